"""``torchface-track batch``: track a recording, write the head poses and per-frame diagnostics.

Artifacts in ``cfg.out`` (names fixed):
- ``poses.txt``: TUM trajectory lines ``timestamp tx ty tz qx qy qz qw``, ``cam_from_head`` in
  the rig's model frame (OpenCV camera axes, metres); one line per frame with a pose (lost
  frames have none);
- ``weights.csv``: Live Link Face CSV exactly as the app writes it (``torchface.io.livelink``):
  the 52 ARKit shapes in [0, 1], mapped from the rig's shapes by ``torchface.models.names``'s
  rules, head yaw/pitch/roll from the pose and eye yaw/pitch from the gaze shapes; timecode the
  frame's timestamp as time of day; one row per frame with a pose;
- ``weights_rig.csv``: the same frames in the rig's own shape names (``torchface.io.table``);
- ``rig.npz``: with ``adapt.enabled`` (the default) and a rig with an identity basis, the rig
  adapted to the person by the end of the take (``torchface.adaptation``; the input rig's
  format, vertex order and shape names; ``diagnostics.json``'s ``adaptation`` lists the updates);
- ``diagnostics.json``: the run (source, rig, config, status counts, stage timings, frames the
  source skipped, ``first_result_s``: seconds from the process's start to the first tracked
  frame, ``first_result_cpu_s``: the CPU seconds it had used by then) and one entry per frame
  (status, residual RMS, inlier ratio, iterations, timings, reason).

Frames are read and decoded a few ahead in a reader thread (``torchface.sensors.prefetch``)
while the tracker works on the current one; a frame whose files cannot be decoded is skipped
and listed in the diagnostics, as without the thread.

While running, the folder holds an incomplete result: ``incomplete.json`` (the run's settings)
and ``poses.txt.partial``, ``weights.csv.partial``, ``weights_rig.csv.partial`` and
``diagnostics.partial.jsonl`` growing frame by frame (a killed run leaves every frame it wrote,
readable with ``track.result.load_result``); at the end the streams are renamed onto the final
names, ``diagnostics.json`` is written atomically and the marker removed (``track.outputs``).
A run into a folder that holds an earlier result replaces it.

Several recordings (``--source`` repeated, a folder of recordings, a list file): ``track/many.py``
runs this function once per recording, isolated, resumable, on processes or Dask.

The animation prior (``--prior``) is fitted in the rig's shape names (``torchface-train prior
--rig RIG``) or in others that map onto them, such as ARKit's 52 (``torchface-train prior``
without ``--rig``): the tracker carries it through the name mapping
(``torchface.priors.runtime.prior_for_rig``); a prior whose names map nowhere is an error.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import torch

from torchface.landmarks.source import LandmarkSource, with_landmarks
from torchface.sensors.frame import FrameSource
from torchface.sensors.prefetch import PrefetchSource
from torchface.sensors.sources import open_source
from torchface.tracking.config import TrackConfig
from torchface.tracking.tracker import FrameResult, open_tracker
from track.outputs import Outputs, ResultWriter
from track.rig_record import rig_identity, write_adapted_rig

log = logging.getLogger(__name__)

__all__ = ["BatchConfig", "BatchResult", "preload_detector", "process_age_s", "run"]


def preload_detector() -> threading.Thread:
    """Load the face detector's libraries and model (OpenCV: 0.3-1 s) in a thread, beside the
    tracker's set-up, instead of at the first frame. A failure (no OpenCV) is left for the
    first detection to report."""

    def load() -> None:
        from torchface.registration.detect import warm_up

        try:
            warm_up()
        except Exception as e:  # noqa: BLE001 -- the first detection raises it properly
            log.debug("preloading the detector failed: %s", e)

    thread = threading.Thread(target=load, name="preload-detector", daemon=True)
    thread.start()
    return thread


def process_age_s() -> float | None:
    """Seconds since this process started (Linux: /proc), or None where that is unknown."""
    try:
        ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])  # field 22
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return round(uptime - ticks / os.sysconf("SC_CLK_TCK"), 3)
    except (OSError, ValueError, IndexError):
        return None


@dataclass(frozen=True)
class BatchConfig:
    """source: a source URI (``tum:DIR``, ``rec:DIR``, a bare directory...); rig: rig file or
    ``default``; out: output folder; prior: animation prior file for the expression fit;
    track: the tracker's configuration; max_frames: stop after this many frames; threads:
    torch intra-op threads for the set-up and tracking (1: per-frame tensors are small, more
    threads only contend; run several recordings in parallel instead)."""

    source: str
    rig: str
    out: Path
    prior: str | None = None
    track: TrackConfig = field(default_factory=TrackConfig)
    max_frames: int | None = None
    threads: int = 1


@dataclass
class BatchResult(Outputs):
    """The files ``ResultWriter`` wrote, and the per-frame results."""

    results: list[FrameResult] = field(default_factory=list)


def run(cfg: BatchConfig, progress: Callable[[int, int], None] | None = None) -> BatchResult:
    """Track every frame of ``cfg.source``; write the artifacts of the module docstring
    (through ``track.outputs.ResultWriter``, which ``live`` uses too)."""
    t0 = time.perf_counter()
    threads_before = torch.get_num_threads()
    # the set-up too: its few large operations (blurs, SVDs) on all cores would spin against
    # the other workers' (measured: a first job 3 s slower with two workers)
    torch.set_num_threads(max(1, cfg.threads))
    preload_detector()  # the first frame's detection would otherwise import OpenCV
    try:
        tracker = open_tracker(cfg.rig, cfg.prior, cfg.track)
        rig = tracker.rig
        out = Path(cfg.out)
        out.mkdir(parents=True, exist_ok=True)
        # frames are read and decoded in a thread, a few ahead, while the tracker works
        # (torchface.sensors.prefetch): the decoders release the GIL, so they overlap
        src: FrameSource = PrefetchSource(open_source(cfg.source), max_frames=cfg.max_frames)
        # the colour image's landmarks, found in their own thread a few frames ahead (the model
        # releases the GIL) when the landmark term is on and its runtime installed
        src = with_landmarks(src, enabled=cfg.track.expression.landmarks.enabled)
        results: list[FrameResult] = []
        first_result_s: float | None = None
        first_result_cpu_s: float | None = None
        try:
            try:
                total = len(src)  # type: ignore[arg-type]
            except TypeError:
                total = 0
            if cfg.max_frames is not None:
                total = min(total, cfg.max_frames) if total else cfg.max_frames
            with ResultWriter(
                out, list(rig.names), str(cfg.source), str(cfg.rig), cfg.prior, cfg.track, rig_identity(rig)
            ) as writer:
                for frame in src:
                    r = tracker.process(frame)
                    if not results:
                        first_result_cpu_s = round(time.process_time(), 3)
                        if (first_result_s := process_age_s()) is not None:
                            log.info("first frame tracked %.2f s after the process started (%.2f s of CPU)",
                                     first_result_s, first_result_cpu_s)  # fmt: skip
                    results.append(r)
                    writer.write(r)
                    if progress is not None:
                        progress(len(results), max(total, len(results)))
                adaptation = write_adapted_rig(tracker, out)
            skipped = [str(s) for s in getattr(src, "skipped", [])]
        finally:
            src.close()
            tracker.adaptation_stage.close()  # a run that failed leaves no update running
    finally:
        torch.set_num_threads(threads_before)

    fps = float(getattr(src, "fps", 0.0)) or 30.0
    # max_frames in the diagnostics: a run cut short is not a finished result of the whole take
    # first_result_s: start-up as a user waits for it, from the process's start to the first
    # result, and first_result_cpu_s the CPU time the process (all its threads) had used by then:
    # on a loaded machine the wall time says more about the load than about the start-up
    # result (bench/startup.py); in a worker of track.many, from the worker's start
    o = writer.finish(fps=fps, wall_s=time.perf_counter() - t0, skipped=skipped,
                      extra={"max_frames": cfg.max_frames, "first_result_s": first_result_s,
                             "first_result_cpu_s": first_result_cpu_s,
                             **({"landmarks": src.stats()} if isinstance(src, LandmarkSource) else {}),
                             **({"adaptation": adaptation} if adaptation is not None else {})})  # fmt: skip
    log.info(
        "tracked %d frames (%s) in %.1f s -> %s", o.frames, o.status_counts, time.perf_counter() - t0, out
    )
    return BatchResult(**vars(o), results=results)
