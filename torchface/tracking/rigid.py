"""The rigid stage: the head pose by projective point-to-plane ICP of the current expression.

- ``follow``: ICP from the previous frame's pose (``rigid.icp``, a short schedule), then the loss
  tests (``loss``: inlier ratio, residual RMS, an implausible jump from the previous pose);
- ``acquire``: when there is no pose to start from (the start, or after a loss): a face
  detection (Haar cascade / depth blob, ``detect``), a coarse pose from the depth in its box,
  then ICP with the wide ``rigid.init_icp`` schedule and the same tests (no jump test).

ICP registers ``IcpModel``: a strided subset of the rig's weighted vertices posed in the
expression the tracker holds (``set_expression``). Poses are ``cam_from_head``: the rig's model
frame to the OpenCV camera frame (x right, y down, z forward), metres; accepted poses are
float64, (3, 3) rotation and (3,) translation.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.mesh import vertex_normals
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import Landmarks
from torchface.models.rig import Rig, blend
from torchface.registration.detect import (
    LANDMARK_POINTS,
    DetectOptions,
    FaceDetection,
    coarse_pose,
    detect_face,
    landmark_pose,
)
from torchface.registration.filter import rotation_angle_deg
from torchface.registration.icp import IcpOptions, RigidResult, icp_projective, region_weights, subsample
from torchface.tracking.config import LossOptions, RigidConfig

# The ICP points follow the expression exactly (a blend of the subsampled vertices is cheap);
# their normals need the whole mesh evaluated, so they are recomputed only once some point has
# moved this far from where they were computed: a frame-to-frame expression change moves points
# by less, so most frames pay for the blend alone, while the normals never lag by more than
# the sensor's own depth step at arm's length (about a millimetre for a Kinect v1).
_NORMALS_REFRESH_M = 1e-3

# After a detection the face must look toward the camera: beyond this angle between the face's
# forward axis and the direction to the camera the sensor could not have seen it as a face
_MAX_FACING_DEG = 75.0
# ICP iterations that rank the starts after a detection (the gate has shrunk from 6 cm to 1 cm)
_SCREEN_ITERATIONS = 8

Lap = Callable[[str], None]
"""``lap(stage)``: the tracker's stopwatch; adds the time since the last lap to ``stage``."""


@dataclass(frozen=True)
class RigidStep:
    """One ICP run and its verdict.

    icp: the ICP result (batch of one), or None when no ICP ran (the coarse pose failed)
    pose: the accepted ``cam_from_head`` (float64), or None when a test failed
    why: what failed ("" when accepted)
    """

    icp: RigidResult | None
    pose: Rigid | None
    why: str = ""


@dataclass(frozen=True)
class Acquisition:
    """A (re)acquisition: the detection (None: no face found) and, given one, the ICP from it."""

    detection: FaceDetection | None
    step: RigidStep | None = None

    @property
    def pose(self) -> Rigid | None:
        return None if self.step is None else self.step.pose

    @property
    def icp(self) -> RigidResult | None:
        return None if self.step is None else self.step.icp


class IcpModel:
    """The model points ICP registers: ``points``, ``normals`` (N, 3) of a strided subset of the
    rig's weighted vertices (``rigid.weights``, at most ``rigid.max_points``), posed in the
    expression ``weights`` (m,)."""

    def __init__(self, rig: Rig, config: RigidConfig, weights: Tensor) -> None:
        self._rig = rig
        vw = region_weights(rig.neutral, rig.regions, config.weights)
        self._idx = subsample(vw, config.max_points)
        self.vertex_weights = vw[self._idx]
        # the points' normals need only the triangles around them: the mesh of those
        # (``_patch``, its vertices ``_used``; the points at ``_at`` of them) is what a refresh
        # blends, about half of a face rig's vertices
        touching = torch.isin(rig.triangles, self._idx).any(dim=1)
        self._used, local = torch.unique(rig.triangles[touching], return_inverse=True)
        self._patch = local.reshape(-1, 3)
        self._at = torch.searchsorted(self._used, self._idx)
        self._set_geometry(rig)
        self.weights = weights
        self.points, self.normals = self._model_points(weights)
        self._normals_at = self.points  # the points the normals were computed at

    def _set_geometry(self, rig: Rig) -> None:
        self._sub_neutral = rig.neutral[self._idx]
        self._sub_deltas = rig.deltas[:, self._idx]
        self._patch_neutral = rig.neutral[self._used]
        self._patch_deltas = rig.deltas[:, self._used].contiguous()

    def reshaped(self, rig: Rig, weights: Tensor | None = None) -> IcpModel:
        """This model for ``rig``, of the same topology and regions with other geometry (an
        adapted rig): the same points of it, posed in ``weights`` (m,) (None: the same
        expression as this one)."""
        w = self.weights if weights is None else torch.as_tensor(weights, dtype=torch.float32)
        new = object.__new__(IcpModel)
        new._rig = rig
        new._idx = self._idx
        new.vertex_weights = self.vertex_weights
        new._used, new._patch, new._at = self._used, self._patch, self._at
        new._set_geometry(rig)
        new.weights = w
        new.points, new.normals = new._model_points(w)
        new._normals_at = new.points
        return new

    def _model_points(self, weights: Tensor) -> tuple[Tensor, Tensor]:
        # the points and their vertex normals, on the patch of triangles around them (the same
        # normals as the whole mesh's: a vertex normal sums the triangles that touch it)
        verts = blend(weights, self._patch_neutral, self._patch_deltas)
        normals = vertex_normals(verts, self._patch)
        return verts[self._at].contiguous(), normals[self._at].contiguous()

    def named_points(self) -> dict[str, np.ndarray]:
        """The rig's named points (``Rig.landmarks`` that ``LANDMARK_POINTS`` knows), (3,)
        float64 model frame, in the expression held (``set_expression``)."""
        lm = {k: v for k, v in self._rig.landmarks.items() if k in LANDMARK_POINTS}
        if not lm:
            return {}
        verts = self._rig.evaluate(self.weights).detach().double().cpu().numpy()
        return {k: verts[int(v)] for k, v in lm.items()}

    def pose_exactly(self, weights: Tensor) -> None:
        """Pose the points and their normals in ``weights`` (m,) (no lag)."""
        self.weights = torch.as_tensor(weights, dtype=torch.float32).reshape(self._rig.num_shapes)
        self.points, self.normals = self._model_points(self.weights)
        self._normals_at = self.points

    def set_expression(self, weights: Tensor) -> None:
        """Pose the points in ``weights`` (m,) (the normals lag by up to ``_NORMALS_REFRESH_M``)."""
        w = torch.as_tensor(weights, dtype=torch.float32).reshape(self._rig.num_shapes)
        if torch.equal(w, self.weights):
            return
        self.weights = w
        # v[i, c] = neutral[idx_i, c] + sum_k w[k] deltas[k, idx_i, c]
        pts = self._sub_neutral + torch.einsum("k,kic->ic", w, self._sub_deltas)
        if float((pts - self._normals_at).norm(dim=-1).max()) > _NORMALS_REFRESH_M:
            self.points, self.normals = self._model_points(w)
            self._normals_at = self.points
        else:
            self.points = pts


class RigidStage:
    """The head pose per frame (module docstring); ``pose`` is the last tracked frame's raw ICP
    pose (float64), None when there is none to start from."""

    def __init__(
        self, rig: Rig, rigid: RigidConfig, loss: LossOptions, detect: DetectOptions, weights: Tensor
    ) -> None:
        self._rigid, self._loss, self._detect = rigid, loss, detect
        self.model = IcpModel(rig, rigid, weights)
        self.pose: Rigid | None = None

    def reset(self) -> None:
        self.pose = None

    def model_for(self, rig: Rig) -> IcpModel:
        """The ICP model of ``rig`` (an adapted one: same topology), the same points of it, in
        the neutral expression (``set_model`` poses it in the current one). It reads only what no
        frame changes, so an adaptation update's thread may call it, and what it makes does not
        depend on when: the expression held changes every frame."""
        return self.model.reshaped(rig, torch.zeros(rig.num_shapes))

    def set_model(self, model: IcpModel) -> None:
        """Register ``model`` (``model_for``) from now on, posed in the current expression; the
        pose stays."""
        model.pose_exactly(self.model.weights)
        self.model = model

    def set_rig(self, rig: Rig) -> None:
        """Register ``rig`` from now on (``model_for`` and ``set_model``)."""
        self.set_model(self.model_for(rig))

    def follow(self, depth: Tensor, K: Tensor) -> RigidStep:
        """ICP from ``pose`` (which must be set); the pose moves on only when accepted.

        depth: (H, W) metres, 0 where missing; K: (3, 3) float32
        """
        if self.pose is None:
            raise TorchfaceError("RigidStage.follow: no previous pose to start from (acquire first)")
        res = self._icp(depth, K, self.pose, self._rigid.icp)
        step = self._accept(res, self.pose)
        if step.pose is not None:
            self.pose = step.pose
        return step

    def acquire(
        self,
        color: np.ndarray,
        depth_m: np.ndarray,
        intrinsics: Intrinsics,
        depth: Tensor,
        K: Tensor,
        lap: Lap,
        landmarks: Landmarks | None = None,
    ) -> Acquisition:
        """Detect the face, start ICP at its coarse poses; the pose is set when accepted.

        color: (H, W, 3) uint8; depth_m: (H, W) metres as the frame holds it (NaN or 0 missing);
        depth, K: as ``follow``; landmarks: the frame's, when a landmarker ran ahead. Times
        ``detect`` and ``rigid`` by ``lap``.

        Starts: the coarse pose at each of ``detect.start_yaws_deg``, and with landmarks the pose
        that puts the rig's named points (``Rig.landmarks``: nose tip, eye and mouth corners,
        chin) on theirs in depth (``landmark_pose``).
        """
        detection = detect_face(color, depth_m, intrinsics, self._detect, landmarks)
        lap("detect")
        if detection is None:
            return Acquisition(None)
        m = self.model
        try:
            starts = [
                coarse_pose(detection, depth_m, intrinsics, m.points, m.normals, yaw_deg=float(yaw))
                for yaw in self._detect.start_yaws_deg
            ]
        except TorchfaceError as e:  # an odd depth in the box: this frame is lost, not the run
            lap("detect")
            return Acquisition(detection, RigidStep(None, None, f"coarse pose failed: {e}"))
        if detection.landmarks is not None:
            named = m.named_points()
            if named:
                pose = landmark_pose(detection.landmarks, depth_m, intrinsics, named)
                if pose is not None:
                    starts.append(pose)
        lap("detect")
        step = self._best_start(depth, K, starts)
        lap("rigid")
        if step.pose is not None:
            self.pose = step.pose
        return Acquisition(detection, step)

    def _best_start(self, depth: Tensor, K: Tensor, starts: list[Rigid]) -> RigidStep:
        """ICP from the best of ``starts``: a short ICP (``_SCREEN_ITERATIONS`` of
        ``rigid.init_icp``) from every start at once (a batch over one depth map) picks the
        accepted result with the least residual, else the one with the most inliers; the whole
        ``rigid.init_icp`` then runs from there. (The whole schedule from every start cost 20
        times one start, measured at 5 starts: the batch runs until its slowest problem ends.)

        A result that turns the face more than ``_MAX_FACING_DEG`` from the camera is refused:
        the sensor saw a face, and a face mask fitted from behind or edge-on can still leave a
        small residual on a round head (seen: 104 degrees, 3 mm RMS, from a 45 degree head)."""
        full = self._rigid.init_icp
        start = starts[0]
        if len(starts) > 1:
            B = len(starts)
            init = Rigid(
                torch.stack([s.rotation for s in starts]).to(torch.float32),
                torch.stack([s.translation for s in starts]).to(torch.float32),
            )
            m = self.model
            maps = depth.expand(B, *depth.shape[-2:])
            short = dataclasses.replace(full, max_iterations=min(_SCREEN_ITERATIONS, full.max_iterations))
            res = icp_projective(m.points, m.normals, m.vertex_weights, maps, K, init, short)
            steps = [self._facing(self._accept(_pick(res, b), None)) for b in range(B)]
            accepted = [b for b in range(B) if steps[b].pose is not None]
            if accepted:
                best = min(accepted, key=lambda b: float(res.rmse[b]))
            else:
                best = max(range(B), key=lambda b: float(res.inlier_ratio[b]))
            start = _pick(res, best).cam_from_model
            start = Rigid(start.rotation[0], start.translation[0])
        return self._facing(self._accept(self._icp(depth, K, start, full), None))

    @staticmethod
    def _facing(step: RigidStep) -> RigidStep:
        """``step`` refused when its pose turns the face away from the camera (``_best_start``)."""
        if step.pose is not None and (away := _facing_away_deg(step.pose)) > _MAX_FACING_DEG:
            return RigidStep(step.icp, None, f"the face would look {away:.0f} deg away from the camera")
        return step

    def _icp(self, depth: Tensor, K: Tensor, start: Rigid, options: IcpOptions) -> RigidResult:
        init = Rigid(start.rotation.to(torch.float32)[None], start.translation.to(torch.float32)[None])
        m = self.model
        return icp_projective(m.points, m.normals, m.vertex_weights, depth, K, init, options)

    def _accept(self, res: RigidResult, previous: Rigid | None) -> RigidStep:
        """The ICP pose (float64) if it passes the loss tests (``previous``: also the jump test)."""
        lo = self._loss
        ratio, rmse = float(res.inlier_ratio[0]), float(res.rmse[0])
        if not ratio >= lo.min_inlier_ratio:
            return RigidStep(res, None, f"inlier ratio {ratio:.2f} < {lo.min_inlier_ratio}")
        if not rmse <= lo.max_rmse_m:
            return RigidStep(res, None, f"residual RMS {rmse * 1e3:.2f} mm > {lo.max_rmse_m * 1e3:.2f} mm")
        pose = Rigid(res.cam_from_model.rotation[0].double(), res.cam_from_model.translation[0].double())
        if previous is not None:
            jump_deg = float(rotation_angle_deg(pose.rotation, previous.rotation.double()))
            jump_m = float((pose.translation - previous.translation.double()).norm())
            if jump_deg > lo.max_jump_deg or jump_m > lo.max_jump_m:
                why = f"implausible jump of {jump_deg:.1f} deg, {jump_m * 1e3:.0f} mm in one frame"
                return RigidStep(res, None, why)
        return RigidStep(res, pose)


def _pick(res: RigidResult, b: int) -> RigidResult:
    """Problem ``b`` of a batched ICP result, as a batch of one."""
    sl = slice(b, b + 1)
    pose = Rigid(res.cam_from_model.rotation[sl], res.cam_from_model.translation[sl])
    return RigidResult(
        pose, res.rmse[sl], res.inlier_ratio[sl], res.converged[sl], res.iterations[sl], res.inliers[sl]
    )


def _facing_away_deg(pose: Rigid) -> float:
    """Angle between the face's forward axis (model +z) and the direction from it to the camera."""
    fwd = pose.rotation.double()[:, 2]
    to_cam = -pose.translation.double()
    c = float(fwd @ to_cam) / max(float(to_cam.norm()), 1e-12)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))  # clamp: acos is undefined past +-1
