"""The Kinect reader's hand-over alone: capture -> frame in the tracking process, no tracker.

A fakenect replay (the generated take of ``bench/live.py``) is read through
``KinectProcessSource`` (libfreenect's fakenect in a child process, frames over a pipe), and
each frame's age is taken when the iterator yields it (host clock at libfreenect's delivery ->
now). Rows: the process otherwise idle (``quiet``), and with a pure-Python thread holding the
GIL (``gil busy``: what the tracking thread's Python code does to the reader thread). Figures:
frames delivered of those offered, hand-over latency median, p95 and max.

    .venv/bin/python bench/handover.py [--frames 90] [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._common import fakenect_take, report  # noqa: E402


def _one(take: Path, busy: bool) -> dict[str, Any]:
    from torchface.sensors.kinect import fakenect_replay_source

    stop = threading.Event()

    def hold_the_gil() -> None:
        x = 0
        while not stop.is_set():
            for i in range(1000):
                x += i * i

    if busy:
        threading.Thread(target=hold_the_gil, daemon=True).start()
    ages = []
    try:
        with fakenect_replay_source(take) as src:
            for f in src:
                ages.append((time.monotonic() - float(f.extra["host_monotonic"])) * 1e3)
            info = src.info()
    finally:
        stop.set()
    a = np.asarray(ages)
    lost = int(info.get("counter_gaps") or 0) + int(info.get("dropped_in_reader") or 0)
    return {"delivered": len(a), "offered": len(a) + lost, "median_ms": float(np.median(a)),
            "p95_ms": float(np.percentile(a, 95)), "max_ms": float(a.max()),
            "load_1min": os.getloadavg()[0]}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--repeat", type=int, default=2, help="interleaved rounds; figures are medians")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "torchface-bench-live"))
    args = ap.parse_args()
    take = fakenect_take(Path(args.work), args.frames)
    runs: dict[str, list[dict[str, Any]]] = {"quiet": [], "gil busy": []}
    for _ in range(max(1, args.repeat)):
        for name in runs:
            runs[name].append(_one(take, busy=name == "gil busy"))
    cols = ["delivered", "offered", "median_ms", "p95_ms", "max_ms", "load_1min"]
    rows = [
        {"process": name, **{c: float(np.median([r[c] for r in rs])) for c in cols}}
        for name, rs in runs.items()
    ]
    report("handover", ["process", *cols], rows, {"frames": args.frames, "runs": runs})


if __name__ == "__main__":
    main()
