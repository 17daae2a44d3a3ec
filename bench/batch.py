"""Batch tracking throughput over an archive of recordings (``track.many.run_many``).

An archive of ``--recordings`` synthetic Kinect-noisy takes of the default rig (``--frames``
each, generated animation and head motion, cached under ``--work``) tracked with the default
configuration and a prior fitted on a generated corpus: one worker (one after another in this
process), local worker processes (2 = both cores), and a Dask LocalCluster with 2 worker
processes. Figures: wall time, recordings per minute, frames per second over the archive and
once the workers are up (``fps_jobs``: the jobs' own time spread over the workers, as if they
were perfectly balanced; ``startup_s``: the rest, starting processes, importing torch and
workers idle at the end); the outputs of every mode are checked equal to the one-worker run's.

    .venv/bin/python bench/batch.py [--recordings 6] [--frames 90] [--work DIR]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402


def archive(work: Path, n: int, frames: int) -> tuple[list[str], str]:
    from torchface.io.livelink import write_livelink_csv
    from torchface.models import open_rig
    from torchface.synth.animation import generate_take
    from torchface.synth.sequence import SynthConfig, synthesize
    from train.prior import PriorConfig
    from train.prior import run as fit_prior

    rig = open_rig("default")
    prior = work / "prior.npz"
    if not prior.is_file():
        takes = []
        for k in range(3):
            times, weights = generate_take(30.0, fps=30.0, seed=500 + k)
            takes.append(str(write_livelink_csv(work / "corpus" / f"take{k}.csv", times, weights)))
        fit_prior(PriorConfig(corpus=takes, out=str(prior), rig="default"))
    sources = []
    for k in range(n):
        out = work / "archive" / f"take{k:02d}"
        if not (out / "synth.json").is_file():
            synthesize(rig, out, SynthConfig(frames=frames, seed=100 + k, format="rec", overwrite=True))
        sources.append(str(out))
    return sources, str(prior)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--recordings", type=int, default=6)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument("--work", default="/tmp/torchface-bench-batch")
    args = ap.parse_args()
    from track.batch import BatchConfig
    from track.many import run_many

    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    sources, prior = archive(work, args.recordings, args.frames)
    print(f"archive of {len(sources)} recordings ready in {time.perf_counter() - t0:.0f} s", flush=True)
    modes: list[tuple[str, int, str | None]] = [("1 worker", 1, None), ("2 processes", 2, None),
                                                ("dask local x2", 2, "local")]  # fmt: skip
    rows: list[dict[str, Any]] = []
    reference: dict[str, str] = {}
    for label, workers, dask in modes:
        out = work / "out" / label.replace(" ", "_")
        shutil.rmtree(out, ignore_errors=True)
        cfg = BatchConfig(source="", rig="default", out=out, prior=prior)
        t = time.perf_counter()
        results = run_many(cfg, sources, workers=workers, dask=dask, resume=False)
        wall = time.perf_counter() - t
        frames = sum(r.frames for r in results)
        failed = [r.name for r in results if r.status != "done"]
        texts = {r.name: (r.out / "weights_rig.csv").read_text() for r in results if r.status == "done"}
        if not reference:
            reference = texts
        # the jobs' own time (each recording from opening the rig to the last file), spread
        # over the workers: the rate once they are up, without starting processes
        busy = sum(r.seconds for r in results) / workers
        rows.append({
            "mode": label, "recordings": len(results), "frames": frames, "wall_s": wall,
            "rec_per_min": 60 * len(results) / wall, "fps": frames / wall, "fps_jobs": frames / busy,
            "startup_s": wall - busy, "failed": len(failed), "same_as_1_worker": texts == reference,
        })  # fmt: skip
        print(f"  {label}: {wall:.1f} s", flush=True)
    cols = ["mode", "recordings", "frames", "wall_s", "rec_per_min", "fps", "fps_jobs", "startup_s", "failed",
            "same_as_1_worker"]  # fmt: skip
    report("batch", cols, rows, {"frames_per_recording": args.frames})


if __name__ == "__main__":
    main()
