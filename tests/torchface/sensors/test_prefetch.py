"""PrefetchSource: the frames of its source in order, read ahead in a thread that never outlives
its iteration; the source's errors and skipped frames as the source gives them."""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import SourceError
from torchface.sensors.frame import Frame, Skipped
from torchface.sensors.prefetch import PrefetchSource
from torchface.sensors.recording import RecordingSource, RecordingWriter

K = Intrinsics(16, 12, 20.0, 20.0, 7.5, 5.5)


def _frame(i: int) -> Frame:
    return Frame(i / 30, np.full((K.height, K.width, 3), i % 256, np.uint8),
                 np.full((K.height, K.width), 0.5 + i / 1000, np.float32), K, i)  # fmt: skip


class FakeSource:
    """n frames; optionally an error raised instead of frame ``fail_at``, and a gate the reader
    waits on before each frame (to hold it inside the source)."""

    def __init__(self, n: int, fail_at: int | None = None, error: BaseException | None = None) -> None:
        self.n, self.fail_at = n, fail_at
        self.error = error or SourceError("fake: frame 3's file vanished")
        self.intrinsics, self.fps = K, 30.0
        self.skipped: list[Skipped] = []
        self.read: list[int] = []  # indices the reader produced, in order
        self.closed = False
        self.reader_threads: set[str] = set()

    def __len__(self) -> int:
        return self.n

    def __iter__(self) -> Iterator[Frame]:
        for i in range(self.n):
            self.reader_threads.add(threading.current_thread().name)
            if i == self.fail_at:
                raise self.error
            self.read.append(i)
            yield _frame(i)

    def close(self) -> None:
        self.closed = True


def _no_reader(name: str = "frame-reader") -> bool:
    deadline = time.monotonic() + 5
    while any(t.name == name for t in threading.enumerate()) and time.monotonic() < deadline:
        time.sleep(0.01)
    return not any(t.name == name for t in threading.enumerate())


@pytest.mark.parametrize("ahead", [1, 3, 50])
def test_frames_come_in_order_and_whole(ahead: int) -> None:
    src = FakeSource(20)
    with PrefetchSource(src, ahead=ahead) as pf:
        got = list(pf)
    assert [f.index for f in got] == list(range(20))
    for f in got:
        np.testing.assert_array_equal(f.color, _frame(f.index).color)
        np.testing.assert_array_equal(f.depth, _frame(f.index).depth)
    assert src.reader_threads == {"frame-reader"}  # read in the thread, not the caller's
    assert src.closed and _no_reader()


def test_reads_ahead_at_most_ahead_frames_while_the_consumer_works() -> None:
    src = FakeSource(30)
    pf = PrefetchSource(src, ahead=4)
    it = iter(pf)
    first = next(it)
    deadline = time.monotonic() + 5
    while len(src.read) < 1 + 4 + 1 and time.monotonic() < deadline:  # 4 queued, 1 blocked handing over
        time.sleep(0.01)
    time.sleep(0.05)
    # the one delivered, ahead=4 waiting, and the one the reader holds while it waits for room
    assert first.index == 0 and len(src.read) == 6
    pf.close()
    assert _no_reader()


def test_error_is_raised_at_its_frame_with_the_frame_named() -> None:
    src = FakeSource(10, fail_at=3)
    got = []
    with PrefetchSource(src, ahead=5) as pf, pytest.raises(SourceError, match="frame 3's file vanished") as e:
        for f in pf:
            got.append(f.index)
    assert got == [0, 1, 2]  # every frame read before the error, then the error
    assert e.value is src.error  # the source's own exception: callers' except clauses work as before
    assert any("reader thread" in n and "after frame 2" in n for n in getattr(e.value, "__notes__", []))
    assert _no_reader()


def test_an_unexpected_reader_exception_keeps_its_type() -> None:
    src = FakeSource(5, fail_at=0, error=MemoryError("out of memory decoding"))
    with PrefetchSource(src) as pf, pytest.raises(MemoryError) as e:
        list(pf)
    assert any("before its first frame" in n for n in e.value.__notes__)


def test_close_while_the_reader_is_blocked_handing_over() -> None:
    src = FakeSource(10_000)
    pf = PrefetchSource(src, ahead=2)
    it = iter(pf)
    next(it)
    time.sleep(0.05)  # the reader fills the queue and blocks on the next frame
    t = time.monotonic()
    pf.close()
    assert time.monotonic() - t < 2.0  # woken, not timed out (JOIN_TIMEOUT_S is 5 s)
    assert src.closed and _no_reader()
    assert len(src.read) < 10  # it stopped reading
    with pytest.raises(TorchfaceError, match="closed"):
        iter(pf)


def test_leaving_the_loop_early_stops_the_reader() -> None:
    src = FakeSource(10_000)
    pf = PrefetchSource(src, ahead=2)
    for f in pf:
        if f.index == 2:
            break
    assert _no_reader()  # the generator was dropped: its finally stopped the reader
    assert not src.closed  # the source is closed by close(), not by a break
    pf.close()
    assert src.closed


def test_an_exception_in_the_consumer_stops_the_reader() -> None:
    pf = PrefetchSource(FakeSource(10_000), ahead=2)
    with pytest.raises(RuntimeError, match="tracker failed"):
        for f in pf:
            if f.index == 1:
                raise RuntimeError("tracker failed")
    assert _no_reader()
    pf.close()


def test_ctrl_c_while_waiting_for_a_stalled_source(monkeypatch: pytest.MonkeyPatch) -> None:
    """A real SIGINT to the main thread while it waits on a stalled reader: KeyboardInterrupt at
    once, and close() (which closes the source under the reader) leaves no thread behind."""
    import torchface.sensors.prefetch as prefetch

    monkeypatch.setattr(prefetch, "STOP_GRACE_S", 0.05)

    class Stalled(FakeSource):
        def __init__(self) -> None:
            super().__init__(2)
            self.released = threading.Event()

        def __iter__(self) -> Iterator[Frame]:
            yield _frame(0)
            self.released.wait(30)  # a sensor that stopped sending, until it is closed
            yield _frame(1)

        def close(self) -> None:
            super().close()
            self.released.set()

    main = threading.main_thread().ident
    assert main is not None and threading.current_thread().ident == main
    # Ctrl-C as a user presses it: again if the first one was not taken (under CI load a single
    # SIGINT was once lost and the wait ran its full 30 s); at most two presses. The handler
    # raises KeyboardInterrupt as Python's own does, once: a late second press is ignored.
    interrupted, sent = threading.Event(), []

    def on_sigint(signum: int, frame: object) -> None:
        if not interrupted.is_set():
            interrupted.set()
            raise KeyboardInterrupt

    def press() -> None:
        while not interrupted.wait(0.3) and len(sent) < 2:
            sent.append(time.monotonic())
            signal.pthread_kill(main, signal.SIGINT)

    previous = signal.signal(signal.SIGINT, on_sigint)
    presser = threading.Thread(target=press, daemon=True)
    src = Stalled()
    pf = PrefetchSource(src, ahead=2)
    got = []
    presser.start()
    t = time.monotonic()
    try:
        with pytest.raises(KeyboardInterrupt):
            for f in pf:
                got.append(f.index)
    finally:
        interrupted.set()
        presser.join()
        signal.signal(signal.SIGINT, previous)
    assert got == [0] and time.monotonic() - t < 5 and 1 <= len(sent) <= 2
    pf.close()
    assert src.closed and _no_reader()


def test_max_frames_stops_reading_at_the_cut() -> None:
    src = FakeSource(100)
    with PrefetchSource(src, ahead=3, max_frames=5) as pf:
        assert [f.index for f in pf] == [0, 1, 2, 3, 4]
    assert src.read == [0, 1, 2, 3, 4]  # nothing past the cut was decoded


def test_iterating_again_reads_again() -> None:
    with PrefetchSource(FakeSource(4)) as pf:
        assert [f.index for f in pf] == [0, 1, 2, 3]
        assert [f.index for f in pf] == [0, 1, 2, 3]
        assert len(pf) == 4 and pf.fps == 30.0 and pf.intrinsics == K


@pytest.mark.parametrize("ahead", [0, -1, 1.5])
def test_bad_ahead_is_an_error(ahead: object) -> None:
    with pytest.raises(TorchfaceError, match="ahead"):
        PrefetchSource(FakeSource(1), ahead=ahead)  # type: ignore[arg-type]


def test_a_broken_frame_of_a_recording_is_skipped_and_reported(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    frames = []
    with RecordingWriter(tmp_path, K, fsync=False) as w:
        for i in range(6):
            c = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
            d = (0.6 + rng.random((K.height, K.width))).astype(np.float32)
            frames.append((c, d))
            w.write((c, d), timestamp=i / 30)
    (tmp_path / "color" / "000003.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    direct = RecordingSource(tmp_path)
    want = [(f.index, f.color.copy(), f.depth.copy()) for f in direct]
    with PrefetchSource(RecordingSource(tmp_path), ahead=2) as pf:
        got = list(pf)
        assert [f.index for f in got] == [0, 1, 2, 4, 5] == [i for i, _, _ in want]
        for f, (_, c, d) in zip(got, want, strict=True):
            np.testing.assert_array_equal(f.color, c)
            np.testing.assert_array_equal(f.depth, d)
        assert [s.file for s in pf.skipped] == [s.file for s in direct.skipped]
        assert len(pf.skipped) == 1 and pf.skipped[0].file.endswith("000003.png")
    assert pf.info()["frames"] == 6
