"""The long fuzz run over every reader and the config loader (issue 19's figure).

Each target is a function ``fuzz_<name>(n, seed) -> counts`` in a module of
``bench/fuzz_targets/``: it makes ``n`` damaged or odd inputs from ``seed`` (mutations of real
files the project writes, crafted headers, random YAML) and feeds each to the public reader, as
a command would. It counts ``clean_error`` (a TorchfaceError naming what is wrong), ``handled``
(read, with what was broken reported and skipped) and ``failure`` (any other exception, or a
result that is silently wrong); ``failures`` lists their descriptions.

What a target cannot see from inside is watched from outside here: each target runs in a
worker process, one input (``n=1``, its own seed) at a time; an input that takes longer than
``--hang`` seconds is a hang and one whose worker passes ``--memory`` MB resident is a memory
failure. Either way the worker is killed, the input is counted, and a fresh worker goes on with
the next seed. Rows: per target, inputs, clean errors, handled, failures, hangs, memory
failures, the slowest input and the peak memory of its workers.

    .venv/bin/python bench/fuzz.py [--inputs 10000] [--only NAME] [--seed 0]
"""

from __future__ import annotations

import argparse
import importlib
import multiprocessing as mp
import pkgutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report, rss_mb  # noqa: E402

Target = Callable[[int, int], dict[str, Any]]


def targets() -> dict[str, str]:
    """``{name: "module:function"}`` of every ``fuzz_*`` function in bench/fuzz_targets/."""
    import bench.fuzz_targets as pkg

    found: dict[str, str] = {}
    for info in pkgutil.iter_modules(pkg.__path__):
        module = importlib.import_module(f"bench.fuzz_targets.{info.name}")
        for attr in dir(module):
            if attr.startswith("fuzz_") and callable(getattr(module, attr)):
                found[attr.removeprefix("fuzz_")] = f"{module.__name__}:{attr}"
    return found


def _resolve(spec: str) -> Target:
    module, attr = spec.split(":")
    fn: Target = getattr(importlib.import_module(module), attr)
    return fn


def _worker(spec: str, seeds: mp.Queue, results: mp.Queue) -> None:
    fn = _resolve(spec)
    torch = sys.modules.get("torch")  # one thread per worker, where the target uses torch at all
    if torch is not None:
        torch.set_num_threads(1)
    while True:
        seed = seeds.get()
        if seed is None:
            return
        t0 = time.perf_counter()
        try:
            counts = fn(1, seed)
        except Exception as e:  # the target itself broke: count it as a failure of that input
            counts = {"clean_error": 0, "handled": 0, "failure": 1, "failures": [f"{type(e).__name__}: {e}"]}
        results.put((seed, counts, time.perf_counter() - t0))


def run_target(spec: str, seeds: list[int], hang_s: float, memory_mb: float) -> dict[str, Any]:
    """Feed ``seeds`` one at a time to a watched worker of ``spec``; the counts and what went wrong."""
    ctx = mp.get_context("spawn")
    row: dict[str, Any] = {"inputs": 0, "clean_error": 0, "handled": 0, "failure": 0, "hang": 0, "memory": 0}
    problems: list[str] = []
    slowest = 0.0
    peak = 0.0
    pending = list(seeds)
    while pending:
        q_in: mp.Queue = ctx.Queue()
        q_out: mp.Queue = ctx.Queue()
        proc = ctx.Process(target=_worker, args=(spec, q_in, q_out), daemon=True)
        proc.start()
        fresh = True
        try:
            while pending:
                seed = pending[0]
                q_in.put(seed)
                t0 = time.monotonic()
                outcome: tuple[int, dict[str, Any], float] | None = None
                killed = ""
                # the first input also pays the worker's start-up (imports): allow for it
                limit = hang_s + (30.0 if fresh else 0.0)
                fresh = False
                while outcome is None:
                    try:
                        outcome = q_out.get(timeout=0.2)
                    except Exception:  # queue.Empty: check the worker's health
                        rss = rss_mb(proc.pid or 0)
                        peak = max(peak, rss)
                        if rss > memory_mb:
                            killed = "memory"
                        elif time.monotonic() - t0 > limit:
                            killed = "hang"
                        elif not proc.is_alive():
                            killed = "crash"
                        if killed:
                            break
                pending.pop(0)
                row["inputs"] += 1
                if outcome is None:
                    key = "failure" if killed == "crash" else killed
                    row[key] += 1
                    problems.append(f"seed {seed}: {killed} (exit code {proc.exitcode})")
                    break  # a fresh worker for the next seed
                _, counts, dt = outcome
                slowest = max(slowest, dt)
                for k in ("clean_error", "handled", "failure"):
                    row[k] += int(counts.get(k, 0))
                problems += [f"seed {seed}: {p}" for p in counts.get("failures", [])]
        finally:
            if proc.is_alive():
                q_in.put(None)
                proc.join(timeout=2.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
    row["slowest_s"] = round(slowest, 3)
    row["peak_mb"] = round(peak, 1)
    return {"row": row, "problems": problems}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--inputs", type=int, default=10000, help="inputs in all, shared out over the targets")
    ap.add_argument("--only", action="append", help="run only this target (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="first seed (inputs use seed, seed+1, ...)")
    ap.add_argument("--hang", type=float, default=60.0, help="seconds after which an input is a hang")
    ap.add_argument("--memory", type=float, default=2048.0, help="MB resident that make a memory failure")
    args = ap.parse_args()
    found = targets()
    chosen = {k: v for k, v in found.items() if not args.only or k in args.only}
    if not chosen:
        raise SystemExit(f"no fuzz target named {args.only}; there are: {', '.join(sorted(found))}")
    rows = []
    problems: dict[str, list[str]] = {}
    for k, (name, spec) in enumerate(sorted(chosen.items())):
        t0 = time.perf_counter()
        # the inputs shared out, the first targets taking the remainder: --inputs in all
        n = max(1, args.inputs // len(chosen) + (1 if k < args.inputs % len(chosen) else 0))
        seeds = list(range(args.seed, args.seed + n))
        out = run_target(spec, seeds, args.hang, args.memory)
        rows.append({"target": name, **out["row"], "wall_s": round(time.perf_counter() - t0, 1)})
        problems[name] = out["problems"]
        print(f"{name}: {out['row']}", file=sys.stderr)
    totals = {
        k: sum(r[k] for r in rows) for k in ("inputs", "clean_error", "handled", "failure", "hang", "memory")
    }
    rows.append({"target": "all", **totals})
    cols = ["target", "inputs", "clean_error", "handled", "failure", "hang", "memory", "slowest_s", "peak_mb"]
    report(
        "fuzz", [*cols, "wall_s"], rows, {"problems": problems, "hang_s": args.hang, "memory_mb": args.memory}
    )
    for name, probs in problems.items():
        for p in probs[:20]:
            print(f"  {name}: {p}")


if __name__ == "__main__":
    main()
