"""Read a frame source ahead of its consumer, in a thread.

``PrefetchSource(source, ahead)`` iterates ``source`` in a reader thread that keeps up to
``ahead`` decoded frames waiting, so that reading and decoding the next frames overlaps the
consumer's work on the current one. The overlap is real parallelism, not just hidden latency:
the PNG/JPEG decoders (Pillow, OpenCV), file reads and the numpy conversions of the readers
release the GIL, and so do torch's operators on the consumer's side.

What the consumer sees is what iterating ``source`` directly gives:

- the same frames in the same order (one reader, one FIFO), and the same end;
- an exception of the reader (a stalled sensor, a recording none of whose frames decode) is
  raised in the consumer at the position where the source raised it, after every frame read
  before it has been delivered; it is the reader's own exception object, with a note naming
  the source and the frame after which it came (``BaseException.add_note``);
- frames the reader skips (undecodable files) are in ``skipped``, the source's own list;
- ``close()`` (also on leaving the iteration early, ``break`` or an exception, and on
  Ctrl-C in the consumer) stops the reader thread, even while it is blocked handing over a
  frame, waits for it, then closes the source.

Nothing is polled: the hand-over is a condition variable, woken by every put, get and close.
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Iterator
from typing import Any

from torchface.errors import TorchfaceError
from torchface.sensors.frame import Frame, FrameSource, WrappedSource

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_AHEAD", "PrefetchSource"]

DEFAULT_AHEAD = 3
"""Frames read ahead: enough to absorb one slow read (a cold file) without holding much memory
(a VGA frame is about 2 MB decoded)."""

# how long leaving an iteration early waits for the reader to notice (it finishes the frame it
# is decoding: milliseconds), and how long close() waits after closing the source under a reader
# stuck inside it (a hung disk, a sensor that stopped answering); the thread is a daemon either way
STOP_GRACE_S = 1.0
JOIN_TIMEOUT_S = 5.0


class _Channel:
    """A bounded FIFO between one producer and one consumer that either side can close."""

    def __init__(self, size: int) -> None:
        self._items: deque[tuple[str, Any]] = deque()
        self._size = size
        self._cond = threading.Condition()
        self.closed = False

    def put(self, item: tuple[str, Any]) -> bool:
        """Wait for room, then append; False (nothing appended) once the channel is closed."""
        with self._cond:
            while len(self._items) >= self._size and not self.closed:
                self._cond.wait()
            if self.closed:
                return False
            self._items.append(item)
            self._cond.notify_all()
            return True

    def put_last(self, item: tuple[str, Any]) -> None:
        """Append the end or an error even when full: the producer's last word never blocks."""
        with self._cond:
            if not self.closed:
                self._items.append(item)
                self._cond.notify_all()

    def get(self) -> tuple[str, Any]:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item = self._items.popleft()
            self._cond.notify_all()
            return item

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._items.clear()
            self._cond.notify_all()


class PrefetchSource(WrappedSource):
    """``source`` read ``ahead`` frames ahead in a thread (module docstring).

    source: any ``FrameSource``; this object owns it from now on (``close`` closes it)
    ahead: frames decoded and waiting at most (>= 1)
    max_frames: read at most this many frames (None: all), so no frame past a cut is decoded
    name: the reader thread's name

    ``len``, ``intrinsics``, ``fps``, ``skipped`` and ``info()`` are the source's. One iteration
    at a time: a new ``iter`` stops the previous one's reader first.
    """

    def __init__(
        self, source: FrameSource, ahead: int = DEFAULT_AHEAD, max_frames: int | None = None,
        name: str = "frame-reader",
    ) -> None:  # fmt: skip
        if not isinstance(ahead, int) or ahead < 1:
            raise TorchfaceError(f"ahead: expected an integer >= 1, got {ahead!r}")
        if max_frames is not None and max_frames < 0:
            raise TorchfaceError(f"max_frames: expected None or >= 0, got {max_frames!r}")
        super().__init__(source)
        self.ahead = ahead
        self.max_frames = max_frames
        self.name = name
        self._running: tuple[_Channel, threading.Thread] | None = None
        self._closed = False

    # -- iteration
    def __iter__(self) -> Iterator[Frame]:
        if self._closed:
            raise TorchfaceError(f"{self._what()}: the prefetching reader is closed")
        if self._running is not None:  # one iteration at a time: the previous reader stops first
            self._halt(*self._running, STOP_GRACE_S)
        channel = _Channel(self.ahead)
        thread = threading.Thread(target=self._read, args=(channel,), name=self.name, daemon=True)
        self._running = (channel, thread)
        thread.start()
        return self._deliver(channel, thread)

    def _deliver(self, channel: _Channel, thread: threading.Thread) -> Iterator[Frame]:
        last: int | None = None
        try:
            while True:
                kind, item = channel.get()
                if kind == "frame":
                    last = item.index
                    yield item
                elif kind == "end":
                    return
                else:
                    after = "before its first frame" if last is None else f"after frame {last}"
                    item.add_note(f"(raised by the reader thread of {self._what()}, {after})")
                    raise item
        finally:
            # also on break, an exception in the consumer's loop body, Ctrl-C, or the
            # generator being dropped: the reader never outlives its iteration
            self._halt(channel, thread, STOP_GRACE_S)

    def _read(self, channel: _Channel) -> None:
        n = 0
        try:
            if self.max_frames == 0:
                channel.put_last(("end", None))
                return
            for frame in self.source:
                if not channel.put(("frame", frame)):
                    return  # closed: the source's generator is dropped (and closed) here
                n += 1
                if self.max_frames is not None and n >= self.max_frames:
                    break
            channel.put_last(("end", None))
        except BaseException as e:  # handed to the consumer, who raises it at this position
            if channel.closed:
                log.debug("%s: reader stopped with %s after close", self._what(), type(e).__name__)
            channel.put_last(("error", e))

    @staticmethod
    def _halt(channel: _Channel, thread: threading.Thread, wait: float) -> None:
        channel.close()  # wakes a reader waiting for room; one inside the source stops after it
        if thread is not threading.current_thread():
            thread.join(wait)

    def close(self) -> None:
        """Stop the reader (waking it if it waits to hand over a frame), then close the source."""
        if self._closed:
            return
        self._closed = True
        if self._running is not None:
            self._halt(*self._running, STOP_GRACE_S)
        self.source.close()  # may release a reader blocked inside the source (a pipe, a sensor)
        if self._running is not None:
            thread = self._running[1]
            thread.join(JOIN_TIMEOUT_S)
            if thread.is_alive():
                log.warning("%s: the reader thread is still inside the closed source after %.0f s; "
                            "left behind (a daemon thread)", self._what(), JOIN_TIMEOUT_S)  # fmt: skip

    def _what(self) -> str:
        return str(self.path or type(self.source).__name__)

    def __enter__(self) -> PrefetchSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"PrefetchSource({self.source!r}, ahead={self.ahead})"
