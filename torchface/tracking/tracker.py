"""The tracker: one object that takes frames and returns per-frame results.

``Tracker(rig, config, prior=None, weights=None)``; ``process(frame) -> FrameResult``. It
composes the stages, each with its own state:

- ``rigid_stage`` (``torchface.tracking.rigid``): ICP of the current expression from the
  previous pose; on a loss (or at the start) detection, coarse pose and ICP from there;
- ``status_machine`` (``torchface.tracking.status``): ``init``, ``tracking``, ``lost`` (the
  reason says why), ``recovered``;
- ``filter``: the adaptive temporal pose filter (``torchface.registration.filter``);
- ``expression_stage`` (``torchface.tracking.expression``): the non-rigid fit of the weights,
  warm started from the previous frame; its result is the expression the next frame's ICP
  registers. With ``expression.fit: false`` the expression stays fixed (zeros or the configured
  weights). With ``expression.joint: true`` (the default) the fit starts from the ICP pose and
  refines it too; the *refined* pose then goes through the filter and is the frame's
  ``cam_from_head``; the raw ICP pose starts the next frame's ICP.
- ``adaptation_stage`` (``torchface.tracking.adaptation``): each tracked frame is offered as a
  keyframe; updates of the rig to the person (``adapt``) run in a worker thread beside the next
  frames and are taken up at the start of a frame, never mid-solve (``prepare_rig`` builds the
  stages' models of the new rig there, ``install_rig`` swaps them in). ``rig`` is the rig in use.

Stages per frame are timed, milliseconds in ``FrameResult.timings_ms``: ``preprocess`` (the
depth map to a tensor), ``rigid``, ``detect`` (only when not tracking), ``filter``,
``expression``, ``adapt`` (keyframes, and an update when one runs in the loop: ``lag_frames: 0``) and
``total``. Poses are ``cam_from_head``: the rig's model frame to the OpenCV camera frame,
metres.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchface.config import ConfigError
from torchface.errors import ShapeNameError
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import LandmarkEmbedding
from torchface.models.rig import Rig
from torchface.priors.runtime import MappedWindowPrior, PriorNamesError, WindowPrior, prior_for_rig
from torchface.registration.detect import FaceDetection
from torchface.registration.filter import PoseFilter
from torchface.sensors.frame import Frame
from torchface.tracking.adaptation import AdaptationStage
from torchface.tracking.config import TrackConfig
from torchface.tracking.expression import EmbeddingSource, ExpressionStage, ExpressionStep, StageParts
from torchface.tracking.rigid import Acquisition, IcpModel, RigidStage, RigidStep
from torchface.tracking.status import Status, StatusMachine

# diagnostics.json precision: 0.1 micrometre, 1e-7 of a ratio; timestamps to the microsecond,
# timings to the microsecond (milliseconds with 3 decimals)
_DIGITS = 7
_TIMESTAMP_DIGITS = 6
_TIMING_DIGITS = 3


@dataclass(frozen=True)
class FrameResult:
    """What the tracker says about one frame.

    status: one of ``torchface.tracking.status.STATUSES``
    cam_from_head: the filtered (and, when joint, refined) pose, rotation (3, 3), translation (3,),
        float64, or None when lost
    cam_from_head_raw: the ICP pose before filtering, or None
    weights: (m,) blendshape weights of this frame (fitted, or the fixed expression), or None
    rmse_m, inlier_ratio, iterations, converged: of the last ICP run on this frame
    expression: the expression fit's statistics (geometry/texture RMS, inliers, landmark RMS in
        pixels and the kept share of the landmarks), if it ran
    detection: the detection used on this frame, if any
    reason: why the frame is lost (or what preceded a recovery); "" otherwise
    timings_ms: per stage, plus ``total``
    """

    index: int
    timestamp: float
    status: Status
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
            return None if not math.isfinite(x) else round(float(x), _DIGITS)

        return {
            "index": self.index,
            "timestamp": round(self.timestamp, _TIMESTAMP_DIGITS),
            "status": self.status,
            "rmse_m": num(self.rmse_m),
            "inlier_ratio": num(self.inlier_ratio),
            "iterations": self.iterations,
            "converged": self.converged,
            "detection": None if self.detection is None else self.detection.as_dict(),
            "reason": self.reason,
            "expression": {k: num(v) for k, v in self.expression.items()},
            "timings_ms": {k: round(v, _TIMING_DIGITS) for k, v in self.timings_ms.items()},
        }


@dataclass(frozen=True)
class PreparedRig:
    """A rig (float32) with the stages' models of it (``Tracker.prepare_rig``): taking it up
    between frames is a swap (``Tracker.install_rig``)."""

    rig: Rig
    icp: IcpModel
    expression: StageParts


class Tracker:
    """``Tracker(rig, config, prior=None)``; ``process(frame) -> FrameResult`` per frame.

    Live capture and batch runs use the same object. ``prior``: a ``WindowPrior``
    (``torchface.priors.runtime``) or None; one in other names (ARKit's) is carried onto the
    rig's shapes through the linear name mapping. ``weights`` (m,) fixes the expression
    (default: the configured ``expression.weights``, else neutral). ``embedding``: the rig's
    landmark embedding (``torchface.landmarks``) or a callable that gets it at the first frame
    with landmarks: the frames' landmarks join the expression fit (``expression.landmarks``);
    None: they are not used.
    """

    def __init__(
        self,
        rig: Rig,
        config: TrackConfig | None = None,
        prior: Any = None,
        weights: Tensor | None = None,
        embedding: EmbeddingSource | None = None,
    ) -> None:
        self.rig = rig.to(dtype=torch.float32)
        self.config = config or TrackConfig()
        self.prior: WindowPrior | MappedWindowPrior | None = None
        if prior is not None:
            self.prior = prior_for_rig(prior, self.rig.names)
        w = self.rig.zeros()
        for name, value in self.config.expression.weights.items():
            try:
                w[self.rig.index(name)] = float(value)
            except ShapeNameError as e:  # a config written for another rig: name the key
                key = name if len(name) <= 40 else name[:37] + "..."
                raise ConfigError(f"expression.weights.{key}: {e}") from None
        if weights is not None:
            w = torch.as_tensor(weights, dtype=torch.float32).reshape(self.rig.num_shapes)
        self._initial_weights = w.clone()  # the expression a fresh track starts from
        c = self.config
        self.rigid_stage = RigidStage(self.rig, c.rigid, c.loss, c.detect, w)
        self.status_machine = StatusMachine()
        self.filter = PoseFilter(c.filter)
        self.expression_stage = ExpressionStage(self.rig, c.expression, self.prior, embedding)
        self.adaptation_stage = AdaptationStage(self.rig, c.adapt, c.expression.solver, self.prepare_rig)
        start = self.adaptation_stage.start_rig()  # without a texture learnt to replace it
        if start is not self.rig:
            self.use_rig(start)

    # ------------------------------------------------------------------ state
    @property
    def tracking(self) -> bool:
        return self.rigid_stage.pose is not None

    @property
    def expression(self) -> Tensor:
        """(m,) the expression the next frame's ICP registers (a copy)."""
        return self.rigid_stage.model.weights.clone()

    @torch.inference_mode()
    def set_expression(self, weights: Tensor) -> None:
        """Use ``weights`` (m,) as the expression ICP registers from the next frame on."""
        self.rigid_stage.model.set_expression(weights)

    @torch.inference_mode()
    def reset(self) -> None:
        """Forget the pose: the next frame starts from a detection (the expression's history and
        a frame-to-frame texture go too: they belong to the lost track)."""
        self.rigid_stage.reset()
        self.filter.reset()
        self.expression_stage.reset()
        # the lost track's expression (a wide-open jaw, say) must not steer re-detection
        self.set_expression(self._initial_weights)

    # -------------------------------------------------------------- the loop
    # inference mode: no autograd bookkeeping per operation (measured: a fifth of a frame's CPU
    # time); every method that changes the tracker's tensors runs in it, so that none of them is
    # modified in place outside it
    @torch.inference_mode()
    def process(self, frame: Frame) -> FrameResult:
        t_start, cpu_start = time.perf_counter(), time.thread_time()
        timings: dict[str, float] = {}
        clock = [t_start]

        def lap(name: str) -> None:
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + (now - clock[0]) * 1e3
            clock[0] = now

        adapted = self.adaptation_stage.take(frame.index)  # between frames: never mid-solve
        if adapted is not None:
            self.install_rig(adapted)
        d = np.asarray(frame.depth, dtype=np.float32)
        # holes may stay NaN: the projective kernel and every other reader clean the pixels
        # they gather; nothing writes into this tensor
        depth = torch.from_numpy(d if d.flags.writeable else d.copy())
        K = frame.intrinsics.K(torch.float32)
        lap("preprocess")

        followed: RigidStep | None = None
        acquired: Acquisition | None = None
        if self.rigid_stage.pose is not None:
            followed = self.rigid_stage.follow(depth, K)
            lap("rigid")
            if followed.pose is None:
                self.reset()
        if self.rigid_stage.pose is None:
            acquired = self.rigid_stage.acquire(
                frame.color, frame.depth, frame.intrinsics, depth, K, lap, frame.landmarks
            )
        update = self.status_machine.update(frame.index, followed, acquired)
        pose = self.rigid_stage.pose
        filtered: Rigid | None = None
        step: ExpressionStep | None = None
        if pose is not None:
            ex = self.config.expression
            if ex.fit and ex.joint:
                # joint: pose and expression refined together from the ICP pose, then the
                # refined pose is filtered (filtering first would let the refinement undo it)
                step = self._fit(frame, depth, K, pose)
                lap("expression")
                filtered = self.filter.update(step.cam_from_head if step.cam_from_head is not None else pose)
                lap("filter")
            else:
                # the paper's order: the filtered pose, then the expression with that pose fixed
                filtered = self.filter.update(pose)
                lap("filter")
                step = self._fit(frame, depth, K, filtered)
                lap("expression")
        # a fitted expression (not a fixed one) of a frame tracked on from the last
        fitted = self.expression_stage.model is not None and update.status == "tracking"
        if fitted and step is not None and filtered is not None:
            lm, embedding = step.landmarks, self.expression_stage.embedding
            if lm is not None and embedding is not None:  # the identity fit reads them too
                self.adaptation_stage.use_landmarks(embedding, lm.options)
            self.adaptation_stage.observe(
                frame.index,
                depth,
                K,
                filtered,
                step.weights,
                frame.color,
                None if lm is None else (lm.points[0], lm.weight[0]),
            )
            lap("adapt")
        # the last ICP run on this frame: from the detection if one ran, else from the last pose
        icp = acquired.icp if acquired is not None else None
        if icp is None and followed is not None:
            icp = followed.icp
        timings["total"] = (time.perf_counter() - t_start) * 1e3
        # this thread's CPU time: what the frame cost, whatever else ran beside it (a reader
        # thread decoding the next frames, other processes)
        timings["cpu"] = (time.thread_time() - cpu_start) * 1e3
        return FrameResult(
            index=frame.index,
            timestamp=frame.timestamp,
            status=update.status,
            cam_from_head=filtered,
            cam_from_head_raw=pose,
            weights=None if step is None else step.weights,
            rmse_m=float(icp.rmse[0]) if icp is not None else math.nan,
            inlier_ratio=float(icp.inlier_ratio[0]) if icp is not None else 0.0,
            iterations=int(icp.iterations[0]) if icp is not None else 0,
            converged=bool(icp.converged[0]) if icp is not None else False,
            detection=None if acquired is None else acquired.detection,
            reason=update.reason,
            timings_ms=timings,
            expression={} if step is None else step.stats,
        )

    def use_rig(self, rig: Rig) -> None:
        """Track with ``rig`` from the next frame on (an adapted rig: the same topology, shape
        names and head frame); pose, filter and expression history stay."""
        self.install_rig(self.prepare_rig(rig))

    def prepare_rig(self, rig: Rig) -> PreparedRig:
        """``rig`` (an adapted rig, as ``use_rig`` takes) with the stages' models built from it:
        the costly part of changing rigs, which reads nothing a frame changes, so that an
        adaptation update's thread makes it while frames are tracked."""
        r = rig.to(dtype=torch.float32)
        return PreparedRig(r, self.rigid_stage.model_for(r), self.expression_stage.parts_for(r))

    def install_rig(self, prepared: PreparedRig) -> None:
        """Track with a ``prepare_rig`` result from the next frame on (``use_rig``)."""
        self.rig = prepared.rig
        self.rigid_stage.set_model(prepared.icp)
        self.expression_stage.set_parts(prepared.expression)

    def _fit(self, frame: Frame, depth: Tensor, K: Tensor, cam_from_head: Rigid) -> ExpressionStep:
        """The expression stage at ``cam_from_head``; its weights become what ICP registers next."""
        step = self.expression_stage.fit(
            frame.color, depth, K, cam_from_head, self.rigid_stage.model.weights, frame.landmarks
        )
        self.set_expression(step.weights)
        return step


def open_tracker(rig_spec: str, prior_path: str | None, config: TrackConfig) -> Tracker:
    """A ``Tracker`` of the rig ``rig_spec`` (a rig file or ``default``) with the animation
    prior file ``prior_path`` (None: no prior): fitted in the rig's shape names, or in others
    that map onto them (ARKit's: ``torchface.priors.runtime.prior_for_rig``); errors name the file.
    The rig's landmark embedding (stored beside it, shipped or cached, else made by the landmark
    runtime: ``torchface.landmarks.embedding.embedding_for``) is got at the first frame that
    carries landmarks."""
    from torchface.models import open_rig
    from torchface.priors.prior_file import PriorFileError, load_prior

    rig = open_rig(rig_spec)
    prior = None
    if prior_path is not None:
        try:
            prior = prior_for_rig(load_prior(prior_path).window_prior(torch.float64), rig.names)
        except PriorNamesError as e:
            raise PriorFileError(f"{prior_path}: {e}") from None

    def embedding() -> LandmarkEmbedding:
        from torchface.landmarks.embedding import embedding_for

        return embedding_for(rig)

    return Tracker(rig, config, prior=prior, embedding=embedding)
