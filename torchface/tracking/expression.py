"""The expression stage: the blendshape weights of a frame at a given head pose.

``ExpressionStage.fit`` prepares the frame's images in the face's projected box, then runs the
non-rigid fit (``torchface.registration.expression.fit_expression``: geometry, texture and the
animation prior), warm started from the expression the tracker holds. It keeps what the fit
needs from earlier frames of the same track:

- the history of previous solutions, oldest first, at most the prior's ``n``: a track's first
  frames have fewer, and the fit uses the prior's exact marginal over the frames there are;
- the texture reference (``expression.texture_reference``): ``rig`` (the rig's own texture,
  shaded as each frame shows it), ``previous`` (the last frame's intensities at its solution)
  or ``first`` (the first tracked frame's, kept); a rig without a texture falls back to
  ``previous``;
- whether the next fit starts fresh (the start, or after a ``reset``: a recovery).

A frame's landmarks (``Frame.landmarks``) join the fit as the landmark term
(``expression.landmarks``) when the rig has a landmark embedding; the embedding (given, or got
from a callable such as ``torchface.landmarks.embedding.embedding_for``) and the landmarks'
points on the rig (``LandmarkRig``) are made once, at the first frame that has landmarks: a run
whose frames carry none never asks for them. A frame without landmarks is fitted without the
term; an embedding that cannot be had turns the term off for the run (a warning says why).

With ``expression.joint`` the fit refines the head pose too, and ``ExpressionStep`` carries the
refined pose. With ``expression.fit: false`` the stage returns the expression it is given.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import Tensor

from torchface.errors import TorchfaceError
from torchface.geometry.projective import bounding_box
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import LandmarkEmbedding, Landmarks
from torchface.models.rig import Rig
from torchface.priors.runtime import MappedWindowPrior, WindowPrior
from torchface.registration.expression import ExpressionResult, fit_expression
from torchface.registration.face_model import FACE_BOX_MARGIN_PX, ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.shading import capture_texture
from torchface.registration.terms.landmarks import LandmarkRig, LandmarkTarget
from torchface.registration.view import View
from torchface.tracking.config import ExpressionConfig, TextureReference

log = logging.getLogger(__name__)

EmbeddingSource = LandmarkEmbedding | Callable[[], LandmarkEmbedding]
"""A rig's landmark embedding, or how to get it when the first frame with landmarks comes."""


@dataclass(frozen=True)
class ExpressionStep:
    """What the stage says about one frame.

    weights: (m,) the frame's weights (fitted, or the expression it was given, copied)
    cam_from_head: the jointly refined pose (float64 (3, 3), (3,)), or None (not joint, no fit)
    stats: the fit's statistics (geometry/texture RMS, inliers, landmark RMS in pixels and the
        kept share of the landmarks, NaN without the landmark term, iterations, cost); {} without
        a fit
    landmarks: the landmark term's target the fit aimed at (the frame's landmarks in the order
        of ``ExpressionStage.embedding``), or None (no landmark term in this frame)
    """

    weights: Tensor
    cam_from_head: Rigid | None = None
    stats: dict[str, float] = field(default_factory=dict)
    landmarks: LandmarkTarget | None = None


@dataclass(frozen=True)
class StageParts:
    """What ``ExpressionStage`` fits one rig with: the rig, its ``ExpressionModel`` (None with
    ``fit: false``), the landmarks' points on it (None: made at the next frame with landmarks)
    and whether its texture differs from the rig's before it."""

    rig: Rig
    model: ExpressionModel | None
    landmarks: LandmarkRig | None
    retextured: bool


class ExpressionStage:
    """``fit(frame images, pose, expression) -> ExpressionStep`` per tracked frame (module docstring).

    prior: a ``WindowPrior`` in the rig's shape names, or None (no prior term); embedding: the
    rig's landmark embedding or a callable that gets it (``EmbeddingSource``), or None (no
    landmark term)
    """

    def __init__(
        self,
        rig: Rig,
        config: ExpressionConfig,
        prior: WindowPrior | MappedWindowPrior | None = None,
        embedding: EmbeddingSource | None = None,
    ) -> None:
        self._config = config
        self._model = ExpressionModel.from_rig(rig, config.solver) if config.fit else None
        self._rig = rig
        self._embedding = embedding
        self._landmarks: LandmarkRig | None = None  # made at the first frame with landmarks
        self._own_surface = _is_own_surface(rig)  # geometry_normals: auto
        # the prior for a history of k = 0..n previous solutions (index k)
        self._priors = [] if prior is None else [prior.shorter(k) for k in range(prior.n + 1)]
        self._keep = 0 if prior is None else prior.n  # previous solutions the prior looks at
        self.reference: TextureReference = config.texture_reference
        if self.reference == "rig" and self._model is not None and self._model.albedo is None:
            if config.solver.use_texture:
                # measured: a texture captured in the first frame instead (its shading divided
                # out) bakes that frame's tracking error in and tracks worse than frame-to-frame flow
                log.info("the rig has no texture: the texture term aims at the previous frame's instead")
            self.reference = "previous"
        self._texture: tuple[Tensor, Tensor] | None = None  # target intensities, valid (1, N)
        self._history: list[Tensor] = []  # previous solutions (m,), oldest first
        self._fresh = True  # the next fit has no previous solution near it (start, recovery)

    @property
    def model(self) -> ExpressionModel | None:
        """The rig's part the fit uses (None with ``fit: false``)."""
        return self._model

    @property
    def embedding(self) -> LandmarkEmbedding | None:
        """The rig's landmark embedding once a frame with landmarks has got it (None before, or
        without a landmark term)."""
        e = self._embedding
        return None if e is None or callable(e) else e

    def parts_for(self, rig: Rig) -> StageParts:
        """What the stage fits ``rig`` with (an adapted rig: same topology and shapes), made
        from what no frame changes, so that an adaptation update's thread may call it: the
        model reshaped (and retextured when the texture changed), the landmarks' points on it
        once they are in use."""
        model = self._model
        retexture = rig.texture is not self._rig.texture
        if model is not None:
            model = model.reshaped(rig)
            if retexture:
                model = model.retextured(rig)
        embedding = self._embedding
        landmarks = None
        if self._landmarks is not None and embedding is not None and not callable(embedding):
            landmarks = LandmarkRig.of(rig, embedding, self._config.landmarks)
        return StageParts(rig, model, landmarks, retexture)

    def set_parts(self, parts: StageParts) -> None:
        """Fit with ``parts`` (``parts_for``) from the next frame on; the history and the
        texture reference stay (they are per vertex and per shape). A rig of another texture
        (one learnt while tracking, ``torchface.adaptation.albedo``, or none) changes the albedo
        the texture term aims at: with ``texture_reference: rig`` the term aims at the rig's
        texture from the next frame on, or at the previous frame's while the rig has none."""
        self._rig = parts.rig
        self._model = parts.model
        self._landmarks = parts.landmarks  # None: made at the next frame with landmarks
        self._own_surface = _is_own_surface(parts.rig)
        if parts.retextured:
            self._aim_at_rig()

    def set_rig(self, rig: Rig) -> None:
        """Fit ``rig`` from the next frame on (``parts_for`` and ``set_parts``)."""
        self.set_parts(self.parts_for(rig))

    def _aim_at_rig(self) -> None:
        """``texture_reference: rig`` after the rig's texture changed: the rig's albedo if it has
        one, else the previous frame's intensities (captured from the next fit on)."""
        if self._config.texture_reference != "rig" or self._model is None:
            return
        ref: TextureReference = "rig" if self._model.albedo is not None else "previous"
        if ref != self.reference:
            log.info("the rig's texture changed: the texture term aims at the %s's from now on", ref)
            self.reference = ref
            self._texture = None

    def reset(self) -> None:
        """A new track: the history goes, and a frame-to-frame texture (it belongs to the lost track)."""
        self._history.clear()
        self._fresh = True
        if self.reference == "previous":
            self._texture = None

    def landmark_target(self, landmarks: Landmarks | None) -> LandmarkTarget | None:
        """The landmark term's target of a frame's landmarks, or None (no landmarks, the term
        off, no embedding, a face score under ``min_presence``)."""
        opt = self._config.landmarks
        if landmarks is None or not opt.enabled or self._embedding is None or self._model is None:
            return None
        if self._landmarks is None:
            embedding = self._embedding
            if callable(embedding):
                try:
                    embedding = embedding()
                except TorchfaceError as e:  # no stored embedding and none can be made here
                    log.warning("the landmark term is off for this run: %s", e)
                    self._embedding = None
                    return None
                self._embedding = embedding  # an adapted rig (``set_rig``) keeps the same one
            self._landmarks = LandmarkRig.of(self._rig, embedding, opt)
        return self._landmarks.observe(landmarks)

    def fit(
        self,
        color: np.ndarray,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        expression: Tensor,
        landmarks: Landmarks | None = None,
    ) -> ExpressionStep:
        """The weights at ``cam_from_head`` (refining it too when joint), from ``expression``.

        color: (H, W, 3) uint8 RGB; depth: (H, W) metres, 0 missing; K: (3, 3) float32
        cam_from_head: float64 (3, 3), (3,); expression: (m,) float32, the warm start and the
            expression whose projection bounds the face box; landmarks: the colour image's, or
            None
        """
        if self._model is None:
            return ExpressionStep(expression.clone())  # each result its own tensor
        opt = self._config.solver
        if opt.geometry_normals == "auto":
            # a track's first fit starts far from the answer, where the model's normals are
            # another expression's: the depth's there, and for a rig fitted to another face
            own = self._own_surface and not self._fresh
            opt = replace(opt, geometry_normals="model" if own else "data")
        pose = Rigid(cam_from_head.rotation.float()[None], cam_from_head.translation.float()[None])
        # the box of the current expression (an open jaw reaches well below the neutral's chin),
        # from the model posed as the fit's first round poses it: the fit takes that view over
        x0 = expression[None]
        view = View.of(self._model, pose, x0.clamp(0.0, 1.0), K)
        roi = bounding_box(view.u, view.v, margin_px=FACE_BOX_MARGIN_PX)
        images = FrameImages.prepare(depth, color, K, roi=roi)
        prior, history = None, None
        target = self.landmark_target(landmarks)
        if self._priors and opt.use_prior:
            # a track's first frames have fewer than n previous solutions: the prior's exact
            # marginal over the frames there are (the first frame: the prior of x alone)
            k = min(len(self._history), len(self._priors) - 1)
            prior = self._priors[k]
            history = torch.stack(self._history[-k:])[None] if k else x0.new_zeros(1, 0, x0.shape[-1])
        res = fit_expression(
            self._model,
            images,
            pose,
            x0,
            opt,
            texture="rig" if self.reference == "rig" else self._texture,
            prior=prior,
            history=history,
            initial=self._fresh,
            joint=self._config.joint,
            landmarks=target,
            view=view,
        )
        refined = None
        if res.cam_from_head is not None:  # joint refinement: the frame's pose is the refined one
            pose = res.cam_from_head
            refined = Rigid(pose.rotation[0].double(), pose.translation[0].double())
        self._fresh = False
        x = res.weights[0]
        if opt.use_texture and (
            self.reference == "previous" or (self.reference == "first" and self._texture is None)
        ):
            self._texture = capture_texture(self._model, pose, res.weights, images, opt, res.on_surface)
        self._history.append(x.detach().clone())
        del self._history[: max(0, len(self._history) - self._keep)]
        return ExpressionStep(x, refined, _stats(res), target)


def _is_own_surface(rig: Rig) -> bool:
    """Whether ``rig`` is taken for the person's own surface, whose normals may direct the
    geometry term (``geometry_normals: auto``): any rig except one the adaptation has fitted to
    another face (``meta['adaptation']`` with updates applied), unless it was calibrated to the
    person (``meta['calibration']``) and only refined (configs/track.yaml has the figures)."""
    if "calibration" in rig.meta:
        return True
    adaptation = rig.meta.get("adaptation")
    return not (isinstance(adaptation, dict) and adaptation.get("updates", 0))


def _stats(res: ExpressionResult) -> dict[str, float]:
    return {
        "geometry_rms_m": float(res.geometry_rms_m[0]),
        "inlier_ratio": float(res.inlier_ratio[0]),
        "texture_rms": float(res.texture_rms[0]),
        "landmark_rms_px": float(res.landmark_rms_px[0]),
        "landmark_inliers": float(res.landmark_inliers[0]),
        "iterations": float(res.iterations[0]),
        "cost": float(res.cost[0]),
    }
