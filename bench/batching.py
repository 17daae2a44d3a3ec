"""Batched expression fits per time step vs separate per-frame fits (issue 6, the batched half).

Batch tracking of several recordings could solve their frames *together*, one batched problem
per time step in one process, instead of spreading the recordings over processes
(``track.many``, measured by ``bench/batch.py``). This measures what the batched problem costs
on this machine, on one torch thread, for B = 1, 2, 4 recordings and the default rig (and the
ICT rig when ``../shared/data/ict-facekit`` exists):

- B short Kinect-noisy sequences (``SynthConfig(frames=30, noise="kinect", seed=k)``, the
  ``alex_rom_3`` take from a different start per recording, head motion as ``bench/track.py``),
  cached under ``--work``; the prior as ``bench/track.py`` fits it (``prior_for``);
- per time step t and recording: the expression stage's inputs as the tracker builds them
  (with the texture term aiming at the previous frame's capture, the tracker's path for a rig
  without a texture; the default ``rig`` target fits its shading inside the same call) —
  ``FrameImages.prepare`` over the face box, the ground-truth ``cam_from_head``, the previous
  frame's true rig weights as x0, the texture captured at the previous frame (true pose and
  weights), the previous n true solutions as the prior's history;
- timed: (a) one ``fit_expression`` call over the B frames stacked along dim 0 vs (b) B calls of
  one frame each (the tracker's options and ``joint``); the batched weights and poses are
  checked against the per-frame ones (max abs difference), and the fits against the true weights
  (``mae_gt``, mean abs weight error: the inputs are the tracker's);
- the per-recording stages a batched tracker would still run one recording at a time
  (preprocess, rigid ICP, filter: ``Tracker`` timings over one sequence; ``FrameImages.prepare``
  and ``capture_texture``: timed here), to project frames/s of a one-process batched tracker
  against B recordings on worker processes (the model is written into the JSON).

Columns (medians over the time steps of the best of 3 runs each, ms unless fps):
``batched_ms`` the one call over B frames, ``singles_ms`` the B one-frame calls, ``speedup``
their ratio, ``ms_per_sample_b`` batched / B, ``icp_ms`` the tracker's rigid stage,
``prep_ms`` prepare + capture per recording, ``stack_ms`` building the batch; projected
frames/s: ``fps_batched_1proc`` one process batching the B recordings, ``fps_serial_1proc``
one process tracking them one after another, ``fps_processes`` min(B, cores) processes of
singles (ideal scaling), ``fps_batched_procs`` min(B, cores) processes each batching
B / min(B, cores); ``max_dw`` / ``max_dpose`` batched vs single results, ``mae_gt`` the fits'
mean abs weight error against the truth. ``--profile`` adds a pyinstrument profile of the
largest B (first rig), batched vs singles.

    .venv/bin/python bench/batching.py [--rigs default,ict] [--batches 1,2,4] [--work DIR] [--profile]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.errors import TorchfaceError  # noqa: E402
from torchface.geometry.transforms import Rigid  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.registration.expression import ExpressionResult, fit_expression  # noqa: E402
from torchface.registration.face_model import ExpressionModel, face_box  # noqa: E402
from torchface.registration.images import FrameImages  # noqa: E402
from torchface.registration.options import ExpressionOptions  # noqa: E402
from torchface.registration.shading import capture_texture  # noqa: E402
from torchface.sensors.frame import Frame  # noqa: E402

START_S = (15.0, 40.0, 65.0, 90.0)  # where in the take recording k starts (k mod 4)
CORES = os.cpu_count() or 1


@dataclass
class Recording:
    """One synthetic sequence read back: frames, true cam_from_head (T,) and rig weights (T, m)."""

    frames: list[Frame]
    pose: Rigid  # rotation (T, 3, 3), translation (T, 3), float32
    weights: Tensor  # (T, m) float32, the rig's shape order


@dataclass
class StepInputs:
    """``fit_expression``'s inputs for B frames (B = 1 for one recording's frame)."""

    images: FrameImages
    pose: Rigid
    x0: Tensor  # (B, m)
    texture: tuple[Tensor, Tensor]  # (B, N), (B, N)
    history: Tensor | None  # (B, n, m), None without a prior


def make_sequence(rig: Rig, name: str, work: Path, k: int, frames: int) -> Path:
    """Recording k of ``rig`` (synthesised once under ``work``)."""
    from bench.track import DRIVE
    from torchface.synth.sequence import SynthConfig, synthesize

    out = work / f"seq_{name}_{frames}_{k}"
    if not (out / "synth.json").is_file():
        cfg = SynthConfig(
            frames=frames, noise="kinect", seed=k, weights=DRIVE, start_s=START_S[k % len(START_S)],
            yaw_deg=25.0, pitch_deg=15.0, overwrite=True,
        )  # fmt: skip
        synthesize(rig, out, cfg)
    return out


def load_recording(seq: Path, rig: Rig) -> Recording:
    """Frames, ``groundtruth.txt`` poses and ``weights_gt_rig.csv`` weights of a sequence."""
    from torchface.io.table import read_weights_table
    from torchface.sensors.sources import open_source
    from torchface.sensors.tum import read_tum_trajectory

    src = open_source(seq)
    try:
        frames = list(src)
    finally:
        src.close()
    times, poses = read_tum_trajectory(seq / "groundtruth.txt")
    wt, w, names = read_weights_table(seq / "weights_gt_rig.csv")
    if len(times) != len(frames) or len(wt) != len(frames):
        raise TorchfaceError(
            f"{seq}: {len(frames)} frames but {len(times)} groundtruth.txt poses and "
            f"{len(wt)} weights_gt_rig.csv rows"
        )
    for f, t in zip(frames, times):
        if abs(f.timestamp - t) > 1e-3:
            raise TorchfaceError(f"{seq}: frame {f.index} at {f.timestamp:.4f} s but its pose at {t:.4f} s")
    missing = [n for n in rig.names if n not in names]
    if missing:
        raise TorchfaceError(f"{seq / 'weights_gt_rig.csv'}: no column for the rig's shapes {missing}")
    order = [names.index(n) for n in rig.names]
    P = torch.from_numpy(poses).float()
    return Recording(frames, Rigid(P[:, :3, :3], P[:, :3, 3]), torch.from_numpy(w[:, order]).float())


def prepare(model: ExpressionModel, rec: Recording, t: int, opt: ExpressionOptions) -> FrameImages:
    """``FrameImages`` of frame t over the face box at its pose with the previous weights."""
    f = rec.frames[t]
    K = f.intrinsics.K(torch.float32)
    pose = Rigid(rec.pose.rotation[t : t + 1], rec.pose.translation[t : t + 1])
    x0 = rec.weights[max(t - 1, 0)][None]
    depth = torch.nan_to_num(torch.from_numpy(np.asarray(f.depth, dtype=np.float32).copy()), nan=0.0)
    color = torch.from_numpy(np.array(f.color, copy=True))
    roi = face_box(model, pose, x0, K)
    return FrameImages.prepare(depth, color, K, roi=roi)


def step_inputs(
    model: ExpressionModel, rec: Recording, t: int, opt: ExpressionOptions, n: int | None,
    images: list[FrameImages],
) -> StepInputs:  # fmt: skip
    """Frame t's inputs (t >= 1, and t >= n with a prior): images[t'] are the prepared frames."""
    prev = Rigid(rec.pose.rotation[t - 1 : t], rec.pose.translation[t - 1 : t])
    texture = capture_texture(model, prev, rec.weights[t - 1 : t], images[t - 1], opt)
    history = None if n is None else rec.weights[t - n : t][None]
    return StepInputs(
        images=images[t],
        pose=Rigid(rec.pose.rotation[t : t + 1], rec.pose.translation[t : t + 1]),
        x0=rec.weights[t - 1 : t],
        texture=texture,
        history=history,
    )


def stack(items: list[StepInputs]) -> StepInputs:
    """B single-frame inputs as one batch (every field concatenated along dim 0)."""

    def cat(ts: list[Tensor]) -> Tensor:
        return torch.cat(ts, dim=0)

    ims = [s.images for s in items]
    hist = [s.history for s in items]
    return StepInputs(
        images=FrameImages.stack(ims),
        pose=Rigid(cat([s.pose.rotation for s in items]), cat([s.pose.translation for s in items])),
        x0=cat([s.x0 for s in items]),
        texture=(cat([s.texture[0] for s in items]), cat([s.texture[1] for s in items])),
        history=None if any(h is None for h in hist) else cat([h for h in hist if h is not None]),
    )


def fit(
    model: ExpressionModel, s: StepInputs, opt: ExpressionOptions, prior: Any, joint: bool
) -> ExpressionResult:
    """One ``fit_expression`` call over the batch ``s``, as the tracker calls it (not initial)."""
    return fit_expression(
        model, s.images, s.pose, s.x0, opt, texture=s.texture,
        prior=prior if s.history is not None else None, history=s.history, joint=joint,
    )  # fmt: skip


def max_difference(batched: ExpressionResult, singles: list[ExpressionResult]) -> tuple[float, float]:
    """Max abs difference of the weights and of the refined poses (rotation and translation)."""
    w = torch.cat([r.weights for r in singles])
    dw = float((batched.weights - w).abs().max())
    dp = 0.0
    if batched.cam_from_head is not None:
        R = torch.cat([r.cam_from_head.rotation for r in singles if r.cam_from_head is not None])
        T = torch.cat([r.cam_from_head.translation for r in singles if r.cam_from_head is not None])
        dp = max(
            float((batched.cam_from_head.rotation - R).abs().max()),
            float((batched.cam_from_head.translation - T).abs().max()),
        )
    return dw, dp


def measure_expression(
    model: ExpressionModel, recs: list[Recording], opt: ExpressionOptions, prior: Any, joint: bool,
    n: int | None, steps: range, warmup: int = 2, repeat: int = 3,
) -> dict[str, Any]:  # fmt: skip
    """Per time step: ms of the batched call and of the B single calls (best of ``repeat``), of
    preparing the inputs (per recording: ``FrameImages.prepare`` and ``capture_texture``), the
    batched-vs-single differences, and the single fits' mean abs weight error against the truth."""
    images = [[prepare(model, r, t, opt) for t in range(len(r.frames))] for r in recs]
    batched_ms: list[float] = []
    singles_ms: list[float] = []
    prep_ms: list[float] = []
    stack_ms: list[float] = []
    dws: list[float] = []
    dps: list[float] = []
    maes: list[float] = []  # the fits against the true weights: a check that the inputs are right
    for i, t in enumerate(steps):
        t0 = time.perf_counter()
        _ = [prepare(model, r, t, opt) for r in recs]
        items = [step_inputs(model, r, t, opt, n, im) for r, im in zip(recs, images)]
        t1 = time.perf_counter()
        batch = stack(items) if len(items) > 1 else items[0]  # one frame needs no concatenation
        t_stack = time.perf_counter() - t1
        # best of ``repeat`` rounds, the order alternating so that neither side always runs on a
        # warm cache: the machine is shared, and the best is the least disturbed
        tb, ts = math.inf, math.inf
        for k in range(repeat):
            for side in (0, 1) if (i + k) % 2 == 0 else (1, 0):
                t2 = time.perf_counter()
                if side == 0:
                    res_b = fit(model, batch, opt, prior, joint)
                    tb = min(tb, time.perf_counter() - t2)
                else:
                    res_s = [fit(model, s, opt, prior, joint) for s in items]
                    ts = min(ts, time.perf_counter() - t2)
        dw, dp = max_difference(res_b, res_s)
        dws.append(dw)
        dps.append(dp)
        truth = torch.stack([r.weights[t] for r in recs])
        maes.append(float((torch.cat([r.weights for r in res_s]) - truth).abs().mean()))
        if i >= warmup:
            batched_ms.append(tb * 1e3)
            singles_ms.append(ts * 1e3)
            prep_ms.append((t1 - t0) * 1e3 / len(recs))
            stack_ms.append(t_stack * 1e3)
    return {
        "batched_ms": statistics.median(batched_ms),
        "singles_ms": statistics.median(singles_ms),
        "prep_ms_per_rec": statistics.median(prep_ms),
        "stack_ms": statistics.median(stack_ms),
        "max_dw": max(dws),
        "max_dpose": max(dps),
        "mae_vs_truth": statistics.mean(maes),
        "steps": len(batched_ms),
    }


def tracker_stages(spec: str, rig: Rig, seq: Path, prior_path: Path) -> dict[str, float]:
    """Median per-stage ms of a ``Tracker`` over one sequence's tracking frames (one thread)."""
    from torchface.priors.prior_file import load_prior
    from torchface.sensors.sources import open_source
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import Tracker

    prior = load_prior(prior_path, rig_names=rig.names).window_prior(torch.float64)
    tracker = Tracker(rig, load_config(None), prior=prior)
    src = open_source(seq)
    try:
        results = [tracker.process(f) for f in src]
    finally:
        src.close()
    frames = [r for r in results if r.status == "tracking"]
    if not frames:
        raise TorchfaceError(f"{seq}: the tracker tracked no frame ({[r.reason for r in results][:3]})")
    out = {
        s: statistics.median(r.timings_ms.get(s, 0.0) for r in frames)
        for s in ("preprocess", "rigid", "filter", "expression", "total")
    }
    out["frames"] = float(len(frames))
    return out


def rig_rows(
    rig_name: str, work: Path, batches: list[int], frames: int, pool: int | None = None,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:  # fmt: skip
    from bench.track import prior_for, rig_spec
    from torchface.priors.prior_file import load_prior
    from torchface.tracking.config import load_config

    got = rig_spec(rig_name, work)
    if got is None:
        return [], {}
    spec, rig = got
    rig = rig.to(dtype=torch.float32)
    t0 = time.perf_counter()
    prior_path = prior_for(spec, rig_name, work)
    seqs = [make_sequence(rig, rig_name, work, k, frames) for k in range(max(batches))]
    ready = time.perf_counter() - t0
    print(f"{rig_name}: prior and {len(seqs)} sequences ready in {ready:.0f} s", flush=True)
    cfg = load_config(None)
    opt, joint = cfg.expression.solver, cfg.expression.joint
    model = ExpressionModel.from_rig(rig, opt)
    prior = load_prior(prior_path, rig_names=rig.names).window_prior(torch.float64)
    n = prior.n if opt.use_prior else None
    recs = [load_recording(s, rig) for s in seqs]
    steps = range(max(1, n or 0), frames)
    stages = tracker_stages(spec, rig, seqs[0], prior_path)
    # what a tracker runs per recording whichever way the fits go: all but the expression stage
    per_rec_ms = stages["preprocess"] + stages["rigid"] + stages["filter"]
    print(
        f"  tracker, one recording: rigid {stages['rigid']:.2f} ms, "
        f"expression {stages['expression']:.2f} ms, total {stages['total']:.2f} ms per frame",
        flush=True,
    )
    rows = []
    for B in batches:
        m = measure_expression(model, recs[:B], opt, prior, joint, n, steps)
        one = m["singles_ms"] / B  # one recording's fit, one frame
        frame_single = per_rec_ms + m["prep_ms_per_rec"] + one
        step_batched = B * (per_rec_ms + m["prep_ms_per_rec"]) + m["stack_ms"] + m["batched_ms"]
        procs = min(B, pool or CORES)
        row = {
            "rig": rig_name,
            "B": B,
            "batched_ms": m["batched_ms"],
            "singles_ms": m["singles_ms"],
            "speedup": m["singles_ms"] / m["batched_ms"],
            "ms_per_sample_b": m["batched_ms"] / B,
            "icp_ms": stages["rigid"],
            "prep_ms": m["prep_ms_per_rec"],
            "stack_ms": m["stack_ms"],
            "fps_batched_1proc": 1e3 * B / step_batched,
            "fps_serial_1proc": 1e3 / frame_single,
            "fps_processes": 1e3 * procs / frame_single,
            "max_dw": f"{m['max_dw']:.1e}",
            "max_dpose": f"{m['max_dpose']:.1e}",
            "mae_gt": f"{m['mae_vs_truth']:.4f}",
            "steps": m["steps"],
        }
        rows.append(row)
        print(
            f"  B={B}: batched {m['batched_ms']:.1f} ms vs {B} singles {m['singles_ms']:.1f} ms "
            f"per time step (x{row['speedup']:.2f}); max |dw| {m['max_dw']:.2e}, "
            f"max |dpose| {m['max_dpose']:.2e}",
            flush=True,
        )
    # both: min(B, cores) processes, each tracking a batch of B / processes recordings
    by_b = {r["B"]: r for r in rows}
    for r in rows:
        procs = min(r["B"], pool or CORES)
        sub = by_b.get(r["B"] // procs) if r["B"] % procs == 0 else None
        r["fps_batched_procs"] = None if sub is None else procs * sub["fps_batched_1proc"]
    extra = {"tracker_stage_ms": stages, "prior_n": n, "joint": joint, "steps": [steps.start, steps.stop]}
    return rows, extra


def profile_batched(rig_name: str, work: Path, B: int, frames: int) -> str:
    """pyinstrument text of the batched call vs B single calls over the time steps."""
    try:
        from pyinstrument import Profiler
    except ImportError:
        return "pyinstrument is not installed"
    from bench.track import prior_for, rig_spec
    from torchface.priors.prior_file import load_prior
    from torchface.tracking.config import load_config

    got = rig_spec(rig_name, work)
    assert got is not None
    spec, rig = got
    rig = rig.to(dtype=torch.float32)
    cfg = load_config(None)
    opt, joint = cfg.expression.solver, cfg.expression.joint
    model = ExpressionModel.from_rig(rig, opt)
    prior = load_prior(prior_for(spec, rig_name, work), rig_names=rig.names).window_prior(torch.float64)
    n = prior.n if opt.use_prior else None
    recs = [load_recording(make_sequence(rig, rig_name, work, k, frames), rig) for k in range(B)]
    images = [[prepare(model, r, t, opt) for t in range(len(r.frames))] for r in recs]
    steps = range(max(1, n or 0), frames)
    inputs = [[step_inputs(model, r, t, opt, n, im) for r, im in zip(recs, images)] for t in steps]
    text = []
    for label, calls in (
        ("batched", lambda: [fit(model, stack(it), opt, prior, joint) for it in inputs]),
        ("singles", lambda: [[fit(model, s, opt, prior, joint) for s in it] for it in inputs]),
    ):
        calls()
        p = Profiler(interval=0.0005)
        p.start()
        calls()
        p.stop()
        text.append(f"===== {label} (B = {B}, {len(inputs)} time steps)\n" + p.output_text(show_all=False))
    return "\n".join(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", default="default,ict")
    ap.add_argument("--batches", default="1,2,4")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--work", default="/tmp/torchface-bench-batching", help="cache of sequences and priors")
    ap.add_argument(
        "--profile", action="store_true",
        help="also profile (pyinstrument) the largest B's batched vs single fits on the first rig; "
        "printed and written to WORK/profile.txt",
    )  # fmt: skip
    args = ap.parse_args()
    torch.set_num_threads(1)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    batches = [int(b) for b in args.batches.split(",")]
    rows: list[dict[str, Any]] = []
    extra: dict[str, Any] = {
        "frames": args.frames,
        "cores": CORES,
        "threads": 1,
        "model": {
            "batched_step_ms": "B * (preprocess + rigid + filter + prep) + stack + expression_batched(B)",
            "stack": "concatenating the B recordings' inputs (full-frame images) into one batch",
            "fps_batched_1proc": "1000 * B / batched_step_ms (one process, one thread)",
            "fps_serial_1proc": "1000 / single_frame_ms, single_frame_ms = preprocess + rigid + filter "
            "+ prep + expression_single (B recordings one after another in one process)",
            "fps_processes": "1000 * min(B, cores) / single_frame_ms: perfect scaling over the "
            "cores, which bench/batch.py shows is optimistic on this shared machine",
            "fps_batched_procs": "min(B, cores) processes, each a one-process batched tracker of "
            "B / min(B, cores) recordings: min(B, cores) * fps_batched_1proc(B / min(B, cores))",
            "prep": "per recording: FrameImages.prepare + capture_texture (measured here)",
            "preprocess, rigid, filter": "medians of a Tracker over recording 0's tracking frames",
        },
        "rigs": {},
    }
    for rig_name in args.rigs.split(","):
        r, e = rig_rows(rig_name, work, batches, args.frames)
        rows.extend(r)
        if e:
            extra["rigs"][rig_name] = e
    cols = [
        "rig", "B", "batched_ms", "singles_ms", "speedup", "ms_per_sample_b", "icp_ms", "prep_ms",
        "stack_ms", "fps_batched_1proc", "fps_serial_1proc", "fps_processes", "fps_batched_procs", "max_dw",
        "max_dpose", "mae_gt", "steps",
    ]  # fmt: skip
    report("batching", cols, rows, extra)
    if args.profile:
        text = profile_batched(args.rigs.split(",")[0], work, max(batches), args.frames)
        print(text)
        (work / "profile.txt").write_text(text)
        print(f"wrote {work / 'profile.txt'}")


if __name__ == "__main__":
    main()
