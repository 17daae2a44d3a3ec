"""LandmarkSource: every frame of its source, in order, with the landmarks found in its own thread;
a frame whose landmarks fail passes without them; the source's errors and end are the source's."""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from PIL import Image

from tests._shared import shared_data
from torchface.geometry.camera import Intrinsics
from torchface.landmarks.runtime import LandmarkRuntimeMissing
from torchface.landmarks.source import LandmarkSource, with_landmarks
from torchface.landmarks.types import LANDMARK_COUNT, Landmarks
from torchface.sensors._images import SourceError
from torchface.sensors.frame import Frame, Skipped
from torchface.sensors.prefetch import PrefetchSource

K = Intrinsics(16, 12, 20.0, 20.0, 7.5, 5.5)


class ListSource:
    def __init__(self, colors: list[np.ndarray], fail_at: int | None = None) -> None:
        self.colors, self.fail_at = colors, fail_at
        self.intrinsics, self.fps = K, 30.0
        self.skipped: list[Skipped] = []
        self.closed = False
        self.frames: list[Frame] = []

    def __len__(self) -> int:
        return len(self.colors)

    def __iter__(self) -> Iterator[Frame]:
        for i, c in enumerate(self.colors):
            if i == self.fail_at:
                raise SourceError(f"list: frame {i} unreadable")
            f = Frame(i / 30, c, np.zeros(c.shape[:2], np.float32), K, i)
            self.frames.append(f)
            yield f

    def close(self) -> None:
        self.closed = True


class FakeLandmarker:
    """Landmarks whose points are the frame's colour value; raises on colour 13; records threads."""

    def __init__(self) -> None:
        self.threads: set[str] = set()
        self.resets = 0
        self.calls: list[int] = []

    def track(self, rgb: np.ndarray) -> Landmarks | None:
        self.threads.add(threading.current_thread().name)
        v = int(rgb[0, 0, 0])
        self.calls.append(v)
        if v == 13:
            raise RuntimeError("the model fell over")
        if v == 0:
            return None
        return Landmarks(np.full((LANDMARK_COUNT, 2), float(v)), np.ones(LANDMARK_COUNT), 0.9)

    def reset(self) -> None:
        self.resets += 1


def colors(values: list[int]) -> list[np.ndarray]:
    return [np.full((K.height, K.width, 3), v, np.uint8) for v in values]


def test_every_frame_in_order_with_its_landmarks_from_another_thread() -> None:
    src = ListSource(colors([5, 6, 0, 7, 8, 9]))
    lm = FakeLandmarker()
    with LandmarkSource(src, lm) as ls:  # type: ignore[arg-type]
        out = list(ls)
        assert len(ls) == 6 and ls.intrinsics is K and ls.fps == 30.0
    assert [f.index for f in out] == list(range(6))
    for f, orig in zip(out, src.frames):
        assert f.depth is orig.depth and f.color is orig.color and orig.landmarks is None  # not mutated
    got = [None if f.landmarks is None else f.landmarks.points[0, 0] for f in out]
    assert got == [5, 6, None, 7, 8, 9]
    assert lm.threads == {"landmarks"}
    assert src.closed and ls.stats()["found"] == 5 and ls.stats()["looked"] == 6


def test_a_failing_frame_passes_without_landmarks(caplog: pytest.LogCaptureFixture) -> None:
    src = ListSource(colors([5, 13, 7]))
    lm = FakeLandmarker()
    ls = LandmarkSource(src, lm)  # type: ignore[arg-type]
    with caplog.at_level("WARNING"):
        out = list(ls)
    assert [f.index for f in out] == [0, 1, 2]
    assert out[1].landmarks is None and out[2].landmarks is not None
    assert ls.errors == [(1, "RuntimeError: the model fell over")]
    assert "frame 1" in caplog.text and "fell over" in caplog.text
    assert lm.resets == 2  # at the start, and after the failure: the next frame detects afresh
    ls.close()


def test_a_source_error_is_raised_after_the_frames_before_it() -> None:
    src = ListSource(colors([5, 6, 7, 8]), fail_at=2)
    seen = []
    with LandmarkSource(src, FakeLandmarker()) as ls, pytest.raises(SourceError, match="frame 2 unreadable"):  # type: ignore[arg-type]
        for f in ls:
            seen.append(f.index)
    assert seen == [0, 1]


def test_runs_ahead_of_a_slow_consumer() -> None:
    src = ListSource(colors([5, 6, 7, 8, 9]))
    lm = FakeLandmarker()
    with LandmarkSource(src, lm, ahead=2) as ls:  # type: ignore[arg-type]
        it = iter(ls)
        next(it)
        deadline = time.monotonic() + 5
        # the consumer holds frame 0; the landmark thread goes on: 2 waiting + 1 in hand
        while len(lm.calls) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(lm.calls) >= 3
        assert len(lm.calls) <= 4  # bounded: no more than ``ahead`` waiting and one being handed over
        assert [f.index for f in it] == [1, 2, 3, 4]


def test_real_landmarker_over_a_prefetched_source() -> None:
    pytest.importorskip("ai_edge_litert", reason="the landmarks extra (ai-edge-litert) is not installed")
    from torchface.landmarks.landmarker import open_landmarker

    bundle = shared_data("mediapipe", "face_landmarker.task")
    rgb_dir = shared_data("sample-tum-ict", "rgb")
    imgs = [np.asarray(Image.open(p).convert("RGB")) for p in sorted(rgb_dir.glob("*.png"))[:5]]
    imgs.insert(2, np.zeros_like(imgs[0]))  # a frame without a face in the middle
    lm = open_landmarker(bundle)
    want = [lm.track(c) for c in imgs]
    lm.reset()
    with LandmarkSource(PrefetchSource(ListSource(imgs)), lm) as ls:  # type: ignore[arg-type]
        out = list(ls)
    assert (
        [f.landmarks is None for f in out] == [w is None for w in want] == [False, False, True] + [False] * 3
    )
    for f, w in zip(out, want):
        if w is not None:
            assert f.landmarks is not None
            np.testing.assert_allclose(f.landmarks.points, w.points, atol=1e-6)


def test_with_landmarks_off_or_unavailable_gives_the_source(
    monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    src = ListSource(colors([5]))
    assert with_landmarks(src, enabled=False) is src  # type: ignore[arg-type]
    monkeypatch.setitem(sys.modules, "ai_edge_litert", None)
    monkeypatch.setitem(sys.modules, "ai_edge_litert.interpreter", None)
    with caplog.at_level("WARNING"):
        assert with_landmarks(src) is src  # type: ignore[arg-type]
    assert "landmarks are off" in caplog.text and "torchface[landmarks]" in caplog.text
    with pytest.raises(LandmarkRuntimeMissing):
        with_landmarks(src, required=True)  # type: ignore[arg-type]


def test_with_landmarks_on_wraps_the_source() -> None:
    pytest.importorskip("ai_edge_litert", reason="the landmarks extra (ai-edge-litert) is not installed")
    bundle = shared_data("mediapipe", "face_landmarker.task")
    src = ListSource(colors([0, 0]))
    ls = with_landmarks(src, path=str(bundle))  # type: ignore[arg-type]
    assert isinstance(ls, LandmarkSource) and ls.source is src
    assert [f.landmarks for f in ls] == [None, None]  # blank frames: looked at, no face
    assert ls.stats()["looked"] == 2 and ls.stats()["found"] == 0
    ls.close()
