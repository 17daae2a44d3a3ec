"""Rigid head tracking on synthetic Kinect sequences: accuracy, filter, recovery, speed.

For the default rig and the ICT rig (from ../shared/data when present), rendered with the exact
rig the tracker uses at 640x480 with Kinect v1 noise and a wall at 1.6 m:
- ``motion``: head_trajectory with |yaw| <= 25, |pitch| <= 15, |roll| <= 5 degrees, +-3 cm, at
  0.75 m: median / p95 rotation and translation error of the filtered pose, its jitter (mean
  norm of the second difference, deg / mm; the truth's own in the JSON), lost frames after
  the first lock, the rigid stage's time per frame (median, p95) on one thread;
  ``motion-nofilter``: the same frames with ``filter.window=1`` (the filter's input);
- ``static``: a still head, independent noise per frame: frame-to-frame jitter with and without
  the filter (reduction, floor 50 %);
- ``fast-turn``: a 50-degree yaw turn in 0.5 s: lag of the filtered pose behind the raw one,
  in frames, negative when it leads (an overshoot; floor |lag| <= 1);
- ``recovery``: 20 empty frames (the wall only) in the middle: frames reported lost, frames until
  the pose is back after the face returns (floor 5);
- ``kd-ref``: projective ICP vs the k-d-tree reference on the same frames and start poses.

``--speed`` measures only the rigid stage's time (bench/results/rigid_speed.json), on the
``motion`` frames: the tracker's ``rigid`` lap per tracked frame (median, p95), and
``icp_projective`` alone at the tracker's settings (``rigid.icp``) called from each frame's
previous raw pose under ``torch.inference_mode`` as the tracker runs it, ``--repeat`` times over
the frames (median, p95, and the median of the thread's CPU time, which a loaded machine
inflates less than the wall clock).

    .venv/bin/python bench/rigid.py [--frames 150] [--rigs default,ict] [--speed [--repeat 10]]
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
from torchface.geometry.transforms import Rigid  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.registration.icp import IcpOptions, icp_kdtree_reference, icp_projective  # noqa: E402
from torchface.sensors.frame import Frame  # noqa: E402
from torchface.tracking.config import load_config  # noqa: E402
from torchface.tracking.tracker import FrameResult, Tracker  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
WALL_M = 1.6


def load_rig(name: str) -> Rig | None:
    if name == "default":
        from torchface.models.default_rig import default_rig

        return default_rig()
    kit = SHARED / "ict-facekit"
    if not kit.is_dir():
        print(f"skipping the ICT rig: {kit} is absent")
        return None
    from torchface.io.ict import import_ict

    return import_ict(kit)


def render(
    rig: Rig, R: np.ndarray, t: np.ndarray, seed: int, empty: set[int] | None = None, noisy: bool = True
) -> list[Frame]:
    from torchface.render.offscreen import Renderer
    from torchface.synth.noise import KinectNoise

    K = Intrinsics.kinect_v1()
    noise = KinectNoise()
    rng = np.random.default_rng(seed)
    frames = []
    with Renderer(K) as r:
        for i in range(len(R)):
            if empty and i in empty:
                color = np.full((K.height, K.width, 3), 90, np.uint8)
                depth = np.zeros((K.height, K.width), np.float32)
            else:
                pose = Rigid(torch.tensor(R[i], dtype=torch.float32), torch.tensor(t[i], dtype=torch.float32))
                out = r.render_rig(rig, None, pose)
                color, depth = np.array(out.color), np.array(out.depth, dtype=np.float32)
            bg = depth == 0
            depth[bg] = WALL_M
            color[bg] = 90
            if noisy:
                depth = noise.apply(depth, K.K().numpy(), rng)
            frames.append(Frame(timestamp=i / 30.0, color=color, depth=depth, intrinsics=K, index=i))
    return frames


def errors(
    results: list[FrameResult], R: np.ndarray, t: np.ndarray, raw: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    rot, tr = [], []
    for r in results:
        p = r.cam_from_head_raw if raw else r.cam_from_head
        if p is None:
            continue
        Rp, tp = p.rotation.numpy(), p.translation.numpy()
        c = (np.trace(Rp.T @ R[r.index]) - 1) / 2
        rot.append(math.degrees(math.acos(min(1.0, max(-1.0, c)))))  # clamp: acos at +-1
        tr.append(float(np.linalg.norm(tp - t[r.index])) * 1e3)
    return np.array(rot), np.array(tr)


def error_stats(rot: np.ndarray, trans: np.ndarray) -> dict[str, float]:
    """Median and p95 of per-frame rotation (deg) and translation (mm) errors, as row fields."""
    return {
        "rot_med_deg": float(np.median(rot)),
        "rot_p95_deg": float(np.percentile(rot, 95)),
        "trans_med_mm": float(np.median(trans)),
        "trans_p95_mm": float(np.percentile(trans, 95)),
    }


def track(rig: Rig, frames: list[Frame], overrides: list[str] | None = None) -> list[FrameResult]:
    tracker = Tracker(rig, load_config(None, overrides or []))
    return [tracker.process(f) for f in frames]


def jitter(results: list[FrameResult], raw: bool) -> tuple[float, float]:
    poses = [r.cam_from_head_raw if raw else r.cam_from_head for r in results]
    dr, dt = [], []
    for a, b in zip(poses[:-1], poses[1:]):
        if a is None or b is None:
            continue
        c = (np.trace(a.rotation.numpy().T @ b.rotation.numpy()) - 1) / 2
        dr.append(math.degrees(math.acos(min(1.0, max(-1.0, c)))))
        dt.append(float(np.linalg.norm(a.translation.numpy() - b.translation.numpy())) * 1e3)
    return float(np.mean(dr)), float(np.mean(dt))


def second_difference(
    results: list[FrameResult], R: np.ndarray | None = None, t: np.ndarray | None = None
) -> tuple[float, float]:
    """Mean norm of the second difference of the filtered poses (or of R, t when given), over
    runs of consecutive tracked frames: rotation (deg, of the frame-to-frame rotation vectors)
    and translation (mm)."""
    from scipy.spatial.transform import Rotation

    if R is None or t is None:
        tracked = [r for r in results if r.cam_from_head is not None]
        idx = np.array([r.index for r in tracked])
        R = np.stack([r.cam_from_head.rotation.numpy() for r in tracked])  # type: ignore[union-attr]
        t = np.stack([r.cam_from_head.translation.numpy() for r in tracked])  # type: ignore[union-attr]
    else:
        idx = np.arange(len(R))
    ok = (idx[2:] - idx[:-2]) == 2
    rv = np.degrees((Rotation.from_matrix(R[1:]) * Rotation.from_matrix(R[:-1]).inv()).as_rotvec())
    dr = np.linalg.norm(rv[1:] - rv[:-1], axis=1)[ok]
    dt = np.linalg.norm(t[2:] - 2 * t[1:-1] + t[:-2], axis=1)[ok] * 1e3
    return float(dr.mean()), float(dt.mean())


def yaw_deg(R: np.ndarray) -> float:
    """Yaw of a cam_from_head rotation (the head's own y axis), as trajectory.py defines it."""
    Rh = np.diag([1.0, -1.0, -1.0]) @ R
    return math.degrees(math.atan2(Rh[0, 2], Rh[2, 2]))


def fast_turn_lag(results: list[FrameResult]) -> float:
    """Frames by which the filtered yaw trails the raw yaw, by least-squares shift (-3..3, 0.05 steps;
    negative: it leads)."""
    raw = np.array(
        [yaw_deg(r.cam_from_head_raw.rotation.numpy()) for r in results if r.cam_from_head_raw is not None]
    )
    filt = np.array(
        [yaw_deg(r.cam_from_head.rotation.numpy()) for r in results if r.cam_from_head is not None]
    )
    n = np.arange(len(raw), dtype=np.float64)
    best, best_err = 0.0, math.inf
    for s in sorted(np.round(np.arange(-3.0, 3.0001, 0.05), 2) + 0.0, key=abs):  # + 0.0: no -0.0
        shifted = np.interp(n - s, n, raw)  # raw delayed by s frames
        err = float(np.sum((filt[5:] - shifted[5:]) ** 2))
        if err < best_err - 1e-12:  # ties: the smallest |shift| (first in this order)
            best, best_err = float(s), err
    return best


def kd_agreement(
    rig: Rig, frames: list[Frame], results: list[FrameResult], count: int = 6
) -> tuple[float, float]:
    """Largest pose difference between projective ICP and the k-d-tree reference over ``count``
    frames, both started from the previous frame's tracked pose, both run to convergence."""
    tr = Tracker(rig)
    opt = IcpOptions(max_iterations=40, converge_rotation_rad=1e-6, converge_translation_m=1e-7)
    worst_r, worst_t = 0.0, 0.0
    picks = np.linspace(1, len(frames) - 1, count).astype(int)
    for i in picks:
        start = results[i - 1].cam_from_head_raw
        if start is None:
            continue
        f = frames[i]
        init = Rigid(start.rotation[None].double(), start.translation[None].double())
        depth = torch.from_numpy(f.depth).double()
        args = (
            tr.rigid_stage.model.points.double(),
            tr.rigid_stage.model.normals.double(),
            tr.rigid_stage.model.vertex_weights.double(),
            depth,
            f.intrinsics.K(torch.float64),
            init,
            opt,
        )
        a = icp_projective(*args)
        b = icp_kdtree_reference(*args)
        Ra, Rb = a.cam_from_model.rotation[0].numpy(), b.cam_from_model.rotation[0].numpy()
        c = (np.trace(Ra.T @ Rb) - 1) / 2
        worst_r = max(worst_r, math.degrees(math.acos(min(1.0, max(-1.0, c)))))
        worst_t = max(
            worst_t, float((a.cam_from_model.translation - b.cam_from_model.translation).norm()) * 1e3
        )
    return worst_r, worst_t


def speed(rig: Rig, frames: list[Frame], repeat: int) -> dict[str, Any]:
    """Row fields of ``--speed``: the tracker's rigid lap and ``icp_projective`` alone (ms)."""
    tracker = Tracker(rig, load_config(None, []))
    results = [tracker.process(f) for f in frames]
    first = next(i for i, r in enumerate(results) if r.has_pose)
    lap = np.array([r.timings_ms["rigid"] for r in results[first + 1 :] if r.status == "tracking"])
    model, opt = tracker.rigid_stage.model, tracker.config.rigid.icp
    calls = []
    for i in range(first + 1, len(frames)):
        start = results[i - 1].cam_from_head_raw
        if start is None:
            continue
        d = np.asarray(frames[i].depth, dtype=np.float32)
        depth = torch.nan_to_num(torch.from_numpy(d.copy()), nan=0.0)  # as the tracker passes it
        init = Rigid(start.rotation.float()[None], start.translation.float()[None])
        calls.append((depth, frames[i].intrinsics.K(torch.float32), init))
    wall, cpu = [], []
    with torch.inference_mode():  # as Tracker.process runs it
        for _ in range(repeat):
            for depth, K, init in calls:
                t0, c0 = time.perf_counter(), time.thread_time()
                icp_projective(model.points, model.normals, model.vertex_weights, depth, K, init, opt)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.thread_time() - c0)
    w, c = np.array(wall) * 1e3, np.array(cpu) * 1e3
    return {
        "frames": len(frames),
        "points": int(model.points.shape[0]),
        "iterations": opt.max_iterations,
        "rigid_med_ms": float(np.median(lap)),
        "rigid_p95_ms": float(np.percentile(lap, 95)),
        "icp_med_ms": float(np.median(w)),
        "icp_p95_ms": float(np.percentile(w, 95)),
        "icp_cpu_med_ms": float(np.median(c)),
        "calls": len(w),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--rigs", default="default,ict")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--speed", action="store_true", help="only the rigid stage's time (see above)")
    ap.add_argument(
        "--repeat", type=int, default=10, help="--speed: passes of icp_projective over the frames"
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from torchface.synth.trajectory import head_trajectory

    if args.speed:
        speed_rows = []
        for name in args.rigs.split(","):
            rig = load_rig(name)
            if rig is None:
                continue
            R, t = head_trajectory(
                np.arange(args.frames) / 30.0,
                seed=args.seed,
                distance_m=0.75,
                amplitude_deg=(25.0, 15.0, 5.0),
                translation_m=0.03,
            )
            speed_rows.append({"rig": name, **speed(rig, render(rig, R, t, seed=args.seed), args.repeat)})
        cols = ["rig", "frames", "points", "iterations", "rigid_med_ms", "rigid_p95_ms", "icp_med_ms"]
        report("rigid_speed", [*cols, "icp_p95_ms", "icp_cpu_med_ms", "calls"], speed_rows)
        return 0

    rows: list[dict[str, Any]] = []
    extra: dict[str, Any] = {
        "floors": {
            "rot_med_deg": 1.0,
            "trans_med_mm": 3.0,
            "jitter_reduction": 0.5,
            "lag_frames": 1.0,
            "recover_frames": 5,
            "kd_deg": 0.1,
            "kd_mm": 0.5,
        }
    }
    for name in args.rigs.split(","):
        rig = load_rig(name)
        if rig is None:
            continue
        t0 = time.perf_counter()
        times = np.arange(args.frames) / 30.0
        R, t = head_trajectory(
            times, seed=args.seed, distance_m=0.75, amplitude_deg=(25.0, 15.0, 5.0), translation_m=0.03
        )
        frames = render(rig, R, t, seed=args.seed)
        results = track(rig, frames)
        rot, tr = errors(results, R, t)
        rot_raw, tr_raw = errors(results, R, t, raw=True)
        first = next(i for i, r in enumerate(results) if r.has_pose)
        lost = sum(1 for r in results[first:] if not r.has_pose)
        rig_ms = np.array([r.timings_ms["rigid"] for r in results[first + 1 :] if r.status == "tracking"])
        tot_ms = np.array([r.timings_ms["total"] for r in results[first + 1 :] if r.status == "tracking"])
        jit_r, jit_t = second_difference(results)
        jit_gt_r, jit_gt_t = second_difference([], R, t)
        results_nof = track(rig, frames, ["filter.window=1"])
        rot_n, tr_n = errors(results_nof, R, t)
        jit_nr, jit_nt = second_difference(results_nof)
        kd_r, kd_t = kd_agreement(rig, frames, results)
        clean = render(rig, R[:12], t[:12], seed=args.seed, noisy=False)
        kdc_r, kdc_t = kd_agreement(rig, clean, track(rig, clean), count=4)
        rows.append(
            {
                "rig": name,
                "scenario": "motion",
                "frames": len(frames),
                **error_stats(rot, tr),
                "raw_rot_med_deg": float(np.median(rot_raw)),
                "raw_trans_med_mm": float(np.median(tr_raw)),
                "lost": lost,
                "rigid_med_ms": float(np.median(rig_ms)),
                "rigid_p95_ms": float(np.percentile(rig_ms, 95)),
                "total_med_ms": float(np.median(tot_ms)),
                "iters_med": float(np.median([r.iterations for r in results[first + 1 :]])),
                "jit_deg": jit_r,
                "jit_mm": jit_t,
                "result": f"kd-ref max diff: clean {kdc_r:.3f} deg / {kdc_t:.3f} mm, "
                f"noisy {kd_r:.3f} deg / {kd_t:.3f} mm",
            }
        )
        rows.append(
            {
                "rig": name,
                "scenario": "motion-nofilter",
                "frames": len(frames),
                **error_stats(rot_n, tr_n),
                "jit_deg": jit_nr,
                "jit_mm": jit_nt,
                "lost": sum(1 for r in results_nof[first:] if not r.has_pose),
                "result": f"truth's own jitter {jit_gt_r:.3f} deg / {jit_gt_t:.3f} mm",
            }
        )
        extra[f"{name}_motion_jitter"] = {
            "filtered_deg": jit_r,
            "filtered_mm": jit_t,
            "unfiltered_deg": jit_nr,
            "unfiltered_mm": jit_nt,
            "truth_deg": jit_gt_r,
            "truth_mm": jit_gt_t,
        }

        # a still head: jitter with and without the filter (same frames, same tracker otherwise)
        n_static = 60
        Rs, ts = np.repeat(R[:1], n_static, 0), np.repeat(t[:1], n_static, 0)
        static = render(rig, Rs, ts, seed=args.seed + 1)
        res_s = track(rig, static)
        jr_raw, jt_raw = jitter(res_s[1:], raw=True)
        jr_f, jt_f = jitter(res_s[6:], raw=False)
        red_r, red_t = 1 - jr_f / jr_raw, 1 - jt_f / jt_raw
        rot_s, tr_s = errors(res_s, Rs, ts)
        rows.append(
            {
                "rig": name,
                "scenario": "static",
                "frames": n_static,
                "rot_med_deg": float(np.median(rot_s)),
                "trans_med_mm": float(np.median(tr_s)),
                "lost": sum(1 for r in res_s if not r.has_pose),
                "result": f"jitter {jr_raw:.3f}->{jr_f:.3f} deg ({red_r:.0%} less), "
                f"{jt_raw:.3f}->{jt_f:.3f} mm ({red_t:.0%} less)",
            }
        )
        extra[f"{name}_static"] = {
            "jitter_raw_deg": jr_raw,
            "jitter_filtered_deg": jr_f,
            "jitter_raw_mm": jt_raw,
            "jitter_filtered_mm": jt_f,
            "reduction_rot": red_r,
            "reduction_trans": red_t,
        }

        # a fast turn: 50 degrees of yaw in 0.5 s (smoothstep), still before and after
        n_turn = 40
        from scipy.spatial.transform import Rotation

        s = np.clip((np.arange(n_turn) - 10) / 15.0, 0, 1)
        yaw = -25 + 50 * s * s * (3 - 2 * s)
        Rt = np.einsum(
            "ij,tjk->tik",
            np.diag([1.0, -1.0, -1.0]),
            Rotation.from_euler("Y", yaw[:, None], degrees=True).as_matrix(),
        )
        tt = np.repeat(np.array([[0.0, 0.0, 0.75]]), n_turn, 0)
        turn = render(rig, Rt, tt, seed=args.seed + 2)
        res_t = track(rig, turn)
        lag = fast_turn_lag(res_t)
        rot_t, tr_t = errors(res_t, Rt, tt)
        peak = float(np.abs(np.diff(yaw)).max())
        rows.append(
            {
                "rig": name,
                "scenario": "fast-turn",
                "frames": n_turn,
                **error_stats(rot_t, tr_t),
                "lost": sum(1 for r in res_t if not r.has_pose),
                "result": f"filter lag {lag:.2f} frames (peak {peak:.1f} deg/frame)",
            }
        )
        extra[f"{name}_fast_turn"] = {"lag_frames": lag, "peak_deg_per_frame": peak}

        # recovery: 20 empty frames in the middle of a moving sequence
        n_rec = 60
        empty = set(range(20, 40))
        rec = render(rig, R[:n_rec], t[:n_rec], seed=args.seed + 3, empty=empty)
        res_r = track(rig, rec)
        lost_empty = sum(1 for i in empty if res_r[i].status == "lost")
        back = next((i - 40 for i in range(40, n_rec) if res_r[i].has_pose), None)
        lost_other = sum(1 for i in range(n_rec) if i not in empty and not res_r[i].has_pose)
        rows.append(
            {
                "rig": name,
                "scenario": "recovery",
                "frames": n_rec,
                "lost": lost_other,
                "result": f"{lost_empty}/20 empty frames reported lost; "
                f"back {back} frames after the face returns "
                f"(status '{res_r[40 + (back or 0)].status}')",
            }
        )
        extra[f"{name}_recovery"] = {
            "lost_reported": lost_empty,
            "frames_to_recover": back,
            "lost_outside": lost_other,
        }
        extra[f"{name}_kd"] = {
            "noisy_max_rot_deg": kd_r,
            "noisy_max_trans_mm": kd_t,
            "clean_max_rot_deg": kdc_r,
            "clean_max_trans_mm": kdc_t,
        }
        print(f"[{name}: {time.perf_counter() - t0:.0f} s]", file=sys.stderr)

    cols = [
        "rig",
        "scenario",
        "frames",
        "rot_med_deg",
        "rot_p95_deg",
        "trans_med_mm",
        "trans_p95_mm",
        "lost",
        "rigid_med_ms",
        "rigid_p95_ms",
        "total_med_ms",
        "iters_med",
        "jit_deg",
        "jit_mm",
        "result",
    ]
    report("rigid", cols, rows, extra)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
