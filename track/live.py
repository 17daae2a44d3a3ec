"""``torchface-track live``: track a Kinect (or a replay) in realtime, optionally recording it.

Threads:

- the sensor thread reads the source and posts each frame to a one-slot mailbox; the tracker
  always takes the newest frame, a frame replaced before the tracker took it is dropped and
  counted (``dropped``): nothing queues up, so a frame waits at most one tracking step;
- with ``--record REC`` every frame the sensor delivers also goes into a bounded queue
  (``record_queue`` frames) that a recorder thread writes as a ``rec:`` recording
  (``RecordingWriter``: crash-safe, each frame's files before its index line). Tracking never
  waits for the disk or the PNG encoder (the thread runs at a lower priority, nice +10 on Linux,
  so tracking has the CPU first); if the queue is full the frame is not recorded, and that is
  logged and counted (``record_dropped``);
- the main thread tracks; it sends each result to ``--vmc HOST[:PORT]``
  (``torchface.stream.vmc.VmcSender``) and ``--livelink HOST[:PORT] [--subject NAME]``
  (``torchface.stream.livelink.LiveLinkSender``) at once (UDP datagrams: nothing to wait for),
  and hands it to the output thread; once a second a status line: fps, capture->result
  latency (median over the last second), dropped frames, tracking state;
- the output thread (``OutputThread``) writes the OUTDIR files (``track.outputs.ResultWriter``,
  the same files as ``batch``, growing frame by frame) and then calls the caller's sinks, so a
  file write never delays the next frame's tracking.

The statistics (``LiveResult.stats``, diagnostics.json's ``live``) count the frames offered,
tracked and dropped (in the mailbox, and before it on the sensor's side) and give the latency
with its parts: capture to mailbox, waiting in the mailbox, tracking.

Sources (``--source``): ``kinect`` / ``kinect:N`` (device N, ``torchface.sensors.kinect``);
``fakenect:DIR`` replays DIR through the real libfreenect fakenect library in a child process
(fakenect paces itself at the recording's rate, like a sensor); anything else is a recording
(``open_source``): with ``--realtime`` it is paced at its timestamps (frames the tracker cannot
keep up with are dropped, as from a sensor); without, each frame waits until the tracker took
the previous one (no drops: the result equals ``batch`` on the same source).

Latency of a frame: from its capture (``extra["host_monotonic"]``, the clock when libfreenect
delivered it, for sensors; the moment the sensor thread released it, for recordings) to its
result. Stopping: the source's end, ``--seconds``, Ctrl-C (SIGINT: the loop stops, the
recorder writes what is queued, every file is closed and the final outputs are written), or a
source error (a stalled stream, a pulled cable: logged, the outputs and the recording up to
that point are finished and kept, and ``main`` exits 2).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import signal
import sys
import threading
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from torchface.errors import TorchfaceError
from torchface.sensors.frame import Frame, FrameSource
from torchface.tracking.config import TrackConfig

log = logging.getLogger(__name__)


class LiveError(TorchfaceError):
    """The live run ended because its source failed (the message says how); outputs are kept."""


@dataclass(frozen=True)
class LiveConfig:
    """source: ``kinect[:N]``, ``fakenect:DIR`` or a recording URI; rig; prior; out: OUTDIR (the
    batch files) or None; record: ``rec:`` recording folder to write or None; seconds: stop
    after this long (None: at the source's end or Ctrl-C); realtime: pace a recording at its
    timestamps; vmc / livelink: ``HOST[:PORT]`` to stream VMC / Live Link Face to; subject: the
    Live Link subject name; track: tracker config; threads: torch threads;
    record_queue: frames the recorder may fall behind before frames go unrecorded;
    record_fsync: fsync each recorded frame (crash safety against power loss, not just kills);
    timeout_s: a sensor must deliver a frame within this; status_every_s: status line period."""

    source: str
    rig: str
    prior: str | None = None
    out: Path | None = None
    record: Path | None = None
    seconds: float | None = None
    realtime: bool = False
    vmc: str | None = None
    livelink: str | None = None
    subject: str = "torchface"
    track: TrackConfig = field(default_factory=TrackConfig)
    threads: int = 1
    record_queue: int = 64
    record_fsync: bool = True
    timeout_s: float = 2.0
    status_every_s: float = 1.0


@dataclass
class LiveStatus:
    """The once-a-second status: over the last period, and totals."""

    elapsed_s: float
    fps: float
    latency_ms: float
    frames_in: int
    tracked: int
    dropped: int
    record_written: int
    record_dropped: int
    state: str

    def line(self) -> str:
        rec = (
            f", recorded {self.record_written} (unrecorded {self.record_dropped})"
            if self.record_written
            else ""
        )
        return (
            f"{self.elapsed_s:6.1f} s  {self.fps:5.1f} fps  latency {self.latency_ms:6.1f} ms  "
            f"tracked {self.tracked}/{self.frames_in}  dropped {self.dropped}{rec}  [{self.state}]"
        )


@dataclass
class LiveResult:
    stopped_by: str  # "end", "seconds", "interrupt" or "error"
    error: str | None
    stats: dict[str, Any]
    outputs: Any = None  # track.outputs.Outputs when out was given
    recording: Path | None = None


class Sink(Protocol):
    """A per-frame consumer of results."""

    def __call__(self, result: Any, frame: Frame) -> None: ...

    def close(self) -> None: ...


# ----------------------------------------------------------------------------------------------
# plumbing


class Mailbox:
    """One slot: ``put`` replaces an untaken item (counted in ``dropped``) unless ``wait``."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self.closed = False
        self.dropped = 0

    def put(self, item: Any, wait: bool = False) -> None:
        with self._cond:
            while wait and self._item is not None and not self.closed:
                self._cond.wait(0.1)
            if self._item is not None:
                self.dropped += 1
            self._item = item
            self._cond.notify_all()

    def get(self, timeout: float) -> Any:
        """The newest item, or None after ``timeout`` or when closed and empty."""
        with self._cond:
            if self._item is None and not self.closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()

    @property
    def done(self) -> bool:
        with self._cond:
            return self.closed and self._item is None


NICE = 10  # the recorder thread's priority below tracking (Linux)


class Recorder:
    """Writes frames to a ``rec:`` recording in its own thread (niced), from a bounded queue."""

    def __init__(self, path: Path, source: FrameSource, maxsize: int, fsync: bool, sensor: str) -> None:
        from torchface.sensors.recording import RecordingWriter

        self.path = Path(path)
        # uncompressed PNGs: level 1 costs ~3x the CPU and cannot keep up with 30 Hz beside tracking
        self.writer = RecordingWriter(
            self.path, source.intrinsics, sensor=sensor, fsync=fsync, png_compress_level=0
        )
        self._q: queue.Queue[Frame | None] = queue.Queue(maxsize=max(1, maxsize))
        self.written = 0
        self.dropped = 0
        self.error: str | None = None
        self._warned_at = 0.0
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()

    def offer(self, frame: Frame) -> None:
        if self.error is not None:
            self.dropped += 1
            return
        try:
            self._q.put_nowait(frame)
        except queue.Full:
            self.dropped += 1
            now = time.monotonic()
            if now - self._warned_at > 1.0:
                self._warned_at = now
                log.warning(
                    "recording %s: the disk cannot keep up (queue of %d full): %d frames not recorded so far",
                    self.path,
                    self._q.maxsize,
                    self.dropped,
                )

    def _run(self) -> None:
        # PNG encoding is CPU-bound (measured: the GIL is released, a process does no better):
        # on Linux this thread yields the CPU to tracking (nice +NICE), and falls behind instead
        with contextlib.suppress(AttributeError, OSError):
            os.setpriority(
                os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + NICE
            )
        while True:
            frame = self._q.get()
            if frame is None:
                return
            if self.error is not None:
                continue
            try:
                self.writer.write(frame)
                self.written += 1
            except (OSError, TorchfaceError) as e:
                self.error = f"recording {self.path}: writing frame {frame.index} failed: {e}"
                log.error("%s; recording stopped (tracking goes on)", self.error)

    def close(self) -> None:
        """Write every queued frame, then close the recording."""
        self._q.put(None)
        self._thread.join()
        self.writer.close()


class StreamSink:
    """Streams each result's weights and head pose through a sender (``VmcSender``,
    ``LiveLinkSender``), a lost frame holding the last tracked values; a frame the kernel
    refused is counted by the sender and logged."""

    def __init__(self, sender: Any) -> None:
        self.sender = sender
        self._held: tuple[np.ndarray, np.ndarray] | None = None

    @classmethod
    def vmc(cls, target: str, rig_names: list[str]) -> StreamSink:
        from torchface.stream.net import parse_host_port
        from torchface.stream.vmc import DEFAULT_PORT, VmcSender

        return cls(VmcSender(*parse_host_port(target, DEFAULT_PORT, "--vmc"), rig_names))

    @classmethod
    def livelink(cls, target: str, rig_names: list[str], subject: str) -> StreamSink:
        from torchface.stream.livelink import DEFAULT_PORT, LiveLinkSender
        from torchface.stream.net import parse_host_port

        host, port = parse_host_port(target, DEFAULT_PORT, "--livelink")
        return cls(LiveLinkSender(host, port, rig_names, subject=subject))

    def __call__(self, result: Any, frame: Frame) -> None:
        if result.weights is not None and result.cam_from_head is not None:
            pose = np.eye(4)
            pose[:3, :3] = result.cam_from_head.rotation.double().numpy()
            pose[:3, 3] = result.cam_from_head.translation.double().numpy()
            self._held = (result.weights.double().numpy(), pose)
        if self._held is None:  # nothing tracked yet: nothing to show
            return
        # a lost frame repeats the last tracked one, as export's replay and weights.csv do: the
        # receiver keeps getting frames at the sensor's rate
        self.sender.send_frame(*self._held, result.timestamp)

    def close(self) -> None:
        s = self.sender
        if s.send_errors:
            log.warning("%s: the kernel refused %d of %d frames (last: %s)", s.target.what, s.send_errors,
                        s.send_errors + s.frames_sent, s.target.last_error)  # fmt: skip
        s.close()


def _check_streams(cfg: LiveConfig) -> None:
    from torchface.stream import livelink, vmc
    from torchface.stream.net import parse_host_port

    if cfg.vmc:
        parse_host_port(cfg.vmc, vmc.DEFAULT_PORT, "--vmc")
    if cfg.livelink:
        parse_host_port(cfg.livelink, livelink.DEFAULT_PORT, "--livelink")
        livelink.check_subject(cfg.subject)


class OutputThread:
    """Runs the result files' writer and the caller's sinks in their own thread, in that order
    per frame, so that tracking never waits for a file write (a flush can stall behind the
    recorder's fsyncs on the same disk). Frames go through an unbounded FIFO: a result is small
    (weights and a pose), and a stalled disk delays the files, not the tracker; a backlog is
    logged. A sink's exception stops the thread and is raised in the tracking thread by
    ``check`` (the run then fails as it would have in series); ``close`` writes what is queued.

    Crash safety is the writer's own (``track.outputs``): a frame counts as written once its
    diagnostics line is down; a kill loses only the results still queued here.
    """

    BACKLOG_WARNING = 30  # queued results (a second at 30 Hz) before the backlog is logged

    def __init__(self, writer: Any, sinks: list[Sink]) -> None:
        self.writer = writer
        self.sinks = sinks
        self._q: queue.SimpleQueue[tuple[Any, Frame] | None] = queue.SimpleQueue()
        self.error: BaseException | None = None
        self.written = 0
        self.max_backlog = 0
        self._warned = False
        self._thread = threading.Thread(target=self._run, name="outputs", daemon=True)
        self._thread.start()

    def __call__(self, result: Any, frame: Frame) -> None:
        self._q.put((result, frame))
        backlog = self._q.qsize()
        self.max_backlog = max(self.max_backlog, backlog)
        if backlog > self.BACKLOG_WARNING and not self._warned:
            self._warned = True
            log.warning("the result files are %d frames behind tracking (a slow disk?)", backlog)

    def check(self) -> None:
        """Raise the output thread's error here, once."""
        if self.error is not None:
            e, self.error = self.error, None
            raise e

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            if self.error is not None:
                continue  # failed: the rest is dropped, the tracking thread raises the error
            result, frame = item
            try:
                if self.writer is not None:
                    self.writer.write(result)
                for sink in self.sinks:
                    sink(result, frame)
                self.written += 1
            except BaseException as e:  # raised in the tracking thread by check()
                self.error = e

    def close(self) -> None:
        """Write every queued result, stop the thread; the sinks are closed (not the writer)."""
        self._q.put(None)
        self._thread.join()
        for sink in self.sinks:
            sink.close()


# ----------------------------------------------------------------------------------------------
# the loop


def run(
    cfg: LiveConfig,
    stop: threading.Event | None = None,
    on_status: Callable[[LiveStatus], None] | None = None,
    sinks: list[Sink] | None = None,
) -> LiveResult:
    """Track ``cfg.source`` live until its end, ``cfg.seconds``, ``stop`` being set or Ctrl-C.

    sinks: more per-frame consumers, called in the output thread after the OUTDIR writer
    (``OutputThread``). Returns how the run ended and its statistics (also in diagnostics.json
    under ``live``).
    """
    import torch

    from torchface.tracking.tracker import open_tracker
    from track.outputs import ResultWriter
    from track.rig_record import rig_identity, write_adapted_rig

    t_wall0 = time.perf_counter()
    stop = stop or threading.Event()
    _check_streams(cfg)  # a bad --vmc / --livelink / --subject fails before the tracker loads
    # the detector's libraries and model (OpenCV) load beside the tracker's set-up, and are
    # there before the sensor starts: at the first detection they would take 0.3-1 s while the
    # sensor delivers, every frame of it dropped
    from track.batch import preload_detector

    preloading = preload_detector()
    tracker = open_tracker(cfg.rig, cfg.prior, cfg.track)
    rig = tracker.rig
    preloading.join()
    streams: list[Sink] = []  # UDP sends: on the tracking thread, the lowest latency
    writer = None
    recorder = None
    outputs: OutputThread | None = None
    from torchface.sensors.sources import open_live_source

    src, is_live = open_live_source(cfg.source, cfg.timeout_s)
    if is_live or cfg.realtime:
        # frames that do not wait: an adaptation update's rig is taken up at the first frame
        # after it has finished, so that the frame loop never waits for one (a lockstep replay
        # takes it up at its fixed frame, as batch does, and gives batch's results)
        tracker.adaptation_stage.background = True
    # landmarks in their own thread beside the tracker, one frame ahead (latency): if it falls
    # behind, the sensor side drops frames and counts them, nothing queues up
    from torchface.landmarks.source import LandmarkSource, with_landmarks

    src = with_landmarks(src, enabled=cfg.track.expression.landmarks.enabled, ahead=1)
    try:  # outputs only once the source is open; a refused recording folder closes it again
        if cfg.vmc:
            streams.append(StreamSink.vmc(cfg.vmc, list(rig.names)))
        if cfg.livelink:
            streams.append(StreamSink.livelink(cfg.livelink, list(rig.names), cfg.subject))
        if cfg.record is not None:
            recorder = Recorder(
                Path(cfg.record), src, cfg.record_queue, cfg.record_fsync, f"torchface live: {cfg.source}"
            )
        if cfg.out is not None:
            writer = ResultWriter(
                cfg.out, list(rig.names), cfg.source, cfg.rig, cfg.prior, cfg.track, rig_identity(rig)
            )
        if writer is not None or sinks:
            outputs = OutputThread(writer, list(sinks or []))
    except BaseException:
        src.close()
        if recorder is not None:
            recorder.close()
        for sink in streams:
            sink.close()
        if writer is not None:
            writer.close()
        raise
    mailbox = Mailbox()
    counters = {"frames_in": 0}
    sensor_error: list[str] = []
    paced = not is_live and cfg.realtime
    lockstep = not is_live and not cfg.realtime

    def sensor() -> None:
        t0 = ts0 = 0.0
        try:
            for frame in src:
                if stop.is_set():
                    return
                if paced:
                    if counters["frames_in"] == 0:
                        t0, ts0 = time.time(), frame.timestamp
                    delay = t0 + (frame.timestamp - ts0) - time.time()
                    if delay > 0 and stop.wait(delay):
                        return
                now = time.monotonic()
                captured = float(frame.extra.get("host_monotonic", now)) if is_live else now
                counters["frames_in"] += 1
                mailbox.put((frame, captured, now), wait=lockstep)
                if recorder is not None:  # after the hand-over: the tracker has the frame first
                    recorder.offer(frame)
        except Exception as e:  # a source error ends the run; the main thread reports it
            if not stop.is_set():
                sensor_error.append(str(e) if isinstance(e, TorchfaceError) else f"{type(e).__name__}: {e}")
        finally:
            mailbox.close()

    threads_before = torch.get_num_threads()
    torch.set_num_threads(max(1, cfg.threads))
    latencies = array("d")  # compact: a live run of hours tracks 10^5 frames
    # where a frame's latency goes: capture -> in the mailbox (the sensor's hand-over: the
    # reader process, the pipe), mailbox -> taken by the tracker (waiting for the previous
    # frame's tracking), tracking itself
    to_mailbox, in_mailbox, tracking = array("d"), array("d"), array("d")
    window: list[tuple[float, float]] = []  # (done time, latency ms) of the last period
    tracked = 0
    state = "starting"
    stopped_by = "end"
    t_first = t_last = 0.0
    dropped_at_start = 0
    th = threading.Thread(target=sensor, name="sensor", daemon=True)
    t_start = time.monotonic()
    next_status = t_start + cfg.status_every_s
    last_status = [t_start]

    def status(now: float) -> LiveStatus:
        lat = [v for _, v in window]
        # over the time since the last line: checked between frames, a period runs a frame long
        period = max(now - last_status[0], 1e-9)
        last_status[0] = now
        return LiveStatus(
            elapsed_s=now - t_start,
            fps=len(window) / period,
            latency_ms=float(np.median(lat)) if lat else float("nan"),
            frames_in=counters["frames_in"],
            tracked=tracked,
            dropped=mailbox.dropped,
            record_written=recorder.written if recorder else 0,
            record_dropped=recorder.dropped if recorder else 0,
            state=state,
        )

    try:
        th.start()
        while True:
            now = time.monotonic()
            if now >= next_status:
                st = status(now)
                (on_status or (lambda s: log.info("%s", s.line())))(st)
                window.clear()
                next_status = now + cfg.status_every_s
            if stop.is_set():
                stopped_by = "interrupt"
                break
            if cfg.seconds is not None and now - t_start >= cfg.seconds:
                stopped_by = "seconds"
                break
            item = mailbox.get(timeout=0.05)
            if item is None:
                if mailbox.done:
                    stopped_by = "error" if sensor_error else "end"
                    break
                continue
            frame, captured, posted = item
            taken = time.monotonic()
            r = tracker.process(frame)
            done = time.monotonic()
            lat_ms = (done - captured) * 1e3
            latencies.append(lat_ms)
            to_mailbox.append((posted - captured) * 1e3)
            in_mailbox.append((taken - posted) * 1e3)
            tracking.append((done - taken) * 1e3)
            if tracked == 0:
                t_first = time.monotonic()
                # the first frame costs the most (detection, a multi-start fit): what the
                # mailbox replaced meanwhile is the start's, apart from steady-state drops
                dropped_at_start = mailbox.dropped
            window.append((time.monotonic(), lat_ms))
            tracked += 1
            t_last = time.monotonic()
            state = r.status
            for sink in streams:
                sink(r, frame)
            if outputs is not None:
                outputs.check()  # a failed write fails the run, as it would in this thread
                outputs(r, frame)
    except KeyboardInterrupt:
        stopped_by = "interrupt"
    finally:
        stop.set()
        mailbox.close()
        th.join(timeout=cfg.timeout_s + 1.0)
        src.close()
        th.join(timeout=2.0)
        torch.set_num_threads(threads_before)
        if recorder is not None:
            recorder.close()
        for sink in streams:
            sink.close()
        if outputs is not None:
            outputs.close()  # every tracked frame's result written, then the sinks closed
        if writer is not None and sys.exc_info()[0] is not None:
            writer.close()  # failing: keep the partial files as they are
    if outputs is not None and outputs.error is not None:  # failed after the last frame's check
        if writer is not None:
            writer.close()  # the partial files stay as they are
        outputs.check()

    duration = time.monotonic() - t_start
    lat = np.asarray(latencies)
    try:  # a wrapper passes its source's info() on, and raises AttributeError without one
        source_info = src.info() if hasattr(src, "info") else {}
    except AttributeError:
        source_info = {}
    sensor_dropped = int(source_info.get("counter_gaps") or 0) + int(
        source_info.get("dropped_in_reader") or 0
    )
    offered = counters["frames_in"] + sensor_dropped
    stats: dict[str, Any] = {
        "source": cfg.source,
        "live_source": is_live,
        "paced": "sensor" if is_live else ("timestamps" if paced else "lockstep (no drops)"),
        "stopped_by": stopped_by,
        "error": sensor_error[0] if sensor_error else None,
        "duration_s": round(duration, 3),
        "frames_in": counters["frames_in"],
        "tracked": tracked,
        "dropped": mailbox.dropped,
        "dropped_before_first_result": dropped_at_start,
        # frames the sensor side lost before they reached us (libfreenect replaced them, or the
        # reader's newest-wins hand-over did): counter gaps in the delivered sequence
        "sensor_dropped": sensor_dropped,
        "dropped_share": round((mailbox.dropped + sensor_dropped) / offered, 4) if offered else 0.0,
        # results per second from the first result to the last (the start's detection excluded)
        "fps": round((tracked - 1) / (t_last - t_first), 3) if tracked > 1 and t_last > t_first else 0.0,
        "latency_ms": _spread(lat),
        # the latency's parts (they add up to it frame by frame)
        "latency_parts_ms": {
            "capture_to_mailbox": _spread(np.asarray(to_mailbox)),
            "in_mailbox": _spread(np.asarray(in_mailbox)),
            "tracking": _spread(np.asarray(tracking)),
        },
        "outputs_max_backlog": outputs.max_backlog if outputs is not None else None,
        "depth_mode": source_info.get("depth_mode"),
        "recording": str(cfg.record) if cfg.record is not None else None,
        "record_written": recorder.written if recorder else None,
        "record_dropped": recorder.dropped if recorder else None,
        "record_error": recorder.error if recorder else None,
    }
    written = None
    if writer is not None:
        skipped = [str(s) for s in getattr(src, "skipped", [])]
        fps = float(getattr(src, "fps", 0.0)) or 30.0
        adaptation = write_adapted_rig(tracker, writer.out)
        extra: dict[str, Any] = {"live": stats}
        if isinstance(src, LandmarkSource):
            extra["landmarks"] = src.stats()
        if adaptation is not None:
            extra["adaptation"] = adaptation
        written = writer.finish(fps=fps, wall_s=time.perf_counter() - t_wall0, skipped=skipped, extra=extra)
    log.info(
        "live: %s after %.1f s: tracked %d of %d frames, %d dropped, latency median %s ms",
        stopped_by,
        duration,
        tracked,
        counters["frames_in"],
        mailbox.dropped,
        stats["latency_ms"]["median"],
    )
    return LiveResult(stopped_by, stats["error"], stats, written, cfg.record)


def _spread(a: np.ndarray) -> dict[str, float | None]:
    """median, p95 and max of ``a`` (milliseconds), None when empty."""
    if not a.size:
        return {"median": None, "p95": None, "max": None}
    return {"median": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "max": round(float(a.max()), 3)}  # fmt: skip


# ----------------------------------------------------------------------------------------------
# CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    from torchface.cli_common import add_adapt_flag

    p.add_argument(
        "--source",
        required=True,
        help="kinect (or kinect:N), fakenect:DIR (replay through libfreenect's fakenect), or a recording",
    )
    p.add_argument("--rig", required=True, help="rig file (.npz) or 'default'")
    p.add_argument("--prior", default=None, help="animation prior file (for the expression fit)")
    p.add_argument("--out", default=None, help="output folder: the same files as batch")
    p.add_argument("--record", default=None, help="also record every frame to this rec: folder")
    p.add_argument("--seconds", type=float, default=None, help="stop after this many seconds")
    p.add_argument("--realtime", action="store_true", help="pace a recording at its timestamps")
    p.add_argument(
        "--vmc", default=None, metavar="HOST[:PORT]", help="stream VMC over OSC (default port 39539)"
    )
    p.add_argument("--livelink", default=None, metavar="HOST[:PORT]",
                   help="stream Live Link Face to Unreal (default port 11111)")  # fmt: skip
    p.add_argument("--subject", default="torchface", help="Live Link subject name (default torchface)")
    p.add_argument("--config", default=None, help="tracker config YAML (default values: configs/track.yaml)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key")
    add_adapt_flag(p)
    p.add_argument("--threads", type=int, default=1, help="torch threads while tracking")
    p.add_argument("--timeout", type=float, default=2.0, help="a sensor frame must come within this (s)")
    p.add_argument("--no-fsync", action="store_true", help="do not fsync each recorded frame")


def main(args: argparse.Namespace) -> int:
    from torchface.cli_common import track_overrides
    from torchface.tracking.config import load_config

    cfg = LiveConfig(
        source=args.source,
        rig=args.rig,
        prior=args.prior,
        out=Path(args.out) if args.out else None,
        record=Path(args.record) if args.record else None,
        seconds=args.seconds,
        realtime=args.realtime,
        vmc=args.vmc,
        livelink=args.livelink,
        subject=args.subject,
        track=load_config(args.config, track_overrides(args)),
        threads=args.threads,
        timeout_s=args.timeout,
        record_fsync=not args.no_fsync,
    )
    stop = threading.Event()

    def on_sigint(signum: int, frame: Any) -> None:
        if stop.is_set():  # a second Ctrl-C: stop now
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        print("stopping (Ctrl-C again to abort)...", file=sys.stderr)
        stop.set()

    previous = signal.signal(signal.SIGINT, on_sigint)
    previous_term = signal.signal(signal.SIGTERM, on_sigint)
    try:
        res = run(cfg, stop=stop, on_status=lambda s: print(s.line(), file=sys.stderr, flush=True))
    finally:
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
    s = res.stats
    print(
        f"live ({res.stopped_by}): tracked {s['tracked']} of {s['frames_in']} frames "
        f"in {s['duration_s']:.1f} s, "
        f"{s['dropped']} dropped, {s['fps']:.1f} fps, latency median {s['latency_ms']['median']} ms, "
        f"p95 {s['latency_ms']['p95']} ms"
    )
    if res.recording is not None:
        print(
            f"  recording: {res.recording} ({s['record_written']} frames, {s['record_dropped']} unrecorded)"
        )
    if res.outputs is not None:
        for path in (
            res.outputs.poses,
            res.outputs.weights,
            res.outputs.weights_rig,
            res.outputs.diagnostics,
        ):
            print(f"  {path}")
    if res.error:
        print(f"torchface-track live: error: {res.error}", file=sys.stderr)
        return 2
    return 0
