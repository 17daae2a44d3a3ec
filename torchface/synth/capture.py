"""Synthetic calibration captures: a rig performing a capture protocol, with exact ground truth.

The performance: expression ``e`` (the performing rig's *own* weights, row ``e`` of ``weights``
(E, m)) is held for ``hold_s[e]`` seconds while the head slowly turns (yaw ``±yaw_deg`` over one
``period_s`` sweep, pitch at twice that rate, a little roll and translation). Before each
expression a countdown of ``countdown_s`` seconds passes; with ``gaps=True`` its frames are
rendered too (neutral face, facing the camera, unlabelled), else the recording simply has no
frames there. Timestamps follow the schedule of ``torchface/calibration/protocol.py``: hold ``e``
starts at ``sum_{j<e} (countdown + hold_j) + countdown`` seconds.

Rendering reuses the pieces of ``torchface.synth.sequence``: ``Renderer.render_rig``, a flat
wall behind the head, ``KinectNoise`` on depth and ``color_noise`` on colour. One addition the
noise model lacks: a *fixed-pattern bias* of the depth (``fixed_pattern_mm``): a static, smooth
random field over the image (features ``fixed_pattern_px`` across), added to the clean depth
before the Kinect noise, the same in every frame, so a surface point sees a different bias as
the head turns (what fusing a segment averages out).

Output: a ``rec:`` recording (segment labels on the hold frames) and, beside it,
``groundtruth.txt`` (TUM lines of cam_from_head, head frame = the rig's model frame),
``weights_gt_rig.csv`` (the rig's names), ``weights_gt.csv`` (ARKit names via
``torchface.models.names``) and ``capture_gt.json`` (labels per frame, segments, config).
Bad-capture cases for tests: ``frames`` overrides a segment's frame count (0 = the segment is
missing) and ``out_of_view`` moves the head out of the image for the named segments.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid
from torchface.io.atomic import atomic_write_text
from torchface.io.livelink import write_livelink_csv
from torchface.io.table import write_weights_table
from torchface.models.names import ARKIT52, mapping_for
from torchface.models.rig import Rig
from torchface.sensors.tum import write_tum_trajectory
from torchface.synth.noise import KinectNoise, color_noise
from torchface.synth.trajectory import R0_CAM_FROM_HEAD

log = logging.getLogger(__name__)

NOISES: tuple[str, ...] = ("none", "kinect")
WALL_RGB = np.array([150, 150, 140], np.uint8)


@dataclass(frozen=True)
class CaptureScript:
    """What is performed, as plain data (``torchface.calibration.protocol.Protocol.script`` builds one).

    labels: (E,) segment names, unique
    weights: (E, m) the performing rig's own weights of each expression, in [0, 1]
    hold_s: (E,) seconds each is held
    countdown_s: seconds before each expression
    """

    labels: tuple[str, ...]
    weights: np.ndarray
    hold_s: tuple[float, ...]
    countdown_s: float = 3.0

    def __post_init__(self) -> None:
        E = len(self.labels)
        w = np.asarray(self.weights)
        if w.ndim != 2 or w.shape[0] != E:
            raise ShapeError(f"weights: expected ({E}, m) for {E} labels, got {w.shape}")
        if len(self.hold_s) != E:
            raise ShapeError(f"hold_s: expected {E} values, got {len(self.hold_s)}")
        if len(set(self.labels)) != E:
            raise TorchfaceError(f"labels: expected unique names, got {list(self.labels)}")
        if not all(h > 0 for h in self.hold_s):
            raise TorchfaceError(f"hold_s: expected positive durations, got {list(self.hold_s)}")
        if not self.countdown_s >= 0:
            raise TorchfaceError(f"countdown_s: expected >= 0, got {self.countdown_s}")

    def starts(self) -> np.ndarray:
        """(E,) hold start times, seconds from the capture's start.

        >>> s = CaptureScript(("neutral", "smile"), np.zeros((2, 3)), (2.0, 1.0), countdown_s=3.0)
        >>> s.starts().tolist()
        [3.0, 8.0]
        """
        steps = self.countdown_s + np.asarray(self.hold_s, dtype=np.float64)
        return np.concatenate(([0.0], np.cumsum(steps)[:-1])) + self.countdown_s


@dataclass(frozen=True)
class CaptureSynthConfig:
    """How the capture is rendered. Angles in degrees, lengths in metres."""

    fps: float = 30.0
    noise: str = "kinect"
    seed: int = 0
    distance_m: float = 0.7
    yaw_deg: float = 25.0
    pitch_deg: float = 8.0
    roll_deg: float = 3.0
    period_s: float = 4.0  # one left-right-left yaw sweep
    translation_m: float = 0.01
    fixed_pattern_mm: float = 1.0  # std of the static depth bias field (0 = none)
    fixed_pattern_px: float = 40.0  # its feature size
    wall_m: float | None = 1.6
    gaps: bool = False  # render the countdown frames (neutral, unlabelled)
    frames: dict[str, int] = field(default_factory=dict)  # segment -> frame count (0 = missing)
    out_of_view: tuple[str, ...] = ()  # segments whose head is moved out of the image
    intrinsics: Intrinsics = field(default_factory=Intrinsics.kinect_v1)
    overwrite: bool = False
    color_format: str = "png"  # png | jpg (faster to write and read; lossy colour)
    fsync: bool = False  # synthetic data can be regenerated

    def __post_init__(self) -> None:
        if self.noise not in NOISES:
            raise TorchfaceError(f"noise: expected one of {list(NOISES)}, got {self.noise!r}")
        if not self.fps > 0:
            raise TorchfaceError(f"fps: expected > 0, got {self.fps}")
        if not self.distance_m > 0:
            raise TorchfaceError(f"distance_m: expected > 0, got {self.distance_m}")
        if not self.period_s > 0:
            raise TorchfaceError(f"period_s: expected > 0, got {self.period_s}")
        if not (self.fixed_pattern_mm >= 0 and self.fixed_pattern_px > 0):
            raise TorchfaceError(
                f"fixed_pattern_mm, fixed_pattern_px: expected >= 0 and > 0, "
                f"got {self.fixed_pattern_mm}, {self.fixed_pattern_px}"
            )
        for k, v in self.frames.items():
            if not (isinstance(v, int) and v >= 0):
                raise TorchfaceError(f"frames.{k}: expected a frame count >= 0, got {v!r}")


@dataclass(frozen=True)
class CaptureSynthResult:
    """out: the recording; per frame (T): times, labels (None in gaps), the rig's weights (T, m),
    cam_from_head (T, 4, 4) float64; segments: label -> (first, last) frame positions."""

    out: Path
    frames: int
    times: np.ndarray
    labels: list[str | None]
    rig_weights: np.ndarray
    cam_from_head: np.ndarray
    segments: dict[str, tuple[int, int]]
    fixed_pattern_m: np.ndarray | None
    timings_s: dict[str, float]


def fixed_pattern(intrinsics: Intrinsics, std_m: float, feature_px: float, seed: int) -> np.ndarray:
    """(H, W) float32 metres: a smooth random bias field with std ``std_m`` (0 -> zeros)."""
    import cv2

    H, W = intrinsics.height, intrinsics.width
    if std_m <= 0:
        return np.zeros((H, W), np.float32)
    rng = np.random.default_rng(np.random.default_rng(seed).integers(0, 2**63) ^ 0x5EED)
    gh, gw = max(2, math.ceil(H / feature_px) + 2), max(2, math.ceil(W / feature_px) + 2)
    coarse = rng.standard_normal((gh, gw)).astype(np.float32)
    field_ = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_CUBIC)
    field_ -= field_.mean()
    return (field_ * np.float32(std_m / max(float(field_.std()), 1e-9))).astype(np.float32)


def head_pose(tau: np.ndarray, cfg: CaptureSynthConfig, phase: float, offset_x_m: float = 0.0) -> np.ndarray:
    """(T, 4, 4) cam_from_head at times ``tau`` (seconds into a hold) (module docstring)."""
    w = 2.0 * np.pi * np.asarray(tau, dtype=np.float64) / cfg.period_s
    yaw = cfg.yaw_deg * np.sin(w)
    pitch = cfg.pitch_deg * np.sin(2.0 * w + phase)
    roll = cfg.roll_deg * np.sin(0.5 * w + 2.0 * phase)
    R = np.einsum(
        "ij,tjk->tik",
        R0_CAM_FROM_HEAD,
        Rotation.from_euler("YXZ", np.stack((yaw, pitch, roll), 1), degrees=True).as_matrix(),
    )
    tr = np.stack(
        (
            offset_x_m + cfg.translation_m * np.sin(0.7 * w + phase),
            cfg.translation_m * np.sin(0.9 * w + 3.0 * phase),
            cfg.distance_m + cfg.translation_m * np.sin(0.5 * w + 5.0 * phase),
        ),
        axis=1,
    )
    T = np.tile(np.eye(4), (len(w), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = tr
    return T


def plan(
    script: CaptureScript, cfg: CaptureSynthConfig
) -> tuple[np.ndarray, list[str | None], np.ndarray, np.ndarray]:
    """Per frame: times (T,), labels, expression index (T,) (-1 = gap), cam_from_head (T, 4, 4)."""
    rng = np.random.default_rng(cfg.seed)
    times: list[np.ndarray] = []
    labels: list[str | None] = []
    expr: list[np.ndarray] = []
    poses: list[np.ndarray] = []
    starts = script.starts()
    dt = 1.0 / cfg.fps
    for e, (name, start, hold) in enumerate(zip(script.labels, starts, script.hold_s)):
        if cfg.gaps:
            tg = np.arange(start - script.countdown_s, start - 1e-9, dt)
            times.append(tg)
            labels += [None] * len(tg)
            expr.append(np.full(len(tg), -1))
            poses.append(head_pose(np.zeros(len(tg)), cfg, 0.0))
        n = cfg.frames.get(name, max(1, int(math.floor(hold * cfg.fps + 1e-9))))
        step = dt if n * dt <= hold + 1e-9 else hold / n
        tau = np.arange(n) * step
        times.append(start + tau)
        labels += [name] * n
        expr.append(np.full(n, e))
        off = 0.6 * cfg.distance_m / 0.7 * (1.0 if e % 2 == 0 else -1.0) if name in cfg.out_of_view else 0.0
        poses.append(head_pose(tau, cfg, float(rng.uniform(0, 2 * np.pi)), off))
    return (
        np.concatenate(times) if times else np.zeros(0),
        labels,
        np.concatenate(expr).astype(np.int64) if expr else np.zeros(0, np.int64),
        np.concatenate(poses) if poses else np.zeros((0, 4, 4)),
    )


def synthesize_capture(
    rig: Rig,
    script: CaptureScript,
    out: str | Path,
    cfg: CaptureSynthConfig | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CaptureSynthResult:
    """Render ``rig`` performing ``script`` into the ``rec:`` recording ``out`` (module docstring).

    rig: the performer (any ``Rig``; e.g. a synthetic user); ``script.weights`` are its own weights
    """
    from torchface.render.offscreen import Renderer
    from torchface.sensors.recording import RecordingWriter

    cfg = cfg or CaptureSynthConfig()
    m = rig.num_shapes
    W = np.asarray(script.weights, dtype=np.float64)
    if W.shape[1] != m:
        raise ShapeError(f"script.weights: expected (E, {m}) for this rig's {m} shapes, got {W.shape}")
    unknown = [k for k in (*cfg.frames, *cfg.out_of_view) if k not in script.labels]
    if unknown:
        raise TorchfaceError(
            f"frames/out_of_view: segments {unknown} are not in the script {list(script.labels)}"
        )
    out = Path(out)
    timings = {"render": 0.0, "noise": 0.0, "write": 0.0}
    times, labels, expr, poses = plan(script, cfg)
    T = len(times)
    rig_w = np.where(expr[:, None] >= 0, W[np.maximum(expr, 0)], 0.0) if T else np.zeros((0, m))
    bias = fixed_pattern(cfg.intrinsics, cfg.fixed_pattern_mm * 1e-3, cfg.fixed_pattern_px, cfg.seed)
    noise = KinectNoise() if cfg.noise == "kinect" else None
    rng = np.random.default_rng(cfg.seed + 1)
    K = cfg.intrinsics.K(torch.float64).numpy()
    meta = {
        "capture_start_s": 0.0,
        "script": {
            "labels": list(script.labels),
            "hold_s": list(script.hold_s),
            "countdown_s": script.countdown_s,
        },
    }
    sensor = f"torchface synth capture (rig {rig.meta.get('name', '?')}, noise {cfg.noise})"
    writer = RecordingWriter(
        out,
        cfg.intrinsics,
        sensor=sensor,
        color_format=cfg.color_format,
        overwrite=cfg.overwrite,
        fsync=cfg.fsync,
        meta=meta,
    )
    dtype = rig.neutral.dtype
    try:
        with Renderer(cfg.intrinsics) as renderer:
            for i in range(T):
                t1 = time.perf_counter()
                pose = Rigid(
                    torch.from_numpy(poses[i, :3, :3]).to(dtype), torch.from_numpy(poses[i, :3, 3]).to(dtype)
                )
                img = renderer.render_rig(rig, torch.from_numpy(rig_w[i]).to(dtype), pose)
                color, depth = img.color, img.depth
                if color is None:
                    raise TorchfaceError("renderer returned no colour image")
                if cfg.wall_m is not None:
                    empty = depth <= 0
                    depth = np.where(empty, np.float32(cfg.wall_m), depth)
                    color = np.where(empty[..., None], WALL_RGB, color)
                t2 = time.perf_counter()
                depth = np.where(depth > 0, depth + bias, 0.0).astype(np.float32)
                if noise is not None:
                    depth = noise.apply(depth, K, rng)
                    color = color_noise(color, rng, sigma=2.0, blur_sigma_px=0.6)
                t3 = time.perf_counter()
                writer.write(
                    (np.ascontiguousarray(color), depth), timestamp=float(times[i]), segment=labels[i]
                )
                timings["render"] += t2 - t1
                timings["noise"] += t3 - t2
                timings["write"] += time.perf_counter() - t3
                if progress is not None:
                    progress(i + 1, T)
    finally:
        writer.close()
    segments: dict[str, tuple[int, int]] = {}
    for j, lab in enumerate(labels):
        if lab is not None:
            segments[lab] = (segments.get(lab, (j, j))[0], j)
    write_tum_trajectory(
        out / "groundtruth.txt",
        times,
        poses,
        comment="ground truth: cam_from_head (OpenCV camera frame), metres; head frame = the rig's model "
        "frame",
    )
    write_weights_table(out / "weights_gt_rig.csv", times, rig_w, rig.names)
    arkit = mapping_for(rig.names).rig_to_arkit(torch.from_numpy(rig_w)).numpy()
    write_livelink_csv(out / "weights_gt.csv", times, arkit, names=ARKIT52, fps=cfg.fps)
    gt = {
        "generator": "torchface synth capture",
        "rig": rig.meta.get("name", ""),
        "rig_vertices": rig.num_vertices,
        "labels": labels,
        "segments": {k: {"first": a, "last": b, "frames": b - a + 1} for k, (a, b) in segments.items()},
        "script": meta["script"],
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    atomic_write_text(out / "capture_gt.json", json.dumps(gt, indent=1, default=_jsonable) + "\n")
    log.info(
        "synthesised a capture of %d frames (%d segments) into %s: %s", T, len(segments), out, gt["timings_s"]
    )
    return CaptureSynthResult(
        out, T, times, labels, rig_w, poses, segments, bias if cfg.fixed_pattern_mm > 0 else None, timings
    )


def _jsonable(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    return str(v)


def read_capture_truth(dir: str | Path) -> dict[str, Any]:
    """A synthetic capture's ``capture_gt.json`` plus ``cam_from_head`` (T, 4, 4), ``rig_weights`` (T, m)."""
    from torchface.io.table import read_weights_table
    from torchface.sensors.tum import read_tum_trajectory

    d = Path(dir)
    try:
        gt = json.loads((d / "capture_gt.json").read_text())
    except (OSError, ValueError) as e:
        raise TorchfaceError(
            f"{d / 'capture_gt.json'}: cannot read the capture's ground truth ({e})"
        ) from None
    _, gt["cam_from_head"] = read_tum_trajectory(d / "groundtruth.txt")
    _, gt["rig_weights"], gt["rig_names"] = read_weights_table(d / "weights_gt_rig.csv")
    return gt


def script_from(
    labels: Sequence[str], weights: np.ndarray, hold_s: Sequence[float], countdown_s: float
) -> CaptureScript:
    """A ``CaptureScript`` from plain sequences (a convenience for callers holding lists)."""
    return CaptureScript(
        tuple(labels),
        np.asarray(weights, dtype=np.float64),
        tuple(float(h) for h in hold_s),
        float(countdown_s),
    )
