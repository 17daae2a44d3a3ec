"""Frames and the frame-source interface every sensor and recording reader implements.

A frame is what one sensor tick gives: a timestamp in seconds, a colour image ``(H, W, 3)``
uint8 RGB, a depth map ``(H, W)`` float32 metres registered to the colour image (0 or NaN =
invalid) and the intrinsics of that registered pair (``torchface.geometry.camera``).

Sources are iterables of frames. Recordings also know their length and allow random access;
live sensors do not (``len`` raises ``TypeError``).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from torchface.geometry.camera import Intrinsics
from torchface.landmarks.types import Landmarks


@dataclass(frozen=True)
class Frame:
    """One registered colour + depth frame.

    timestamp: seconds (a recording's own clock; monotonic within a source)
    color: (H, W, 3) uint8 RGB
    depth: (H, W) float32 metres, 0 or NaN where invalid
    intrinsics: of the registered pair
    index: position in its source (0-based)
    segment: calibration-capture label of the frame, if any
    landmarks: the colour image's facial landmarks, when a landmarker ran ahead of the tracker
        (``torchface.landmarks``); None: not looked for, or no face found
    """

    timestamp: float
    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    index: int = 0
    segment: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    landmarks: Landmarks | None = None


@dataclass(frozen=True)
class Skipped:
    """A frame or index line a reader could not use, and why (reported, never silent)."""

    file: str
    reason: str
    line: int | None = None

    def __str__(self) -> str:
        where = f"{self.file}:{self.line}" if self.line is not None else self.file
        return f"{where}: {self.reason}"


@runtime_checkable
class FrameSource(Protocol):
    """What trackers read from. Recordings add ``__len__`` and ``__getitem__``. The facts are
    read-only here, so that a wrapper (``PrefetchSource``, ``LandmarkSource``) may pass its
    source's on as properties."""

    @property
    def intrinsics(self) -> Intrinsics: ...

    @property
    def fps(self) -> float: ...

    @property
    def skipped(self) -> list[Skipped]: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def close(self) -> None: ...


class WrappedSource:
    """A source that wraps another (``source``, which it owns) and says what that one says
    about itself: ``intrinsics``, ``fps``, ``skipped``, ``len`` and ``info()`` are the
    source's, ``path`` names it. Subclasses give the frames (``__iter__``) and ``close``."""

    def __init__(self, source: FrameSource) -> None:
        self.source = source
        self.path = getattr(source, "path", None)  # as the source names itself, for messages

    @property
    def intrinsics(self) -> Intrinsics:
        return self.source.intrinsics

    @property
    def fps(self) -> float:
        return self.source.fps

    @property
    def skipped(self) -> list[Skipped]:
        return self.source.skipped

    def __len__(self) -> int:
        return len(self.source)  # type: ignore[arg-type]  # TypeError for live sources, as theirs

    def info(self) -> dict[str, Any]:
        info = getattr(self.source, "info", None)
        if info is None:
            raise AttributeError(f"{type(self.source).__name__} has no info()")
        return dict(info())
