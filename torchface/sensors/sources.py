"""Frame sources named by URI-like strings, and what ``source_info`` reports about them.

``scheme:PATH`` with a scheme of ``SCHEMES``:

- ``rec:DIR``       torchface's own capture format (``torchface.sensors.recording``)
- ``tum:DIR``       TUM RGB-D layout (``torchface.sensors.tum``)
- ``fakenect:DIR``  libfreenect's ``record`` output (``torchface.sensors.fakenect``)

A bare directory is recognised by its files, in this order: ``recording.json`` -> rec,
``rgb.txt``/``depth.txt``/``associations.txt`` -> tum, ``INDEX.txt`` -> fakenect. Anything else
is an ``UnknownSourceError`` naming the path and the accepted schemes.

>>> sorted(SCHEMES)
['fakenect', 'rec', 'tum']
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchface.sensors._images import FrameDecodeError, SourceError, UnknownSourceError
from torchface.sensors.fakenect import FakenectSource
from torchface.sensors.frame import FrameSource
from torchface.sensors.recording import IndexedSource, RecordingSource
from torchface.sensors.tum import TumSource

__all__ = [
    "SCHEMES",
    "FrameDecodeError",
    "SourceError",
    "UnknownSourceError",
    "detect_format",
    "open_live_source",
    "open_source",
    "parse_uri",
    "source_info",
]

SCHEMES: dict[str, Callable[..., FrameSource]] = {
    "rec": RecordingSource,
    "tum": TumSource,
    "fakenect": FakenectSource,
}

# which files identify a bare directory's layout, checked in order
_MARKERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("rec", ("recording.json",)),
    ("tum", ("rgb.txt", "depth.txt", "associations.txt")),
    ("fakenect", ("INDEX.txt",)),
)

_URI = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]+):(.*)$")  # 2+ letters: never a drive letter


def _accepted() -> str:
    return ", ".join(f"{s}:DIR" for s in SCHEMES) + ", or a bare directory holding one of those layouts"


def _is_dir(p: Path) -> bool:
    try:
        return p.is_dir()
    except (OSError, ValueError):  # ValueError: a NUL in the path; OSError: a name too long...
        return False


def detect_format(path: str | os.PathLike[str]) -> str:
    """Scheme of a bare directory, by its marker files; ``UnknownSourceError`` if none match."""
    p = Path(path)
    if not _is_dir(p):
        raise UnknownSourceError(f"{p}: no such directory (accepted sources: {_accepted()})")
    for scheme, markers in _MARKERS:
        # lexists: a marker that is a broken link or a FIFO still says the layout; its reader
        # then says what is wrong with it
        if any(os.path.lexists(p / m) for m in markers):
            return scheme
    marks = ", ".join(f"{m} ({s})" for s, ms in _MARKERS for m in ms)
    raise UnknownSourceError(
        f"{p}: not a recognised recording: it holds none of {marks}; accepted: {_accepted()}"
    )


def parse_uri(uri: str | os.PathLike[str]) -> tuple[str, Path]:
    """(scheme, path) of a source URI; a bare path's scheme is detected from its files."""
    s = os.fspath(uri)
    m = _URI.match(s)
    if m:
        scheme, rest = m.group(1).lower(), m.group(2)
        if scheme not in SCHEMES:
            raise UnknownSourceError(f"{s!r}: unknown source scheme {scheme!r}; accepted: {_accepted()}")
        if not rest:
            raise UnknownSourceError(f"{s!r}: the scheme {scheme!r} needs a path ({scheme}:DIR)")
        return scheme, Path(rest).expanduser()
    p = Path(s).expanduser()
    return detect_format(p), p


def open_source(uri: str | os.PathLike[str], **options: Any) -> FrameSource:
    """Open a frame source by URI (see the module docstring).

    options: passed to the reader (e.g. ``tolerance=`` for tum, ``depth_format=`` for
    fakenect); an option the reader does not take is a ``SourceError`` naming it.
    """
    scheme, path = parse_uri(uri)
    if not _is_dir(path):
        raise SourceError(f"{path}: no such directory (from {os.fspath(uri)!r})")
    try:
        return SCHEMES[scheme](path, **options)
    except TypeError as e:
        if options and "unexpected keyword" in str(e):
            raise SourceError(f"{scheme}: unknown option ({e})") from None
        raise


def source_info(uri: str | os.PathLike[str], verify: bool = False, **options: Any) -> dict[str, Any]:
    """What a source holds: ``frames, width, height, fps, duration_s, intrinsics, format,
    skipped ([{file, line, reason}]), segments`` (None where the format has none) and more per
    format. ``verify=True`` decodes every frame so that undecodable ones show in ``skipped``
    (``frames`` then counts the decodable ones)."""
    src = open_source(uri, **options)
    try:
        if verify:
            n = sum(1 for _ in src)
        info = src.info() if isinstance(src, IndexedSource) else _generic_info(src)
        if verify:
            info["frames"] = n
        return info
    finally:
        src.close()


def _generic_info(src: FrameSource) -> dict[str, Any]:
    K = src.intrinsics
    return {
        "format": type(src).__name__,
        "frames": None,
        "width": K.width,
        "height": K.height,
        "fps": src.fps,
        "duration_s": None,
        "intrinsics": K.as_dict(),
        "skipped": [{"file": s.file, "line": s.line, "reason": s.reason} for s in src.skipped],
        "segments": None,
    }


def open_live_source(spec: str, timeout_s: float = 2.0) -> tuple[FrameSource, bool]:
    """(source, is_live) for the live commands (``torchface-track live``, ``capture``).

    ``kinect`` / ``kinect:N``: the Kinect v1 (device N) through libfreenect (it has delivered its
    first frame when this returns, or this raises ``SourceError``); ``fakenect:DIR``: a
    fakenect recording replayed through the real libfreenect fakenect library at its own rate
    (``torchface.sensors.kinect``), as the sensor would deliver it; anything else: a recording
    opened by ``open_source`` (not live: read as fast as it is consumed).
    """
    s = os.fspath(spec)
    if s == "kinect" or s.startswith("kinect:"):
        from torchface.sensors.kinect import KinectProcessSource

        n = s.partition(":")[2] or "0"
        if not n.isdigit():
            raise UnknownSourceError(f"{s!r}: expected kinect or kinect:N (device number)")
        # in a child process, as a replay is: libfreenect's printed lines become one error
        # message, and the device has delivered a frame before this returns
        return KinectProcessSource(index=int(n), timeout_s=timeout_s), True
    if s.startswith("fakenect:"):
        from torchface.sensors.kinect import fakenect_replay_source

        return fakenect_replay_source(s.partition(":")[2], timeout_s=timeout_s), True
    return open_source(s), False
