"""torchface's own capture format (``rec:DIR``), crash-safe, and the base of every recording reader.

Layout of a recording directory::

    recording.json      format, version, intrinsics, depth scale (mm per unit), sensor, created
    frames.jsonl        append-only index: one JSON object per line and frame
    depth/000000.png    16-bit PNG, depth in units of ``depth_scale_mm`` (default 1 mm), 0 = invalid
    color/000000.png    8-bit RGB PNG or JPEG (``color_format``)

An index line is ``{"index", "timestamp", "depth", "color", "segment", "extra"}`` (file names
relative to the directory; ``extra`` is JSON, numpy arrays stored as ``{"__ndarray__": ...}``).

Crash safety: ``recording.json`` is written atomically at open. For every frame the image files
are written to temporary names, fsynced and renamed onto their final names *before* the frame's
index line is appended (one ``write`` of the whole line with its newline) and fsynced. A
process killed at any point therefore leaves every indexed frame readable; an unterminated last
index line is a partial write, and readers report it in ``skipped`` and ignore it. Temporary
files left by a kill (``.000123.png.tmp-PID``) are never indexed and are ignored.

Reader policy for broken input (shared by the TUM and fakenect readers, which subclass
``IndexedSource``): a broken frame is reported and skipped, not a reason to drop the take.

- Index and list files are read as bytes and decoded line by line: a line that is not UTF-8,
  is longer than ``LINE_LIMIT``, cannot be parsed, has a timestamp that is not finite (or beyond
  ``MAX_ABS_TIMESTAMP``), repeats an earlier line's files, or names a file that is missing, not
  a regular file, or outside the recording's folder (``..``, an absolute path, a symbolic link
  leading out) is reported in ``skipped`` with its file and line and left out at open.
- Frames out of time order: the fewest lines whose removal leaves the timestamps
  non-decreasing are reported and skipped (never reordered); if that would drop more than
  ``max(1, n // 10)`` of n lines, the index is not one take in time order and the reader refuses
  it with a ``SourceError`` naming the file and the first line out of order.
- A file that exists but cannot be decoded (or has the wrong size or pixel format) is found when
  the frame is read: ``source[i]`` raises ``FrameDecodeError`` naming the file, iteration skips
  the frame and appends it to ``skipped``.
- Metadata (``recording.json``, intrinsics, depth scale) is not skippable: a missing field, a
  focal length that is not a positive finite number, a depth scale of 0... is a ``SourceError``
  naming the file and the field (``checked_intrinsics``). So is a recording without a single
  usable frame, at open or, if no frame decodes, at the end of iteration.
- Errors and skip reasons name files, lines and fields and describe the fault; they never quote
  a file's contents.
"""

from __future__ import annotations

import bisect
import json
import logging
import math
import os
import shutil
import stat
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import (
    FrameDecodeError,
    SourceError,
    fsync_dir,
    jpeg_bytes,
    png_bytes,
    read_color,
    read_depth_png,
    read_regular,
    write_atomic,
)
from torchface.sensors.frame import Frame, Skipped

log = logging.getLogger(__name__)

FORMAT_NAME = "torchface-recording"
FORMAT_VERSION = 1
COLOR_FORMATS = ("png", "jpg")


# ----------------------------------------------------------------------------------------------
# base of the recording readers


@dataclass(frozen=True)
class Entry:
    """One indexed frame of a recording: its time, where it was indexed and what to decode."""

    timestamp: float
    files: tuple[str, ...]
    line: int | None = None
    data: dict[str, Any] = field(default_factory=dict)


# limits beyond which a value or a file cannot be a real recording's: refused, never trusted
LINE_LIMIT = 1 << 20  # bytes of one index line (frames.jsonl lines carry a frame's extras)
INDEX_FILE_LIMIT = 1 << 30  # bytes of an index or list file
META_FILE_LIMIT = 16 << 20  # bytes of recording.json, intrinsics.json, camera.txt
MAX_ABS_TIMESTAMP = 1e12  # seconds (~31,700 years): beyond it a timestamp is a corrupt number
MAX_IMAGE_SIDE = 32768  # pixels
MAX_FOCAL_PX = 1e6  # pixels: a 0.04 degree field of view across VGA


def _type_name(value: object) -> str:
    return "null" if value is None else type(value).__name__


def _number(where: str, key: str, value: object) -> float:
    """``value`` as a float if it is a JSON/Python number (not a bool), else a ``SourceError``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise SourceError(f"{where}: {key} is a {_type_name(value)}, expected a number")
    try:
        return float(value)
    except OverflowError:  # a JSON integer of a thousand digits
        raise SourceError(f"{where}: {key} is an integer too large for a float") from None


def checked_intrinsics(
    where: str, width: object, height: object, fx: object, fy: object, cx: object, cy: object
) -> Intrinsics:
    """Intrinsics from raw values, or a ``SourceError`` naming ``where`` and the field at fault.

    width, height: whole numbers in [1, MAX_IMAGE_SIDE]; fx, fy: finite, in (0, MAX_FOCAL_PX];
    cx, cy: finite, within one image size of the image (a principal point beyond that is a
    corrupt value, not a cropped sensor).
    """
    vals = {"width": width, "height": height, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    v = {k: _number(where, f"intrinsics {k}", x) for k, x in vals.items()}
    for k in ("width", "height"):
        if not (math.isfinite(v[k]) and v[k] == int(v[k]) and 1 <= v[k] <= MAX_IMAGE_SIDE):
            raise SourceError(
                f"{where}: intrinsics {k} = {v[k]!r}: expected a whole number of pixels "
                f"in [1, {MAX_IMAGE_SIDE}]"
            )
    for k in ("fx", "fy"):
        if not (math.isfinite(v[k]) and 0 < v[k] <= MAX_FOCAL_PX):
            raise SourceError(
                f"{where}: intrinsics {k} = {v[k]!r}: expected a focal length in pixels "
                f"in (0, {MAX_FOCAL_PX:g}]"
            )
    for k, side in (("cx", v["width"]), ("cy", v["height"])):
        if not (math.isfinite(v[k]) and -side <= v[k] <= 2 * side):
            raise SourceError(
                f"{where}: intrinsics {k} = {v[k]!r}: expected a finite principal point "
                f"within [{-side:g}, {2 * side:g}] pixels"
            )
    return Intrinsics(int(v["width"]), int(v["height"]), v["fx"], v["fy"], v["cx"], v["cy"])


def intrinsics_from_json(where: str, d: object) -> Intrinsics:
    """``checked_intrinsics`` of a JSON object holding width, height, fx, fy, cx, cy."""
    if not isinstance(d, dict):
        raise SourceError(
            f"{where}: intrinsics are a {_type_name(d)}, expected an object with "
            "width, height, fx, fy, cx, cy"
        )
    for k in ("width", "height", "fx", "fy", "cx", "cy"):
        if k not in d:
            raise SourceError(f"{where}: intrinsics lack the field {k!r}")
    return checked_intrinsics(where, d["width"], d["height"], d["fx"], d["fy"], d["cx"], d["cy"])


def check_intrinsics(K: Intrinsics, where: str = "intrinsics") -> Intrinsics:
    """``K`` itself if its values pass ``checked_intrinsics``; writers call it before writing."""
    return checked_intrinsics(where, K.width, K.height, K.fx, K.fy, K.cx, K.cy)


def checked_scale(where: str, key: str, value: object, low: float, high: float) -> float:
    """A depth scale in [low, high], or a ``SourceError`` naming the field (0 would make every
    depth pixel invalid, NaN or inf every depth value)."""
    x = _number(where, key, value)
    if not (math.isfinite(x) and low <= x <= high):
        raise SourceError(f"{where}: {key} = {x!r}: expected a number in [{low:g}, {high:g}]")
    return x


def timestamp_problem(t: float) -> str | None:
    """Why ``t`` (seconds) cannot be a frame's time, or None."""
    if not math.isfinite(t):
        return f"timestamp {t} is not finite"
    if abs(t) > MAX_ABS_TIMESTAMP:
        return f"timestamp {t:g} is beyond +-{MAX_ABS_TIMESTAMP:g} s"
    return None


def keep_in_order(index_file: str, entries: list[Entry], skipped: list[Skipped]) -> list[Entry]:
    """The entries minus the fewest whose removal leaves the timestamps non-decreasing; those
    are reported in ``skipped``. More than ``max(1, n // 10)`` of them: a ``SourceError``
    naming the file and the first line out of order (frames are never reordered)."""
    n = len(entries)
    # longest non-decreasing subsequence by patience sorting: tails[k] = position of the
    # smallest last timestamp of a kept run of length k + 1; prev links each position to its run
    tails: list[int] = []
    tail_t: list[float] = []
    prev = [-1] * n
    for i, e in enumerate(entries):
        k = bisect.bisect_right(tail_t, e.timestamp)
        prev[i] = tails[k - 1] if k else -1
        if k == len(tails):
            tails.append(i)
            tail_t.append(e.timestamp)
        else:
            tails[k] = i
            tail_t[k] = e.timestamp
    keep = set()
    i = tails[-1] if tails else -1
    while i >= 0:
        keep.add(i)
        i = prev[i]
    dropped = [j for j in range(n) if j not in keep]
    if not dropped:
        return entries
    if len(dropped) > max(1, n // 10):
        for a, b in zip(entries, entries[1:]):
            if b.timestamp < a.timestamp:
                where = f"{index_file}:{b.line}" if b.line is not None else index_file
                raise SourceError(
                    f"{where}: timestamp {b.timestamp:.6f} is earlier than the previous frame's "
                    f"{a.timestamp:.6f} (line {a.line}); {len(dropped)} of {n} lines are out of time "
                    "order: the index is refused, frames are never reordered"
                )
    kept_pos = sorted(keep)
    for j in dropped:
        k = bisect.bisect_left(kept_pos, j)
        before = entries[kept_pos[k - 1]] if k > 0 else None
        after = entries[kept_pos[k]] if k < len(kept_pos) else None
        near = "; ".join(
            f"{side} kept line {e.line} at {e.timestamp:.6f}"
            for side, e in (("previous", before), ("next", after))
            if e is not None
        )
        skipped.append(
            Skipped(
                index_file,
                f"timestamp {entries[j].timestamp:.6f} is out of time order ({near}); skipped, not reordered",
                entries[j].line,
            )
        )
    return [entries[j] for j in kept_pos]


def drop_duplicates(index_file: str, entries: list[Entry], skipped: list[Skipped]) -> list[Entry]:
    """The entries minus those naming the same files as an earlier one (a duplicated line)."""
    seen: dict[tuple[str, ...], Entry] = {}
    out = []
    for e in entries:
        first = seen.setdefault(e.files, e)
        if first is not e:
            skipped.append(
                Skipped(index_file, f"names the same file(s) as line {first.line}; duplicate skipped", e.line)
            )
            continue
        out.append(e)
    return out


class Folder:
    """A recording's folder: every file an index names must be a regular file inside it.

    Names are checked after resolving every symbolic link on the way, so ``../x``, ``/etc/x``
    and a link (of the file or of a directory above it) leading out of the folder are refused
    alike; links that stay inside are followed.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)
        try:
            self.real = self.root.resolve(strict=True)
        except (OSError, RuntimeError) as e:
            raise SourceError(
                f"{self.root}: cannot be opened ({getattr(e, 'strerror', None) or e})"
            ) from None
        self._dirs: dict[Path, Path] = {}

    # what is wrong with a name itself (reported against the index line, not as a file)
    _EMPTY = "an empty file name"
    _NUL = "a file name holding a NUL character"
    _ABSOLUTE = "an absolute path; indexed files must lie inside the recording's folder"
    _UP = "a path leading out of the recording's folder ('..'); refused"
    _NAME_PROBLEMS = (_EMPTY, _NUL, _ABSOLUTE, _UP)

    def problem(self, name: str) -> str | None:
        """None if ``name`` (relative to the folder) is a regular file inside it, else why not."""
        if not name:
            return self._EMPTY
        if "\x00" in name:
            return self._NUL
        if os.path.isabs(name):
            return self._ABSOLUTE
        if os.path.normpath(name).split(os.sep)[0] == "..":
            return self._UP
        path = self.root / name
        # each directory resolved once (a take has thousands of files in one or two folders),
        # the file itself every time: a link there is resolved in full
        real_dir = self._dirs.get(path.parent)
        if real_dir is None:
            try:
                real_dir = path.parent.resolve()  # follows every link on the way
            except (OSError, RuntimeError) as e:  # RuntimeError: a symbolic link loop (Python < 3.13)
                return f"cannot be resolved ({getattr(e, 'strerror', None) or e})"
            self._dirs[path.parent] = real_dir
        out = "a symbolic link leading out of the recording's folder; refused"
        if not real_dir.is_relative_to(self.real):
            return out
        real = real_dir / path.name
        try:
            st = os.lstat(real)
            if stat.S_ISLNK(st.st_mode):
                try:
                    real = real.resolve()
                except RuntimeError as e:
                    return f"cannot be resolved ({e})"
                if not real.is_relative_to(self.real):
                    return out
                st = os.stat(real)
        except FileNotFoundError:
            return "file named in the index is missing"
        except OSError as e:
            return f"cannot be examined ({e.strerror or e})"
        if not stat.S_ISREG(st.st_mode):
            return "not a regular file"
        return None

    def skipped(self, index_file: str, line: int | None, name: str, why: str) -> Skipped:
        """The record of an index line whose file ``name`` has the ``problem`` ``why``: against
        the index line if the name itself is at fault, else against the file."""
        if why in self._NAME_PROBLEMS:
            shown = repr(name) if len(name) <= 120 else repr(name[:120]) + "..."
            return Skipped(index_file, f"file {shown}: {why}", line)
        return Skipped(self.display(name), why, line)

    def path(self, name: str) -> Path:
        """``root / name`` if it passes ``problem``, else a ``FrameDecodeError`` naming it."""
        why = self.problem(name)
        if why is not None:
            raise FrameDecodeError(self.display(name), why)
        return self.root / name

    def display(self, name: str) -> str:
        """``root / name`` for messages; an absurdly long or NUL-holding name is cut and quoted."""
        if len(name) > 200 or "\x00" in name:
            return f"{self.root}/{name[:120]!r}..."
        return str(self.root / name)

    def has(self, name: str) -> bool:
        """Whether the folder holds an entry ``name`` at all (a dangling link counts: reading it
        then says what is wrong, rather than the reader acting as if it were absent)."""
        return os.path.lexists(self.root / name)

    def read_json(self, name: str) -> Any:
        """A metadata file's JSON value; a ``SourceError`` naming the file if it is not JSON."""
        path = self.root / name
        raw = self.read(name, META_FILE_LIMIT)
        try:
            return json.loads(raw.decode("utf-8"))
        except UnicodeDecodeError as e:
            raise SourceError(f"{path}: cannot be read as JSON (not UTF-8 text at byte {e.start})") from None
        except (ValueError, RecursionError) as e:
            raise SourceError(f"{path}: cannot be read as JSON ({_json_error(e)})") from None

    def read(self, name: str, limit: int) -> bytes:
        """The bytes of a metadata or index file of the folder; a ``SourceError`` if it cannot be
        one (outside the folder, not a regular file, larger than ``limit``)."""
        why = self.problem(name)
        if why is not None:
            raise SourceError(f"{self.root / name}: {why.replace('file named in the index is ', '')}")
        return read_regular(self.root / name, limit, SourceError)


def text_lines(
    file: str, data: bytes, skipped: list[Skipped] | None, limit: int = LINE_LIMIT
) -> Iterator[tuple[int, str]]:
    """(line number, text) of each line of ``data``; a line that is not UTF-8 or longer than
    ``limit`` bytes is reported in ``skipped`` and left out, or, if ``skipped`` is None, is a
    ``SourceError`` naming the file and line. A UTF-8 byte-order mark is dropped."""
    for n, raw in enumerate(data.split(b"\n"), start=1):
        why = None
        if len(raw) > limit:
            why = f"a line of {len(raw)} bytes, more than the {limit} a line may have"
        else:
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError as e:
                why = f"not UTF-8 text (an invalid byte at column {e.start + 1})"
        if why is not None:
            if skipped is None:
                raise SourceError(f"{file}:{n}: {why}")
            skipped.append(Skipped(file, f"{why}; skipped", n))
            continue
        if n == 1:
            text = text.removeprefix("\ufeff")
        yield n, text.rstrip("\r")


def median_fps(timestamps: list[float] | np.ndarray) -> float:
    """Frame rate from the median timestamp step; 0.0 when fewer than two distinct times."""
    t = np.asarray(timestamps, dtype=np.float64)
    if t.size < 2:
        return 0.0
    dt = np.diff(t)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if dt.size else 0.0


class IndexedSource:
    """A recording on disk: an index of entries, each decoded on demand into a ``Frame``.

    Subclasses fill ``entries`` and ``skipped`` at open and implement ``_decode`` (reading
    files through ``self.folder.path(name)``, which confines them to the recording's folder).
    ``len`` counts indexed frames whose files exist; iteration may yield fewer if some of them
    turn out undecodable (each is then recorded in ``skipped``). No usable entry at open, or
    no decodable frame by the end of an iteration, is a ``SourceError``.
    """

    format: str = "?"

    def __init__(
        self,
        path: str | os.PathLike[str],
        intrinsics: Intrinsics,
        entries: list[Entry],
        folder: Folder | None = None,
    ) -> None:
        self.path = Path(path)
        self.folder = folder if folder is not None else Folder(self.path)
        self.intrinsics = intrinsics
        self.entries = entries
        self.skipped: list[Skipped] = getattr(self, "skipped", [])
        if not entries:
            raise SourceError(
                f"{self.path}: no usable frame in this {self.format} recording" + _skip_summary(self.skipped)
            )
        self.fps = median_fps([e.timestamp for e in entries])
        self._closed = False

    # -- subclass hook
    def _decode(self, position: int, entry: Entry) -> Frame:
        raise NotImplementedError

    @property
    def _size(self) -> tuple[int, int]:
        return (self.intrinsics.width, self.intrinsics.height)

    # -- sequence protocol
    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, i: int) -> Frame:
        if not isinstance(i, int | np.integer):
            raise TypeError(f"{type(self).__name__} indices must be integers, not {type(i).__name__}")
        n = len(self.entries)
        j = int(i) + n if i < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"frame {i} out of range for {self.path} with {n} frames")
        return self._decode(j, self.entries[j])

    def __iter__(self) -> Iterator[Frame]:
        yielded = 0
        for j, entry in enumerate(self.entries):
            try:
                frame = self._decode(j, entry)
            except FrameDecodeError as e:
                skip = Skipped(e.file, e.reason, entry.line)
                if skip not in self.skipped:
                    self.skipped.append(skip)
                log.warning("skipping frame %d: %s", j, skip)
                continue
            yielded += 1
            yield frame
        if yielded == 0:
            raise SourceError(
                f"{self.path}: none of the {len(self.entries)} indexed frames could be "
                "decoded" + _skip_summary(self.skipped)
            )

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([e.timestamp for e in self.entries], dtype=np.float64)

    def segments(self) -> list[dict[str, Any]] | None:
        return None

    def info(self) -> dict[str, Any]:
        """What ``source_info`` reports: frames, size, fps, intrinsics, skipped, duration..."""
        t = self.timestamps
        return {
            "format": self.format,
            "path": str(self.path),
            "frames": len(self),
            "width": self.intrinsics.width,
            "height": self.intrinsics.height,
            "fps": self.fps,
            "duration_s": float(t[-1] - t[0]) if t.size else 0.0,
            "intrinsics": self.intrinsics.as_dict(),
            "skipped": [{"file": s.file, "line": s.line, "reason": s.reason} for s in self.skipped],
            "segments": self.segments(),
        }

    def close(self) -> None:
        self._closed = True

    def __enter__(self) -> IndexedSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r}, frames={len(self)}, fps={self.fps:.2f})"


def _skip_summary(skipped: list[Skipped], n: int = 3) -> str:
    if not skipped:
        return ""
    more = f" (and {len(skipped) - n} more)" if len(skipped) > n else ""
    return "; skipped: " + "; ".join(str(s) for s in skipped[:n]) + more


def depth_m_to_units(depth: np.ndarray, metres_per_unit: float, what: str) -> np.ndarray:
    """Metres -> uint16 units (rounded); NaN, <= 0 and out-of-range values become 0 (invalid)."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    units = np.zeros(d.shape, dtype=np.float64)
    units[valid] = np.rint(d[valid] / metres_per_unit)
    over = units > 65535
    if over.any():
        log.warning(
            "%s: %d depth values beyond the 16-bit range stored as invalid (0)", what, int(over.sum())
        )
        units[over] = 0
    return units.astype(np.uint16)


# ----------------------------------------------------------------------------------------------
# extras <-> JSON


def _to_json(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return {"__ndarray__": value.tolist(), "dtype": str(value.dtype)}
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _to_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_to_json(v) for v in value]
    return value


_EXTRA_KINDS = "biuf"  # numpy dtype kinds an extra's array may have: bool, ints, floats


def _from_json(value: Any) -> Any:
    """Inverse of ``_to_json``; a malformed ``__ndarray__`` is a ``TorchfaceError`` saying why."""
    if isinstance(value, dict):
        if "__ndarray__" in value:
            dtype_name = value.get("dtype", "float64")
            try:
                dtype = np.dtype(dtype_name) if isinstance(dtype_name, str) else None
            except TypeError:
                dtype = None
            if dtype is None or dtype.kind not in _EXTRA_KINDS:
                raise TorchfaceError(
                    f"array dtype is not a numeric numpy dtype name ({_type_name(dtype_name)})"
                )
            data = value["__ndarray__"]
            if not isinstance(data, list | int | float):
                raise TorchfaceError(
                    f"array data is a {_type_name(data)}, expected a (nested) list of numbers"
                )
            try:
                with np.errstate(all="ignore"):
                    return np.array(data, dtype=dtype)
            except (ValueError, TypeError, OverflowError):
                raise TorchfaceError(f"array data is ragged or does not fit dtype {dtype.name}") from None
        return {k: _from_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_from_json(v) for v in value]
    return value


def _clean_extra(name: str, line: int, extra: object, skipped: list[Skipped]) -> dict[str, Any]:
    """The keys of a frame's ``extra`` that decode; each one that does not is reported (the
    frame itself is fine: an extra is auxiliary data, not a reason to skip it)."""
    if extra is None:
        return {}
    if not isinstance(extra, dict):
        skipped.append(Skipped(name, f"extra is a {_type_name(extra)}, expected an object; ignored", line))
        return {}
    out = {}
    for k, v in extra.items():
        try:
            _from_json(v)
        except TorchfaceError as e:
            skipped.append(Skipped(name, f"extra {k[:40]!r}: {e}; ignored", line))
            continue
        except RecursionError:
            skipped.append(Skipped(name, f"extra {k[:40]!r}: nested too deeply; ignored", line))
            continue
        out[k] = v
    return out


# ----------------------------------------------------------------------------------------------
# writer


class RecordingWriter:
    """Write a ``rec:`` recording frame by frame, crash-safe (see the module docstring).

    dir: recording directory (created; refused if it already holds a recording unless
        ``overwrite=True``, which deletes only that recording's files)
    intrinsics: of the registered colour + depth pair
    sensor: free-text sensor description stored in ``recording.json``
    color_format: "png" (lossless) or "jpg" (``jpeg_quality``)
    png_compress_level: zlib level of the PNGs (0 = stored: fastest to write, for live capture)
    depth_scale_mm: millimetres per stored depth unit (1 = 1 mm, range 65.535 m)
    fsync: fsync files, index and directory per frame (turn off only for throw-away data)

    >>> import tempfile, numpy as np
    >>> from torchface.geometry.camera import Intrinsics
    >>> K = Intrinsics(4, 3, 5.0, 5.0, 1.5, 1.0)
    >>> d = tempfile.mkdtemp()
    >>> with RecordingWriter(d, K, overwrite=True) as w:
    ...     w.write((np.zeros((3, 4, 3), np.uint8), np.full((3, 4), 0.8)), timestamp=0.0)
    0
    >>> RecordingSource(d)[0].depth[0, 0]
    np.float32(0.8)
    """

    def __init__(
        self,
        dir: str | os.PathLike[str],
        intrinsics: Intrinsics,
        sensor: str = "unknown",
        color_format: str = "png",
        depth_scale_mm: float = 1.0,
        overwrite: bool = False,
        jpeg_quality: int = 95,
        fsync: bool = True,
        png_compress_level: int = 1,
        meta: dict[str, Any] | None = None,
    ) -> None:
        if color_format not in COLOR_FORMATS:
            raise TorchfaceError(f"color_format: expected one of {COLOR_FORMATS}, got {color_format!r}")
        lo, hi = DEPTH_SCALE_MM_RANGE
        if not (lo <= depth_scale_mm <= hi):  # what the reader accepts (False for NaN)
            raise TorchfaceError(
                f"depth_scale_mm: expected a number in [{lo:g}, {hi:g}], got {depth_scale_mm!r}"
            )
        self.dir = Path(dir)
        self.intrinsics = check_intrinsics(intrinsics)
        self.color_format = color_format
        self.depth_scale_mm = float(depth_scale_mm)
        self.jpeg_quality = int(jpeg_quality)
        if not 0 <= png_compress_level <= 9:
            raise TorchfaceError(f"png_compress_level: expected 0-9, got {png_compress_level!r}")
        self.png_compress_level = int(png_compress_level)
        self.fsync = fsync
        ours = [self.dir / n for n in ("recording.json", "frames.jsonl", "depth", "color")]
        if any(p.exists() for p in ours):
            if not overwrite:
                raise SourceError(f"{self.dir}: already holds a recording; pass overwrite=True to replace it")
            for p in ours:
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        (self.dir / "depth").mkdir(parents=True, exist_ok=True)
        (self.dir / "color").mkdir(parents=True, exist_ok=True)
        header = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "intrinsics": intrinsics.as_dict(),
            "depth_scale_mm": self.depth_scale_mm,
            "depth_file": "16-bit PNG, depth = value * depth_scale_mm millimetres, 0 = invalid",
            "color_format": color_format,
            "sensor": sensor,
            "created": datetime.now(UTC).isoformat(),
            "meta": _to_json(meta or {}),
        }
        write_atomic(self.dir / "recording.json", (json.dumps(header, indent=1) + "\n").encode(), fsync)
        self._index = open(self.dir / "frames.jsonl", "ab")  # noqa: SIM115 -- held open while writing
        if fsync:
            os.fsync(self._index.fileno())
            fsync_dir(self.dir)
        self._count = 0
        self._segment: str | None = None
        self._last_t = -math.inf

    # -- segments
    def begin_segment(self, name: str | None) -> None:
        """Label the following frames ``name`` (a calibration expression); None ends labelling."""
        self._segment = name

    def end_segment(self) -> None:
        self._segment = None

    @property
    def frames_written(self) -> int:
        return self._count

    def write(
        self,
        frame: Frame | tuple[np.ndarray, np.ndarray],
        timestamp: float | None = None,
        segment: str | None = None,
        extra: dict[str, Any] | None = None,
    ) -> int:
        """Append one frame; returns its index.

        frame: a ``Frame`` (its timestamp, segment and extra are used unless given here) or
            ``(color, depth)``: color (H, W, 3) uint8 RGB; depth (H, W) float metres (0/NaN =
            invalid) or an integer array already in stored units
        timestamp: seconds; required for arrays; must not decrease
        """
        if self._index.closed:
            raise TorchfaceError(f"{self.dir}: writer is closed")
        if isinstance(frame, Frame):
            color, depth = frame.color, frame.depth
            timestamp = frame.timestamp if timestamp is None else timestamp
            segment = frame.segment if segment is None else segment
            extra = {**frame.extra, **(extra or {})}
        else:
            try:
                color, depth = frame
            except (TypeError, ValueError):
                raise TorchfaceError("write: expected a Frame or a (color, depth) pair") from None
        if timestamp is None:
            raise TorchfaceError("write: a timestamp is required when writing arrays")
        timestamp = float(timestamp)
        if not math.isfinite(timestamp) or timestamp < self._last_t:
            raise TorchfaceError(
                f"write: timestamp {timestamp} is not finite or earlier than the previous {self._last_t}"
            )
        H, W = self.intrinsics.height, self.intrinsics.width
        color = np.asarray(color)
        depth = np.asarray(depth)
        if color.shape != (H, W, 3) or color.dtype != np.uint8:
            raise ShapeError(f"color: expected ({H}, {W}, 3) uint8, got {color.shape} {color.dtype}")
        if depth.shape != (H, W):
            raise ShapeError(f"depth: expected ({H}, {W}), got {depth.shape}")
        if np.issubdtype(depth.dtype, np.integer):
            if depth.min(initial=0) < 0 or depth.max(initial=0) > 65535:
                raise ShapeError("depth: integer depth must be in stored units within [0, 65535]")
            units = depth.astype(np.uint16)
        else:
            units = depth_m_to_units(depth, self.depth_scale_mm / 1000.0, f"{self.dir} frame {self._count}")
        i = self._count
        seg = segment if segment is not None else self._segment
        depth_name = f"depth/{i:06d}.png"
        color_name = f"color/{i:06d}.{self.color_format}"
        level = self.png_compress_level
        cbytes = (
            png_bytes(color, level) if self.color_format == "png" else jpeg_bytes(color, self.jpeg_quality)
        )
        # files first (temp + fsync + rename), then the index line: a kill never indexes a partial frame
        write_atomic(self.dir / depth_name, png_bytes(units, level), self.fsync)
        write_atomic(self.dir / color_name, cbytes, self.fsync)
        if self.fsync:
            fsync_dir(self.dir / "depth")
            fsync_dir(self.dir / "color")
        line = {
            "index": i,
            "timestamp": timestamp,
            "depth": depth_name,
            "color": color_name,
            "segment": seg,
            "extra": _to_json(extra or {}),
        }
        self._index.write((json.dumps(line) + "\n").encode())
        self._index.flush()
        if self.fsync:
            os.fsync(self._index.fileno())
        self._count += 1
        self._last_t = timestamp
        return i

    def close(self) -> None:
        if not self._index.closed:
            self._index.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# reader


# rec stores depth as uint16 * depth_scale_mm millimetres: 1 um to 1 m per unit
DEPTH_SCALE_MM_RANGE = (1e-3, 1e3)


def _read_header(folder: Folder) -> dict[str, Any]:
    hp = folder.root / "recording.json"
    if not folder.has("recording.json"):
        raise SourceError(f"{hp}: missing; not a {FORMAT_NAME} directory")
    header = folder.read_json("recording.json")
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        got = header.get("format") if isinstance(header, dict) else None
        shown = repr(got) if isinstance(got, str) and len(got) <= 40 else f"a {_type_name(got)}"
        raise SourceError(f"{hp}: format is {shown}, expected {FORMAT_NAME!r}")
    version = header.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or not 1 <= version <= FORMAT_VERSION:
        shown = repr(version) if type(version) is int and abs(version) < 10**6 else f"a {_type_name(version)}"
        raise SourceError(f"{hp}: version {shown} unsupported (this reader: 1 to {FORMAT_VERSION})")
    for key in ("intrinsics", "depth_scale_mm"):
        if key not in header:
            raise SourceError(f"{hp}: lacks the field {key!r}")
    return header


def _json_error(e: BaseException) -> str:
    """json's own message (positions only, no data) or a word for a nesting bomb."""
    if isinstance(e, RecursionError):
        return "nested too deeply"
    if isinstance(e, json.JSONDecodeError):
        return f"{e.msg} at line {e.lineno} column {e.colno}"
    return type(e).__name__


class RecordingSource(IndexedSource):
    """Read a ``rec:`` recording (random access, iteration, segments); see the module docstring."""

    format = "rec"

    def __init__(self, path: str | os.PathLike[str]) -> None:
        path = Path(path)
        folder = Folder(path)
        self.header = _read_header(folder)
        where = str(path / "recording.json")
        intrinsics = intrinsics_from_json(where, self.header["intrinsics"])
        self.depth_scale_mm = checked_scale(
            where, "depth_scale_mm", self.header["depth_scale_mm"], *DEPTH_SCALE_MM_RANGE
        )
        self.skipped = []
        entries = self._read_index(folder)
        super().__init__(path, intrinsics, entries, folder)

    def _read_index(self, folder: Folder) -> list[Entry]:
        ip = folder.root / "frames.jsonl"
        name = str(ip)
        if not folder.has("frames.jsonl"):
            raise SourceError(f"{ip}: missing; the recording has no index")
        raw = folder.read("frames.jsonl", INDEX_FILE_LIMIT)
        body, sep, tail = raw.rpartition(b"\n")
        if not sep:  # no newline at all: the only line is the partial one
            body, tail = b"", raw
        entries: list[Entry] = []
        n_lines = body.count(b"\n") + 1 if sep else 0
        if body:
            for n, text in text_lines(name, body, self.skipped):
                if not text.strip():
                    continue
                e = self._parse_line(folder, name, n, text)
                if e is not None:
                    entries.append(e)
        if tail.strip():
            self.skipped.append(
                Skipped(
                    name,
                    f"truncated last index line (partial write, {len(tail)} bytes), ignored",
                    n_lines + 1,
                )
            )
        entries = drop_duplicates(name, entries, self.skipped)
        return keep_in_order(name, entries, self.skipped)

    def _parse_line(self, folder: Folder, name: str, n: int, text: str) -> Entry | None:
        def skip(reason: str) -> None:
            self.skipped.append(Skipped(name, reason, n))

        try:
            d = json.loads(text)
        except (ValueError, RecursionError) as e:
            skip(f"unreadable index line ({_json_error(e)})")
            return None
        if not isinstance(d, dict):
            skip(f"unreadable index line (a JSON {_type_name(d)}, expected an object)")
            return None
        for key in ("timestamp", "depth", "color"):
            if key not in d:
                skip(f"unreadable index line (no field {key!r})")
                return None
        t = d["timestamp"]
        if isinstance(t, bool) or not isinstance(t, int | float):
            skip(f"unreadable index line (timestamp is a {_type_name(t)}, expected a number)")
            return None
        try:
            t = float(t)
        except OverflowError:
            t = math.inf
        why = timestamp_problem(t)
        if why is not None:
            skip(why)
            return None
        files = (d["depth"], d["color"])
        for key, f in zip(("depth", "color"), files):
            if not isinstance(f, str):
                skip(f"unreadable index line ({key} is a {_type_name(f)}, expected a file name)")
                return None
        for f in files:
            why = folder.problem(f)
            if why is not None:
                self.skipped.append(folder.skipped(name, n, f, why))
                return None
        index = d.get("index")
        if index is not None and (isinstance(index, bool) or not isinstance(index, int)):
            skip(f"field 'index' is a {_type_name(index)}, expected an integer; ignored")
            index = None
        segment = d.get("segment")
        if segment is not None and not isinstance(segment, str):
            skip(f"segment label is a {_type_name(segment)}, expected a string; the frame is read unlabelled")
            segment = None
        extra = _clean_extra(name, n, d.get("extra"), self.skipped)
        return Entry(t, files, n, {"index": index, "segment": segment, "extra": extra})

    def _decode(self, position: int, entry: Entry) -> Frame:
        depth_file, color_file = (self.folder.path(f) for f in entry.files)
        units = read_depth_png(depth_file, size=self._size)
        color = read_color(color_file, size=self._size)
        K = self.intrinsics
        depth = units.astype(np.float32) * np.float32(self.depth_scale_mm / 1000.0)
        d = entry.data
        extra = _from_json(d["extra"])
        extra["recording_index"] = d["index"]
        return Frame(entry.timestamp, color, depth, K, position, d["segment"], extra)

    def segments(self) -> list[dict[str, Any]]:
        """Contiguous runs of a segment label: ``{"name", "first", "last", "frames"}`` (positions)."""
        out: list[dict[str, Any]] = []
        for j, e in enumerate(self.entries):
            name = e.data.get("segment")
            if name is None:
                continue
            if out and out[-1]["name"] == name and out[-1]["last"] == j - 1:
                out[-1]["last"] = j
                out[-1]["frames"] += 1
            else:
                out.append({"name": name, "first": j, "last": j, "frames": 1})
        return out

    def info(self) -> dict[str, Any]:
        info = super().info()
        h = self.header
        # only strings from the free-form header fields: a NaN there would make info invalid JSON
        info.update(
            sensor=h.get("sensor") if isinstance(h.get("sensor"), str) else None,
            created=h.get("created") if isinstance(h.get("created"), str) else None,
            depth_scale_mm=self.depth_scale_mm,
            color_format=h.get("color_format") if isinstance(h.get("color_format"), str) else None,
            intrinsics_source="recording.json",
        )
        return info
