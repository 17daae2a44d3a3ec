"""Where a batch run's time goes, by thread, from a py-spy profile.

Runs ``torchface-track batch`` (the default rig, a prior fitted on a generated corpus, a
generated Kinect-noisy take of ``--frames`` frames in the rec layout, all as ``bench/batch.py``
makes them) under ``py-spy record --threads`` and sorts every sample by thread and activity:

- ``decode``: reading and decoding frame files (``torchface.sensors`` readers);
- ``track``: ``Tracker.process``;
- ``write results``: ``ResultWriter.write``;
- ``wait for a frame``: the tracking thread waiting for the reader (``torchface.sensors.prefetch``);
- ``set-up``: ``open_tracker``; ``start-up and finish``: imports, opening, the final files.

py-spy names a thread by the first name it saw for its id, and a thread that starts after
another ended may get the ended one's id: the activity, not the name, says which thread is
which (decoding off the main thread is the frame reader's).

The figure the reader thread is for: the share of the tracking thread's frame loop spent
decoding, i.e. decoding in series with tracking (0 when the reader thread does it all).

    .venv/bin/python bench/profile_batch.py [--frames 60] [--rate 50] [--py-spy PATH]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
LOOP = ("decode", "track", "write results", "wait for a frame", "loop, other")


def activity(frames: list[str]) -> str:
    """What one sampled stack (outermost first, py-spy's ``name (file:line)`` frames) was doing."""

    def has(s: str) -> bool:
        return any(s in f for f in frames)

    if has("_decode (torchface/sensors") or has("read_color (") or has("read_depth_png ("):
        return "decode"
    if has("process (torchface/tracking/tracker.py") or has("process (track/tracker.py"):
        return "track"
    if has("open_tracker ("):
        return "set-up"
    if has("ResultWriter.write ("):
        return "write results"
    if has("_Channel.get ("):
        return "wait for a frame"
    if has("run (track/batch.py"):
        return "loop, other"
    return "start-up and finish"


def summarise(raw: Path) -> Counter[tuple[str, str]]:
    """Samples per (thread name, activity) of a ``py-spy record --threads -f raw`` file."""
    counts: Counter[tuple[str, str]] = Counter()
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack:
            continue
        frames = stack.split(";")
        thread = frames[0].split(": ", 1)[1] if ": " in frames[0] else "?"
        counts[(thread, activity(frames[1:]))] += int(n)
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--rate", type=int, default=50, help="samples a second (py-spy falls behind above ~100)")
    ap.add_argument("--py-spy", default=shutil.which("py-spy") or str(Path(sys.executable).parent / "py-spy"))
    ap.add_argument("--work", default="/tmp/torchface-bench-profile")
    args = ap.parse_args()
    from bench.batch import archive

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    (take,), prior = archive(work, 1, args.frames)
    out, raw = work / "out", work / "profile.txt"
    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [args.py_spy, "record", "--threads", "-f", "raw", "-r", str(args.rate), "-o", str(raw), "--"]
    cmd += [sys.executable, "-m", "track.cli", "batch", "--source", take, "--rig", "default"]
    cmd += ["--prior", prior]
    subprocess.run([*cmd, "--out", str(out)], cwd=REPO, env=env, check=True, stdout=subprocess.DEVNULL)
    counts = summarise(raw)
    rows = [{"thread": t, "activity": a, "samples": n} for (t, a), n in sorted(counts.items())]
    loop = {a: counts[("MainThread", a)] for a in LOOP}
    total = max(1, sum(loop.values()))
    share = {a: round(100.0 * v / total, 1) for a, v in loop.items()}
    in_series = round(100.0 * loop["decode"] / max(1, loop["track"]), 1)
    elsewhere = sum(n for (t, a), n in counts.items() if t != "MainThread" and a == "decode")
    report("profile_batch", ["thread", "activity", "samples"], rows,
           {"main_loop_share_pct": share, "decode_in_series_pct_of_tracking": in_series,
            "decode_samples_off_the_main_thread": elsewhere, "rate_hz": args.rate, "frames": args.frames,
            "load_1min": os.getloadavg()[0]})  # fmt: skip
    print("tracking thread's frame loop: " + ", ".join(f"{a} {v}%" for a, v in share.items()))
    print(f"decoding in series with tracking: {in_series}% of the tracker's samples; "
          f"decoding samples in other threads: {elsewhere}")  # fmt: skip


if __name__ == "__main__":
    main()
