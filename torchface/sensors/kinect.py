"""Kinect v1 through libfreenect (the ``freenect`` binding's sync API), live or from fakenect.

``KinectSource`` reads the device in this process; ``KinectProcessSource`` runs the same code in
a child process (``python -m torchface.sensors.kinect``) and passes frames back over a pipe,
which is how the live commands read both a device (``kinect``: libfreenect's printed lines are
captured there) and a fakenect replay: fakenect is selected by ``LD_LIBRARY_PATH``/``LD_PRELOAD``
(``torchface.sensors.fakenect.fakenect_env``), dynamic-linker variables that only take effect
when a process starts (``fakenect_replay_source(dir)`` does this).

Depth modes (``depth=``):

- ``registered``: ``freenect.DEPTH_REGISTERED``, uint16 millimetres already registered to the
  colour image by libfreenect (its registration tables from the device's calibration); -> metres.
- ``disparity``: ``freenect.DEPTH_11BIT`` raw disparity in the IR camera's frame, converted with
  the generic Kinect v1 model of ``torchface.sensors.fakenect`` (``disparity_to_metres``); NOT
  registered to colour. Debian's fakenect (0.5.3) replays only this mode (it asserts on others).
- ``auto`` (default): ``disparity`` when ``FAKENECT_PATH`` is set (a fakenect replay), else
  ``registered``. ``info()["depth_mode"]`` says which was used.

Frames: ``color`` (480, 640, 3) uint8 RGB (``freenect.VIDEO_RGB``), ``depth`` (480, 640) float32
metres (0 = invalid), ``intrinsics`` the Kinect v1 default (fx = fy = 525, cx = 319.5, cy = 239.5)
unless given, or a fakenect recording's ``intrinsics.json`` sidecar. ``extra`` holds ``counter``
and ``rgb_counter`` (the device's uint32 frame timestamps that libfreenect returns) and
``host_time`` (host clock, seconds, when the depth frame arrived: the wall clock at the source's
start plus the monotonic clock since, so it never steps back) and ``host_monotonic`` (the
system-wide monotonic clock then, comparable across processes). ``timestamp`` is
``host_time`` from a device; in a fakenect replay it is the recording's own time of that frame
(from ``INDEX.txt``, matched by counter), so that a replay has the timestamps of the recording.

Pairing: the sync API hands out the newest frame of each stream, blocking until one arrives.
From a device, each depth frame is paired with the next colour frame read after it (both run at
30 Hz). In a fakenect replay depth and colour carry the same counter, and a pair is emitted only
when both counters agree (the first colour frame is always missed: it plays before the colour
stream starts). Counter gaps (frames libfreenect replaced before we read them) are counted in
``info()["counter_gaps"]``.

Stopping: after ``max_frames``; in a fakenect replay after the recording's last frame; and with
a ``SourceError`` when no frame arrives within ``timeout_s`` (``start_timeout_s`` for the first
one) -- a stalled stream or a pulled cable -- or libfreenect reports an error. The sync calls
block inside C (releasing the GIL), so they run in a daemon thread that hands the newest frame
over (``dropped_in_reader`` counts the replaced ones) and the iterator waits with the timeout.

The end of a fakenect replay: Debian's fakenect (0.5.3) does not loop. At the end of INDEX.txt
its ``freenect_process_events`` returns -1, and libfreenect_sync's runloop thread then stops the
streams and frees the device's state -- its frame buffers and the mutexes and condition variables
that a ``sync_get_depth``/``sync_get_video`` caller may be waiting on at that moment (and the
next call finds no device, sets up a new one and waits forever). A reader in the sync API then
touches freed memory: the replay lost its last frame or two (the wait never woke), the child
died by SIGSEGV, or glibc aborted it (``free(): corrupted unsorted chunks``), more often the
busier the machine. So fakenect never reaches the end here: it replays a view of the recording
(``replay_view``: a temporary folder of links to the recording's files, whose INDEX.txt has one
more line, far in the future), sleeps on that line while the last real frame is read, and the
process exits with it still asleep.

Without a device: ``start()`` (the first frame, before anything is written) fails with one
message. For a device (not a replay) the USB bus is checked first
(``torchface.sensors.devices.check_camera``: none plugged in, fewer than ``index + 1``, no
permission), so libfreenect's own lines are only seen when it fails on a device that is there;
``KinectProcessSource`` captures the child's output and puts those lines in its error message.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import select
import shutil
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

import numpy as np

from torchface.errors import MissingExtraError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import SourceError
from torchface.sensors.fakenect import FRAME_H, FRAME_W, FakenectSource, disparity_to_metres, fakenect_env
from torchface.sensors.frame import Frame, Skipped

log = logging.getLogger(__name__)

DEPTH_MODES = ("auto", "registered", "disparity")
KINECT_FPS = 30.0


def import_freenect() -> Any:
    """The ``freenect`` binding, or ``MissingExtraError`` naming the ``kinect`` extra."""
    try:
        import freenect
    except ImportError as e:
        if "freenect" not in str(e):
            raise SourceError(f"the freenect binding failed to load: {e}") from None
        raise MissingExtraError("freenect", "kinect", "reading a Kinect") from None
    return freenect


# the recording a replay was started for, once FAKENECT_PATH names its view (``replay_view``)
_RECORDING_ENV = "TORCHFACE_FAKENECT_RECORDING"


def _fakenect_dir() -> Path | None:
    p = os.environ.get(_RECORDING_ENV) or os.environ.get("FAKENECT_PATH")
    return Path(p) if p else None


_VIEW_PREFIX = "torchface-fakenect-"
_INDEX_LINE = re.compile(r"^([dra])-(\d+(?:\.\d*)?)-(\d+)\.(pgm|ppm|dump)$")
# how far past the recording's last line the view's extra line is (fakenect sleeps until then;
# its sleep takes whole seconds as an int): 115 days
_PARK_S = 1e7


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _sweep_views(tmp: Path) -> None:
    """Remove the views of processes that are gone (a reader killed before it cleaned up)."""
    for d in tmp.glob(f"{_VIEW_PREFIX}*"):
        pid = d.name[len(_VIEW_PREFIX) :].partition("-")[0]
        if pid.isdigit() and not _pid_alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)


def replay_view(recording: str | os.PathLike[str], tmp: str | os.PathLike[str] | None = None) -> Path:
    """A folder for ``FAKENECT_PATH`` that replays ``recording`` to its end without fakenect
    reaching the end of its index (module docstring): links to the recording's files, and an
    INDEX.txt of the recording's lines plus one accelerometer line ``_PARK_S`` later.

    Lines our reader skips (no fakenect name, a missing file: ``FakenectSource``) are left out:
    fakenect would exit(1) on a missing file, and take a blank line for the end. Made under
    ``tmp`` (default: the system's temporary folder), named by this process's id; whoever
    made it removes it once the replaying process has exited (``KinectProcessSource.close``),
    and views of dead processes are swept when the next one is made.
    """
    rec = Path(recording).resolve()
    root = Path(tmp) if tmp is not None else Path(tempfile.gettempdir())
    _sweep_views(root)
    view = Path(tempfile.mkdtemp(prefix=f"{_VIEW_PREFIX}{os.getpid()}-", dir=root))
    lines, last_t = [], 0.0
    for raw in (rec / "INDEX.txt").read_text(errors="replace").splitlines():
        name = raw.strip()
        m = _INDEX_LINE.match(name)
        if not m or not (rec / name).is_file():
            continue
        (view / name).symlink_to(rec / name)
        lines.append(name)
        last_t = max(last_t, float(m.group(2)))
    park = f"a-{last_t + _PARK_S:f}-0.dump"
    (view / park).write_bytes(bytes(12))  # a freenect_raw_tilt_state of zeros, never delivered
    lines.append(park)
    (view / "INDEX.txt").write_text("\n".join(lines) + "\n")
    return view


class KinectSource:
    """A Kinect v1 (or a fakenect replay, in a process started with ``fakenect_env``).

    index: device number (0 = first)
    depth: ``auto``, ``registered`` or ``disparity`` (module docstring)
    timeout_s: a frame must arrive within this, else ``SourceError`` (stall / unplugged)
    start_timeout_s: the same for the first frame (the device takes a moment to start)
    max_frames: stop after this many frames (None: until stopped, or the replay's end)
    intrinsics: of the registered pair (default: Kinect v1, or a replay's ``intrinsics.json``)
    """

    def __init__(
        self,
        index: int = 0,
        depth: str = "auto",
        timeout_s: float = 2.0,
        start_timeout_s: float = 10.0,
        max_frames: int | None = None,
        intrinsics: Intrinsics | None = None,
    ) -> None:
        if depth not in DEPTH_MODES:
            raise TorchfaceError(f"depth: expected one of {DEPTH_MODES}, got {depth!r}")
        if not timeout_s > 0 or not start_timeout_s > 0:
            raise TorchfaceError(
                f"timeout_s, start_timeout_s: expected > 0, got {timeout_s}, {start_timeout_s}"
            )
        self.device_index = int(index)
        self.timeout_s, self.start_timeout_s = float(timeout_s), float(start_timeout_s)
        self.max_frames = max_frames
        self.skipped: list[Skipped] = []
        self.fakenect = _fakenect_dir()
        self._times: dict[int, float] = {}  # fakenect: counter -> recording time
        self._last_counter: int | None = None
        self.fps = KINECT_FPS
        intrinsics_source = "given" if intrinsics is not None else "default (Kinect v1)"
        if self.fakenect is not None:
            rec = FakenectSource(self.fakenect)  # reads INDEX.txt only
            self._times = {int(e.data["counter"]): e.timestamp for e in rec.entries}
            self._last_counter = max(self._times) if self._times else None
            self.fps = rec.fps or KINECT_FPS
            if intrinsics is None:
                intrinsics, intrinsics_source = rec.intrinsics, f"fakenect recording: {rec.intrinsics_source}"
            rec.close()
        self.intrinsics = intrinsics or Intrinsics.kinect_v1()
        self.intrinsics_source = intrinsics_source
        if depth == "auto":
            depth = "disparity" if self.fakenect is not None else "registered"
        if depth == "registered" and self.fakenect is not None:
            raise SourceError(
                f"depth='registered': Debian's fakenect (replaying {self.fakenect}) has 11-bit disparity "
                "only; use depth='disparity' or 'auto'"
            )
        if (self.intrinsics.width, self.intrinsics.height) != (FRAME_W, FRAME_H):
            raise SourceError(f"intrinsics: the Kinect streams {FRAME_W}x{FRAME_H}, got {self.intrinsics}")
        self.depth_mode = depth
        self._fn = import_freenect()
        self._fmt = self._fn.DEPTH_REGISTERED if depth == "registered" else self._fn.DEPTH_11BIT
        # newest-wins hand-over: the reader never waits for the consumer (libfreenect must be
        # drained promptly; a fakenect replay read late stalls before its end), so an untaken
        # frame is replaced by the next one and counted in ``dropped_in_reader``
        self._items: deque[tuple[str, Any]] = deque()
        self._cond = threading.Condition()
        self.dropped_in_reader = 0
        self.last_counter_read = -1
        self._wall0, self._mono0 = time.time(), time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_delivered = 0
        self.counter_gaps = 0
        self.fakenect_view: Path | None = None
        self._closed = False

    def start(self) -> None:
        """Start reading, and wait for the first frame (``start_timeout_s``).

        A source that cannot deliver fails here with one ``SourceError`` (for a device: the USB
        bus is checked first, ``devices.check_camera``), before its consumer has written anything.
        Iterating starts it if this was not called.
        """
        if self._closed:
            raise SourceError(f"Kinect {self.device_index}: source is closed")
        if self._thread is not None:
            return
        if self.fakenect is None:
            from torchface.sensors.devices import DeviceError, check_camera

            try:
                check_camera(self.device_index)
            except DeviceError as e:
                raise SourceError(str(e)) from None
        else:
            # before the first sync call: fakenect reads FAKENECT_PATH when it opens its index
            self.fakenect_view = replay_view(self.fakenect)
            os.environ[_RECORDING_ENV] = str(self.fakenect)
            os.environ["FAKENECT_PATH"] = str(self.fakenect_view)
        self._thread = threading.Thread(target=self._read_loop, name="kinect-reader", daemon=True)
        self._thread.start()
        got = self._get(self.start_timeout_s)
        if got is None:
            raise SourceError(
                f"Kinect {self.device_index}: no frame within {self.start_timeout_s:g} s of starting "
                "(the stream did not start)"
            )
        if got[0] == "error":
            raise SourceError(str(got[1]))
        with self._cond:  # back in front, for the iterator (the newest-wins rule still applies)
            self._items.appendleft(got)

    # -- the reader thread
    def _get_depth(self) -> tuple[np.ndarray, int, float]:
        got = self._fn.sync_get_depth(self.device_index, self._fmt)
        host = time.monotonic()
        if got is None:
            raise SourceError(
                f"Kinect {self.device_index}: libfreenect gave no depth frame: no device, it cannot be "
                "opened (permissions: see `torchface devices`), or it was unplugged"
            )
        # copy now: the binding's array wraps libfreenect_sync's buffer, which its thread refills
        return np.array(got[0], copy=True), int(got[1]), host

    def _get_video(self) -> tuple[np.ndarray, int]:
        got = self._fn.sync_get_video(self.device_index, self._fn.VIDEO_RGB)
        if got is None:
            raise SourceError(
                f"Kinect {self.device_index}: libfreenect gave no colour frame (unplugged or stopped)"
            )
        return np.array(got[0], copy=True), int(got[1])  # copied now, as the depth above

    def _read_loop(self) -> None:
        try:
            if self.fakenect is None:
                while not self._stop.is_set():
                    d, dc, host = self._get_depth()
                    v, vc = self._get_video()
                    self._put(("frame", (d, dc, v, vc, host)))
            else:
                self._read_replay()
        except SourceError as e:
            self._put(("error", str(e)))
        except Exception as e:  # a reader thread must not die silently
            self._put(("error", f"Kinect {self.device_index}: reader failed: {type(e).__name__}: {e}"))

    def _read_replay(self) -> None:
        # fakenect: depth and colour of a recorded frame share its counter; read whichever
        # stream is behind until both agree, emit, and stop at the recording's last counter
        last = -1
        depth: tuple[np.ndarray, int, float] | None = None
        video: tuple[np.ndarray, int] | None = None
        while not self._stop.is_set():
            if depth is None or depth[1] <= last or (video is not None and video[1] > depth[1]):
                depth = self._get_depth()
            else:
                video = self._get_video()
            if video is None or depth[1] != video[1] or depth[1] <= last:
                continue
            if last >= 0 and depth[1] > last + 1:
                self.counter_gaps += depth[1] - last - 1
            last = self.last_counter_read = depth[1]
            self._put(("frame", (depth[0], depth[1], video[0], video[1], depth[2])))
            if last == self._last_counter:
                self._put(("end", "the fakenect recording's last frame"))
                return

    def _put(self, item: tuple[str, Any]) -> None:
        with self._cond:
            if item[0] == "frame" and self._items and self._items[-1][0] == "frame":
                self._items.pop()
                self.dropped_in_reader += 1
            self._items.append(item)
            self._cond.notify_all()

    def _get(self, timeout: float) -> tuple[str, Any] | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items.popleft() if self._items else None

    # -- FrameSource
    def __iter__(self) -> Iterator[Frame]:
        if self._closed:
            raise SourceError(f"Kinect {self.device_index}: source is closed")
        self.start()
        while self.max_frames is None or self.frames_delivered < self.max_frames:
            wait = self.start_timeout_s if self.frames_delivered == 0 else self.timeout_s
            got = self._get(wait)
            if got is None and self._near_replay_end():
                log.warning(
                    "fakenect replay: the last %d frame(s) of %s never came (fakenect stops at the end of "
                    "its index); ending the replay after counter %d",
                    (self._last_counter or 0) - self.last_counter_read,
                    self.fakenect,
                    self.last_counter_read,
                )
                return
            if got is None:
                raise SourceError(
                    f"Kinect {self.device_index}: no frame within {wait:g} s after frame "
                    f"{self.frames_delivered} (stream stalled, or the device was unplugged)"
                )
            kind, payload = got
            if kind == "end":
                log.info(
                    "Kinect %d: %s: stopping after %d frames",
                    self.device_index,
                    payload,
                    self.frames_delivered,
                )
                return
            if kind == "error":
                raise SourceError(str(payload))
            yield self._frame(*payload)

    def _near_replay_end(self) -> bool:
        # a guard, not the normal end (fakenect never reaches the end of its index here: module
        # docstring): a stall within 2 frames of the recording's end is its end
        return (
            self.fakenect is not None
            and self._last_counter is not None
            and self.last_counter_read >= self._last_counter - 2
        )

    def _frame(self, d: np.ndarray, dc: int, v: np.ndarray, vc: int, host: float) -> Frame:
        if d.shape != (FRAME_H, FRAME_W) or v.shape != (FRAME_H, FRAME_W, 3):
            raise SourceError(
                f"Kinect {self.device_index}: frame {self.frames_delivered}: depth {d.shape}, colour "
                f"{v.shape}; expected ({FRAME_H}, {FRAME_W}) and ({FRAME_H}, {FRAME_W}, 3)"
            )
        if self.depth_mode == "registered":
            depth = d.astype(np.float32) / np.float32(1000.0)  # mm, 0 = no reading
        else:
            depth = disparity_to_metres(d)
        wall = self._wall0 + (host - self._mono0)
        t = self._times.get(dc, wall) if self.fakenect is not None else wall
        extra = {"counter": dc, "rgb_counter": vc, "host_time": wall, "host_monotonic": host}
        f = Frame(
            t,
            np.ascontiguousarray(v, dtype=np.uint8),
            depth,
            self.intrinsics,
            self.frames_delivered,
            None,
            extra,
        )
        self.frames_delivered += 1
        return f

    def info(self) -> dict[str, Any]:
        mode = (
            "registered: DEPTH_REGISTERED millimetres, registered to colour by libfreenect"
            if self.depth_mode == "registered"
            else "disparity: DEPTH_11BIT converted by z = 1 / (-0.0030711016 d + 3.3309495161), "
            "not registered to colour"
        )
        return {
            "format": "kinect",
            "device_index": self.device_index,
            "fakenect": str(self.fakenect) if self.fakenect is not None else None,
            "fakenect_view": str(self.fakenect_view) if self.fakenect_view is not None else None,
            "depth_mode": mode,
            "frames": None,
            "frames_delivered": self.frames_delivered,
            "counter_gaps": self.counter_gaps,
            "dropped_in_reader": self.dropped_in_reader,
            "last_counter": self._last_counter,
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "fps": self.fps,
            "intrinsics": self.intrinsics.as_dict(),
            "intrinsics_source": self.intrinsics_source,
            "timestamps": "fakenect recording time (by counter)"
            if self.fakenect
            else "host wall clock at arrival",
            "skipped": [],
            "segments": None,
        }

    def close(self) -> None:
        """Stop the reader thread and libfreenect's streams (a fakenect replay: see below)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        th = self._thread
        if th is not None:
            th.join(timeout=max(1.0, 2.0 / self.fps))
        if th is None:
            return
        if self.fakenect is not None:
            # sync_stop() joins the runloop thread, which sleeps on the view's last line
            log.debug("fakenect replay: freenect.sync_stop() skipped (fakenect sleeps past the end)")
            return
        stopper = threading.Thread(target=self._fn.sync_stop, name="kinect-stop", daemon=True)
        stopper.start()
        stopper.join(timeout=3.0)
        if stopper.is_alive():
            log.warning("Kinect %d: freenect.sync_stop() did not return within 3 s", self.device_index)

    def __enter__(self) -> KinectSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# the same source in a child process (fakenect needs LD_PRELOAD at process start)

_MSG = struct.Struct("<cI")  # kind, payload length


def _send(out: IO[bytes], kind: bytes, meta: dict[str, Any], *arrays: np.ndarray) -> None:
    head = json.dumps(meta).encode()
    parts = [np.ascontiguousarray(a).data.cast("B") for a in arrays]  # views: no copies
    out.write(_MSG.pack(kind, len(head)) + head + struct.pack("<I", sum(len(p) for p in parts)))
    for p in parts:
        out.write(p)
    out.flush()


# F_SETPIPE_SZ (Linux): a pipe holds 64 KiB by default, so a 2.1 MB frame crossed in ~33 reads,
# each needing the GIL back from the tracking thread (up to its 5 ms switch interval each, under
# load): with 1 MiB (the unprivileged maximum) it crosses in 3
_F_SETPIPE_SZ = 1031
PIPE_BYTES = 1 << 20


def _grow_pipe(fd: int) -> None:
    try:
        import fcntl

        limit = int(Path("/proc/sys/fs/pipe-max-size").read_text())
        fcntl.fcntl(fd, _F_SETPIPE_SZ, min(PIPE_BYTES, limit))
    except (ImportError, OSError, ValueError):  # not Linux, or refused: the default pipe works
        pass


def _line_buffered_stdout() -> None:
    # libfreenect and fakenect printf() to C's stdout, fully buffered on a pipe: line by line
    # instead, so each line reaches the parent as it is printed, not at exit (never, at _exit)
    try:
        import ctypes

        libc = ctypes.CDLL(None)
        libc.setvbuf(ctypes.c_void_p.in_dll(libc, "stdout"), None, 1, 0)  # 1 = _IOLBF
    except (OSError, AttributeError, ValueError):
        pass


def _flush_c_stdio() -> None:
    with contextlib.suppress(OSError, AttributeError):
        import ctypes

        ctypes.CDLL(None).fflush(None)


LOG_PREFIX = "kinect reader: "


def serve(argv: list[str] | None = None) -> int:
    """Child side: run ``KinectSource`` and write its frames to the original stdout.

    The first message (``I``, the source's info) is sent once the first frame has arrived, so
    the parent's constructor returns an open source or raises. The child's stderr (and its fd 1,
    where libfreenect prints) carry log lines prefixed ``LOG_PREFIX`` and libfreenect's own.
    """
    import argparse

    p = argparse.ArgumentParser(prog="python -m torchface.sensors.kinect")
    p.add_argument("--index", type=int, default=0)
    p.add_argument("--depth", choices=DEPTH_MODES, default="auto")
    p.add_argument("--timeout", type=float, default=2.0)
    p.add_argument("--start-timeout", type=float, default=10.0)
    p.add_argument("--max-frames", type=int, default=None)
    args = p.parse_args(argv)
    # the protocol owns the original stdout; libfreenect/fakenect print to fd 1, so fd 1 -> stderr
    out = os.fdopen(os.dup(1), "wb", buffering=1 << 20)
    os.dup2(2, 1)
    _line_buffered_stdout()
    logging.basicConfig(level=logging.WARNING, format=f"{LOG_PREFIX}%(levelname)s %(message)s")
    code = 0
    try:
        src = KinectSource(args.index, args.depth, args.timeout, args.start_timeout, args.max_frames)
        src.start()
        _send(out, b"I", src.info())
        for f in src:
            meta = {"timestamp": f.timestamp, "index": f.index, **f.extra}
            _send(out, b"F", meta, f.color, f.depth.astype(np.float32))
        _send(out, b"Z", src.info())
    except (TorchfaceError, MissingExtraError) as e:
        with contextlib.suppress(BrokenPipeError, OSError):
            _send(out, b"E", {"message": str(e)})
        code = 3
    except BrokenPipeError:
        code = 0  # the reading process went away
    with contextlib.suppress(BrokenPipeError, OSError):
        out.flush()
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()
        sys.stderr.flush()
    _flush_c_stdio()
    # never sync_stop/exit normally: libfreenect's runloop thread is asleep in fakenect (or
    # reading a device); _exit ends the process without waiting for it
    os._exit(code)


# libfreenect prints sentences without line ends ("...not disabled.Failed to open motor ..."):
# a new one starts after . ! ? or ] directly followed by a capital
_SENTENCE = re.compile(r"(?<=[.!?\]])(?=[A-Z])")


def summarize_library_output(lines: list[str], limit: int = 400) -> str:
    """libfreenect's printed lines as one line: sentences split apart, repeats dropped.

    >>> summarize_library_output(["Failed to open camera.Failed to open motor.", "Failed to open camera."])
    'Failed to open camera.; Failed to open motor.'
    """
    seen: list[str] = []
    for line in lines:
        for part in _SENTENCE.split(line):
            part = part.strip()
            if part and part not in seen:
                seen.append(part)
    text = "; ".join(seen)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class KinectProcessSource:
    """``KinectSource`` run in a child process with extra environment ``env``; frames over a pipe.

    env: variables for the child (e.g. ``fakenect_env(dir)``); the rest as ``KinectSource``.
    The constructor returns once the first frame has arrived, or raises ``SourceError`` (no
    device, no permission, libfreenect failed: one message, with what libfreenect printed). A
    child that dies or reports an error ends iteration with a ``SourceError``.

    The child's log lines are logged here at their level; libfreenect's printed lines at debug
    level, and kept for error messages. After ``close()``: ``exit_code`` (the child's) and
    ``stderr_text`` (everything it printed).
    """

    def __init__(
        self,
        env: dict[str, str] | None = None,
        index: int = 0,
        depth: str = "auto",
        timeout_s: float = 2.0,
        start_timeout_s: float = 10.0,
        max_frames: int | None = None,
    ) -> None:
        cmd = [sys.executable, "-m", "torchface.sensors.kinect", "--index", str(index), "--depth", depth]
        cmd += ["--timeout", str(timeout_s), "--start-timeout", str(start_timeout_s)]
        if max_frames is not None:
            cmd += ["--max-frames", str(max_frames)]
        self.skipped: list[Skipped] = []
        self.timeout_s = timeout_s + 5.0  # the child enforces the stall timeout; this is a backstop
        self._start_timeout = start_timeout_s + 60.0  # includes the child's interpreter start
        self.exit_code: int | None = None
        self._stderr: list[str] = []
        self._library_lines: list[str] = []
        self._finished = False
        self._view: str | None = None
        self._proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, **(env or {})}
        )
        assert self._proc.stdout is not None and self._proc.stderr is not None
        self._fd = self._proc.stdout.fileno()
        _grow_pipe(self._fd)
        self._stderr_thread = threading.Thread(
            target=self._read_stderr, args=(self._proc.stderr,), name="kinect-reader-stderr", daemon=True
        )
        self._stderr_thread.start()
        self._closed = False
        self.frames_delivered = 0
        try:
            kind, meta, _ = self._recv(self._start_timeout)
        except SourceError as e:  # a hung or broken child: never leave it running
            self.close()
            raise SourceError(self._with_library_output(str(e))) from None
        except BaseException:
            self.close()
            raise
        if kind == b"E":
            self.close()
            raise SourceError(self._with_library_output(str(meta["message"])))
        if kind != b"I":
            self.close()
            raise SourceError(f"Kinect reader process: expected its info first, got {kind!r}")
        self._info: dict[str, Any] = meta
        self._view = meta.get("fakenect_view")
        self.intrinsics = Intrinsics.from_dict(meta["intrinsics"])
        self.fps = float(meta["fps"])

    # -- the child's stderr
    def _read_stderr(self, stream: IO[bytes]) -> None:
        levels = logging.getLevelNamesMapping()
        for raw in stream:
            line = raw.decode(errors="replace").rstrip("\n")
            self._stderr.append(line)
            if line.startswith(LOG_PREFIX):
                level, _, message = line[len(LOG_PREFIX) :].partition(" ")
                log.log(
                    levels.get(level, logging.WARNING), "kinect reader (pid %d): %s", self._proc.pid, message
                )
            elif line.strip():
                self._library_lines.append(line)
                log.debug("libfreenect (pid %d): %s", self._proc.pid, line)

    def _with_library_output(self, message: str) -> str:
        # the child exits right after its error; its last lines come with the end of its stderr
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(timeout=5)
        self._stderr_thread.join(timeout=2)
        said = summarize_library_output(self._library_lines)
        return f"{message} (libfreenect: {said})" if said else message

    @property
    def stderr_text(self) -> str:
        return "\n".join(self._stderr)

    # -- frames
    def _read_exact(self, n: int, timeout: float) -> bytearray:
        buf = bytearray(n)
        view = memoryview(buf)
        got = 0
        deadline = time.monotonic() + timeout
        while got < n:
            left = deadline - time.monotonic()
            r, _, _ = select.select([self._fd], [], [], max(0.0, left))
            if not r:
                raise SourceError(
                    f"Kinect reader process (pid {self._proc.pid}): nothing for {timeout:g} s (hung?)"
                )
            k = os.readv(self._fd, [view[got:]])  # straight into place: no chunks to join
            if not k:
                try:
                    rc: int | str = self._proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    rc = "none (it closed its output but did not exit; killed)"
                raise SourceError(
                    f"Kinect reader process (pid {self._proc.pid}) ended with exit code {rc} "
                    f"after {self.frames_delivered} frames, without finishing its stream"
                )
            got += k
        return buf

    def _recv(self, timeout: float) -> tuple[bytes, dict[str, Any], bytearray]:
        kind, n = _MSG.unpack(self._read_exact(_MSG.size, timeout))
        meta = json.loads(self._read_exact(n, 10.0))
        (m,) = struct.unpack("<I", self._read_exact(4, 10.0))
        body = self._read_exact(m, 10.0) if m else bytearray()
        return kind, meta, body

    def __iter__(self) -> Iterator[Frame]:
        K = self.intrinsics
        H, W = K.height, K.width
        while not self._closed:
            wait = self._start_timeout if self.frames_delivered == 0 else self.timeout_s
            try:
                kind, meta, body = self._recv(wait)
            except SourceError as e:
                raise SourceError(self._with_library_output(str(e))) from None
            if kind == b"Z":
                self._info = meta
                self._finished = True
                return
            if kind == b"E":
                raise SourceError(self._with_library_output(str(meta["message"])))
            if kind != b"F" or len(body) != H * W * 7:
                raise SourceError(f"Kinect reader process: bad message {kind!r} of {len(body)} bytes")
            color = np.frombuffer(body, np.uint8, H * W * 3).reshape(H, W, 3)
            depth = np.frombuffer(body, np.float32, H * W, offset=H * W * 3).reshape(H, W)
            extra = {k: v for k, v in meta.items() if k not in ("timestamp", "index")}
            self.frames_delivered += 1
            yield Frame(float(meta["timestamp"]), color, depth, K, int(meta["index"]), None, extra)

    def info(self) -> dict[str, Any]:
        return {**self._info, "reader_pid": self._proc.pid}

    def close(self) -> None:
        """Stop the child and close the pipes: a child that finished its stream exits by itself
        (waited for up to 5 s), any other is terminated, then killed. Then ``exit_code`` is set
        and a fakenect replay's view folder (``replay_view``) removed."""
        if self._closed:
            return
        self._closed = True
        if self._finished:
            with contextlib.suppress(subprocess.TimeoutExpired):
                self._proc.wait(timeout=5)
        if self._proc.poll() is None:
            self._proc.terminate()
            try:
                self._proc.wait(timeout=3)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=3)
        self.exit_code = self._proc.returncode
        self._stderr_thread.join(timeout=2)
        for stream in (self._proc.stdout, self._proc.stderr):
            if stream is not None:
                stream.close()
        if self._view:  # only now: the child's fakenect opened its files until it died
            shutil.rmtree(self._view, ignore_errors=True)

    def __enter__(self) -> KinectProcessSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def fakenect_replay_source(recording_dir: str | os.PathLike[str], **options: Any) -> KinectProcessSource:
    """Replay a fakenect recording through the real libfreenect fakenect library, at its own rate.

    options: as ``KinectSource`` (``timeout_s``, ``max_frames``...). Raises
    ``FakenectUnavailableError`` when Debian's fakenect or a C compiler for its stub is missing.
    """
    return KinectProcessSource(env=fakenect_env(recording_dir), **options)


if __name__ == "__main__":
    raise SystemExit(serve())
