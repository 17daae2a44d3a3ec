"""Start-up: how long the commands take before they do anything.

Rows:
- ``<tool> --help``: wall time of the command as a subprocess (``python -m <module> --help``),
  median and best of ``--repeat`` runs; the issue's target for ``torchface-track`` is 0.5 s;
- ``import torch``: the same for ``python -c "import torch"``, the floor under any command that
  tracks;
- ``batch: first frame``: a batch run (``torchface-track batch``, the default rig and a prior
  fitted on a generated corpus, ``--max-frames 5``) of a generated Kinect-noisy take, as a
  subprocess: seconds from its spawn to its first tracked frame (the first line of its
  diagnostics stream on disk, watched from here; the process's own figure, ``first_result_s``
  of its diagnostics.json, is in the JSON) and the whole run's wall time; target 1.5 s.

``cpu_median_s``: the CPU time (user + system, every thread) the process used for it (for the
batch row, by its first frame, as the process counts it): on a loaded machine the wall time
mostly measures the load, the CPU time stays near what a quiet machine's wall time would be
(a little above it where threads overlap). The machine's 1-minute load average is written
beside each row.

    .venv/bin/python bench/startup.py [--repeat 5] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._common import report  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TOOLS = (
    ("torchface-track", "track.cli"),
    ("torchface", "torchface.cli"),
    ("torchface-train", "train.cli"),
    ("torchface-demo", "train.demo"),
)


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _wall(cmd: list[str], cpu: list[float] | None = None) -> float:
    """Wall time of ``cmd``; its CPU time (user + system, all threads) appended to ``cpu``."""
    c, t = _children_cpu(), time.perf_counter()
    quiet = subprocess.DEVNULL
    subprocess.run(cmd, cwd=REPO, env=_env(), check=True, stdout=quiet, stderr=quiet)
    wall = time.perf_counter() - t
    if cpu is not None:
        cpu.append(_children_cpu() - c)
    return wall


def _first_frame(cmd: list[str], out: Path) -> tuple[float, float, dict[str, Any]]:
    """(seconds from spawning ``cmd`` to its first frame's diagnostics line on disk, the run's
    wall time, its diagnostics.json). Watched from outside, so any version of the command can
    be measured; the stream line is written right after the frame is tracked."""
    stream = out / "diagnostics.partial.jsonl"
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    first = None
    while proc.poll() is None:
        try:
            if first is None and stream.stat().st_size > 0:
                first = time.perf_counter() - t0
        except FileNotFoundError:
            pass
        time.sleep(0.002)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        said = proc.stderr.read().decode()[-2000:] if proc.stderr else ""
        raise SystemExit(f"{' '.join(cmd)} failed: {said}")
    diag = json.loads((out / "diagnostics.json").read_text())
    if first is None:  # finished between two looks: the process's own figure
        first = float(diag.get("first_result_s") or wall)
    return first, wall, diag


def _row(
    what: str,
    values: list[float],
    target: float | None,
    cpu: list[float],
    extra: dict[str, Any] | None = None,
) -> dict:
    med = float(np.median(values))
    return {
        "what": what,
        "median_s": med,
        "best_s": float(min(values)),
        "cpu_median_s": float(np.median(cpu)) if cpu else None,
        "target_s": target,
        "meets_target": None if target is None else med <= target,
        "runs": len(values),
        "load_1min": round(os.getloadavg()[0], 2),
        **(extra or {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=5, help="runs per row (medians)")
    ap.add_argument("--batch-repeat", type=int, default=3, help="batch runs")
    ap.add_argument("--work", default="/tmp/torchface-bench-startup")
    args = ap.parse_args()
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    rows = []
    for tool, module in TOOLS:
        cpu: list[float] = []
        try:
            times = [_wall([py, "-m", module, "--help"], cpu) for _ in range(args.repeat)]
        except subprocess.CalledProcessError:
            continue  # a tool this tree does not have yet
        rows.append(_row(f"{tool} --help", times, 0.5 if tool == "torchface-track" else None, cpu))
        print(f"  {rows[-1]['what']}: {rows[-1]['median_s']:.2f} s", flush=True)
    cpu = []
    rows.append(
        _row("import torch", [_wall([py, "-c", "import torch"], cpu) for _ in range(args.repeat)], None, cpu)
    )

    from bench.batch import archive

    (take,), prior = archive(work, 1, 10)
    first, walls, own, own_cpu = [], [], [], []
    for k in range(max(1, args.batch_repeat)):
        out = work / "out"
        shutil.rmtree(out, ignore_errors=True)
        cmd = [py, "-m", "track.cli", "batch", "--source", take, "--rig", "default", "--prior", prior]
        t_first, wall, diag = _first_frame([*cmd, "--out", str(out), "--max-frames", "5"], out)
        first.append(t_first)
        walls.append(wall)
        own.append(diag.get("first_result_s"))
        own_cpu.append(diag.get("first_result_cpu_s"))
        print(f"  batch run {k + 1}: first frame {t_first:.2f} s (the process says {own[-1]}), "
              f"whole run {wall:.2f} s", flush=True)  # fmt: skip
    cpu_first = [c for c in own_cpu if c is not None]
    rows.append(_row("batch: first frame", first, 1.5, cpu_first, {"wall_median_s": float(np.median(walls))}))
    cols = ["what", "median_s", "best_s", "cpu_median_s", "target_s", "meets_target", "runs", "load_1min"]
    extra = {"batch_walls_s": walls, "batch_first_s": first, "batch_first_result_s_own": own, "take": take}
    report("startup", cols, rows, extra)


if __name__ == "__main__":
    main()
