"""Shared plumbing of the benchmarks: a printed table and a JSON file per benchmark."""

from __future__ import annotations

import json
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from torchface.io.atomic import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"


def timeit(fn: Callable[[], object], repeat: int, warmup: int = 2) -> dict[str, float]:
    """Median and best wall time of ``fn`` in milliseconds over ``repeat`` calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    times.sort()
    return {"median_ms": times[len(times) // 2], "best_ms": times[0], "repeat": repeat}


def host_speed() -> dict[str, float]:
    """How fast this host runs the tracker's kind of work right now, on one thread: a Gauss-Newton
    product (4000 x 58 rows, ms) and a tiny torch operation (us). The machine is a shared VM whose
    speed has varied up to 3x within an hour: a figure is comparable with another only beside
    these (written into every results file's meta)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = torch.Generator().manual_seed(0)
        A, w, x = torch.randn(4000, 58, generator=g), torch.rand(4000, generator=g), torch.zeros(16)
        gemm = timeit(lambda: (A * w[:, None]).mT @ A, repeat=200)["median_ms"]
        t0 = time.perf_counter()
        for _ in range(5000):
            x.add(1.0)
        op_us = (time.perf_counter() - t0) / 5000 * 1e6
    finally:
        torch.set_num_threads(threads)
    return {"gemm_ms": round(gemm, 4), "op_us": round(op_us, 3)}


def report(
    name: str, columns: Sequence[str], rows: list[dict[str, Any]], extra: dict[str, Any] | None = None
) -> Path:
    """Print ``rows`` as a table and write them with machine facts to bench/results/NAME.json."""
    widths = [max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns]
    print("  ".join(c.ljust(w) for c, w in zip(columns, widths)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(w) for c, w in zip(columns, widths)))
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    meta = {
        "machine": platform.machine(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "host_speed": host_speed(),
    }
    print(f"host speed now: {meta['host_speed']} (a shared VM: compare figures only beside it)")
    # atomic: a bench interrupted while writing leaves the last complete results readable
    doc = {"benchmark": name, "meta": meta, "rows": rows, **(extra or {})}
    atomic_write_text(path, json.dumps(doc, indent=2))
    print(f"\nwrote {path}")
    return path


def rss_mb(pid: int) -> float:
    """Resident memory of process ``pid`` in MB (0 when it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def fakenect_take(work: Path, frames: int) -> Path:
    """``work/take-<frames>``: a synthetic take of the default rig in libfreenect's record layout
    (``torchface synth --format fakenect``), made once."""
    import subprocess
    import sys

    take = work / f"take-{frames}"
    if not (take / "INDEX.txt").is_file():
        cmd = [sys.executable, "-m", "torchface.cli", "synth", "--rig", "default", "--out", str(take)]
        cmd += ["--format", "fakenect", "--frames", str(frames), "--overwrite"]
        subprocess.run(cmd, check=True)
    return take


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.2f}"
    return "" if v is None else str(v)
