"""Soak of the live loop: an hour (``--minutes``) of a looping fakenect replay at 30 Hz.

The live path is the real one: Debian's fakenect library replays the take in the Kinect
reader's child process at the recording's rate, ``track.live.run`` tracks it with one torch
thread and writes a result folder (``--out`` as a user would). fakenect plays a recording once,
so the loop is made on disk: an INDEX.txt that lists the take's frames again and again with
increasing timestamps, each entry a hard link to the original image (no extra space).

Every ``--sample`` seconds a thread reads the resident memory of this process and of its
children (the reader). Rows: one per ``--bucket`` minutes of the run: frames tracked, results
per second, share dropped, tracker time per frame (median, p95), capture -> result latency
(median, p95), resident memory at the bucket's end. The summary gives the memory growth after
the warm-up bucket (the figure the issue bounds: < 50 MB) and the drift of the tracker's frame
time (last bucket's median over the first's).

    .venv/bin/python bench/soak.py [--minutes 60] [--frames 150] [--work DIR]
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

from bench._common import fakenect_take, report, rss_mb  # noqa: E402

FPS = 30.0


def looping_take(take: Path, out: Path, seconds: float) -> int:
    """A fakenect folder at ``out`` replaying ``take`` over and over for ``seconds``; its frame count."""
    entries = [line.strip() for line in (take / "INDEX.txt").read_text().splitlines() if line.strip()]
    frames = sorted({int(e.rsplit("-", 1)[1].split(".")[0]) for e in entries})
    n = len(frames)
    total = int(seconds * FPS)
    if (
        (out / "INDEX.txt").is_file()
        and (out / "FRAMES").is_file()
        and int((out / "FRAMES").read_text()) == total
    ):
        return total
    out.mkdir(parents=True, exist_ok=True)
    for old in out.iterdir():
        old.unlink()
    by_frame: dict[int, list[str]] = {}
    for e in entries:
        by_frame.setdefault(int(e.rsplit("-", 1)[1].split(".")[0]), []).append(e)
    lines = []
    for k in range(total):
        src_frame = frames[k % n]
        t = k / FPS
        for e in by_frame[src_frame]:
            kind, ext = e[0], e.rsplit(".", 1)[1]
            name = f"{kind}-{t:.6f}-{k}.{ext}"
            os.link(take / e, out / name)
            lines.append(name)
    (out / "INDEX.txt").write_text("\n".join(lines) + "\n")
    (out / "FRAMES").write_text(str(total))
    return total


def children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--frames", type=int, default=150, help="frames of the synthetic take that loops")
    ap.add_argument("--bucket", type=float, default=5.0, help="minutes per table row")
    ap.add_argument("--sample", type=float, default=5.0, help="seconds between memory samples")
    ap.add_argument("--work", default=str(Path(tempfile.gettempdir()) / "torchface-bench-soak"))
    args = ap.parse_args()
    work = Path(args.work)
    take = fakenect_take(work, args.frames)
    seconds = args.minutes * 60.0
    # a few seconds more on disk than the run takes: the run ends by time, not by the source's end
    loop = work / "loop"
    n_frames = looping_take(take, loop, seconds + 30.0)

    from torchface.tracking.config import load_config
    from track.live import LiveConfig, run

    t0 = time.monotonic()
    per_frame: list[tuple[float, float, float]] = []  # (time since start, tracker ms, status ok)
    memory: list[dict[str, float]] = []
    done = threading.Event()

    class TimingSink:
        def __call__(self, result: Any, frame: Any) -> None:
            per_frame.append(
                (time.monotonic() - t0, float(result.timings_ms.get("total", float("nan"))), result.has_pose)
            )

        def close(self) -> None:
            pass

    def sampler() -> None:
        me = os.getpid()
        while not done.wait(args.sample):
            kids = children(me)
            memory.append(
                {
                    "t_s": time.monotonic() - t0,
                    "main_mb": rss_mb(me),
                    "children_mb": sum(rss_mb(c) for c in kids),
                }
            )

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    cfg = LiveConfig(
        source=f"fakenect:{loop}",
        rig="default",
        out=work / "out",
        track=load_config(None, []),
        seconds=seconds,
    )
    result = run(cfg, sinks=[TimingSink()])
    done.set()
    th.join()

    stats = result.stats
    bucket_s = args.bucket * 60.0
    rows: list[dict[str, Any]] = []
    times = np.asarray([p[0] for p in per_frame])
    ms = np.asarray([p[1] for p in per_frame])
    ok = np.asarray([p[2] for p in per_frame], dtype=bool)
    n_buckets = max(1, int(np.ceil(seconds / bucket_s)))
    for b in range(n_buckets):
        lo, hi = b * bucket_s, (b + 1) * bucket_s
        sel = (times >= lo) & (times < hi)
        mem = [m for m in memory if lo <= m["t_s"] < hi]
        rows.append(
            {
                "minutes": f"{lo / 60:g}-{hi / 60:g}",
                "tracked": int(sel.sum()),
                "fps": float(sel.sum() / bucket_s)
                if b < n_buckets - 1
                else float(sel.sum() / max(seconds - lo, 1)),
                "with_pose_pct": float(100.0 * ok[sel].mean()) if sel.any() else None,
                "frame_ms_median": float(np.median(ms[sel])) if sel.any() else None,
                "frame_ms_p95": float(np.percentile(ms[sel], 95)) if sel.any() else None,
                "main_mb": mem[-1]["main_mb"] if mem else None,
                "reader_mb": mem[-1]["children_mb"] if mem else None,
            }
        )
    after_warmup = [m for m in memory if m["t_s"] >= min(bucket_s, seconds / 2)]
    growth = (
        max(m["main_mb"] + m["children_mb"] for m in after_warmup)
        - (after_warmup[0]["main_mb"] + after_warmup[0]["children_mb"])
        if after_warmup
        else None
    )
    first, last = rows[0]["frame_ms_median"], rows[-1]["frame_ms_median"]
    summary = {
        "minutes": args.minutes,
        "loop_frames_on_disk": n_frames,
        "stopped_by": result.stopped_by,
        "error": result.error,
        "offered": stats["frames_in"] + stats["sensor_dropped"],
        "tracked": stats["tracked"],
        "dropped_share": stats["dropped_share"],
        "latency_ms": stats["latency_ms"],
        "memory_growth_after_warmup_mb": growth,
        "frame_time_drift": (last / first) if first and last else None,
        "load_average_1min_end": os.getloadavg()[0],
    }
    cols = [
        "minutes",
        "tracked",
        "fps",
        "with_pose_pct",
        "frame_ms_median",
        "frame_ms_p95",
        "main_mb",
        "reader_mb",
    ]
    report("soak", cols, rows, {"summary": summary, "memory": memory})
    for k, v in summary.items():
        print(f"{k}: {v}")


if __name__ == "__main__":
    main()
