"""Record the calibration protocol: prompts with a countdown per expression, one labelled recording.

``torchface-track capture --source SRC --out REC [--protocol configs/capture.yaml]``

For each expression of the protocol (``torchface/calibration/protocol.py``) the person sees its
instruction and the head-turn guidance, a countdown of ``countdown_s`` seconds, then holds the
expression for ``hold_s`` seconds while slowly turning the head. Every frame goes into one
``rec:`` recording (crash-safe: ``RecordingWriter``; a kill leaves every written frame readable):
hold frames labelled with the expression's name, countdown frames unlabelled. The recording's
``meta`` holds the protocol and ``capture_start_s`` (the source time the first countdown began),
so a replay without labels can be split by the protocol's timing again.

Sources:
- ``kinect`` / ``kinect:N``: the live sensor (``torchface.sensors.kinect``), paced by it; the
  schedule follows the frames' timestamps and ends after the last hold;
- a recording (``rec:DIR``, ``tum:DIR``, ``fakenect:DIR``, a bare directory): a replay. If it
  has segment labels, all of them protocol names, frames keep their labels; labels the protocol
  does not know are an error (the wrong protocol); without labels, frames are assigned by the
  protocol's timing from the recording's ``capture_start_s`` (else its first frame). A replay is
  paced at its timestamps when ``wait`` (a terminal); ``--no-wait`` or a non-terminal stdout
  never sleeps.
"""

from __future__ import annotations

import argparse
import logging
import math
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError
from torchface.sensors.frame import Frame, FrameSource

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CaptureConfig:
    """source: ``kinect[:N]`` or a recording URI; out: the rec: directory to write;
    protocol: protocol YAML (None: configs/capture.yaml); wait: pace replays in real time;
    color_format: png | jpg; fsync: per frame (crash safety)."""

    source: str
    out: Path
    protocol: Path | None = None
    wait: bool = False
    overwrite: bool = False
    color_format: str = "png"
    fsync: bool = True


@dataclass
class CaptureResult:
    """out: the recording; frames: written; segments: label -> frames; missing: protocol
    expressions without frames; labels_from: "live", "source labels" or "protocol timing"."""

    out: Path
    frames: int
    segments: dict[str, int]
    missing: list[str]
    labels_from: str
    skipped: list[str] = field(default_factory=list)


def open_capture_source(spec: str) -> tuple[FrameSource, bool]:
    """(source, is_live): ``kinect[:N]`` opens the sensor; anything else ``open_source``."""
    from torchface.sensors.sources import open_live_source

    if str(spec).startswith("fakenect:"):  # a capture replays a fakenect recording from its files
        from torchface.sensors.sources import open_source

        return open_source(spec), False
    return open_live_source(spec)


class _Prompter:
    """Turns the schedule position of each frame into prompts (instruction, countdown, hold)."""

    def __init__(self, protocol: Any, say: Callable[[str], None]) -> None:
        self.protocol = protocol
        self.say = say
        self.schedule = protocol.schedule()
        self._last: tuple[int, str, int] | None = None

    def at_time(self, t: float) -> None:
        """Prompt for the schedule position ``t`` seconds after the capture's start."""
        for i, seg in enumerate(self.schedule):
            if t < seg.start_s:
                self._show(i, "countdown", int(math.ceil(seg.start_s - t)))
                return
            if t < seg.end_s:
                self._show(i, "hold", 0)
                return
        self._show(len(self.schedule), "done", 0)

    def at_label(self, label: str | None) -> None:
        if label is not None:
            self._show(self.protocol.names.index(label), "hold", 0)

    def _show(self, i: int, phase: str, count: int) -> None:
        key = (i, phase, count)
        if key == self._last:
            return
        prev = self._last
        self._last = key
        E = len(self.schedule)
        if phase == "done":
            self.say("Done: every expression recorded. Thank you!")
            return
        e = self.protocol.expressions[i]
        if prev is None or prev[0] != i:
            self.say(f"[{i + 1}/{E}] {e.name}: {e.instruction}")
            self.say(f"        {self.protocol.head_turn.instruction}")
        if phase == "countdown":
            self.say(f"        {count}...")
        else:
            self.say(f"        HOLD ({e.hold_s:g} s) and turn your head slowly")


def _source_labels(src: Any, names: tuple[str, ...], protocol_file: str) -> bool:
    """Whether a replay's own labels are used (they exist and all are protocol names)."""
    segs = src.segments() if hasattr(src, "segments") else None
    if not segs:
        return False
    unknown = sorted({s["name"] for s in segs} - set(names))
    if unknown:
        raise TorchfaceError(
            f"{getattr(src, 'path', 'source')}: segment labels {unknown} are not expressions of the "
            f"protocol {protocol_file} ({list(names)}); pass the protocol the capture was recorded with"
        )
    return True


def run(
    cfg: CaptureConfig,
    prompt: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> CaptureResult:
    """Record (or re-record from a replay) the protocol into ``cfg.out`` (module docstring)."""
    from torchface.calibration.protocol import load_protocol
    from torchface.sensors.recording import RecordingWriter

    protocol = load_protocol(cfg.protocol)
    say = prompt or (lambda msg: log.info("%s", msg))
    src, live = open_capture_source(cfg.source)
    counts: Counter[str] = Counter()
    written = 0
    try:
        keep_labels = not live and _source_labels(src, protocol.names, protocol.source)
        labels_from = "live" if live else ("source labels" if keep_labels else "protocol timing")
        t0: float | None = None
        if not live and not keep_labels:
            header = getattr(src, "header", None)
            if isinstance(header, dict):
                start = (header.get("meta") or {}).get("capture_start_s")
                t0 = float(start) if isinstance(start, int | float) else None
        try:
            total = len(src)  # type: ignore[arg-type]
        except TypeError:
            total = 0
        prompter = _Prompter(protocol, say)
        sensor = f"torchface-track capture from {cfg.source}"
        meta: dict[str, Any] = {"protocol": protocol.as_dict(), "protocol_file": protocol.source}
        say(
            f"Calibration capture: {len(protocol)} expressions, about {protocol.duration_s:.0f} s. "
            f"Sit about 70 cm from the sensor, face it, and follow the prompts."
        )
        writer: Any = None
        wall0 = time.monotonic()
        try:
            for n, frame in enumerate(src, start=1):
                if t0 is None:
                    t0 = frame.timestamp
                t_rel = frame.timestamp - t0
                if keep_labels:
                    label = frame.segment
                    prompter.at_label(label)
                else:
                    if live and t_rel >= protocol.duration_s:
                        break
                    label = protocol.assign([t_rel])[0]
                    prompter.at_time(t_rel)
                if cfg.wait and not live:
                    ahead = t_rel - (time.monotonic() - wall0)
                    if ahead > 0:
                        time.sleep(ahead)
                if writer is None:
                    meta["capture_start_s"] = t0
                    writer = RecordingWriter(
                        cfg.out,
                        frame.intrinsics,
                        sensor=sensor,
                        color_format=cfg.color_format,
                        overwrite=cfg.overwrite,
                        fsync=cfg.fsync,
                        meta=meta,
                    )
                extra = {k: v for k, v in frame.extra.items() if k != "recording_index"}
                writer.write(_arrays(frame), timestamp=frame.timestamp, segment=label, extra=extra)
                written += 1
                if label is not None:
                    counts[label] += 1
                if progress is not None:
                    progress(n, max(total, n))
        finally:
            if writer is not None:
                writer.close()
        skipped = [str(s) for s in getattr(src, "skipped", [])]
    finally:
        src.close()
    if writer is None:
        raise TorchfaceError(f"{cfg.source}: the source gave no frames; nothing was recorded to {cfg.out}")
    if not keep_labels:
        prompter.at_time(math.inf)
    missing = [n for n in protocol.names if counts[n] == 0]
    for name in missing:
        log.warning("segment %r: no frames recorded", name)
    log.info("capture: %d frames into %s (%s), %d segments", written, cfg.out, labels_from, len(counts))
    return CaptureResult(cfg.out, written, dict(counts), missing, labels_from, skipped)


def _arrays(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    return np.ascontiguousarray(frame.color), np.asarray(frame.depth, dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--source", required=True, help="kinect (or kinect:N) live, or a recording to replay")
    p.add_argument("--out", required=True, help="the rec: recording directory to write")
    p.add_argument("--protocol", default=None, help="protocol YAML (default: configs/capture.yaml)")
    p.add_argument(
        "--no-wait",
        action="store_true",
        help="never sleep: replay as fast as possible (implied without a TTY)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a recording already at --out")
    p.add_argument("--color-format", choices=("png", "jpg"), default="png", help="colour image files")
    p.add_argument(
        "--no-fsync", action="store_true", help="do not fsync each frame (faster, less crash-safe)"
    )


def main(args: argparse.Namespace) -> int:
    from torchface.cli_common import Progress

    tty = sys.stdout.isatty()
    cfg = CaptureConfig(
        source=args.source,
        out=Path(args.out),
        protocol=Path(args.protocol) if args.protocol else None,
        wait=tty and not args.no_wait,
        overwrite=args.overwrite,
        color_format=args.color_format,
        fsync=not args.no_fsync,
    )
    with Progress("capture") as bar:
        # a paced capture shows the prompts only; a fast replay a progress bar too (on a TTY stderr)
        result = run(cfg, prompt=lambda msg: print(msg, flush=True), progress=None if cfg.wait else bar)
    segs = ", ".join(f"{k} {v}" for k, v in result.segments.items())
    print(f"recorded {result.frames} frames to {result.out} ({result.labels_from}): {segs}")
    if result.missing:
        print(f"  no frames for: {', '.join(result.missing)}")
    for s in result.skipped:
        print(f"  skipped: {s}")
    return 0
