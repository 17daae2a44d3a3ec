"""Online face-model adaptation (after Bouaziz, Wang and Pauly, SIGGRAPH 2013): the rig is fitted
to the person while they are tracked.

- ``basis``: the template's identity modes with their rigid motion on the rigid region removed,
  so that no identity moves the head frame (poses from adapted rigs stay comparable);
- ``keyframes``: the tracked frames the adaptation learns from, chosen for how much new
  expression (and view) space they cover;
- ``identity``: the identity coefficients (and a rigid correction per keyframe) by Gauss-Newton
  over the keyframes' depth, under the modes' N(0, 1) prior;
- ``albedo``: the person's texture, from tracked frames' colour divided by the fitted shading,
  baked into the rig's UV layout, when the rig has none (the ICT kit) or it is not theirs;
- ``online``: what the tracker calls between frames: offer a frame, update, the adapted rig.

The module never touches a tracker: ``torchface.tracking`` owns when updates are applied.
"""
