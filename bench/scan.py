"""Fused calibration scans vs single frames, against the true surface of the performer.

A performer (the default rig itself, and a synthetic user made from it by
``torchface.synth.user.synthetic_user`` when that module is present) performs a few expressions
of ``configs/capture.yaml`` (its own weights: the generic ones mapped, or ``performed_weights``
for the synthetic user), rendered by ``torchface.synth.capture`` at 640x480 / 30 fps with Kinect
noise and a fixed-pattern bias (``--fixed-pattern-mm``, default 1), yaw +-25 deg.
``aggregate_capture`` (template: the default rig) aligns and fuses every segment. Figures per
segment (mm, point-to-surface distance to the performer's true surface at its performed weights):

- ``fused``: the fused scan, mapped from the template's frame into the performer's by the mean
  of ``true_f^-1 . estimated_f`` over the segment's frames (the template and the user need not
  share a model frame);
- ``single``: the same pipeline on one frame (the segment's keyframes: normal-ray samples of one
  depth map at its estimated pose), mapped the same way, median over the keyframes;
- ``raw``: one frame's depth points put into the performer's frame by the TRUE pose (sensor
  error alone, no alignment);
  all three keep the points within 4 mm of a true vertex (``kept`` says how many of the fused).

    .venv/bin/python bench/scan.py [--hold 1.5] [--expressions neutral,jaw_open,smile,brows_up]
        [--fixed-pattern-mm 1.0] [--name scan] [--work DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.calibration.protocol import Protocol, load_protocol, script_for  # noqa: E402
from torchface.models import open_rig  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.sensors.recording import RecordingSource  # noqa: E402
from torchface.synth.capture import CaptureSynthConfig, synthesize_capture  # noqa: E402
from train.calibrate.scan import aggregate_capture, sample_offsets, surface_distance  # noqa: E402

GATE_M = 0.004


def subset(p: Protocol, names: list[str], hold_s: float) -> Protocol:
    from dataclasses import replace

    exprs = tuple(replace(p.expression(n), hold_s=hold_s) for n in names)
    return replace(p, expressions=exprs, countdown_s=1.0)


def mean_pose(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(T[:, :3, :3]).mean().as_matrix()
    out[:3, 3] = T[:, :3, 3].mean(0)
    return out


def stats(d: np.ndarray) -> tuple[float, float]:
    return float(np.median(d) * 1e3), float(np.percentile(d, 95) * 1e3)


def run_one(
    name: str,
    performer: Rig,
    weights: np.ndarray,
    template: Rig,
    protocol: Protocol,
    work: Path,
    bias_mm: float,
) -> list:
    out = work / f"capture-{name}"
    cfg = CaptureSynthConfig(
        yaw_deg=25.0,
        pitch_deg=8.0,
        period_s=protocol.expressions[0].hold_s,
        fixed_pattern_mm=bias_mm,
        overwrite=True,
    )
    t0 = time.perf_counter()
    res = synthesize_capture(performer, script_for(protocol, performer.names, weights), out, cfg)
    t_synth = time.perf_counter() - t0
    t0 = time.perf_counter()
    scans, problems = aggregate_capture(f"rec:{out}", protocol, template)
    t_agg = time.perf_counter() - t0
    src = RecordingSource(out)
    generic = protocol.weights_for(template.names)
    rows = []
    for s in scans:
        e = protocol.names.index(s.label)
        tv_t = performer.evaluate(torch.from_numpy(weights[e]).to(performer.neutral.dtype))
        tv, tn = tv_t.double().numpy(), performer.normals(tv_t).double().numpy()
        est = np.asarray(s.cam_from_head)
        true = res.cam_from_head[np.asarray(s.frame_indices)]
        off = mean_pose(np.einsum("tij,tjk->tik", np.linalg.inv(true), est))  # user_from_template

        def to_user(P: np.ndarray, off: np.ndarray = off) -> np.ndarray:
            return P @ off[:3, :3].T + off[:3, 3]

        d, near = surface_distance(to_user(s.points), tv, tn)
        fused = d[near < GATE_M]
        # one frame through the same pipeline (normal-ray samples at its estimated pose)
        gw = torch.from_numpy(generic[e]).to(template.neutral.dtype)
        gv_t = template.evaluate(gw)
        gv, gn = gv_t.double().numpy(), template.normals(gv_t).double().numpy()
        singles, raws = [], []
        for k in s.keyframes:
            o, _ = sample_offsets(gv, gn, k.cam_from_head, k.depth, k.intrinsics)
            ok = np.isfinite(o)
            P = gv[ok] + o[ok, None] * gn[ok]
            d1, n1 = surface_distance(to_user(P), tv, tn)
            singles.append(stats(d1[n1 < GATE_M]))
            f = src[k.frame_index]
            K = f.intrinsics
            vv, uu = np.nonzero((f.depth > 0) & (f.depth < 1.2))
            z = f.depth[vv, uu].astype(np.float64)
            Pc = np.stack(((uu - K.cx) / K.fx * z, (vv - K.cy) / K.fy * z, z), axis=1)
            T = res.cam_from_head[k.frame_index]
            d2, n2 = surface_distance((Pc - T[:3, 3]) @ T[:3, :3], tv, tn)
            raws.append(stats(d2[n2 < GATE_M]))
        fm, fp = stats(fused)
        sm, sp = np.median(np.array(singles), axis=0)
        rm, rp = np.median(np.array(raws), axis=0)
        rows.append(
            {
                "performer": name,
                "segment": s.label,
                "frames": f"{s.frames_used}/{s.frames_total}",
                "icp_rms_mm": s.alignment_rms_m * 1e3,
                "points": len(s.points),
                "kept": round(float(fused.size / max(len(s.points), 1)), 3),
                "fused_med_mm": fm,
                "fused_p95_mm": fp,
                "single_med_mm": float(sm),
                "single_p95_mm": float(sp),
                "raw_med_mm": float(rm),
                "raw_p95_mm": float(rp),
            }
        )
    print(
        f"{name}: synth {t_synth:.1f} s, aggregation {t_agg:.1f} s ({res.frames} frames); "
        f"problems: {problems}"
    )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hold", type=float, default=1.5, help="seconds per expression (30 fps)")
    ap.add_argument("--expressions", default="neutral,jaw_open,smile,brows_up")
    ap.add_argument("--work", default=None, help="folder for the captures (default: a temp dir)")
    ap.add_argument("--fixed-pattern-mm", type=float, default=1.0, help="std of the static depth bias")
    ap.add_argument("--name", default="scan", help="results file bench/results/NAME.json")
    args = ap.parse_args()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench-scan-"))
    work.mkdir(parents=True, exist_ok=True)
    protocol = subset(load_protocol(), args.expressions.split(","), args.hold)
    template = open_rig("default")
    performers = [("default", template, protocol.weights_for(template.names))]
    try:
        from torchface.synth.user import performed_weights, synthetic_user

        made = synthetic_user(template, seed=0)
        user = made[0] if isinstance(made, tuple) else made
        performers.append(("user", user, performed_weights(protocol.weights_for(user.names), seed=0)))
    except ImportError as e:
        print(f"no synthetic user ({e}); the default rig only")
    rows = []
    for name, rig, w in performers:
        rows += run_one(
            name, rig, np.asarray(w, dtype=np.float64), template, protocol, work, args.fixed_pattern_mm
        )
    cols = ["performer", "segment", "frames", "icp_rms_mm", "points", "kept", "fused_med_mm", "fused_p95_mm",
            "single_med_mm", "single_p95_mm", "raw_med_mm", "raw_p95_mm"]  # fmt: skip
    extra = {"hold_s": args.hold, "expressions": protocol.names, "gate_mm": GATE_M * 1e3}
    report(args.name, cols, rows, {**extra, "fixed_pattern_mm": args.fixed_pattern_mm})


if __name__ == "__main__":
    main()
