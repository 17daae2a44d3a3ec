"""A frame source whose frames carry their colour image's landmarks, found in a thread of their
own ahead of the consumer.

``LandmarkSource(source, landmarker)`` gives ``source``'s frames, in order and all of them, with
``frame.landmarks`` filled (``dataclasses.replace``: the source's frame objects are not changed).
The landmarker runs in the reader thread of a ``PrefetchSource`` wrapped around a generator that
annotates the frames, so the thread, the bounded hand-over, the error propagation and the
shutdown are PrefetchSource's: while the consumer (the tracker) fits frame t, the landmarker is
already on frame t + 1. LiteRT releases the GIL while a model runs, so this is real parallelism
(2 cores: the depth fit on one, the landmark model on the other).

Per frame: ``Landmarker.track`` (the face followed from the previous frame's landmarks, the
detector when it is lost). A frame whose landmarker call fails (an exception inside it) is
reported (a warning naming the frame; ``errors``) and passes with ``landmarks=None``; the
landmarker then starts over with a detection. A frame without a colour image passes with None
silently. A source's own error ends the iteration as it would without this wrapper.

``with_landmarks(source, enabled)`` is what a tracking command calls: the source unchanged when
landmarks are off, or when they are on but the runtime or the model bundle is missing (a warning
saying what to install; the tracker runs without the landmark term), else a ``LandmarkSource``.

The landmark thread of a ``LandmarkSource`` owns its landmarker; when ``source`` is itself a
``PrefetchSource`` (batch: decoding in its own thread), decoding, landmarks and tracking form a
three-stage pipeline.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Iterator
from typing import Any

from torchface.errors import TorchfaceError
from torchface.landmarks.landmarker import Landmarker, open_landmarker
from torchface.landmarks.types import Landmarks
from torchface.sensors.frame import Frame, FrameSource, WrappedSource
from torchface.sensors.prefetch import PrefetchSource

log = logging.getLogger(__name__)

__all__ = ["DEFAULT_AHEAD", "LandmarkSource", "with_landmarks"]

DEFAULT_AHEAD = 2
"""Frames with landmarks waiting at most: one in the hand-over while the next is being done. More
only adds memory and, live, latency (a frame waits behind the ones queued before it)."""

MAX_REPORTED = 20  # warnings per iteration; the rest counted in ``errors`` only


class _Annotated(WrappedSource):
    """``source``'s frames with landmarks; what PrefetchSource's reader thread iterates."""

    def __init__(self, owner: LandmarkSource) -> None:
        super().__init__(owner.source)
        self.owner = owner

    def __iter__(self) -> Iterator[Frame]:
        owner = self.owner
        owner.landmarker.reset()  # a new iteration is a new take: no face carried over
        for frame in self.source:
            yield dataclasses.replace(frame, landmarks=owner._landmarks(frame))

    def close(self) -> None:
        self.source.close()


class LandmarkSource(WrappedSource):
    """``source``'s frames with ``frame.landmarks`` filled ahead of the consumer (module docstring).

    source: any ``FrameSource``; this object owns it from now on (``close`` closes it)
    landmarker: used by the landmark thread only, from now on
    ahead: frames with landmarks waiting at most (>= 1)

    ``errors``: (frame index, message) of the frames whose landmarker call failed;
    ``found``/``looked``: frames with a face / frames with a colour image looked at;
    ``seconds``: the landmarker's total time. ``len``, ``intrinsics``, ``fps``, ``skipped`` and
    ``info()`` are the source's.
    """

    def __init__(self, source: FrameSource, landmarker: Landmarker, ahead: int = DEFAULT_AHEAD,
                 name: str = "landmarks") -> None:  # fmt: skip
        super().__init__(source)
        self.landmarker = landmarker
        self.errors: list[tuple[int, str]] = []
        self.found = 0
        self.looked = 0
        self.seconds = 0.0
        self._prefetch = PrefetchSource(_Annotated(self), ahead=ahead, name=name)  # type: ignore[arg-type]

    def _landmarks(self, frame: Frame) -> Landmarks | None:
        color = frame.color
        if color is None or getattr(color, "size", 0) == 0:
            return None
        self.looked += 1
        t = time.perf_counter()
        try:
            got = self.landmarker.track(color)
        except Exception as e:  # any failure of one frame's landmarks: that frame has none
            msg = f"{type(e).__name__}: {e}"
            self.errors.append((frame.index, msg))
            if len(self.errors) <= MAX_REPORTED:
                log.warning("landmarks of frame %d failed (the frame passes without): %s", frame.index, msg)
            self.landmarker.reset()
            return None
        finally:
            self.seconds += time.perf_counter() - t
        self.found += got is not None
        return got

    def stats(self) -> dict[str, Any]:
        """What the landmarker did, for a run's diagnostics."""
        return {
            "looked": self.looked,
            "found": self.found,
            "errors": len(self.errors),
            "first_errors": [f"frame {i}: {m}" for i, m in self.errors[:5]],
            "ms_per_frame": 1e3 * self.seconds / self.looked if self.looked else None,
        }

    def __iter__(self) -> Iterator[Frame]:
        return iter(self._prefetch)

    def close(self) -> None:
        """Stop the landmark thread, then close the source."""
        self._prefetch.close()

    def __enter__(self) -> LandmarkSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LandmarkSource({self.source!r})"


def with_landmarks(
    source: FrameSource, enabled: bool = True, path: str | None = None, ahead: int = DEFAULT_AHEAD,
    required: bool = False,
) -> FrameSource | LandmarkSource:  # fmt: skip
    """``source`` with landmarks found ahead of the consumer, when ``enabled`` and possible.

    path: the model bundle (None: ``bundle.find_bundle``'s search)
    required: raise (``LandmarkRuntimeMissing``, ``BundleError``) instead of warning and giving
        ``source`` unchanged when the landmarker cannot be opened
    """
    if not enabled:
        return source
    try:
        landmarker = open_landmarker(path, threads=1)
    except TorchfaceError as e:  # the runtime or the bundle: the tracker can go on without
        if required:
            raise
        log.warning("landmarks are off for this run: %s", e)
        return source
    return LandmarkSource(source, landmarker, ahead=ahead)
