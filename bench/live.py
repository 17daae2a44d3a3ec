"""The live loop at 30 Hz input: a fakenect replay through the real libfreenect fakenect library.

A synthetic take of the default rig (``torchface synth --format fakenect``: head motion, a
generated expression animation, Kinect v1 noise, 640x480 at 30 Hz) is replayed by Debian's
fakenect in the Kinect reader's child process, which paces it at the recording's rate like a
sensor, and tracked by ``track.live.run`` (one torch thread). Rows: the default tracker config
without an animation prior (``full``), the same while recording every frame (``full+record``,
fsync per frame), and rigid tracking only (``rigid``). Figures per row: frames the sensor
offered, frames tracked, frames dropped and their share (stale in the mailbox or lost before it),
frames the mailbox dropped after the first result (the first frame's detection and multi-start
fit take the longest), results per second, capture -> result latency median and p95 (capture = host clock when
libfreenect handed the frame over in the reader process) and its parts (capture -> mailbox: the
reader process and the pipe; waiting in the mailbox for the tracker; tracking); medians over
``--repeat`` interleaved rounds (the machine is shared: the JSON keeps every run and the load
average after each).

    .venv/bin/python bench/live.py [--frames 150] [--work DIR]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from bench._common import fakenect_take, report  # noqa: E402

VARIANTS: dict[str, tuple[list[str], bool]] = {
    "full": ([], False),
    "full+record": ([], True),
    "rigid": (["expression.fit=false"], False),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--repeat", type=int, default=3, help="rounds over the variants; figures are medians")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "torchface-bench-live"))
    args = ap.parse_args()
    work = Path(args.work)
    take = fakenect_take(work, args.frames)

    from torchface.tracking.config import load_config
    from track.live import LiveConfig, run

    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in VARIANTS}
    loads = []
    for _ in range(max(1, args.repeat)):  # interleaved: a change in machine load hits every variant
        for name, (settings, record) in VARIANTS.items():
            out = work / "out" / name
            rec = work / "rec" / name if record else None
            if rec is not None and rec.exists():
                shutil.rmtree(rec)
            cfg = LiveConfig(
                source=f"fakenect:{take}",
                rig="default",
                out=out,
                record=rec,
                track=load_config(None, settings),
            )
            runs[name].append(run(cfg).stats)
            loads.append(os.getloadavg()[0])
    rows: list[dict[str, Any]] = []
    for name, stats in runs.items():

        def med(f: Any, stats: list[dict[str, Any]] = stats) -> Any:
            vals = [f(s) for s in stats]
            return None if any(v is None for v in vals) else float(np.median(vals))

        rows.append(
            {
                "variant": name,
                "offered": med(lambda s: s["frames_in"] + s["sensor_dropped"]),
                "tracked": med(lambda s: s["tracked"]),
                "dropped": med(lambda s: s["dropped"] + s["sensor_dropped"]),
                "dropped_pct": med(lambda s: 100.0 * s["dropped_share"]),
                # of the mailbox's drops, those after the first result (the start excluded)
                "dropped_after_start": med(lambda s: s["dropped"] - s["dropped_before_first_result"]),
                "fps": med(lambda s: s["fps"]),
                "latency_median_ms": med(lambda s: s["latency_ms"]["median"]),
                "latency_p95_ms": med(lambda s: s["latency_ms"]["p95"]),
                # where the latency goes: the sensor's hand-over, waiting for the tracker, tracking
                "to_mailbox_p95_ms": med(lambda s: s["latency_parts_ms"]["capture_to_mailbox"]["p95"]),
                "in_mailbox_p95_ms": med(lambda s: s["latency_parts_ms"]["in_mailbox"]["p95"]),
                "tracking_median_ms": med(lambda s: s["latency_parts_ms"]["tracking"]["median"]),
                "recorded": med(lambda s: s["record_written"]),
                "unrecorded": med(lambda s: s["record_dropped"]),
                "runs": len(stats),
            }
        )
    cols = [
        "variant",
        "offered",
        "tracked",
        "dropped",
        "dropped_pct",
        "fps",
        "latency_median_ms",
        "latency_p95_ms",
    ]
    cols += ["to_mailbox_p95_ms", "in_mailbox_p95_ms", "tracking_median_ms", "recorded", "unrecorded", "runs"]
    extra = {"frames": args.frames, "input_hz": 30, "load_average_1min": loads, "runs": runs}
    report("live", cols, rows, extra)


if __name__ == "__main__":
    main()
