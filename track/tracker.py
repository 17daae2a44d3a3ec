"""The tracker's frame loop: one object that takes frames and returns per-frame results.

Stages per frame (each timed, milliseconds in ``FrameResult.timings_ms``):
- ``preprocess``: the depth map to a tensor;
- ``rigid``: projective point-to-plane ICP of the current expression from the previous pose;
- ``detect``: only when not tracking (the start, or after a loss): Haar cascade / depth blob,
  coarse pose, then ICP with the wide ``init_icp`` schedule;
- ``filter``: the adaptive temporal pose filter;
- ``expression``: the non-rigid fit of the blendshape weights with the filtered pose fixed
  (``torchface.registration.expression``: geometry, texture and the animation prior), warm
  started from the previous frame; its result is the expression the next frame's ICP registers.
  With ``expression.fit: false`` the expression stays fixed (zeros or the configured weights).
  With ``expression.joint: true`` (the default) the fit starts from the ICP pose and refines it
  too (6 more unknowns of the same solve); the *refined* pose then goes through the filter and
  is the frame's ``cam_from_head``; the raw ICP pose starts the next frame's ICP.

Status per frame: ``init`` (first lock), ``tracking``, ``lost`` (no pose this frame; the
reason says why), ``recovered`` (locked again by re-detection after a loss). Poses are
``cam_from_head``: the rig's model frame to the OpenCV camera frame, metres.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.priors.runtime import PriorNamesError, prior_for_rig
from torchface.registration.detect import FaceDetection, coarse_pose, detect_face
from torchface.registration.expression import (
    ExpressionModel,
    ExpressionResult,
    FrameImages,
    capture_texture,
    face_box,
    fit_expression,
)
from torchface.registration.filter import PoseFilter, rotation_angle_deg
from torchface.registration.icp import IcpOptions, RigidResult, icp_projective, region_weights, subsample
from torchface.sensors.frame import Frame
from track.config import TrackConfig

log = logging.getLogger(__name__)

STATUSES = ("init", "tracking", "lost", "recovered")
_NORMALS_REFRESH_M = 1e-3  # ICP model normals are recomputed once a point moved this far


@dataclass(frozen=True)
class FrameResult:
    """What the tracker says about one frame.

    cam_from_head: the filtered (and, when joint, refined) pose, rotation (3, 3), translation (3,),
        float64, or None when lost
    cam_from_head_raw: the ICP pose before filtering, or None
    weights: (m,) blendshape weights of this frame (fitted, or the fixed expression), or None
    rmse_m, inlier_ratio, iterations, converged: of the last ICP run on this frame
    expression: the expression fit's statistics (geometry/texture RMS, inliers), if it ran
    detection: the detection used on this frame, if any
    reason: why the frame is lost (or what preceded a recovery); "" otherwise
    timings_ms: per stage, plus ``total``
    """

    index: int
    timestamp: float
    status: str
    cam_from_head: Rigid | None
    cam_from_head_raw: Rigid | None
    weights: Tensor | None
    rmse_m: float
    inlier_ratio: float
    iterations: int
    converged: bool
    detection: FaceDetection | None = None
    reason: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    expression: dict[str, float] = field(default_factory=dict)

    @property
    def has_pose(self) -> bool:
        return self.cam_from_head is not None

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the per-frame entries of diagnostics.json)."""

        def num(x: float) -> float | None:
            return None if not math.isfinite(x) else round(float(x), 7)

        return {
            "index": self.index,
            "timestamp": round(self.timestamp, 6),
            "status": self.status,
            "rmse_m": num(self.rmse_m),
            "inlier_ratio": num(self.inlier_ratio),
            "iterations": self.iterations,
            "converged": self.converged,
            "detection": None if self.detection is None else self.detection.as_dict(),
            "reason": self.reason,
            "expression": {k: num(v) for k, v in self.expression.items()},
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
        }


class Tracker:
    """``Tracker(rig, config, prior=None)``; ``process(frame) -> FrameResult`` per frame.

    Live capture and batch runs use the same object. ``weights`` (m,) fixes the expression
    (default: the configured ``expression.weights``, else neutral).
    """

    def __init__(
        self, rig: Rig, config: TrackConfig | None = None, prior: Any = None, weights: Tensor | None = None
    ) -> None:
        self.rig = rig.to(dtype=torch.float32)
        self.config = config or TrackConfig()
        # a WindowPrior (torchface.priors.runtime) or None; a prior in other names (ARKit's)
        # is carried onto the rig's shapes through the linear name mapping
        self.prior = None if prior is None else prior_for_rig(prior, self.rig.names)
        # the prior for a history of k = 0..n previous solutions (index k)
        self._priors = [] if self.prior is None else [self.prior.shorter(k) for k in range(self.prior.n + 1)]
        w = self.rig.zeros()
        for name, value in self.config.expression.weights.items():
            w[self.rig.index(name)] = float(value)
        if weights is not None:
            w = torch.as_tensor(weights, dtype=torch.float32).reshape(self.rig.num_shapes)
        self._initial_weights = w.clone()  # the expression a fresh track starts from
        self._weights = w
        vw = region_weights(self.rig.neutral, self.rig.regions, self.config.rigid.weights)
        self._idx = subsample(vw, self.config.rigid.max_points)
        self._vertex_weights = vw[self._idx]
        self._sub_neutral = self.rig.neutral[self._idx]
        self._sub_deltas = self.rig.deltas[:, self._idx]
        self._points, self._normals = self._model_points(w)
        self._normals_at = self._points  # the points the normals were computed at
        self.filter = PoseFilter(self.config.filter)
        self._pose: Rigid | None = None  # raw ICP pose of the last tracked frame
        self._ever_tracked = False
        self._lost_reason = "no face found yet"
        ex = self.config.expression
        self._model = ExpressionModel.from_rig(self.rig, ex.solver) if ex.fit else None
        self._texture: tuple[Tensor, Tensor] | None = None  # target intensities, valid (1, N)
        self._reference = ex.texture_reference
        if self._reference == "rig" and self._model is not None and self._model.albedo is None:
            if ex.solver.use_texture:
                # measured: a texture captured in the first frame instead (its shading divided
                # out) bakes that frame's tracking error in and tracks worse than frame-to-frame flow
                log.info("the rig has no texture: the texture term aims at the previous frame's instead")
            self._reference = "previous"
        self._history: list[Tensor] = []  # previous solutions (m,), oldest first
        self._last_fit: ExpressionResult | None = None
        self._fresh = True  # the next fit has no previous solution near it (start, recovery)
        self._refined: Rigid | None = None  # this frame's jointly refined pose, if any

    # ------------------------------------------------------------------ state
    @property
    def tracking(self) -> bool:
        return self._pose is not None

    @property
    def expression(self) -> Tensor:
        """(m,) the expression the next frame's ICP registers (a copy)."""
        return self._weights.clone()

    def reset(self) -> None:
        """Forget the pose: the next frame starts from a detection (the expression's history and
        a frame-to-frame texture go too: they belong to the lost track)."""
        self._pose = None
        self.filter.reset()
        self._history.clear()
        self._fresh = True
        # the lost track's expression (a wide-open jaw, say) must not steer re-detection
        self.set_expression(self._initial_weights)
        if self._reference == "previous":
            self._texture = None

    def _model_points(self, weights: Tensor) -> tuple[Tensor, Tensor]:
        verts = self.rig.evaluate(weights)
        return verts[self._idx].contiguous(), self.rig.normals(verts)[self._idx].contiguous()

    # -------------------------------------------------------------- the loop
    def process(self, frame: Frame) -> FrameResult:
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        clock = [t_start]

        def lap(name: str) -> None:
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + (now - clock[0]) * 1e3
            clock[0] = now

        K = frame.intrinsics
        d = np.asarray(frame.depth, dtype=np.float32)
        # torch.nan_to_num: 4x faster than numpy's here; it copies, so the frame stays intact
        depth = torch.nan_to_num(torch.from_numpy(d if d.flags.writeable else d.copy()), nan=0.0)
        Kt = K.K(torch.float32)
        lap("preprocess")

        status, reason = "lost", ""
        res: RigidResult | None = None
        detection: FaceDetection | None = None
        pose: Rigid | None = None
        if self._pose is not None:
            res = self._icp(depth, Kt, self._pose, self.config.rigid.icp)
            lap("rigid")
            pose, why = self._accept(res, self._pose)
            if pose is not None:
                status = "tracking"
            else:
                reason = f"tracking lost: {why}"
                log.info("frame %d: %s", frame.index, reason)
                self._lost_reason = reason
                self.reset()
        if pose is None:
            detection = detect_face(frame.color, frame.depth, K, self.config.detect)
            lap("detect")
            if detection is None:
                reason = reason or f"no face detected ({self._lost_reason})"
            else:
                try:
                    start: Rigid | None = coarse_pose(detection, frame.depth, K, self._points, self._normals)
                except TorchfaceError as e:  # an odd depth in the box: this frame is lost, not the run
                    start, why = None, f"coarse pose failed: {e}"
                lap("detect")
                if start is not None:
                    res = self._icp(depth, Kt, start, self.config.rigid.init_icp)
                    lap("rigid")
                    pose, why = self._accept(res, None)
                if pose is None:
                    failed = f"detected ({detection.method}) but ICP failed: {why}"
                    reason = f"{reason}; {failed}" if reason else failed
                else:
                    status = "recovered" if self._ever_tracked else "init"
                    if reason:
                        reason += "; re-detected"
            if pose is None:
                self._lost_reason = reason
        filtered: Rigid | None = None
        weights: Tensor | None = None
        if pose is not None:
            self._pose = pose
            self._ever_tracked = True
            self._refined = None
            if self.config.expression.fit and self.config.expression.joint:
                # joint: pose and expression refined together from the ICP pose, then the
                # refined pose is filtered (filtering first would let the refinement undo it)
                weights = self._fit_expression(frame, depth, Kt, pose)
                lap("expression")
                filtered = self.filter.update(self._refined if self._refined is not None else pose)
                lap("filter")
            else:
                # the paper's order: the filtered pose, then the expression with that pose fixed
                filtered = self.filter.update(pose)
                lap("filter")
                weights = self._fit_expression(frame, depth, Kt, filtered)
                lap("expression")
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            status=status,
            cam_from_head=filtered,
            cam_from_head_raw=pose,
            weights=weights,
            rmse_m=float(res.rmse[0]) if res is not None else math.nan,
            inlier_ratio=float(res.inlier_ratio[0]) if res is not None else 0.0,
            iterations=int(res.iterations[0]) if res is not None else 0,
            converged=bool(res.converged[0]) if res is not None else False,
            detection=detection,
            reason=reason,
            timings_ms=timings,
            expression=self._fit_stats() if weights is not None else {},
        )

    # ---------------------------------------------------------------- stages
    def _icp(self, depth: Tensor, K: Tensor, start: Rigid, options: IcpOptions) -> RigidResult:
        init = Rigid(start.rotation.to(torch.float32)[None], start.translation.to(torch.float32)[None])
        return icp_projective(self._points, self._normals, self._vertex_weights, depth, K, init, options)

    def _accept(self, res: RigidResult, previous: Rigid | None) -> tuple[Rigid | None, str]:
        """The ICP pose (float64) if it passes the loss tests, else (None, why)."""
        lo = self.config.loss
        ratio, rmse = float(res.inlier_ratio[0]), float(res.rmse[0])
        if not ratio >= lo.min_inlier_ratio:
            return None, f"inlier ratio {ratio:.2f} < {lo.min_inlier_ratio}"
        if not rmse <= lo.max_rmse_m:
            return None, f"residual RMS {rmse * 1e3:.2f} mm > {lo.max_rmse_m * 1e3:.2f} mm"
        pose = Rigid(res.cam_from_model.rotation[0].double(), res.cam_from_model.translation[0].double())
        if previous is not None:
            jump_deg = float(rotation_angle_deg(pose.rotation, previous.rotation.double()))
            jump_m = float((pose.translation - previous.translation.double()).norm())
            if jump_deg > lo.max_jump_deg or jump_m > lo.max_jump_m:
                return None, f"implausible jump of {jump_deg:.1f} deg, {jump_m * 1e3:.0f} mm in one frame"
        return pose, ""

    def _fit_expression(self, frame: Frame, depth: Tensor, K: Tensor, cam_from_head: Rigid) -> Tensor:
        """The non-rigid stage: fit the weights at ``cam_from_head`` (refining it too when joint),
        warm started from the last frame; the result becomes the expression the next frame's ICP
        registers, and a refined pose is left in ``self._refined``."""
        if self._model is None:
            self._last_fit = None
            return self._weights.clone()  # each result its own tensor
        opt = self.config.expression.solver
        pose = Rigid(cam_from_head.rotation.float()[None], cam_from_head.translation.float()[None])
        color = torch.from_numpy(np.array(frame.color, copy=True))
        images = FrameImages.prepare(depth, color, K, roi=self._face_box(pose, K))
        x0 = self._weights[None]
        prior, history = None, None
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
            texture="rig" if self._reference == "rig" else self._texture,
            prior=prior,
            history=history,
            initial=self._fresh,
            joint=self.config.expression.joint,
        )
        if res.cam_from_head is not None:  # joint refinement: the frame's pose is the refined one
            pose = res.cam_from_head
            self._refined = Rigid(pose.rotation[0].double(), pose.translation[0].double())
        self._last_fit = res
        self._fresh = False
        x = res.weights[0]
        if opt.use_texture and (
            self._reference == "previous" or (self._reference == "first" and self._texture is None)
        ):
            self._texture = capture_texture(self._model, pose, res.weights, images, opt)
        self._history.append(x.detach().clone())
        keep = self.prior.n if self.prior is not None else 0
        del self._history[: max(0, len(self._history) - keep)]
        self.set_expression(x)
        return x

    def _face_box(self, pose: Rigid, K: Tensor) -> tuple[int, int, int, int]:
        """(u0, v0, u1, v1): the projected bounding box of the face at ``pose``, with a margin."""
        assert self._model is not None
        # the current expression (an open jaw reaches well below the neutral's chin)
        return face_box(self._model, pose, self._weights[None], K)

    def _fit_stats(self) -> dict[str, float]:
        res = self._last_fit
        if res is None:
            return {}
        return {
            "geometry_rms_m": float(res.geometry_rms_m[0]),
            "inlier_ratio": float(res.inlier_ratio[0]),
            "texture_rms": float(res.texture_rms[0]),
            "iterations": float(res.iterations[0]),
            "cost": float(res.cost[0]),
        }

    def set_expression(self, weights: Tensor) -> None:
        """Use ``weights`` (m,) as the expression ICP registers from the next frame on."""
        w = torch.as_tensor(weights, dtype=torch.float32).reshape(self.rig.num_shapes)
        if torch.equal(w, self._weights):
            return
        self._weights = w
        # the ICP points are cheap on their own; the normals need the whole mesh, so they are
        # refreshed only once the points have moved by more than ``_NORMALS_REFRESH_M``
        # v[i, c] = neutral[idx_i, c] + sum_k w[k] deltas[k, idx_i, c]
        pts = self._sub_neutral + torch.einsum("k,kic->ic", w, self._sub_deltas)
        if float((pts - self._normals_at).norm(dim=-1).max()) > _NORMALS_REFRESH_M:
            self._points, self._normals = self._model_points(w)
            self._normals_at = self._points
        else:
            self._points = pts


def open_tracker(rig_spec: str, prior_path: str | None, config: TrackConfig) -> Tracker:
    """A ``Tracker`` of the rig ``rig_spec`` (a rig file or ``default``) with the animation
    prior file ``prior_path`` (None: no prior): fitted in the rig's shape names, or in others
    that map onto them (ARKit's: ``torchface.priors.runtime.prior_for_rig``); errors name the file."""
    from torchface.models import open_rig
    from torchface.priors.prior_file import PriorFileError, load_prior

    rig = open_rig(rig_spec)
    prior = None
    if prior_path is not None:
        try:
            prior = prior_for_rig(load_prior(prior_path).window_prior(torch.float64), rig.names)
        except PriorNamesError as e:
            raise PriorFileError(f"{prior_path}: {e}") from None
    return Tracker(rig, config, prior=prior)
