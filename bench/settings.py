"""Validation sweep of the expression fit's cost settings (issue 16): vertex subsample
``expression.solver.max_vertices``, rounds ``outer_iterations`` x ``inner_iterations`` and
``rigid.max_points``, ranked on data bench/track.py does NOT use.

- validation data, the reverse of bench/track.py's split: the face driven by ``alex_rom_4``
  (segments at 20 and 95 s, where sigma_im was chosen, configs/track.yaml), each at head
  distances 0.65 and 0.9 m (the benchmark: 0.75 m), the animation prior fitted on ``alex_rom_3``
  + ``jmtechart_myslate_3``; synth seed 11 (the benchmark: 3); Kinect noise; both rigs (``default``, the
  ICT face) tracked with the rig that rendered them; every term on (the default config);
- per setting and rig: face vertex error (mm) median / p95 pooled over the sequences, eye and
  mouth p95, ARKit MAE, and each sequence's vertex median and MAE (the spread), with the change
  against the first setting of the grid (the defaults) on the worst sequence;
- speed: THREAD CPU time of ``Tracker.process`` (``time.thread_time``, one torch thread), median
  and p95 over the frames tracked from the previous pose (status ``tracking``; the first frames'
  detection and multi-start are left out): on a machine shared with other work, wall time
  measures the neighbours. The settings run in lockstep (each frame through every setting's
  tracker in turn), so ``cpu_rel``, the median per-frame ratio to the defaults' CPU on the same
  frame, compares them under the same load (thread CPU still varies some 10-15 % between runs on a
  loaded machine: compare ``cpu_rel`` within a run, not ``cpu_med`` across runs). ``gn_iters``:
  the fit's Gauss-Newton iterations per frame (the rounds stop early on convergence).
  ``proc_thr`` is the process CPU over the thread CPU of the same calls: about 1 when no other
  thread (a library pool) does the frame's work out of sight;
- ``--null KEY=VALUE``: a row of the defaults with a harmless change (sigma_geo_m 1 % off): how far
  it lands from the defaults is the accuracy's noise floor on these sequences (the tracker is
  sensitive to any perturbation over 60 frames).

The criterion, fixed before the sweep: a setting is ``ok`` when on every sequence its vertex
median is within +3 % of the defaults' and its ARKit MAE within +0.002, and its pooled vertex
p95 within +5 %; the recommendation is the ``ok`` setting with the lowest ``cpu_rel`` on each rig.

Sequences, priors and results are cached under ``--work`` (finished rows too, per commit of the
checkout, so that a refinement re-runs only new settings; ``--fresh`` ignores them).

    .venv/bin/python bench/settings.py [--rigs default,ict] [--frames 60]
        [--max-vertices 4000,3000,2000,1500] [--outer 2,1] [--inner 4] [--rigid-points 1500]
        [--only MV:OUTER:INNER:RP,...] [--null KEY=VALUE] [--seqs 20@0.65,20@0.9,95@0.65,95@0.9]
        [--work /tmp/torchface-bench-settings] [--fresh]
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from bench.track import TAKES, prior_for, rig_spec, sequence  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.tracking.config import load_config  # noqa: E402

VALIDATION_DRIVE = TAKES / "alex_rom_4.csv"
VALIDATION_PRIOR_TAKES = (TAKES / "alex_rom_3.csv", TAKES / "jmtechart_myslate_3.csv")
SEED = 11
# the criterion (module docstring)
MAX_VERT_MED_REL = 0.03
MAX_MAE_ABS = 0.002
MAX_VERT_P95_REL = 0.05

KNOBS = {  # short name -> config key
    "mv": "expression.solver.max_vertices",
    "outer": "expression.solver.outer_iterations",
    "inner": "expression.solver.inner_iterations",
    "rp": "rigid.max_points",
}


def overrides_of(setting: dict[str, Any]) -> list[str]:
    return [f"{KNOBS[k]}={v}" for k, v in setting.items() if k in KNOBS] + list(setting.get("null", ()))


def tag_of(setting: dict[str, Any]) -> str:
    tag = "_".join(f"{k}{v}" for k, v in setting.items() if k in KNOBS)
    return tag + "".join("_null_" + o.replace("=", "-") for o in setting.get("null", ()))


def fit_vertices(rig: Rig, max_vertices: int) -> int:
    """Vertices the expression fit uses: the subsample is every k-th vertex with an integer k, so
    max_vertices only takes effect where ceil(n / max_vertices) changes."""
    from torchface.registration.face_model import ExpressionModel
    from torchface.registration.options import ExpressionOptions

    return int(ExpressionModel.from_rig(rig, ExpressionOptions(max_vertices=max_vertices)).index.numel())


def track_lockstep(
    seq: Path, rig: Rig, prior: Path | None, settings: list[dict[str, Any]], outs: list[Path]
) -> list[list[dict[str, Any]]]:
    """Track ``seq`` once per setting, into ``outs`` (the artifacts of track/batch.py, for
    track.evaluate), the settings' trackers taking each frame in turn (the order rotating by
    frame): a change of the machine's load hits them alike, so their CPU times pair frame by
    frame. Per setting and frame: the status, the fit's Gauss-Newton iterations, and the thread
    CPU, process CPU and wall time of ``Tracker.process`` (ms)."""
    from contextlib import ExitStack

    from torchface.priors.prior_file import load_prior
    from torchface.sensors.sources import open_source
    from torchface.tracking.tracker import Tracker
    from track.outputs import ResultWriter

    cfgs = [load_config(None, overrides_of(st)) for st in settings]
    prior_s = None if prior is None else str(prior)
    trackers = [
        Tracker(rig, c, prior=None if prior is None else load_prior(prior).window_prior(torch.float64))
        for c in cfgs
    ]
    frames: list[list[dict[str, Any]]] = [[] for _ in settings]
    # no prefetch thread: reading is outside the timed call either way, and a plain loop keeps
    # the process CPU of the call comparable with its thread CPU
    src = open_source(str(seq))
    with ExitStack() as stack:
        writers = [
            stack.enter_context(ResultWriter(out, list(t.rig.names), str(seq), "bench", prior_s, c))
            for out, t, c in zip(outs, trackers, cfgs)
        ]
        for k, frame in enumerate(src):
            for j in (np.arange(len(settings)) + k) % len(settings):
                c0, p0, t0 = time.thread_time(), time.process_time(), time.perf_counter()
                r = trackers[j].process(frame)
                c1, p1, t1 = time.thread_time(), time.process_time(), time.perf_counter()
                writers[j].write(r)
                frames[j].append({"status": r.status, "iters": r.expression.get("iterations"),
                                  "cpu_ms": (c1 - c0) * 1e3, "proc_ms": (p1 - p0) * 1e3,
                                  "wall_ms": (t1 - t0) * 1e3})  # fmt: skip
        for w in writers:
            w.finish(fps=float(getattr(src, "fps", 0.0)) or 30.0, wall_s=0.0)
    close = getattr(src, "close", None)
    if close is not None:
        close()
    return frames


def setting_rows(
    rig_name: str, rig: Rig, seqs: list[Path], prior: Path | None, settings: list[dict[str, Any]], work: Path
) -> list[dict[str, Any]]:
    """A row per setting: accuracy pooled and per sequence, thread CPU per tracked frame, and
    ``cpu_rel``: the median over frames of its CPU over the first setting's on the same frame
    (tracked in lockstep: ``track_lockstep``)."""
    from track.evaluate import evaluate_many

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    pairs: list[list[tuple[Path, Path]]] = [[] for _ in settings]
    timed: list[list[dict[str, Any]]] = [[] for _ in settings]
    try:
        for k, seq in enumerate(seqs):
            outs = [work / "out" / f"{rig_name}_{tag_of(st)}_{k}" for st in settings]
            for j, got in enumerate(track_lockstep(seq, rig, prior, settings, outs)):
                timed[j].extend(got)
                pairs[j].append((outs[j], seq))
    finally:
        torch.set_num_threads(threads)
    rows = []
    for setting, pair, frames in zip(settings, pairs, timed):
        ev = evaluate_many(pair, rig)
        per_seq = [evaluate_many([p], rig) for p in pair]
        tracking = [f for f in frames if f["status"] == "tracking"]
        if not tracking:
            raise RuntimeError(f"{rig_name} {tag_of(setting)}: no frame tracked from the previous pose")
        both = [(f["cpu_ms"], b["cpu_ms"]) for f, b in zip(frames, timed[0])
                if f["status"] == b["status"] == "tracking" and b["cpu_ms"] > 0]  # fmt: skip
        cpu = np.array([f["cpu_ms"] for f in tracking])
        proc = np.array([f["proc_ms"] for f in tracking])
        wall = np.array([f["wall_ms"] for f in tracking])
        iters = [f["iters"] for f in tracking if f["iters"] is not None]
        regions = ev["region_vertex_mm"]
        rows.append({
            "rig": rig_name,
            **{k: setting[k] for k in KNOBS},
            "null": " ".join(setting.get("null", ())),
            "fit_verts": fit_vertices(rig, setting["mv"]),
            "vert_med": ev["vertex_mm"]["median"],
            "vert_p95": ev["vertex_mm"]["p95"],
            "eyes_p95": regions.get("eyes", {}).get("p95"),
            "mouth_p95": regions.get("mouth", {}).get("p95"),
            "mae": ev["arkit_mae"],
            "seq_vert_med": [e["vertex_mm"]["median"] for e in per_seq],
            "seq_mae": [e["arkit_mae"] for e in per_seq],
            "seq_vert_p95": [e["vertex_mm"]["p95"] for e in per_seq],
            "cpu_med": float(np.median(cpu)),
            "cpu_p95": float(np.quantile(cpu, 0.95)),
            "cpu_rel": float(np.median([a / b for a, b in both])) if both else None,
            "gn_iters": float(np.mean(iters)) if iters else None,
            "proc_thr": float(proc.sum() / cpu.sum()) if cpu.sum() > 0 else None,
            "wall_med": float(np.median(wall)),
            "tracked": len(tracking),
            "lost": ev["lost"],
        })  # fmt: skip
    return rows


def setting_row(
    rig_name: str, rig: Rig, seqs: list[Path], prior: Path | None, setting: dict[str, Any], work: Path
) -> dict[str, Any]:
    """``setting_rows`` of one setting."""
    return setting_rows(rig_name, rig, seqs, prior, [setting], work)[0]


def judge(rows: list[dict[str, Any]]) -> None:
    """Add the change against the rig's first row (the defaults) on the worst sequence and the
    criterion's verdict (module docstring) to each row."""
    base: dict[str, dict[str, Any]] = {}
    for r in rows:
        b = base.setdefault(r["rig"], r)
        dv = max(v / v0 - 1.0 for v, v0 in zip(r["seq_vert_med"], b["seq_vert_med"]))
        dm = max(m - m0 for m, m0 in zip(r["seq_mae"], b["seq_mae"]))
        dp = r["vert_p95"] / b["vert_p95"] - 1.0
        r["worst_dvert_%"] = 100.0 * dv
        r["worst_dmae"] = dm
        r["dp95_%"] = 100.0 * dp
        r["ok"] = "yes" if dv <= MAX_VERT_MED_REL and dm <= MAX_MAE_ABS and dp <= MAX_VERT_P95_REL else "no"
        r["spread_vert"] = f"{min(r['seq_vert_med']):.3f}-{max(r['seq_vert_med']):.3f}"
        r["spread_mae"] = f"{min(r['seq_mae']):.3f}-{max(r['seq_mae']):.3f}"


def _ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


def _code_version() -> str:
    """The tracker's code as git trees (torchface/, track/; -dirty with uncommitted changes there):
    cached rows of other code are not reused, a commit to bench/ alone keeps them."""
    root = Path(__file__).resolve().parents[1]
    try:
        trees = subprocess.run(
            ["git", "rev-parse", "HEAD:torchface", "HEAD:track"], cwd=root, capture_output=True, text=True
        ).stdout.split()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "torchface", "track"], cwd=root, capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        return "unknown"
    return "-".join(t[:10] for t in trees) + ("-dirty" if dirty else "")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rigs", default="default,ict")
    ap.add_argument("--frames", type=int, default=60, help="frames per sequence")
    ap.add_argument("--max-vertices", default="4000,3000,2000,1500")
    ap.add_argument("--outer", default="2,1")
    ap.add_argument("--inner", default="4")
    ap.add_argument("--rigid-points", default="1500")
    ap.add_argument(
        "--seqs",
        default="20@0.65,20@0.9,95@0.65,95@0.9",
        help="START_S@DISTANCE_M of each validation sequence",
    )
    ap.add_argument(
        "--work", default="/tmp/torchface-bench-settings", help="cache of sequences, priors, rows"
    )
    ap.add_argument(
        "--null", action="append", default=[], metavar="KEY=VALUE",
        help="also a row of the defaults with this harmless change (say sigma_geo_m 1 %% off): its distance "
        "from the defaults is the accuracy's noise floor on these sequences; repeatable",
    )  # fmt: skip
    ap.add_argument("--only", default=None, metavar="MV:OUTER:INNER:RP,...",
                    help="these settings instead of the product of the four lists")  # fmt: skip
    ap.add_argument("--fresh", action="store_true", help="re-run settings whose rows are cached")
    ap.add_argument("--name", default="settings", help="results file bench/results/NAME.json")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    seq_specs = [(float(a), float(b)) for a, b in (s.split("@") for s in args.seqs.split(","))]
    d = load_config(None)
    default = {"mv": d.expression.solver.max_vertices, "outer": d.expression.solver.outer_iterations,
               "inner": d.expression.solver.inner_iterations, "rp": d.rigid.max_points}  # fmt: skip
    grid: list[dict[str, Any]] = [
        dict(zip(KNOBS, v))
        for v in itertools.product(
            _ints(args.max_vertices), _ints(args.outer), _ints(args.inner), _ints(args.rigid_points)
        )
    ]
    if args.only:
        grid = [dict(zip(KNOBS, _ints(v.replace(":", ",")))) for v in args.only.split(",")]
    grid = [default] + [g for g in grid if g != default]  # the defaults first: the baseline
    grid += [{**default, "null": [o]} for o in args.null]
    commit = _code_version()
    cache = work / "rows" / commit
    cache.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    for rig_name in args.rigs.split(","):
        got = rig_spec(rig_name, work)
        if got is None:
            continue
        spec, rig = got
        t0 = time.perf_counter()
        prior = prior_for(spec, rig_name, work, takes=VALIDATION_PRIOR_TAKES)
        seqs = [
            sequence(
                rig,
                rig_name,
                work,
                args.frames,
                "kinect",
                seed=SEED,
                start_s=s,
                drive=VALIDATION_DRIVE,
                distance_m=dist,
            )  # fmt: skip
            for s, dist in seq_specs
        ]
        print(f"{rig_name}: prior and sequences ready in {time.perf_counter() - t0:.0f} s", flush=True)
        keys = [cache / f"{rig_name}_{tag_of(st)}_{args.frames}_{args.seqs}.json" for st in grid]
        todo = [st for st, key in zip(grid, keys) if args.fresh or not key.is_file()]
        if todo:
            # the defaults run again beside every group: cpu_rel pairs against them (lockstep)
            group = [grid[0]] + [st for st in todo if st is not grid[0]]
            t0 = time.perf_counter()
            for st, row in zip(group, setting_rows(rig_name, rig, seqs, prior, group, work)):
                (cache / f"{rig_name}_{tag_of(st)}_{args.frames}_{args.seqs}.json").write_text(
                    json.dumps(row)
                )
            print(f"  {len(group)} settings in lockstep: {time.perf_counter() - t0:.0f} s", flush=True)
        for setting, key in zip(grid, keys):
            row = json.loads(key.read_text())
            row.setdefault("fit_verts", fit_vertices(rig, row["mv"]))  # rows cached before these columns
            row.setdefault("null", "")
            print(
                f"  {tag_of(setting)}: vertex {row['vert_med']:.3f} / {row['vert_p95']:.2f} mm, "
                f"MAE {row['mae']:.4f}, CPU {row['cpu_med']:.1f} / {row['cpu_p95']:.1f} ms",
                flush=True,
            )
            rows.append(row)
    judge(rows)
    columns = [
        "rig", *KNOBS, "fit_verts", "null", "vert_med", "vert_p95", "eyes_p95", "mouth_p95", "mae",
        "spread_vert", "spread_mae",
        "worst_dvert_%", "worst_dmae", "dp95_%", "ok", "cpu_med", "cpu_p95", "cpu_rel", "gn_iters",
        "proc_thr", "tracked", "lost",
    ]  # fmt: skip

    first = {r["rig"]: r for r in reversed(rows)}  # each rig's defaults

    def cost(r: dict[str, Any]) -> float:  # CPU over the defaults' (rows cached before lockstep: medians)
        if r.get("cpu_rel") is not None:
            return float(r["cpu_rel"])
        return float(r["cpu_med"] / first[r["rig"]]["cpu_med"])

    best: dict[str, dict[str, Any]] = {}
    for r in rows:
        if r["ok"] == "yes" and not r["null"] and (r["rig"] not in best or cost(r) < cost(best[r["rig"]])):
            best[r["rig"]] = r
    extra = {
        "frames": args.frames,
        "drive": VALIDATION_DRIVE.name,
        "prior_takes": [p.name for p in VALIDATION_PRIOR_TAKES],
        "sequences": [{"start_s": s, "distance_m": dist, "seed": SEED} for s, dist in seq_specs],
        "criterion": {
            "vert_med_rel": MAX_VERT_MED_REL,
            "mae_abs": MAX_MAE_ABS,
            "vert_p95_rel": MAX_VERT_P95_REL,
        },
        "code": commit,
        "recommended": {k: tag_of({n: v[n] for n in KNOBS}) for k, v in best.items()},
    }
    # the table with 4 significant digits (vertex medians are a few hundredths of a mm: report's
    # two decimals would hide the differences); the JSON's "results" keep the full rows
    shown = [{c: f"{r[c]:.4g}" if isinstance(r[c], float) else r[c] for c in columns} for r in rows]
    report(args.name, columns, shown, {**extra, "results": rows})
    for rig_name, r in best.items():
        print(f"cheapest ok on {rig_name}: {tag_of({n: r[n] for n in KNOBS})} (CPU x{cost(r):.3f})")


if __name__ == "__main__":
    main()
