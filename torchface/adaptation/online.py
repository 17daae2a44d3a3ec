"""Online adaptation as the tracker sees it: offer tracked frames, update between frames, use the
adapted rig.

``OnlineAdaptation(template, options)``: ``offer(...)`` keeps a tracked frame as a keyframe
when it covers new expression or view space (``keyframes``); ``due()`` says an update would use
new keyframes; ``update()`` refits the identity over the keyframes from the current estimate
(``identity``) and returns the update's record, applying the fit only once its evidence shows
that the face is not the template's (an exact rig stays as it is); ``rig()`` is the adapted
rig: the template's topology, shape names, regions and head frame (``basis``) with the
person's neutral. The
template's expression deltas are kept (the identity models of the ICT kit and the default rig
are linear: an identity moves the neutral, its expressions move alike).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from torchface.adaptation.albedo import AlbedoOptions
from torchface.adaptation.basis import head_frame_basis, without_rigid_motion
from torchface.adaptation.correctives import CorrectiveOptions, corrective_basis
from torchface.adaptation.identity import (
    IdentityOptions,
    LandmarkPoints,
    chi2_quantile,
    data_rows,
    evidence,
    fit_identity,
    identity_model,
)
from torchface.adaptation.keyframes import KeyframeOptions, KeyframeSet, crop_keyframe
from torchface.config import ranged
from torchface.geometry.mesh import vertex_normals
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import LandmarkEmbedding
from torchface.models.rig import Rig
from torchface.registration.face_model import ExpressionModel, face_box
from torchface.registration.options import ExpressionOptions, LandmarkOptions


@dataclass(frozen=True)
class AdaptOptions:
    """enabled: adapt while tracking; lag_frames: an update due after frame k runs in a worker
    thread beside the tracking of the next frames and its rig is taken up at frame k +
    lag_frames, waited for if it has not finished (a batch run's results do not depend on
    timing); 0 runs it in the loop, between frames k and k + 1; background: take the rig up as
    soon as its update has finished instead (live mode: the frame loop never waits); min_keyframes:
    keyframes before the first update; min_new: new keyframes since the last update that make
    one due; interval: frames at least between updates (an update costs tens of milliseconds:
    a background step, not every frame's); settled_mm, max_interval: an update that moves the
    fit's vertices by less than ``settled_mm`` (RMS) doubles the frames to the next, up to
    ``max_interval`` (a settled identity is not refitted three times a second for the rest of a
    take), one that moves them more brings ``interval`` back; significance: the rig is adapted only
    once the keyframes' depth shows that the face is not the rig's, at this false-alarm rate
    per update (``identity.evidence`` against the chi-square quantile; an exact rig is then left
    as it is rather than refitted to the noise; 1: adapt from the first update; a rig calibrated
    to the person, ``meta['calibration']``, is refined from the first update);
    keyframes, identity, correctives:
    the parts' settings; albedo: the person's texture, learnt (``enabled``) when the rig has
    none (``torchface.adaptation.albedo``)."""

    enabled: bool = True
    lag_frames: int = ranged(1, 0, 1000)
    background: bool = False
    min_keyframes: int = ranged(3, 1, 1000)
    min_new: int = ranged(1, 1, 1000)
    interval: int = ranged(10, 1, 100000)
    settled_mm: float = ranged(0.1, 0.0, 1000.0)
    max_interval: int = ranged(300, 1, 1000000)
    significance: float = ranged(1e-3, 0.0, 1.0, lo_open=True)
    keyframes: KeyframeOptions = field(default_factory=KeyframeOptions)
    identity: IdentityOptions = field(default_factory=IdentityOptions)
    correctives: CorrectiveOptions = field(default_factory=CorrectiveOptions)
    albedo: AlbedoOptions = field(default_factory=AlbedoOptions)


class OnlineAdaptation:
    """The person's rig, learnt while tracking (module docstring). ``template``: a rig with an
    identity basis; ``association``: the expression fit's options (its subsample and the
    correspondences' rejections)."""

    def __init__(
        self, template: Rig, options: AdaptOptions | None = None, association: ExpressionOptions | None = None
    ) -> None:
        opt = options or AdaptOptions()
        if "calibration" in template.meta:
            ident = replace(opt.identity, row_correlation=opt.identity.calibrated_row_correlation)
            opt = replace(opt, identity=ident)
        self.options = opt
        self.template = template
        self.association = association or ExpressionOptions()
        V = template.num_vertices
        self.basis = (
            head_frame_basis(template)
            if template.identity is not None
            else template.neutral.new_zeros(0, V, 3)
        )
        self.identity_count = self.basis.shape[0]
        # the identity's own subsample: far fewer rows than the expression fit needs
        # (the identity fit's rows run along the model's normals of its own: no shapes' normals)
        sub = replace(
            self.association, max_vertices=self.options.identity.max_vertices, geometry_normals="data"
        )
        self.model = ExpressionModel.from_rig(template, sub)
        self.modes = identity_model(self.model, self.basis)
        ident = self.options.identity
        self.rows = data_rows(self.model, template.regions, ident.skip_regions, ident.max_expression_m)
        self.coeffs = template.neutral.new_zeros(self.basis.shape[0], dtype=torch.float64)
        self._correctives_added = False
        self.version = 0  # updates applied so far
        self.keyframes = KeyframeSet(self.options.keyframes)
        self.updates: list[dict[str, Any]] = []
        self._new = 0  # keyframes kept since the last update
        self._last = -(1 << 30)  # the frame index of the last update
        self._interval = opt.interval  # frames from the last update to the next (``settled_mm``)
        # the evidence has shown the face is not the rig's; a calibrated rig is the person's own,
        # measured, and refined from the first update (its row correlation keeps it close)
        self._adapting = opt.significance >= 1.0 or "calibration" in template.meta
        self._fitted = self.coeffs  # the last update's fit, applied or held
        self._landmarks: tuple[LandmarkEmbedding, LandmarkOptions] | None = None  # ``use_landmarks``

    def use_landmarks(self, embedding: LandmarkEmbedding, options: LandmarkOptions) -> None:
        """The keyframes' landmarks (``offer``) are in this embedding's order: once the rig adapts,
        the identity fit adds their reprojection rows (``identity`` module docstring; with
        ``landmark_row_correlation`` > 0). They take no part in the decision to adapt: a
        landmarker's bias against the embedding is no sign that the face is not the rig's, and
        an exact rig stays as it is (once adapting, an update's recorded ``evidence`` includes
        them)."""
        self._landmarks = (embedding, options)

    def neutral_of(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """The adapted neutral (V, 3) at coefficients y (k,) and its normals (V, 3)."""
        # N[v, c] = template[v, c] + sum_j y[j] basis[j, v, c]
        N = self.template.neutral + torch.einsum("j,jvc->vc", y.to(self.basis.dtype), self.basis)
        return N, vertex_normals(N, self.template.triangles)

    def offer(
        self,
        index: int,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        weights: Tensor,
        version: int | None = None,
        landmarks: tuple[Tensor, Tensor] | None = None,
    ) -> bool:
        """A tracked frame: depth (H, W) metres, K (3, 3), its pose (3, 3)/(3,) and weights (m,);
        version: the update whose rig tracked it (None: the last one); landmarks: its landmarks
        (points (L, 2) pixels, prior weights (L,)) in the order of ``use_landmarks``'s embedding,
        or None. True if kept as a keyframe (only then is the face's box projected: most frames
        are not)."""
        version = self.version if version is None else version
        R = cam_from_head.rotation.reshape(3, 3)
        if not self.keyframes.wants(weights, R, version):
            return False
        pose = Rigid(R.float()[None], cam_from_head.translation.float().reshape(1, 3))
        box = face_box(self.model, pose, weights.float()[None], K, margin_px=self.options.keyframes.margin_px)
        kf = crop_keyframe(depth, K, box, cam_from_head, weights, index, version, landmarks)
        kept = self.keyframes.offer(kf)
        self._new += int(kept)
        return kept

    def due(self, index: int) -> bool:
        """Whether ``update`` at frame ``index`` would learn from keyframes it has not seen."""
        opt = self.options
        return (
            opt.enabled
            and len(self.keyframes.frames) >= opt.min_keyframes
            and self._new >= opt.min_new
            and index - self._last >= self._interval
        )

    def update(self, index: int) -> dict[str, Any]:
        """Refit the identity over the keyframes at frame ``index``; the update's record (also
        in ``updates``)."""
        t0 = time.perf_counter()
        self._last = index
        self._add_correctives()
        points = None
        landmarks = self._landmarks
        # not while held: whether to adapt is the depth's decision alone
        if self._adapting and landmarks is not None and self.options.identity.landmark_row_correlation > 0:
            points = LandmarkPoints.of(self.template, landmarks[0], self.basis, landmarks[1])
        fit = fit_identity(
            self.model,
            self.modes,
            self.neutral_of,
            self.keyframes.frames,
            self.coeffs,
            self.options.identity,
            self.association,
            self.rows,
            points,
        )
        shown, dof = evidence(fit.coeffs, fit.information)
        needed = chi2_quantile(1.0 - self.options.significance, dof)
        self._adapting = self._adapting or (dof > 0 and shown >= needed)  # no rows: nothing shown
        coeffs = fit.coeffs if self._adapting else self.coeffs
        step = float((coeffs - self.coeffs).norm())
        # how far the fit moved from the last one (the fit's vertices, RMS of sum_j dy_j mode_j):
        # a held update's too, so that a face the depth cannot yet tell apart is tested less often
        # only once the fits agree
        dy = (fit.coeffs - self._fitted).to(self.modes.deltas.dtype)
        self._fitted = fit.coeffs
        moved = torch.einsum("j,jnc->nc", dy, self.modes.deltas)
        moved_mm = float(moved.square().sum(-1).mean().sqrt()) * 1e3
        opt = self.options
        settled = moved_mm < opt.settled_mm
        # doubling, capped, but never below ``interval`` (a max_interval set lower than it)
        grown = max(opt.interval, min(2 * self._interval, opt.max_interval))
        self._interval = grown if settled else opt.interval
        self.version += int(self._adapting)
        self.coeffs = coeffs
        self._new = 0
        record = {
            "frame": index,
            "version": self.version,
            "applied": self._adapting,
            "keyframes": [f.index for f in self.keyframes.frames],
            "coeffs": [round(float(c), 5) for c in fit.coeffs[: self.identity_count]],
            "corrective_mm": round(self.corrective_rms_m() * 1e3, 4),
            "step": round(step, 5),
            "moved_mm": round(moved_mm, 4),
            "evidence": round(shown, 2),
            "evidence_needed": round(needed, 2),
            "evidence_dof": dof,
            "next_in": self._interval,
            "rms_mm": [round(r * 1e3, 4) for r in fit.rms_m],
            "rows": fit.rows,
            "landmark_rows": fit.landmark_rows,
            "ms": round((time.perf_counter() - t0) * 1e3, 2),
        }
        self.updates.append(record)
        return record

    def rig(self) -> Rig:
        """The adapted rig: the template with the person's neutral (same topology, names,
        regions, head frame); ``meta['adaptation']`` says how it was made."""
        N, _ = self.neutral_of(self.coeffs)
        meta = dict(self.template.meta)
        meta["adaptation"] = {
            "identity_coeffs": [float(c) for c in self.coeffs[: self.identity_count]],
            "corrective_rms_mm": self.corrective_rms_m() * 1e3,
            "updates": self.version,
        }
        return replace(self.template, neutral=N.to(self.template.neutral.dtype), meta=meta)

    def _add_correctives(self) -> None:
        """Join the smooth corrections' modes to the identity's, once, at the first update (their
        harmonics cost up to seconds to compute: an update's work, not the tracker's start)."""
        opt = self.options.correctives
        if self._correctives_added or opt.count == 0:
            return
        self._correctives_added = True
        extra = without_rigid_motion(
            self.template, corrective_basis(self.template, opt.count, opt.amplitude_m)
        )
        self.basis = torch.cat((self.basis, extra.to(self.basis.dtype)))
        self.modes = identity_model(self.model, self.basis)
        self.coeffs = torch.cat((self.coeffs, self.coeffs.new_zeros(extra.shape[0])))
        self._fitted = torch.cat((self._fitted, self._fitted.new_zeros(extra.shape[0])))

    def corrective_rms_m(self) -> float:
        """The RMS over the rig's vertices of the smooth correction learnt so far (metres)."""
        z = self.coeffs[self.identity_count :]
        if z.numel() == 0:
            return 0.0
        d = torch.einsum("j,jvc->vc", z.to(self.basis.dtype), self.basis[self.identity_count :])
        return float(d.double().square().sum(-1).mean().sqrt())
