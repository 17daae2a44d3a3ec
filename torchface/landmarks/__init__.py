"""Learned 2D facial landmarks (MediaPipe Face Landmarker's 478 points) and where they sit on a rig.

``types``: what the parts exchange, ``Landmarks`` (one frame's points) and ``LandmarkEmbedding``
(the points' places on a rig's surface). The runtime that finds them in a colour image, the
embedding maker and the fit's landmark term (``torchface.registration.terms.landmarks``) build on
these two and nothing else.
"""
