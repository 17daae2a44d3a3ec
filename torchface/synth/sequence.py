"""Synthetic RGB-D sequences of a rig with exact ground truth (``torchface synth``).

One frame: ARKit weights at time t (from a Live Link take or ``generate_take``) -> the rig's own
weights by the name-mapping rules of ``torchface.models.names`` -> vertices -> posed by the head
trajectory (``cam_from_head``) -> rendered to colour and metric depth, a flat wall behind the
head -> Kinect v1 noise on depth (``KinectNoise``) and sensor noise on colour -> written in the
chosen format. Ground truth beside the frames, in every format:

- ``groundtruth.txt``: TUM trajectory lines ``t tx ty tz qx qy qz qw`` = cam_from_head (the
  head's pose in the OpenCV camera frame, head frame = the rig's model frame);
- ``weights_gt.csv``: Live Link Face layout with ARKit names, the weights as rendered (a shape
  the rig lacks is 0);
- ``weights_gt_rig.csv``: the rig's own shape names, ``time_s`` then one column per shape;
- ``synth.json``: the configuration, rig, seeds and noise parameters.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid
from torchface.io.atomic import atomic_write_text
from torchface.io.livelink import read_weights, write_livelink_csv
from torchface.io.table import write_weights_table
from torchface.models.names import ARKIT52, mapping_for
from torchface.models.rig import Rig
from torchface.sensors.tum import write_tum_trajectory
from torchface.synth.animation import generate_take
from torchface.synth.appearance import (
    AppearanceError,
    FaceLook,
    gaze_directions,
    person_appearance,
    procedural_look,
)
from torchface.synth.noise import KinectNoise, color_noise
from torchface.synth.trajectory import head_trajectory

log = logging.getLogger(__name__)

Format = Literal["tum", "fakenect", "rec"]
FORMATS: tuple[str, ...] = ("tum", "fakenect", "rec")
NOISES: tuple[str, ...] = ("none", "kinect")
APPEARANCES: tuple[str, ...] = ("rig", "procedural", "auto")


class SynthError(TorchfaceError):
    """A synthesis setting or input is invalid."""


@dataclass(frozen=True)
class SynthConfig:
    """What to synthesise. Angles are the amplitudes of the head motion in degrees."""

    frames: int = 90
    fps: float = 30.0
    format: str = "tum"
    noise: str = "kinect"
    seed: int = 0
    weights: Path | None = None  # a take (Live Link CSV, NPZ, JSON); None = generated animation
    start_s: float = 0.0  # where in the take to start
    distance_m: float = 0.75
    yaw_deg: float = 20.0
    pitch_deg: float = 12.0
    roll_deg: float = 5.0
    translation_m: float = 0.03
    wall_m: float | None = 1.6  # a flat background wall at this depth; None = empty
    intrinsics: Intrinsics = field(default_factory=Intrinsics.kinect_v1)
    # how the face looks: "rig" = its texture, or one uniform skin colour without one;
    # "procedural" = torchface.synth.appearance's lips, brows, eyes and mouth (what a landmark
    # model can read), in the colours of synthetic person ``person``; "auto" = the rig's
    # texture if it has one, else procedural
    appearance: str = "rig"
    person: int = 0
    solid_look: bool = False  # the procedural eyeballs and mouth interior in depth too
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise SynthError(f"format: expected one of {list(FORMATS)}, got {self.format!r}")
        if self.noise not in NOISES:
            raise SynthError(f"noise: expected one of {list(NOISES)}, got {self.noise!r}")
        if self.frames < 1:
            raise SynthError(f"frames: expected >= 1, got {self.frames}")
        if self.fps <= 0:
            raise SynthError(f"fps: expected > 0, got {self.fps}")
        if self.appearance not in APPEARANCES:
            raise SynthError(f"appearance: expected one of {list(APPEARANCES)}, got {self.appearance!r}")


@dataclass(frozen=True)
class SynthResult:
    out: Path
    frames: int
    times: np.ndarray  # (T,)
    rig_weights: np.ndarray  # (T, m)
    arkit_weights: np.ndarray  # (T, 52)
    cam_from_head: Rigid  # (T,)
    timings_s: dict[str, float]


def animation_weights(rig: Rig, cfg: SynthConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame times (T,), the rig's weights (T, m) and the rendered ARKit weights (T, 52)."""
    times = np.arange(cfg.frames) / cfg.fps
    if cfg.weights is None:
        _, arkit = generate_take(cfg.frames / cfg.fps, fps=cfg.fps, seed=cfg.seed)
        arkit = np.asarray(arkit)[: cfg.frames]
    else:
        take = read_weights(cfg.weights)
        for s in take.skipped:
            log.warning("%s", s)
        src_t = np.asarray(take.times) - float(take.times[0])
        want = times + cfg.start_s
        if want[-1] > src_t[-1] + 1e-6:
            raise SynthError(
                f"{cfg.weights}: the take lasts {src_t[-1]:.2f} s; {cfg.frames} frames at {cfg.fps} fps "
                f"from {cfg.start_s} s need {want[-1]:.2f} s"
            )
        src = mapping_for(take.names).rig_to_arkit(torch.from_numpy(np.asarray(take.weights, np.float64)))
        arkit = np.stack([np.interp(want, src_t, src[:, j].numpy()) for j in range(len(ARKIT52))], -1)
    mapping = mapping_for(rig.names)
    rig_w = mapping.arkit_to_rig(torch.from_numpy(np.clip(arkit, 0.0, 1.0))).numpy()
    rendered = mapping.rig_to_arkit(torch.from_numpy(rig_w)).numpy()
    return times, rig_w, rendered


def face_look(rig: Rig, cfg: SynthConfig) -> FaceLook | None:
    """The procedural look ``cfg.appearance`` asks for, or None to render the rig as it is."""
    if cfg.appearance == "rig" or (cfg.appearance == "auto" and rig.texture is not None):
        return None
    try:
        return procedural_look(rig, person_appearance(cfg.person))
    except AppearanceError as e:
        raise SynthError(f"appearance {cfg.appearance!r}: {e}") from None


def _writer(cfg: SynthConfig, out: Path, rig: Rig) -> Any:
    from torchface.sensors.fakenect import FakenectWriter
    from torchface.sensors.recording import RecordingWriter
    from torchface.sensors.tum import TumWriter

    if cfg.format == "tum":
        return TumWriter(out, cfg.intrinsics, overwrite=cfg.overwrite)
    if cfg.format == "fakenect":
        return FakenectWriter(out, cfg.intrinsics, overwrite=cfg.overwrite)
    sensor = f"torchface synth (rig {rig.meta.get('name', '?')}, noise {cfg.noise})"
    return RecordingWriter(out, cfg.intrinsics, sensor=sensor, overwrite=cfg.overwrite)


def synthesize(
    rig: Rig,
    out: str | Path,
    cfg: SynthConfig,
    progress: Callable[[int, int], None] | None = None,
) -> SynthResult:
    """Render ``cfg.frames`` frames of ``rig`` into ``out`` with ground truth (module docstring)."""
    from torchface.render.offscreen import Renderer

    out = Path(out)
    timings: dict[str, float] = {"animation": 0.0, "render": 0.0, "noise": 0.0, "write": 0.0}
    t0 = time.perf_counter()
    times, rig_w, arkit = animation_weights(rig, cfg)
    R, t = head_trajectory(
        times,
        seed=cfg.seed,
        distance_m=cfg.distance_m,
        amplitude_deg=(cfg.yaw_deg, cfg.pitch_deg, cfg.roll_deg),
        translation_m=cfg.translation_m,
    )
    poses = Rigid(
        torch.as_tensor(np.asarray(R), dtype=torch.float32),
        torch.as_tensor(np.asarray(t), dtype=torch.float32),
    )
    timings["animation"] = time.perf_counter() - t0
    rng = np.random.default_rng(cfg.seed)
    noise = KinectNoise() if cfg.noise == "kinect" else None
    K = cfg.intrinsics.K(torch.float64).numpy()
    wall_colour = np.array([150, 150, 140], np.uint8)
    look = face_look(rig, cfg)
    gaze = None if look is None else gaze_directions(arkit, look.eye_sides)  # (T, E, 3)
    writer = _writer(cfg, out, rig)
    try:
        with Renderer(cfg.intrinsics) as renderer:
            for i in range(cfg.frames):
                t1 = time.perf_counter()
                w = torch.from_numpy(rig_w[i]).float()
                if look is None:
                    img = renderer.render_rig(rig, w, poses[i])
                    color, depth, color_depth = img.color, img.depth, img.depth
                else:
                    assert gaze is not None
                    got = look.render(renderer, rig, w, poses[i], gaze=gaze[i], solid=cfg.solid_look)
                    color, depth, color_depth = got.color, got.depth, got.color_depth
                assert color is not None
                if cfg.wall_m is not None:
                    depth = np.where(depth <= 0, np.float32(cfg.wall_m), depth)
                    color = np.where((color_depth <= 0)[..., None], wall_colour, color)
                t2 = time.perf_counter()
                if noise is not None:
                    depth = noise.apply(depth, K, rng)
                    color = color_noise(color, rng, sigma=2.0, blur_sigma_px=0.6)
                t3 = time.perf_counter()
                writer.write(
                    (np.ascontiguousarray(color), depth.astype(np.float32)), timestamp=float(times[i])
                )
                t4 = time.perf_counter()
                timings["render"] += t2 - t1
                timings["noise"] += t3 - t2
                timings["write"] += t4 - t3
                if progress is not None:
                    progress(i + 1, cfg.frames)
    finally:
        writer.close()
    write_tum_trajectory(
        out / "groundtruth.txt",
        times,
        poses.matrix().double().numpy(),
        comment="ground truth: cam_from_head (the head's pose in the OpenCV camera frame), metres; "
        "head frame = the rig's model frame (x subject-left, y up, z out of the face)",
    )
    write_livelink_csv(out / "weights_gt.csv", times, arkit, names=ARKIT52, fps=cfg.fps)
    write_weights_table(out / "weights_gt_rig.csv", times, rig_w, rig.names)
    meta = {
        "generator": "torchface synth",
        "rig": rig.meta.get("name", ""),
        "rig_vertices": rig.num_vertices,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(cfg).items()},
        "noise_model": dataclasses.asdict(noise) if noise is not None else None,
        "appearance": None if look is None else dataclasses.asdict(look.appearance),
        "pose": "groundtruth.txt = cam_from_head; camera OpenCV axes; head frame = rig model frame",
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }
    atomic_write_text(out / "synth.json", json.dumps(meta, indent=1, default=str) + "\n")
    log.info("synthesised %d frames into %s: %s", cfg.frames, out, meta["timings_s"])
    return SynthResult(out, cfg.frames, times, rig_w, arkit, poses, timings)
