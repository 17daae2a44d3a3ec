"""Scan aggregation: each capture segment's frames rigidly aligned and fused into one cleaner scan.

Alignment, per segment (labels from the recording, else the protocol's timing): the template
at the protocol's generic weights of that expression is registered to every frame by projective
point-to-plane ICP (``torchface.registration.icp``). The first frame of a run locks by detection
(``detect_face`` + ``coarse_pose``) and the wide ``init_icp`` schedule; later frames start from
the previous frame's pose. If the detection does not lock, the last accepted pose (of this
segment or of the one before) is tried as a start. The neutral segment weighs regions as the
tracker does (``RegionWeights`` of ``configs/track.yaml``); expression segments lean on the
rigid region (``expression_weights``: the skull and forehead, not the moving mouth and eyes). A
frame is accepted by the tracker's loss tests (inlier ratio, RMS, jump from the previous pose).

Fusion (chosen here: per-vertex normal-ray fusion): for each vertex ``v`` of the template at the
generic expression, with unit normal ``n`` (model frame), each accepted frame gives the signed
offset ``s`` along ``n`` where the line ``v + s n`` (posed into the camera) meets the depth
surface: the root of ``n_c . (q(s) - x) - s`` by four secant steps from 0, ``q(s)`` the back-projection of the
bilinearly interpolated depth at the projection of ``x + s n_c`` (rejected at holes, depth
edges, grazing views and ``|s| > max_offset_m``). The fused offset is a robust mean: the median,
then the mean of the samples within ``inlier_m`` of it. As the head turns, a vertex is seen by
different pixels, so per-pixel noise, quantisation (inverse-depth steps) and the sensor's static
fixed-pattern bias average out. The fused point is ``v + s n``, in the template's model frame;
its colour the same robust mean of the sampled colours; its normal that of the displaced
template mesh; ``confidence`` the number of samples fused. Resolution is the template's: one
point per vertex with enough samples.

Bad input is reported per segment in ``problems`` (and logged) and the segment skipped: a
protocol expression with no frames, a segment whose face is never found or never aligned, a
segment with fewer than ``min_frames`` accepted frames, labels the protocol does not know. Only
a missing or failed ``neutral`` is fatal (``ScanError`` naming it).
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchface.calibration.protocol import NEUTRAL, Protocol
from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.registration.detect import DetectOptions, coarse_pose, detect_face
from torchface.registration.icp import IcpOptions, RegionWeights, icp_projective, region_weights, subsample
from torchface.sensors.frame import Frame
from torchface.synth.trajectory import R0_CAM_FROM_HEAD

log = logging.getLogger(__name__)


class ScanError(TorchfaceError):
    """The capture cannot give a neutral scan (the message names the segment and why)."""


@dataclass
class Keyframe:
    """One well-placed view of a segment, for texture and landmark terms.

    color: (H, W, 3) uint8; depth: (H, W) float32 metres, 0/NaN invalid
    cam_from_head: (4, 4) float64, template model frame -> camera (the estimated pose)
    frame_index: the frame's position in the source (-1 if unknown)
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    cam_from_head: np.ndarray
    frame_index: int = -1


@dataclass
class SegmentScan:
    """The fused scan of one protocol expression.

    label: protocol expression name; arkit_weights: its generic ARKit weights
    points: (N, 3) float64, template model frame, metres; normals: (N, 3) unit
    colors: (N, 3) float32 in [0, 1], or None
    confidence: (N,) samples fused per point
    frames_used / frames_total: accepted / labelled frames of the segment
    alignment_rms_m: mean ICP point-to-plane RMS over the accepted frames
    keyframes: 3-5 views spread over the head turn
    template_vertex: (N,) the template vertex each point was fused along (extra)
    cam_from_head: (frames_used, 4, 4) estimated poses; frame_indices: (frames_used,) positions (extra)
    """

    label: str
    arkit_weights: dict[str, float]
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray | None
    confidence: np.ndarray
    frames_used: int
    frames_total: int
    alignment_rms_m: float
    keyframes: list[Keyframe]
    template_vertex: np.ndarray | None = None
    cam_from_head: np.ndarray | None = None
    frame_indices: np.ndarray | None = None


def _init_icp() -> IcpOptions:
    return IcpOptions(max_iterations=30, initial_distance_m=0.06, gate_decay=0.8)


def _track_icp() -> IcpOptions:
    # offline: more iterations than live tracking's 3
    return IcpOptions(max_iterations=10, converge_rotation_rad=2e-4, converge_translation_m=5e-5)


@dataclass(frozen=True)
class AggregateConfig:
    """Alignment and fusion settings (module docstring).

    max_points: template vertices used by ICP
    neutral_weights, expression_weights: ICP region weights of the neutral / expression segments
    icp, init_icp: frame-to-frame ICP and ICP after a detection
    min_inlier_ratio, max_rmse_m, max_jump_deg, max_jump_m: a frame's alignment is accepted
    min_frames: fewer accepted frames than this: the segment is skipped (a problem)
    max_offset_m: samples farther than this along the normal from the template are rejected
    inlier_m: robust mean: samples within this of the per-vertex median are averaged
    fusion: "trimmed" (median, then the mean of its inliers) or "median"
    min_samples: a vertex with fewer samples gives no point
    max_view_angle_deg: a vertex seen more obliquely (normal vs ray) gives no sample
    edge_m: depth edge at 1 m (scaled by depth): the four bilinear neighbours differ by more
    keyframes: views kept per segment (3-5)
    threads: torch threads while aligning (restored afterwards)
    """

    max_points: int = 1500
    neutral_weights: RegionWeights = field(default_factory=RegionWeights)
    expression_weights: RegionWeights = field(
        default_factory=lambda: RegionWeights(rigid=1.0, face=0.2, mouth=0.0, eyes=0.0)
    )
    icp: IcpOptions = field(default_factory=_track_icp)
    init_icp: IcpOptions = field(default_factory=_init_icp)
    detect: DetectOptions = field(default_factory=DetectOptions)
    min_inlier_ratio: float = 0.3
    max_rmse_m: float = 0.004
    max_jump_deg: float = 15.0
    max_jump_m: float = 0.04
    min_frames: int = 3
    max_offset_m: float = 0.015
    inlier_m: float = 0.003
    fusion: Literal["trimmed", "median"] = "trimmed"
    min_samples: int = 2
    max_view_angle_deg: float = 75.0
    edge_m: float = 0.02
    keyframes: int = 4
    threads: int = 1  # torch threads while aligning (small ICP problems: 1 is fastest on a busy machine)

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, want: str) -> None:
            if not ok:
                raise TorchfaceError(f"{name}: expected {want}, got {getattr(self, name)!r}")

        need(isinstance(self.max_points, int) and self.max_points >= 50, "max_points", "an int >= 50")
        need(0 <= self.min_inlier_ratio <= 1, "min_inlier_ratio", "a ratio in [0, 1]")
        for name in ("max_rmse_m", "max_jump_deg", "max_jump_m", "max_offset_m", "inlier_m", "edge_m"):
            need(getattr(self, name) > 0, name, "> 0")
        need(isinstance(self.min_frames, int) and self.min_frames >= 1, "min_frames", "an int >= 1")
        need(isinstance(self.min_samples, int) and self.min_samples >= 1, "min_samples", "an int >= 1")
        need(self.fusion in ("trimmed", "median"), "fusion", "one of ['trimmed', 'median']")
        need(0 < self.max_view_angle_deg < 90, "max_view_angle_deg", "an angle in (0, 90)")
        need(isinstance(self.keyframes, int) and 1 <= self.keyframes <= 5, "keyframes", "an int in [1, 5]")
        need(isinstance(self.threads, int) and self.threads >= 1, "threads", "an int >= 1")


# ------------------------------------------------------------------------------ fusion maths
def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear taps of ``img`` (H, W[, C]) at float pixels: (values, min of taps, max of taps)."""
    H, W = img.shape[:2]
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    a = np.clip(u - u0, 0.0, 1.0)
    b = np.clip(v - v0, 0.0, 1.0)
    t00, t01 = img[v0, u0].astype(np.float64), img[v0, u0 + 1].astype(np.float64)
    t10, t11 = img[v0 + 1, u0].astype(np.float64), img[v0 + 1, u0 + 1].astype(np.float64)
    if img.ndim == 3:
        a, b = a[:, None], b[:, None]
    val = (1 - b) * ((1 - a) * t00 + a * t01) + b * ((1 - a) * t10 + a * t11)
    lo = np.minimum(np.minimum(t00, t01), np.minimum(t10, t11))
    hi = np.maximum(np.maximum(t00, t01), np.maximum(t10, t11))
    return val, lo, hi


def sample_offsets(
    vertices: np.ndarray,
    normals: np.ndarray,
    cam_from_head: np.ndarray,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    color: np.ndarray | None = None,
    max_offset_m: float = 0.015,
    max_view_angle_deg: float = 75.0,
    edge_m: float = 0.02,
    iterations: int = 4,
) -> tuple[np.ndarray, np.ndarray | None]:
    """Signed offsets along the normals where each vertex's normal line meets the depth surface.

    vertices, normals: (V, 3) model frame; cam_from_head: (4, 4); depth: (H, W) metres (0/NaN invalid)
    returns: offsets (V,) metres, NaN where no valid sample; colours (V, 3) in [0, 1] (or None)
    """
    K = intrinsics
    R, t = cam_from_head[:3, :3], cam_from_head[:3, 3]
    x = vertices @ R.T + t
    n = normals @ R.T
    z = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    H, W = z.shape
    dist = np.linalg.norm(x, axis=1)
    ok = -(n * x).sum(1) > math.cos(math.radians(max_view_angle_deg)) * dist

    def g(s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # the fixed-point map s -> n . (q(s) - x): q(s) the depth surface on the ray through x + s n
        p = x + s[:, None] * n
        pz = np.maximum(p[:, 2], 1e-6)
        u = K.fx * p[:, 0] / pz + K.cx
        v = K.fy * p[:, 1] / pz + K.cy
        inside = (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1) & (p[:, 2] > 1e-3)
        zq, lo, hi = _bilinear(z, np.where(inside, u, 0.0), np.where(inside, v, 0.0))
        good = inside & (lo > 0) & (hi - lo < edge_m * np.maximum(zq, 1e-6))
        q = np.stack(((u - K.cx) / K.fx * zq, (v - K.cy) / K.fy * zq, zq), axis=1)
        return np.where(good, (n * (q - x)).sum(1), 0.0), good, u, v

    # secant iterations on h(s) = g(s) - s (its root: the line meets the surface), from s = 0
    s_prev = np.zeros(len(x))
    g0, good, u, v = g(s_prev)
    ok &= good
    h_prev = g0
    s = g0
    for _ in range(max(iterations - 1, 0)):
        gs, good, u, v = g(s)
        ok &= good
        h = gs - s
        denom = h - h_prev
        safe = np.abs(denom) > 1e-12
        s_next = np.where(safe, s - h * (s - s_prev) / np.where(safe, denom, 1.0), gs)
        s_prev, h_prev, s = s, h, s_next
    ok &= np.abs(s) < max_offset_m
    offsets = np.where(ok, s, np.nan)
    colors = None
    if color is not None:
        c, _, _ = _bilinear(np.asarray(color), np.where(ok, u, 0.0), np.where(ok, v, 0.0))
        colors = np.where(ok[:, None], c / 255.0, np.nan)
    return offsets, colors


def fuse_offsets(
    samples: np.ndarray, inlier_m: float = 0.003, mode: str = "trimmed"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robust per-vertex mean of offset samples.

    samples: (F, V) metres, NaN = no sample
    returns: fused (V,) (NaN where no sample), counts (V,) samples fused, inliers (F, V) bool
    """
    valid = np.isfinite(samples)
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: NaN median
            med = np.nanmedian(samples, axis=0)
    if mode == "median":
        return med, valid.sum(0), valid
    inl = valid & (np.abs(samples - med[None]) <= inlier_m)
    cnt = inl.sum(0)
    total = np.where(inl, samples, 0.0).sum(0)
    fused = np.where(cnt > 0, total / np.maximum(cnt, 1), np.nan)
    return fused, cnt, inl


def surface_distance(
    points: np.ndarray, vertices: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Distance of points to a dense mesh surface: point-to-plane to the nearest vertex.

    points: (N, 3); vertices, normals: (V, 3) same frame
    returns: |plane distance| (N,) metres and the distance to that nearest vertex (N,)
    """
    from scipy.spatial import cKDTree

    d, j = cKDTree(vertices).query(points)
    plane = np.abs(((points - vertices[j]) * normals[j]).sum(1))
    return plane, d


def head_angles_deg(cam_from_head: np.ndarray) -> tuple[float, float]:
    """(yaw, pitch) in degrees of a pose, in ``torchface.synth.trajectory``'s convention."""
    R_head = R0_CAM_FROM_HEAD.T @ cam_from_head[:3, :3]
    yaw, pitch, _ = Rotation.from_matrix(R_head).as_euler("YXZ", degrees=True)
    return float(yaw), float(pitch)


def head_yaw_deg(cam_from_head: np.ndarray) -> float:
    """Yaw (degrees, about head +y) of a pose, in ``torchface.synth.trajectory``'s convention."""
    return head_angles_deg(cam_from_head)[0]


# ------------------------------------------------------------------------------ aggregation
_KEY_BIN_DEG = 5.0  # live sources: one keyframe candidate kept per yaw bin this wide


def pick_keyframes(angles_deg: np.ndarray, k: int) -> list[int]:
    """Indices of ``k`` views spread over the head turn: the most frontal, the extreme yaws,
    then farthest-point sampling in (yaw, pitch). angles_deg: (F, 2) yaw, pitch."""
    a = np.asarray(angles_deg, dtype=np.float64).reshape(-1, 2)
    if len(a) == 0:
        return []
    picks = [int(np.argmin(np.abs(a).sum(1))), int(np.argmin(a[:, 0])), int(np.argmax(a[:, 0]))]
    out: list[int] = []
    for i in picks:
        if i not in out:
            out.append(i)
    while len(out) < min(k, len(a)):
        d = np.min(np.linalg.norm(a[:, None, :] - a[out][None], axis=-1), axis=1)
        d[out] = -1.0
        out.append(int(np.argmax(d)))
    return sorted(out[:k], key=lambda i: a[i, 0])


@dataclass
class _Segment:
    """Per-label state while streaming through the capture."""

    label: str
    index: int
    verts: np.ndarray  # (V, 3) template at the generic weights, float64
    normals: np.ndarray  # (V, 3)
    icp_points: torch.Tensor
    icp_normals: torch.Tensor
    icp_weights: torch.Tensor
    frames_total: int = 0
    offsets: list[np.ndarray] = field(default_factory=list)
    colors: list[np.ndarray] = field(default_factory=list)
    rms: list[float] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)
    indices: list[int] = field(default_factory=list)
    failures: Counter[str] = field(default_factory=Counter)
    detections: int = 0
    pose: Rigid | None = None  # the previous frame's accepted pose (frame-to-frame)
    angles: list[tuple[float, float]] = field(default_factory=list)  # (yaw, pitch) per used frame
    # live sources (no random access): per yaw bin (distance to its centre, used-frame number, frame)
    store: dict[int, tuple[float, int, Frame]] = field(default_factory=dict)


class _Aggregator:
    def __init__(
        self,
        protocol: Protocol,
        template: Rig,
        cfg: AggregateConfig,
        reader: Callable[[int], Frame] | None = None,
    ) -> None:
        self.reader = reader  # random access to the source's frames (recordings), else None
        self.protocol = protocol
        self.rig = template.to(dtype=torch.float32)
        self.cfg = cfg
        self.generic = protocol.weights_for(template.names)  # (E, m)
        self.segments: dict[str, _Segment] = {}
        self.unknown: Counter[str] = Counter()
        self.last_pose: Rigid | None = None
        self._neutral64 = template.neutral.detach().double()
        self._deltas64 = template.deltas.detach().double()

    def segment(self, label: str) -> _Segment:
        if label in self.segments:
            return self.segments[label]
        e = self.protocol.names.index(label)
        w = torch.from_numpy(self.generic[e])
        verts = self._neutral64 + torch.einsum("k,kvc->vc", w, self._deltas64)
        normals = self.rig.normals(verts.float()).double()
        rw = self.cfg.neutral_weights if label == NEUTRAL else self.cfg.expression_weights
        vw = region_weights(self.rig.neutral, self.rig.regions, rw)
        idx = subsample(vw, self.cfg.max_points)
        seg = _Segment(
            label,
            e,
            verts.numpy(),
            normals.numpy(),
            verts[idx].float().contiguous(),
            normals[idx].float().contiguous(),
            vw[idx].contiguous(),
        )
        self.segments[label] = seg
        return seg

    def _icp(self, seg: _Segment, depth: torch.Tensor, K: torch.Tensor, start: Rigid, opt: IcpOptions) -> Any:
        init = Rigid(start.rotation.float()[None], start.translation.float()[None])
        return icp_projective(seg.icp_points, seg.icp_normals, seg.icp_weights, depth, K, init, opt)

    def _accept(self, res: Any, previous: Rigid | None) -> tuple[Rigid | None, str]:
        c = self.cfg
        ratio, rmse = float(res.inlier_ratio[0]), float(res.rmse[0])
        if not ratio >= c.min_inlier_ratio:
            return None, f"ICP inlier ratio {ratio:.2f} < {c.min_inlier_ratio}"
        if not rmse <= c.max_rmse_m:
            return None, f"ICP residual RMS {rmse * 1e3:.2f} mm > {c.max_rmse_m * 1e3:.2f} mm"
        pose = Rigid(res.cam_from_model.rotation[0].double(), res.cam_from_model.translation[0].double())
        if previous is not None:
            dR = pose.rotation @ previous.rotation.double().T
            jump_deg = math.degrees(math.acos(max(-1.0, min(1.0, (float(dR.trace()) - 1) / 2))))
            jump_m = float((pose.translation - previous.translation.double()).norm())
            if jump_deg > c.max_jump_deg or jump_m > c.max_jump_m:
                return None, f"implausible jump of {jump_deg:.1f} deg, {jump_m * 1e3:.0f} mm"
        return pose, ""

    def align(self, seg: _Segment, frame: Frame) -> tuple[Rigid | None, float, str]:
        K = frame.intrinsics
        depth = torch.from_numpy(np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0))
        Kt = K.K(torch.float32)
        why = ""
        if seg.pose is not None:
            res = self._icp(seg, depth, Kt, seg.pose, self.cfg.icp)
            pose, why = self._accept(res, seg.pose)
            if pose is not None:
                return pose, float(res.rmse[0]), ""
        reasons = [f"tracking lost: {why}"] if why else []
        det = detect_face(frame.color, frame.depth, K, self.cfg.detect)
        starts: list[tuple[Rigid, str]] = []
        if det is not None:
            seg.detections += 1
            try:
                starts.append((coarse_pose(det, frame.depth, K, seg.icp_points, seg.icp_normals), "detected"))
            except TorchfaceError as e:
                reasons.append(f"coarse pose failed: {e}")
        else:
            reasons.append("no face detected")
        if self.last_pose is not None:
            starts.append((self.last_pose, "from the last aligned pose"))
        for start, how in starts:
            res = self._icp(seg, depth, Kt, start, self.cfg.init_icp)
            pose, w2 = self._accept(res, None)
            if pose is not None:
                return pose, float(res.rmse[0]), ""
            reasons.append(f"{how}, ICP failed: {w2}")
        return None, math.nan, "; ".join(reasons)

    def add(self, label: str, frame: Frame) -> None:
        seg = self.segment(label)
        seg.frames_total += 1
        pose, rms, why = self.align(seg, frame)
        if pose is None:
            seg.failures[why] += 1
            seg.pose = None
            return
        seg.pose = pose
        self.last_pose = pose
        T = pose.matrix().double().numpy()
        off, col = sample_offsets(
            seg.verts,
            seg.normals,
            T,
            frame.depth,
            frame.intrinsics,
            frame.color,
            self.cfg.max_offset_m,
            self.cfg.max_view_angle_deg,
            self.cfg.edge_m,
        )
        seg.offsets.append(off.astype(np.float32))
        if col is not None:
            seg.colors.append(np.nan_to_num(col * 255.0, nan=0.0).astype(np.uint8))
        seg.rms.append(rms)
        seg.poses.append(T)
        seg.indices.append(int(frame.index))
        yaw, pitch = head_angles_deg(T)
        seg.angles.append((yaw, pitch))
        if self.reader is None:  # keep a candidate per yaw bin: the frame nearest the bin's centre
            b = int(round(yaw / _KEY_BIN_DEG))
            d = abs(yaw - b * _KEY_BIN_DEG)
            if b not in seg.store or d < seg.store[b][0]:
                seg.store[b] = (d, len(seg.angles) - 1, frame)

    def finish(self, seg: _Segment) -> SegmentScan:
        c = self.cfg
        samples = np.stack(seg.offsets).astype(np.float64)  # (F, V)
        fused, cnt, inl = fuse_offsets(samples, c.inlier_m, c.fusion)
        keep = np.isfinite(fused) & (cnt >= c.min_samples)
        full = np.where(keep, fused, 0.0)
        pts_all = seg.verts + full[:, None] * seg.normals
        nrm_all = self.rig.normals(torch.from_numpy(pts_all).float()).double().numpy()
        colors = None
        if seg.colors:
            C = np.stack(seg.colors).astype(np.float32) / 255.0  # (F, V, 3)
            w = inl.astype(np.float32)[..., None]
            colors = ((C * w).sum(0) / np.maximum(w.sum(0), 1.0))[keep].astype(np.float32)
        angles = np.asarray(seg.angles)
        if self.reader is not None:
            cand = list(range(len(angles)))
            frames: dict[int, Frame] = {}
        else:
            stored = sorted(seg.store.values(), key=lambda x: x[1])
            cand = [x[1] for x in stored]
            frames = {x[1]: x[2] for x in stored}
        keys = []
        for j in pick_keyframes(angles[cand], c.keyframes):
            i = cand[j]
            f = frames[i] if i in frames else self.reader(seg.indices[i])  # type: ignore[misc]
            keys.append(
                Keyframe(
                    np.array(f.color),
                    np.array(f.depth, dtype=np.float32),
                    f.intrinsics,
                    seg.poses[i],
                    f.index,
                )
            )
        exp = self.protocol.expressions[seg.index]
        return SegmentScan(
            label=seg.label,
            arkit_weights=dict(exp.weights),
            points=pts_all[keep],
            normals=nrm_all[keep],
            colors=colors,
            confidence=cnt[keep].astype(np.float64),
            frames_used=len(seg.offsets),
            frames_total=seg.frames_total,
            alignment_rms_m=float(np.mean(seg.rms)),
            keyframes=keys,
            template_vertex=np.flatnonzero(keep),
            cam_from_head=np.stack(seg.poses),
            frame_indices=np.asarray(seg.indices, dtype=np.int64),
        )


def _labelled_frames(source: Any, protocol: Protocol) -> tuple[Iterable[tuple[str | None, Frame]], str]:
    """(label, frame) pairs: the recording's labels if it has any, else the protocol's timing."""
    segs = source.segments() if hasattr(source, "segments") else None
    if segs:
        return ((f.segment, f) for f in source), "labels"
    start = None
    header = getattr(source, "header", None)
    if isinstance(header, dict):
        start = (header.get("meta") or {}).get("capture_start_s")

    def gen() -> Iterable[tuple[str | None, Frame]]:
        t0 = start
        for f in source:
            if t0 is None:
                t0 = f.timestamp
            yield protocol.assign([f.timestamp - float(t0)])[0], f

    return gen(), "timing"


def aggregate_capture(
    source: Any,
    protocol: Protocol,
    template: Rig,
    cfg: AggregateConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list[SegmentScan], list[str]]:
    """Align and fuse every segment of a capture (module docstring).

    source: a frame source (``open_source``) or its URI; frames labelled by segment (else the
        protocol's timing from the recording's ``capture_start_s``, or its first frame)
    protocol: what was performed; template: the generic rig (its model frame is the scans' frame)
    returns: the scans in protocol order (segments that failed left out) and the problems found
    raises: ``ScanError`` when the neutral segment is missing or fails
    """
    from torchface.sensors.sources import open_source

    cfg = cfg or AggregateConfig()
    own = isinstance(source, str | os.PathLike)
    src: Any = open_source(source) if own else source
    t_start = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    try:
        random_access = hasattr(src, "__getitem__") and hasattr(src, "__len__")
        agg = _Aggregator(protocol, template, cfg, src.__getitem__ if random_access else None)
        try:
            total = len(src)
        except TypeError:
            total = 0
        pairs, how = _labelled_frames(src, protocol)
        known = set(protocol.names)
        for done, (label, frame) in enumerate(pairs, start=1):
            if label is not None:
                if label in known:
                    agg.add(label, frame)
                else:
                    agg.unknown[label] += 1
            if progress is not None:
                progress(done, max(total, done))
        skipped = list(getattr(src, "skipped", []))
        problems: list[str] = []
        for s in skipped:
            problems.append(f"frame skipped by the reader: {s}")
        for label, n in agg.unknown.items():
            problems.append(
                f"segment {label!r}: not in the protocol {protocol.source or ''}; its {n} frames ignored"
            )
        scans: list[SegmentScan] = []
        neutral_problem = ""
        for e in protocol.expressions:
            seg = agg.segments.get(e.name)
            msg = ""
            if seg is None:
                by = "labelled" if how == "labels" else "in its scheduled time"
                msg = f"segment {e.name!r}: missing from the capture (no frames {by})"
            elif not seg.offsets:
                reasons = "; ".join(f"{r} ({k} frames)" for r, k in seg.failures.most_common(3))
                what = "face not found" if seg.detections == 0 else "face never aligned"
                msg = f"segment {e.name!r}: {what} in any of its {seg.frames_total} frames ({reasons})"
            elif len(seg.offsets) < cfg.min_frames:
                reasons = "; ".join(f"{r} ({k})" for r, k in seg.failures.most_common(2))
                msg = (
                    f"segment {e.name!r}: too few valid frames: {len(seg.offsets)} of {seg.frames_total} "
                    f"aligned, {cfg.min_frames} needed" + (f" (others: {reasons})" if reasons else "")
                )
            if msg:
                problems.append(msg)
                if e.name == NEUTRAL:
                    neutral_problem = msg
                continue
            assert seg is not None
            scan = agg.finish(seg)
            if seg.failures:
                reasons = "; ".join(f"{r} ({k})" for r, k in seg.failures.most_common(2))
                problems.append(
                    f"segment {e.name!r}: {seg.frames_total - scan.frames_used} of {seg.frames_total} "
                    f"frames not aligned ({reasons}); fused the other {scan.frames_used}"
                )
            log.info(
                "segment %r: %d/%d frames aligned (RMS %.2f mm), %d points fused",
                e.name, scan.frames_used, scan.frames_total, scan.alignment_rms_m * 1e3, len(scan.points),
            )  # fmt: skip
            scans.append(scan)
    finally:
        torch.set_num_threads(threads)
        if own:
            src.close()
    for p in problems:
        log.warning("%s", p)
    log.info(
        "aggregated %d of %d segments in %.1f s", len(scans), len(protocol), time.perf_counter() - t_start
    )
    if neutral_problem:
        raise ScanError(f"the neutral scan is required: {neutral_problem}")
    return scans, problems
