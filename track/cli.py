"""``torchface-track``: tracking (batch and live), calibration capture, QA and export.

Run ``torchface-track COMMAND --help`` for a command's options.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import importlib.util
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchface.cli_common import (
    Parser,
    add_adapt_flag,
    add_common,
    add_lazy_command,
    load_all_commands,
    run_cli,
)


def _batch(args: argparse.Namespace) -> None:
    from torchface.cli_common import Progress, track_overrides
    from torchface.tracking.config import load_config
    from track.batch import BatchConfig, run
    from track.many import expand_sources

    track_cfg = load_config(args.config, track_overrides(args))
    cfg = BatchConfig(
        source=args.source[0], rig=args.rig, out=Path(args.out), prior=args.prior, track=track_cfg,
        max_frames=args.max_frames, threads=args.threads,
    )  # fmt: skip
    if len(args.source) > 1 or args.dask or not _is_recording(args.source[0]):
        # a folder of recordings or a list: always OUT/<name>/ per recording, isolated, resumable
        _batch_many(cfg, expand_sources(args.source), args)
        return
    with Progress("tracking") as bar:
        result = run(cfg, progress=bar)
    counts = ", ".join(f"{k} {v}" for k, v in sorted(result.status_counts.items()))
    rigid = result.timings_ms.get("rigid", {})
    print(f"tracked {result.frames} frames ({counts}); rigid stage median {rigid.get('median', 0):.1f} ms")
    expr = result.timings_ms.get("expression", {})
    if expr:
        print(f"  expression stage median {expr.get('median', 0):.1f} ms")
    for path in (result.poses, result.weights, result.weights_rig, result.diagnostics):
        print(f"  {path}")


def _is_recording(source: str) -> bool:
    from torchface.sensors.sources import UnknownSourceError, parse_uri

    try:
        parse_uri(source)
    except UnknownSourceError:
        return False
    return True


def _batch_many(cfg: Any, sources: list[str], args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from track.many import run_many

    bars: dict[str, Any] = {}
    overall = tqdm(total=len(sources), desc="recordings", unit="rec", position=0, dynamic_ncols=True)

    def on_progress(name: str, done: int, total: int) -> None:
        bar = bars.get(name)
        if bar is None:
            bar = bars[name] = tqdm(total=total, desc=name, unit="frame", position=len(bars) + 1,
                                    leave=False, dynamic_ncols=True)  # fmt: skip
        bar.total = max(total, done)
        bar.n = done
        bar.refresh()

    def on_job(r: Any) -> None:
        if r.name in bars:
            bars.pop(r.name).close()
        overall.update(1)
        if r.status == "failed":
            what = "FAILED: " + (r.error.splitlines() or [""])[0]
        else:
            what = (
                f"{r.frames} frames in {r.seconds:.1f} s"
                if r.status == "done"
                else "finished before, skipped"
            )
        overall.write(f"{r.name}: {what}")

    try:
        results = run_many(cfg, sources, workers=args.workers, dask=args.dask, resume=not args.no_resume,
                           on_job=on_job, on_progress=on_progress)  # fmt: skip
    finally:
        for bar in bars.values():
            bar.close()
        overall.close()
    failed = [r for r in results if r.status == "failed"]
    done = [r for r in results if r.status == "done"]
    frames, secs = sum(r.frames for r in done), sum(r.seconds for r in done)
    print(
        f"{len(done)} tracked, {len(results) - len(done) - len(failed)} skipped, {len(failed)} failed "
        f"-> {cfg.out}" + (f" ({frames} frames, {frames / secs:.1f} frames/s per worker)" if secs else "")
    )
    if failed:
        for r in failed:
            print(f"  failed: {r.name} ({r.source}): {(r.error.splitlines() or [''])[0]}")
        raise SystemExit(1)


# Commands that live in their own module: ``add_arguments(parser)`` declares the options,
# ``main(args)`` runs it. The module is imported only when its command is chosen (or the whole
# parser is asked for), so ``torchface-track --help`` and ``batch`` do not pay for the others.
_MODULE_COMMANDS = (
    ("capture", "track.capture", "record the calibration protocol (prompts, countdown, labelled segments)"),
    ("live", "track.live", "track a Kinect (or a replay) in realtime; record it, stream VMC or Live Link"),
    ("qa", "track.qa", "QA overlay video (MP4) and summary picture of a tracking result"),
    (
        "export",
        "track.export",
        "export a tracking result: csv (Live Link Face), glb (glTF), usd, "
        "or replay it: vmc, livelink (Unreal)",
    ),
    ("evaluate", "track.evaluate", "compare a tracking result with a synthetic take's ground truth"),
)


def build_parser(load_all: bool = True) -> argparse.ArgumentParser:
    """The whole parser; ``load_all=False`` (the command line's) leaves the commands of
    ``_MODULE_COMMANDS`` to be declared when one is chosen, so ``--help`` imports none of them."""
    parser = Parser(prog="torchface-track", description=__doc__)
    add_common(parser)
    sub = parser.add_subparsers(metavar="COMMAND")
    p = sub.add_parser(
        "batch", help="track a recording: poses.txt, weights.csv, weights_rig.csv, diagnostics.json"
    )
    p.add_argument(
        "--source",
        required=True,
        action="append",
        help="recording: tum:DIR, rec:DIR, fakenect:DIR or a bare directory; a folder of recordings; "
        "a text file listing them; repeat for several (each into OUT/<name>/)",
    )
    p.add_argument("--rig", required=True, help="rig file (.npz) or 'default'")
    p.add_argument("--prior", default=None, help="animation prior file (for the expression fit)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--config", default=None, help="tracker config YAML (default values: configs/track.yaml)")
    p.add_argument(
        "--set", action="append", metavar="KEY=VALUE", help="override a config key, e.g. filter.window=7"
    )
    add_adapt_flag(p)
    p.add_argument("--max-frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--threads", type=int, default=1, help="torch threads for set-up and tracking")
    p.add_argument(
        "--workers", type=int, default=2,
        help="several recordings: worker processes (1 = one after another, here), or Dask workers",
    )  # fmt: skip
    p.add_argument(
        "--dask", default=None, metavar="ADDRESS",
        help="run the recordings on Dask: 'local' (--workers processes here, reachable from 127.0.0.1 "
        "only) or tcp://HOST:PORT, a scheduler you run: it is reachable on whatever network you put it on",
    )  # fmt: skip
    p.add_argument("--no-resume", action="store_true", help="track again recordings whose results exist")
    p.set_defaults(handler=_batch)
    for name, module_name, help_text in _MODULE_COMMANDS:
        if importlib.util.find_spec(module_name) is None:
            continue  # not built yet
        # declared when chosen: importing a command's module imports numpy, torch...
        add_lazy_command(sub, name, functools.partial(_load_command, module_name), help=help_text)
    return load_all_commands(parser) if load_all else parser


def _load_command(module_name: str, p: argparse.ArgumentParser) -> None:
    module = importlib.import_module(module_name)
    p.description = module.__doc__
    module.add_arguments(p)
    p.set_defaults(handler=module.main)


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(build_parser(load_all=False), argv)


if __name__ == "__main__":
    raise SystemExit(main())
