"""Face detection and first lock on synthetic takes of a person, from colour and from depth alone.

Takes: the default rig rendered at 640x480 with its face (nose tip) at 0.5, 1.0 and 1.5 m and
the head turned 0, +-25 and +-45 degrees (a slow sway of +-5 degrees and +-1 cm about it), dressed
as a person by ``torchface.synth.person.dress``: skull, neck, shoulders and torso below the head,
a chair back and a wall behind, Kinect v1 noise, holes on hair and eyes, flying pixels at edges,
noise correlated over ~9 px. "Depth alone" is the same take with a black colour image (a dark
room, an IR-only sensor).

Per take and method (``before``: today's detectors before this benchmark existed, "haar" on
colour and the nearest depth blob "blob", one frontal ICP start; ``after``: "auto" on colour (the
landmark model when installed, then Haar, then depth) and "depth" (``depth_heads``) on depth, ICP
from the starts of ``detect.start_yaws_deg``; ``after-1start``: "depth" from one frontal start):
- ``det_rate``: frames whose detection (``detect_face`` on each frame alone) holds the true
  nose tip in its box, and whose box is at most 2.5 face widths wide;
- ``lock_frames``, ``lock_ms``, ``lock_cpu_ms``: frames (1 = the first) and the tracker's summed
  ``total`` wall time (``cpu``: the tracking thread's CPU time, which other load inflates less)
  until its status is init/tracking/recovered with a pose within 10 mm and 5 degrees of the
  truth (empty: never); ``off_pose``: frames with a pose outside that tolerance;
- occlusion takes (yaw 0 and 25 at each distance): a hand-sized box 25 cm in front of the face
  for 0.5 s (15 frames); ``recover_frames``: frames after the box has gone until the pose is
  back within the tolerance.

The expression fit is off (``expression.fit=false``): detection and the rigid stage decide the
lock. Default run: about 5 minutes on 2 cores shared with other work (330 frames rendered and
dressed, each tracked in every variant).

    .venv/bin/python bench/detection.py [--frames 6] [--distances 0.5,1.0,1.5] [--yaws 0,25,-25,45,-45]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.geometry.camera import Intrinsics  # noqa: E402
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.registration.detect import DetectOptions, detect_face, landmarks_available, warm_up  # noqa: E402
from torchface.sensors.frame import Frame  # noqa: E402
from torchface.tracking.config import load_config  # noqa: E402
from torchface.tracking.tracker import Tracker  # noqa: E402

TOL_MM, TOL_DEG = 10.0, 5.0
OCCLUDED = (10, 25)  # frames [10, 25) occluded: 0.5 s at 30 frames/s
OCCLUSION_FRAMES = 40

METHODS: dict[str, dict[str, list[str]]] = {
    # modality -> variant -> tracker config overrides
    "colour": {
        "before": ["detect.method=haar", "detect.start_yaws_deg=[0]"],
        "after": ["detect.method=auto"],  # the landmark model when installed, then Haar, then depth
    },
    "depth": {
        "before": ["detect.method=blob", "detect.start_yaws_deg=[0]"],
        "after": ["detect.method=depth"],
        "after-1start": ["detect.method=depth", "detect.start_yaws_deg=[0]"],  # what the yaw starts add
    },
}


def pose_at(rig: Rig, face_m: float, yaw: float, phase: float) -> Rigid:
    """``cam_from_head`` with the rig's nose tip ``face_m`` from the camera, turned ``yaw``."""
    base = look_at_head(1.0, dtype=torch.float64)
    s = math.sin(phase)
    aa = torch.tensor([math.radians(3.0 * s), math.radians(yaw + 5.0 * s), 0.0], dtype=torch.float64)
    R = base.rotation @ axis_angle_to_matrix(aa)
    nose = rig.neutral[int(torch.argmax(rig.neutral[:, 2]))].double()
    t = torch.tensor([0.01 * s, 0.02, face_m], dtype=torch.float64) - R @ nose * torch.tensor([0.0, 0.0, 1.0])
    return Rigid(R, t.double())


def make_take(
    rig: Rig, face_m: float, yaw: float, frames: int, seed: int, occluded: tuple[int, int] | None = None
) -> tuple[list[Frame], list[Frame], list[Rigid], list[np.ndarray]]:
    """(colour frames, depth-only frames, true poses, true nose-tip pixels) of one take."""
    from torchface.render.offscreen import Renderer
    from torchface.synth.person import dress, occlude

    K = Intrinsics.kinect_v1()
    rng = np.random.default_rng(seed)
    colour, dark, poses, noses = [], [], [], []
    nose_m = rig.neutral[int(torch.argmax(rig.neutral[:, 2]))].double()
    with Renderer(K) as r:
        for i in range(frames):
            pose = pose_at(rig, face_m, yaw, 2 * math.pi * i / 60.0)
            out = r.render_rig(rig, None, Rigid(pose.rotation.float(), pose.translation.float()))
            d = dress(rig, pose, out.depth, out.color, K, rng)
            depth, color = d.depth, d.color
            p = pose.apply(nose_m[None])[0].numpy()
            if occluded is not None and occluded[0] <= i < occluded[1]:
                depth, color = occlude(depth, color, K, p)
            noses.append(np.array([K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy]))
            colour.append(Frame(timestamp=i / 30.0, color=color, depth=depth, intrinsics=K, index=i))
            black = np.zeros_like(color)
            dark.append(Frame(timestamp=i / 30.0, color=black, depth=depth, intrinsics=K, index=i))
            poses.append(pose)
    return colour, dark, poses, noses


def pose_error(est: Rigid, truth: Rigid) -> tuple[float, float]:
    Rd = est.rotation.double().numpy().T @ truth.rotation.numpy()
    deg = math.degrees(math.acos(min(1.0, max(-1.0, (np.trace(Rd) - 1) / 2))))  # clamp: acos at +-1
    return deg, float(np.linalg.norm(est.translation.double().numpy() - truth.translation.numpy())) * 1e3


def good(est: Rigid | None, truth: Rigid) -> bool:
    if est is None:
        return False
    deg, mm = pose_error(est, truth)
    return deg <= TOL_DEG and mm <= TOL_MM


def detection_rate(
    frames: list[Frame], noses: list[np.ndarray], overrides: list[str], face_px: float
) -> float:
    method = overrides[0].split("=", 1)[1]
    opts = DetectOptions(method=method)  # type: ignore[arg-type]
    hits = 0
    for f, n in zip(frames, noses):
        det = detect_face(f.color, f.depth, f.intrinsics, opts)
        if det is None:
            continue
        x0, y0, x1, y1 = det.box
        if x0 <= n[0] < x1 and y0 <= n[1] < y1 and (x1 - x0) <= 2.5 * face_px:
            hits += 1
    return hits / len(frames)


def run_track(
    rig: Rig, frames: list[Frame], poses: list[Rigid], overrides: list[str]
) -> list[tuple[Any, bool]]:
    tracker = Tracker(rig, load_config(None, ["expression.fit=false", *overrides]))
    out = []
    for f, p in zip(frames, poses):
        r = tracker.process(f)
        locked = r.status in ("init", "tracking", "recovered") and good(r.cam_from_head, p)
        out.append((r, locked))
    return out


def lock_stats(results: list[tuple[Any, bool]]) -> dict[str, Any]:
    ms = cpu = 0.0
    lock_frames = lock_ms = lock_cpu_ms = None
    for i, (r, ok) in enumerate(results):
        ms += r.timings_ms.get("total", 0.0)
        cpu += r.timings_ms.get("cpu", 0.0)
        if ok:
            lock_frames, lock_ms, lock_cpu_ms = i + 1, ms, cpu
            break
    off_pose = sum(1 for r, ok in results if r.cam_from_head is not None and not ok)
    return {"lock_frames": lock_frames, "lock_ms": lock_ms, "lock_cpu_ms": lock_cpu_ms, "off_pose": off_pose}


def recovery(results: list[tuple[Any, bool]], end: int) -> int | None:
    for i in range(end, len(results)):
        if results[i][1]:
            return i - end
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=6, help="frames per lock take")
    ap.add_argument("--distances", default="0.5,1.0,1.5", help="nose-tip depths, metres")
    ap.add_argument("--yaws", default="0,25,-25,45,-45", help="head yaws, degrees")
    ap.add_argument("--no-occlusion", action="store_true", help="skip the occlusion takes")
    args = ap.parse_args()
    torch.set_num_threads(1)
    from torchface.models.default_rig import default_rig

    rig = default_rig().to(dtype=torch.float32)
    K = Intrinsics.kinect_v1()
    face_w = float(rig.neutral[:, 0].max() - rig.neutral[:, 0].min())
    rows: list[dict[str, Any]] = []
    warm_up()  # OpenCV's cascade, the landmark model, scipy: loaded once, not in a first lock
    print(f"landmark model: {'yes' if landmarks_available() else 'no (auto: Haar, then depth)'}")
    detect_face(None, np.ones((K.height, K.width), np.float32), K, DetectOptions(method="depth"))
    t_start = time.perf_counter()
    distances = [float(x) for x in args.distances.split(",")]
    yaws = [float(x) for x in args.yaws.split(",")]
    seed = 0
    for dist in distances:
        for yaw in yaws:
            seed += 1
            colour, dark, poses, noses = make_take(rig, dist, yaw, args.frames, seed)
            face_px = K.fx * face_w / dist
            for modality, variants in METHODS.items():
                frames = colour if modality == "colour" else dark
                for variant, overrides in variants.items():
                    res = run_track(rig, frames, poses, overrides)
                    row: dict[str, Any] = {"take": f"{dist:.1f}m yaw{yaw:+.0f}", "from": modality}
                    row["variant"] = variant
                    row["det_rate"] = detection_rate(frames, noses, overrides, face_px)
                    row.update(lock_stats(res))
                    rows.append(row)
            print(f"  {dist} m, yaw {yaw}: done ({time.perf_counter() - t_start:.0f} s)", flush=True)
    occ_rows: list[dict[str, Any]] = []
    if not args.no_occlusion:
        for dist in distances:
            for yaw in (0.0, 25.0):
                seed += 1
                colour, dark, poses, noses = make_take(rig, dist, yaw, OCCLUSION_FRAMES, seed, OCCLUDED)
                for modality, variants in METHODS.items():
                    frames = colour if modality == "colour" else dark
                    for variant, overrides in variants.items():
                        res = run_track(rig, frames, poses, overrides)
                        before = lock_stats(res[: OCCLUDED[0]])
                        lost = sum(1 for r, _ in res[OCCLUDED[0] : OCCLUDED[1]] if r.cam_from_head is None)
                        occ_rows.append(
                            {
                                "take": f"occl {dist:.1f}m yaw{yaw:+.0f}",
                                "from": modality,
                                "variant": variant,
                                "lock_frames": before["lock_frames"],
                                "lost_while_covered": lost,
                                "recover_frames": recovery(res, OCCLUDED[1]),
                            }
                        )
                print(
                    f"  occlusion {dist} m, yaw {yaw}: done ({time.perf_counter() - t_start:.0f} s)",
                    flush=True,
                )
    summary = []
    for modality, variants in METHODS.items():
        for variant in variants:
            sel = [r for r in rows if r["from"] == modality and r["variant"] == variant]
            locks = [r for r in sel if r["lock_frames"] is not None]
            occ = [r for r in occ_rows if r["from"] == modality and r["variant"] == variant]
            rec = [r["recover_frames"] for r in occ if r["recover_frames"] is not None]
            summary.append(
                {
                    "take": "ALL",
                    "from": modality,
                    "variant": variant,
                    "det_rate": float(np.mean([r["det_rate"] for r in sel])) if sel else None,
                    "locked_takes": f"{len(locks)}/{len(sel)}",
                    "lock_frames": float(np.median([r["lock_frames"] for r in locks])) if locks else None,
                    "lock_ms": float(np.median([r["lock_ms"] for r in locks])) if locks else None,
                    "lock_cpu_ms": float(np.median([r["lock_cpu_ms"] for r in locks])) if locks else None,
                    "off_pose": sum(r["off_pose"] for r in sel),
                    "recovered": f"{len(rec)}/{len(occ)}",
                    "recover_frames": float(np.median(rec)) if rec else None,
                }
            )
    cols = ["take", "from", "variant", "det_rate", "lock_frames", "lock_ms", "lock_cpu_ms", "off_pose"]
    extra = {"occlusion": occ_rows, "summary": summary, "landmark_model": landmarks_available()}
    report("detection", cols, rows, extra)
    if occ_rows:
        print()
        cols = ["take", "from", "variant", "lock_frames", "lost_while_covered", "recover_frames"]
        report("detection_occlusion", cols, occ_rows)
    print()
    cols = [
        "from",
        "variant",
        "det_rate",
        "locked_takes",
        "lock_frames",
        "lock_ms",
        "lock_cpu_ms",
        "off_pose",
    ]
    report("detection_summary", [*cols, "recovered", "recover_frames"], summary)


if __name__ == "__main__":
    main()
