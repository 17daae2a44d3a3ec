"""Reading ``.npz`` archives without trusting them: every rig, prior and weights file goes here.

``np.load`` believes what a file says about itself: a 2 MB archive whose ``.npy`` header claims a
20000 x 20000 texture makes it allocate that much before noticing the data is not there, and a
damaged archive surfaces as whatever ``zipfile`` or ``numpy`` raise (``BadZipFile``, ``EOFError``,
a CRC error, an unpickling error). ``NpzReader`` checks, before allocating anything:

- the archive: readable ZIP directory, at most ``max_members`` members, each a ``NAME.npy``,
  stored or deflated, not encrypted, no duplicate names, every member's data inside the file;
- each member's claimed (uncompressed) size: at most ``max_array_bytes``, all together at most
  ``max_total_bytes``; a stored member's size equals its stored size, a deflated member claims no
  more than deflate can expand (1032:1);
- each ``.npy`` header (format 1.0 or 2.0): shape and dtype parse; the dtype is plain numbers,
  booleans or strings (no objects, so no pickles, no structured records); the bytes the shape and
  dtype need plus the header equal the member's size, so a claimed shape can never exceed the
  data that is present.

Then ``array`` reads the member whole, which checks its CRC-32, and returns a writable,
native-endian array; booleans must be bytes 0 or 1. Callers add their own limits on the shapes
(checked from ``header`` before reading) and on the values.

Every problem raises the caller's ``TorchfaceError`` subclass, with the file and the member named.
"""

from __future__ import annotations

import math
import os
import struct
import tokenize
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import numpy.lib.format as npy_format

from torchface.errors import TorchfaceError
from torchface.io.safe_json import loads_bounded

# What zipfile and numpy raise on damaged input. zipfile has no single base class for it: a
# damaged directory can give BadZipFile, EOFError, struct.error, an OverflowError from a size
# field, a UnicodeDecodeError from a name, NotImplementedError for an unknown method, ...
_DAMAGE = (
    zipfile.BadZipFile,
    zipfile.LargeZipFile,
    EOFError,
    OSError,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    OverflowError,
    NotImplementedError,
    struct.error,
    zlib.error,
    UnicodeError,
    SyntaxError,
    tokenize.TokenError,  # numpy tokenizes the header dict
    RecursionError,
    MemoryError,
)

DEFLATE_MAX_RATIO = 1032
"""Deflate cannot expand data by more than about 1032:1; a member claiming more is forged."""

_CHUNK = 1 << 24  # bytes read at a time into the array's buffer

KINDS = "biufUS"
"""dtype kinds a member may have: bool, signed, unsigned, float, unicode and byte strings."""

_KIND_NAMES = {"b": "bool", "i": "integer", "u": "integer", "f": "float", "U": "string", "S": "bytes"}


@dataclass(frozen=True)
class NpzLimits:
    """Bounds on what one archive may claim (bytes are uncompressed sizes)."""

    max_members: int = 4096
    max_array_bytes: int = 1 << 30
    max_total_bytes: int = 2 << 30
    max_ndim: int = 8
    max_header_bytes: int = 10000  # numpy's own default for untrusted headers
    max_string_bytes: int = 64 << 20


@dataclass(frozen=True)
class ArrayHeader:
    """What a member's ``.npy`` header claims (already checked against the member's size)."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype[Any]
    fortran_order: bool
    offset: int  # bytes of the .npy header before the data
    nbytes: int

    def describe(self) -> str:
        return f"{self.dtype.str} array of shape {self.shape}"


class NpzReader:
    """A checked ``.npz`` archive (module docstring); use as a context manager.

    path: the file; error: the ``TorchfaceError`` subclass to raise; what: a word for messages
    ("rig file", "prior file").
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        error: type[TorchfaceError] = TorchfaceError,
        limits: NpzLimits = NpzLimits(),
        what: str = "file",
    ) -> None:
        self.path = str(path)
        self.error = error
        self.limits = limits
        self.what = what
        self._headers: dict[str, ArrayHeader] = {}
        p = Path(path)
        if not p.is_file():
            self.fail(f"no such {what}" if not p.exists() else f"not a {what}: it is not a regular file")
        try:
            self._size = p.stat().st_size
            self._zip = zipfile.ZipFile(p)
        except _DAMAGE as e:
            self.fail(f"not a readable {what} (.npz): {_say(e)}")
        try:
            self._members = self._check_directory()
        except BaseException:
            self._zip.close()
            raise

    # ------------------------------------------------------------------ context
    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._zip.close()

    def fail(self, msg: str, member: str | None = None) -> NoReturn:
        where = f"{self.path}: " + (f"member {member!r}: " if member is not None else "")
        raise self.error(where + msg)

    # ---------------------------------------------------------------- directory
    def _check_directory(self) -> dict[str, zipfile.ZipInfo]:
        lim = self.limits
        try:
            infos = self._zip.infolist()
        except _DAMAGE as e:  # pragma: no cover - infolist is a list already read
            self.fail(f"not a readable {self.what} (.npz): {_say(e)}")
        if len(infos) > lim.max_members:
            self.fail(f"{len(infos)} members, more than the {lim.max_members} allowed")
        members: dict[str, zipfile.ZipInfo] = {}
        total = 0
        for info in infos:
            fname = info.filename
            if not fname.endswith(".npy"):
                self.fail(f"member {fname!r} is not a .npy array")
            name = fname[: -len(".npy")]
            if name in members:
                self.fail("appears twice in the archive", name)
            if info.flag_bits & 0x1:
                self.fail("is encrypted", name)
            if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
                self.fail(
                    f"compression method {info.compress_type} is not supported (stored or deflate)", name
                )
            if info.file_size > lim.max_array_bytes + lim.max_header_bytes:
                self.fail(
                    f"claims {info.file_size} bytes, more than the {lim.max_array_bytes} allowed per array",
                    name,
                )
            if info.compress_type == zipfile.ZIP_STORED and info.compress_size != info.file_size:
                self.fail(
                    f"stored member of {info.file_size} bytes occupies {info.compress_size}: damaged", name
                )
            if info.file_size > DEFLATE_MAX_RATIO * info.compress_size + 1024:
                self.fail(
                    f"claims {info.file_size} bytes from {info.compress_size} compressed, "
                    "more than deflate can expand: damaged or forged",
                    name,
                )
            if info.header_offset + info.compress_size > self._size:
                self.fail(f"data runs past the end of the {self._size}-byte file: truncated", name)
            total += info.file_size
            members[name] = info
        if total > lim.max_total_bytes:
            self.fail(f"members claim {total} bytes together, more than the {lim.max_total_bytes} allowed")
        return members

    @property
    def files(self) -> tuple[str, ...]:
        """Member names without ``.npy``, in archive order."""
        return tuple(self._members)

    def __contains__(self, name: object) -> bool:
        return name in self._members

    # ------------------------------------------------------------------ headers
    def header(self, name: str) -> ArrayHeader:
        """The checked header of member ``name`` (read once; no data is read)."""
        if name in self._headers:
            return self._headers[name]
        if name not in self._members:
            self.fail(f"lacks the array {name!r}")
        info = self._members[name]
        lim = self.limits
        try:
            with self._zip.open(info) as f:
                version = npy_format.read_magic(f)
                if version == (1, 0):
                    shape, fortran, dtype = npy_format.read_array_header_1_0(
                        f, max_header_size=lim.max_header_bytes
                    )
                elif version == (2, 0):
                    shape, fortran, dtype = npy_format.read_array_header_2_0(
                        f, max_header_size=lim.max_header_bytes
                    )
                else:
                    self.fail(f".npy format version {version} is not supported (1.0 or 2.0)", name)
                offset = f.tell()
        except self.error:
            raise
        except _DAMAGE as e:
            self.fail(f"not a readable .npy array: {_say(e)}", name)
        if not isinstance(dtype, np.dtype) or dtype.hasobject:
            self.fail("holds Python objects (pickled data), which are never loaded", name)
        if dtype.kind not in KINDS or dtype.fields is not None or dtype.subdtype is not None:
            self.fail(f"dtype {dtype.str!r} is not plain numbers, booleans or strings", name)
        if not isinstance(shape, tuple) or not all(isinstance(d, int) and d >= 0 for d in shape):
            self.fail(f"shape {shape!r} is not a tuple of sizes >= 0", name)
        if len(shape) > lim.max_ndim:
            self.fail(f"has {len(shape)} dimensions, more than {lim.max_ndim}", name)
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        if count > lim.max_array_bytes or nbytes > lim.max_array_bytes:
            self.fail(
                f"shape {shape} of {dtype.str} claims {nbytes} bytes, "
                f"more than the {lim.max_array_bytes} allowed",
                name,
            )
        if offset + nbytes != info.file_size:
            self.fail(
                f"header claims shape {shape} of {dtype.str} ({nbytes} bytes) but the member holds "
                f"{info.file_size - offset}: truncated or damaged",
                name,
            )
        h = ArrayHeader(name, tuple(shape), dtype, bool(fortran), offset, nbytes)
        self._headers[name] = h
        return h

    def check(
        self,
        name: str,
        kinds: str | None = None,
        shape: tuple[int | None, ...] | None = None,
        ndim: int | None = None,
    ) -> ArrayHeader:
        """The header of ``name`` if its dtype kind is in ``kinds`` and its shape matches.

        shape: expected sizes, None = any; ndim: expected number of dims (when shape is None).
        """
        h = self.header(name)
        if kinds is not None and h.dtype.kind not in kinds:
            want = " or ".join(dict.fromkeys(_KIND_NAMES[k] for k in kinds))
            self.fail(f"expected a {want} array, got {h.describe()}", name)
        if shape is not None:
            ok = len(h.shape) == len(shape) and all(e is None or e == a for e, a in zip(shape, h.shape))
            if not ok:
                want = (
                    "("
                    + ", ".join("*" if e is None else str(e) for e in shape)
                    + ("," if len(shape) == 1 else "")
                    + ")"
                )
                self.fail(f"expected shape {want}, got {h.shape}", name)
        elif ndim is not None and len(h.shape) != ndim:
            self.fail(f"expected {ndim} dimension(s), got shape {h.shape}", name)
        return h

    # --------------------------------------------------------------------- data
    def array(
        self,
        name: str,
        kinds: str | None = None,
        shape: tuple[int | None, ...] | None = None,
        ndim: int | None = None,
    ) -> np.ndarray:
        """Member ``name`` as a writable native-endian array (checks as ``check``, then the CRC)."""
        h = self.check(name, kinds, shape, ndim)
        info = self._members[name]
        buf = bytearray(info.file_size)
        view = memoryview(buf)
        try:
            with self._zip.open(info) as f:
                pos = 0
                while pos < len(buf):
                    chunk = f.read(min(_CHUNK, len(buf) - pos))
                    if not chunk:
                        self.fail(f"ends after {pos} of {len(buf)} bytes: truncated", name)
                    view[pos : pos + len(chunk)] = chunk
                    pos += len(chunk)
                if f.read(1):
                    self.fail("holds more data than its size says: damaged", name)
        except self.error:
            raise
        except _DAMAGE as e:
            self.fail(f"cannot be read: {_say(e)}", name)
        finally:
            view.release()
        count = math.prod(h.shape)
        arr = np.frombuffer(buf, dtype=h.dtype, count=count, offset=h.offset)
        arr = arr.reshape(h.shape[::-1]).T if h.fortran_order else arr.reshape(h.shape)
        if not arr.dtype.isnative:
            arr = arr.astype(arr.dtype.newbyteorder("="))
        if arr.dtype.kind == "b" and count and int(arr.view(np.uint8).max()) > 1:
            self.fail("boolean array holds bytes other than 0 and 1: damaged", name)
        if arr.dtype.kind == "U" and count:
            codes = np.ascontiguousarray(arr).reshape(-1).view(np.uint32)
            if codes.size and int(codes.max()) > 0x10FFFF:  # numpy would fail converting to str
                self.fail("string holds characters outside Unicode: damaged", name)
        return arr

    def string(self, name: str, max_chars: int | None = None) -> str:
        """A 0-d string member as ``str``."""
        h = self.check(name, "U", shape=())
        if max_chars is not None and h.dtype.itemsize // 4 > max_chars:
            self.fail(f"string of {h.dtype.itemsize // 4} characters, more than {max_chars}", name)
        if h.dtype.itemsize > self.limits.max_string_bytes:
            self.fail(f"string of {h.dtype.itemsize} bytes, more than {self.limits.max_string_bytes}", name)
        arr = self.array(name)
        try:
            return str(arr[()])
        except _DAMAGE as e:  # code points outside Unicode
            self.fail(f"not a valid string: {_say(e)}", name)

    def strings(self, name: str, length: int | None = None) -> tuple[str, ...]:
        """A 1-d string member as a tuple of ``str``."""
        arr = self.array(name, "U", shape=(length,))
        try:
            return tuple(str(s) for s in arr)
        except _DAMAGE as e:
            self.fail(f"not valid strings: {_say(e)}", name)

    def integer(self, name: str, lo: int | None = None, hi: int | None = None) -> int:
        """A 0-d integer member (not bool, not float) as ``int``, within [lo, hi]."""
        v = int(self.array(name, "iu", shape=())[()])
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            rng = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"
            self.fail(f"value {v} outside {rng}", name)
        return v

    def number(self, name: str, positive: bool = False) -> float:
        """A 0-d integer or float member as a finite ``float`` (> 0 with ``positive``)."""
        v = float(self.array(name, "iuf", shape=())[()])
        if not math.isfinite(v):
            self.fail(f"value {v} is not finite", name)
        if positive and not v > 0:
            self.fail(f"value {v} must be > 0", name)
        return v

    def json(self, name: str, max_depth: int = 32) -> Any:
        """A 0-d string member parsed as JSON (``torchface.io.safe_json`` bounds)."""
        text = self.string(name)
        return loads_bounded(text, f"{self.path}: member {name!r}", self.error, max_depth=max_depth)


def finite_or_fail(reader: NpzReader, name: str, arr: np.ndarray) -> np.ndarray:
    """``arr`` if every value is finite, else the reader's error naming the member and a count."""
    if arr.dtype.kind == "f":
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        if bad:
            reader.fail(f"{bad} NaN or infinite value(s)", name)
    return arr


def _say(e: BaseException) -> str:
    text = str(e) or type(e).__name__
    return text if len(text) <= 300 else text[:300] + "..."
