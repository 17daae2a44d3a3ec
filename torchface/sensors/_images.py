"""Image-file helpers shared by the recording readers and writers, and their errors.

Every decoder checks the file's magic bytes against what the caller expects, so a JPEG renamed
``.png`` or a PPM where a PGM belongs is reported as such, and wraps the decoder's own failure
(truncated data, bad header) in a ``FrameDecodeError`` that names the file. Errors describe what
is wrong and never quote the file's bytes: a recording may name any file, and its contents are
nobody's business in a log. Files are read by ``read_regular``: regular files only (a FIFO or a
device named by a recording would block or never end), up to a size limit. Given the expected
``size``, a decoder refuses an image of another size from its header, before decoding pixels (a
PNG header may claim gigapixels).

Pixels are decoded by OpenCV where it is installed (the ``detect`` extra) and gives the same
array as Pillow, else by Pillow: measured on a 640x480 frame, OpenCV decodes an 8-bit RGB PNG in
~5 ms of CPU where Pillow takes ~8 and a 16-bit depth PNG ~10% faster (bench/decode.py); JPEG
stays with Pillow (see ``_cv2_color``). Pillow still reads the header first (format, mode, size: the
checks above and its decompression-bomb limit apply before any pixel is decoded), and OpenCV is
used only for the layouts whose output is tested to be bit-identical to Pillow's
(tests/torchface/sensors/test_decode.py). A file OpenCV cannot decode, or decodes to another
shape, is decoded again by Pillow, so a broken file gets Pillow's error (or its result) as before.

Writers go through ``write_atomic``: data is written to a temporary name in the same directory,
flushed, fsynced, then ``os.replace``d onto its final name, so a reader (or a process killed
half-way) never sees a partial file under the final name.
"""

from __future__ import annotations

import functools
import io
import os
import re
import stat
import struct
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from torchface.errors import TorchfaceError


class SourceError(TorchfaceError):
    """A frame source (recording directory, index, URI) cannot be opened or is inconsistent."""


class UnknownSourceError(SourceError):
    """A source URI has an unknown scheme, or a bare directory matches no known layout."""


class FrameDecodeError(SourceError):
    """One frame's file is missing or cannot be decoded; the message names the file."""

    def __init__(self, file: str | os.PathLike[str], reason: str) -> None:
        self.file = str(file)
        self.reason = reason
        super().__init__(f"{self.file}: {reason}")


PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
JPEG_MAGIC = b"\xff\xd8\xff"


def sniff(data: bytes) -> str:
    """Name of the image format of ``data`` by its magic bytes ('png', 'jpeg', 'P5', ...)."""
    if data.startswith(PNG_MAGIC):
        return "png"
    if data.startswith(JPEG_MAGIC):
        return "jpeg"
    if len(data) >= 2 and data[:1] == b"P" and data[1:2] in b"123456":
        return data[:2].decode()
    return "unknown"


_KIND_NAMES = {"png": "PNG", "jpeg": "JPEG", "P5": "PGM (P5)", "P6": "PPM (P6)", "unknown": "unrecognised"}


# no frame image of a Kinect-class sensor comes near this; a larger file is not one of ours
IMAGE_FILE_LIMIT = 256 * 2**20


def read_regular(path: str | os.PathLike[str], limit: int, error: type[SourceError] | None = None) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes.

    error: the exception class raised (with the file and the reason); ``FrameDecodeError`` by
    default. FIFOs, devices and directories are refused without blocking (O_NONBLOCK, fstat).
    """
    path = Path(path)

    def fail(reason: str) -> SourceError:
        if error is None:
            return FrameDecodeError(path, reason)
        return error(f"{path}: {reason}")

    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise fail("file is missing") from None
    except (OSError, ValueError) as e:  # ValueError: a NUL in the name
        raise fail(f"cannot be opened ({getattr(e, 'strerror', None) or e})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise fail("not a regular file")
        if st.st_size > limit:
            raise fail(f"{st.st_size} bytes, more than the {limit} this reader accepts")
        chunks = []
        left = limit + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as e:
        raise fail(f"cannot be read ({e.strerror or e})") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) > limit:  # grew while being read
        raise fail(f"more than the {limit} bytes this reader accepts")
    return data


def _read_bytes(path: Path) -> bytes:
    return read_regular(path, IMAGE_FILE_LIMIT)


def _check_kind(path: Path, data: bytes, expected: tuple[str, ...]) -> str:
    kind = sniff(data)
    if kind not in expected:
        want = " or ".join(_KIND_NAMES.get(k, k) for k in expected)
        got = _KIND_NAMES.get(kind, kind)
        raise FrameDecodeError(path, f"expected {want} data, the file holds {got} data")
    return kind


def _size_error(path: Path, got: tuple[int, int], want: tuple[int, int]) -> FrameDecodeError:
    return FrameDecodeError(path, f"size {got[0]}x{got[1]} differs from the intrinsics' {want[0]}x{want[1]}")


def _pil_open(path: Path, data: bytes, size: tuple[int, int] | None) -> Image.Image:
    """The image's header (format, mode, size) read by Pillow; no pixel is decoded yet."""
    try:
        with warnings.catch_warnings():
            if size is not None:  # checked below, before any pixel is decoded
                warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            img = Image.open(io.BytesIO(data))
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError... for broken files
        raise FrameDecodeError(path, f"cannot be decoded ({type(e).__name__}: {_short(e)})") from None
    if size is not None and img.size != size:
        raise _size_error(path, img.size, size)  # from the header, before any pixel is decoded
    return img


def _pil_load(path: Path, img: Image.Image) -> Image.Image:
    try:
        img.load()
    except Exception as e:  # PIL raises OSError, SyntaxError, ValueError... for broken files
        raise FrameDecodeError(path, f"cannot be decoded ({type(e).__name__}: {_short(e)})") from None
    return img


@functools.cache
def _cv2() -> Any:
    """OpenCV's module, or None when it is not installed; imported on the first frame, not at
    import time (it costs ~0.1 s of start-up)."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def _png_layout(data: bytes) -> tuple[int, int]:
    """(bit depth, colour type) from the PNG's IHDR chunk; (0, 0), a layout left to Pillow, if
    IHDR is not the first chunk or the chunks are cut or claim more bytes than the file holds."""
    if data[12:16] != b"IHDR" or len(data) < 26 or not _png_chunks_whole(data):
        return 0, 0
    return data[24], data[25]


_PNG_CHUNK_HEAD = struct.Struct(">I4s")


def _png_chunks_whole(data: bytes) -> bool:
    """Whether ``data``'s chunks (length, type, body, CRC) fit in it, up to an IEND chunk.

    OpenCV's PNG reader believes a chunk's length field: a flipped bit there made it spend 4-11 s
    and gigabytes on a 300-byte file (test_decode.py). Such a file, or a cut one, goes to Pillow."""
    pos, n = 8, len(data)
    while pos + 12 <= n:
        length, kind = _PNG_CHUNK_HEAD.unpack_from(data, pos)
        pos += 12 + length
        if length >= 2**31 or pos > n:  # the PNG standard caps lengths at 2^31 - 1
            return False
        if kind == b"IEND":
            return True
    return False


# (bit depth, colour type) of the PNGs OpenCV decodes exactly as Pillow does (test_decode.py):
# for colour, grey of 2-8 bits, palette of 1-8, grey+alpha, RGB and RGBA of 8 and 16 bits (alpha
# dropped, grey and palette expanded, 16-bit samples cut to their high byte, as Pillow's
# convert("RGB") does); 16-bit grey for depth. Other layouts go to Pillow.
_CV2_COLOR_PNG = {
    (2, 0),
    (4, 0),
    (8, 0),
    (8, 2),
    (16, 2),
    (1, 3),
    (2, 3),
    (4, 3),
    (8, 3),
    (8, 4),
    (8, 6),
    (16, 6),
}
_CV2_DEPTH_PNG = {(16, 0)}


def _cv2_decode(data: bytes, flags: int, shape: tuple[int, ...], dtype: type) -> np.ndarray | None:
    """OpenCV's decode of ``data`` if it has the expected shape and dtype, else None."""
    cv2 = _cv2()
    if cv2 is None:
        return None
    try:
        arr = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    except cv2.error:
        return None
    if arr is None or arr.shape != shape or arr.dtype != dtype:
        return None
    return arr


def _cv2_color(kind: str, img: Image.Image, data: bytes) -> np.ndarray | None:
    # JPEG stays with Pillow: where a damaged file's header reads differently to Pillow's own
    # parser and to libjpeg, or data is missing (libjpeg fills it with grey), OpenCV returns an
    # image that Pillow refuses (found by test_decode.py's damaged files)
    cv2 = _cv2()
    if cv2 is None or kind != "png" or _png_layout(data) not in _CV2_COLOR_PNG:
        return None
    w, h = img.size
    # Pillow ignores EXIF orientation; so must OpenCV
    rgb = getattr(cv2, "IMREAD_COLOR_RGB", None)
    flags = (rgb if rgb is not None else cv2.IMREAD_COLOR) | cv2.IMREAD_IGNORE_ORIENTATION
    arr = _cv2_decode(data, flags, (h, w, 3), np.uint8)
    if arr is not None and rgb is None:  # OpenCV < 4.11 decodes to BGR only
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    return arr


def _short(e: BaseException, n: int = 120) -> str:
    """A decoder's message, cut: it describes the failure, it is not a place for file data."""
    text = str(e).replace("\n", " ")
    return text if len(text) <= n else text[: n - 3] + "..."


def read_depth_png(path: str | os.PathLike[str], size: tuple[int, int] | None = None) -> np.ndarray:
    """A single-channel 16-bit PNG as ``(H, W)`` uint16 (raw units, no scaling).

    size: expected (width, height); another size is a ``FrameDecodeError`` before decoding
    """
    path = Path(path)
    data = _read_bytes(path)
    _check_kind(path, data, ("png",))
    img = _pil_open(path, data, size)
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise FrameDecodeError(path, f"expected a 16-bit single-channel depth PNG, got PIL mode {img.mode!r}")
    cv2 = _cv2()
    if cv2 is not None and _png_layout(data) in _CV2_DEPTH_PNG:
        fast = _cv2_decode(data, cv2.IMREAD_UNCHANGED, (img.size[1], img.size[0]), np.uint16)
        if fast is not None:
            return fast
    arr = np.asarray(_pil_load(path, img))
    if arr.dtype != np.uint16:
        if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
            raise FrameDecodeError(path, "depth values outside the 16-bit range")
        arr = arr.astype(np.uint16)
    return np.ascontiguousarray(arr)


_BY_SUFFIX = {".png": ("png",), ".jpg": ("jpeg",), ".jpeg": ("jpeg",), ".ppm": ("P6",)}


def read_color(
    path: str | os.PathLike[str], formats: tuple[str, ...] | None = None, size: tuple[int, int] | None = None
) -> np.ndarray:
    """A colour image (PNG/JPEG/PPM) as ``(H, W, 3)`` uint8 RGB; grey or RGBA are converted.

    formats: accepted contents ('png', 'jpeg', 'P6'); default: the one the file's suffix names,
    so a JPEG renamed ``.png`` is an error, not silently decoded
    size: expected (width, height); another size is a ``FrameDecodeError`` before decoding
    """
    path = Path(path)
    data = _read_bytes(path)
    if formats is None:
        formats = _BY_SUFFIX.get(path.suffix.lower(), ("png", "jpeg"))
    kind = _check_kind(path, data, formats)
    if kind == "P6":
        arr = read_pnm(path, "P6", data=data, size=size)
        if arr.dtype != np.uint8:
            raise FrameDecodeError(path, "expected an 8-bit PPM (maxval < 256), got a 16-bit one")
        return arr
    img = _pil_open(path, data, size)
    # 16-bit colour PNGs open as "RGB" with the low bytes dropped, or as I;16 (grey): refuse the latter
    if img.mode not in ("RGB", "RGBA", "L", "LA", "P", "PA"):
        raise FrameDecodeError(path, f"expected an 8-bit colour image, got PIL mode {img.mode!r}")
    fast = _cv2_color(kind, img, data)
    if fast is not None:
        return fast
    return np.ascontiguousarray(np.asarray(_pil_load(path, img).convert("RGB")))


_PNM_HEADER = re.compile(rb"\A(P[56])(?:\s|#[^\n]*\n)+(\d+)(?:\s|#[^\n]*\n)+(\d+)(?:\s|#[^\n]*\n)+(\d+)\s")


def read_pnm(
    path: str | os.PathLike[str],
    kind: str,
    byteorder: str = ">",
    data: bytes | None = None,
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """A binary PGM (``kind='P5'``) or PPM (``'P6'``).

    Returns ``(H, W)`` (P5) or ``(H, W, 3)`` (P6), uint8 for maxval < 256 else uint16 read with
    ``byteorder`` ('>' = the Netpbm standard, '<' = what libfreenect's ``record`` writes).
    size: expected (width, height); another size is a ``FrameDecodeError``
    """
    path = Path(path)
    if data is None:
        data = _read_bytes(path)
    _check_kind(path, data, (kind,))
    m = _PNM_HEADER.match(data[:512])
    if not m:
        raise FrameDecodeError(path, f"malformed {kind} header (expected '{kind} width height maxval')")
    digits = [m.group(i) for i in (2, 3, 4)]
    if any(len(g) > 9 for g in digits):
        raise FrameDecodeError(path, f"bad {kind} header values: a number of more than 9 digits")
    w, h, maxval = (int(g) for g in digits)
    if not (0 < maxval < 65536) or w <= 0 or h <= 0:
        raise FrameDecodeError(path, f"bad {kind} header values: width {w}, height {h}, maxval {maxval}")
    if size is not None and (w, h) != size:
        raise _size_error(path, (w, h), size)
    channels = 3 if kind == "P6" else 1
    dtype = np.dtype(np.uint8) if maxval < 256 else np.dtype(byteorder + "u2")
    need = w * h * channels * dtype.itemsize
    body = data[m.end() :]
    if len(body) < need:
        raise FrameDecodeError(
            path, f"truncated: {len(body)} bytes of pixel data, {w}x{h} {kind} needs {need}"
        )
    arr = np.frombuffer(body, dtype=dtype, count=w * h * channels)
    arr = arr.reshape((h, w, 3) if channels == 3 else (h, w))
    return arr.astype(dtype.newbyteorder("=")) if dtype.itemsize == 2 else arr.copy()


def pnm_bytes(arr: np.ndarray, byteorder: str = ">") -> bytes:
    """Binary PGM/PPM of a ``(H, W)`` uint16 / uint8 or ``(H, W, 3)`` uint8 image.

    The header is one line (``P5 W H MAXVAL\\n``): libfreenect's fakenect needs exactly that.
    """
    if arr.ndim == 3 and arr.shape[2] == 3 and arr.dtype == np.uint8:
        header = f"P6 {arr.shape[1]} {arr.shape[0]} 255\n"
        return header.encode() + np.ascontiguousarray(arr).tobytes()
    if arr.ndim == 2 and arr.dtype in (np.uint8, np.uint16):
        maxval = 255 if arr.dtype == np.uint8 else 65535
        header = f"P5 {arr.shape[1]} {arr.shape[0]} {maxval}\n"
        body = arr.astype(np.dtype(f"{byteorder}u2")) if arr.dtype == np.uint16 else arr
        return header.encode() + np.ascontiguousarray(body).tobytes()
    raise TorchfaceError(f"pnm: expected (H, W) uint8/uint16 or (H, W, 3) uint8, got {arr.shape} {arr.dtype}")


def png_bytes(arr: np.ndarray, compress_level: int = 1) -> bytes:
    """PNG of a ``(H, W)`` uint16 depth map or a ``(H, W, 3)`` uint8 RGB image.

    compress_level: zlib level 0-9; 0 stores without compression (about 3x faster to write
    than 1 and about twice the size: what live recording uses to keep up with the sensor).
    OpenCV's encoder when it is installed (the ``detect`` extra; measured ~2x faster than
    Pillow's), else Pillow's: the same standard PNG either way. At level 0 OpenCV's rows are
    left unfiltered: filters only help a compressor, and undoing them was most of the decode
    (a stored 640x480 frame, measured: depth 3.4 -> 0.8 ms to decode and 5.8 -> 0.9 ms to
    encode, colour 2.1 -> 1.2 and 13.9 -> 3.0 ms; the file's size is the same)."""
    arr = np.ascontiguousarray(arr)
    try:
        import cv2
    except ImportError:
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="PNG", compress_level=compress_level)
        return buf.getvalue()
    bgr = arr[..., ::-1] if arr.ndim == 3 else arr  # OpenCV writes BGR channel order
    params = [cv2.IMWRITE_PNG_COMPRESSION, compress_level]
    if compress_level == 0 and hasattr(cv2, "IMWRITE_PNG_FILTER"):  # OpenCV >= 4.10
        params += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]
    ok, data = cv2.imencode(".png", np.ascontiguousarray(bgr), params)
    if not ok:
        raise ValueError(f"PNG encoding failed for an array of shape {arr.shape} {arr.dtype}")
    return data.tobytes()


def jpeg_bytes(arr: np.ndarray, quality: int = 95) -> bytes:
    """JPEG of a ``(H, W, 3)`` uint8 RGB image."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(arr)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def fsync_dir(path: str | os.PathLike[str]) -> None:
    """fsync a directory so that renames inside it survive a power loss (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path: str | os.PathLike[str], data: bytes, fsync: bool = True) -> None:
    """Write ``data`` to a temporary name beside ``path``, fsync it, then rename it onto ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed write leaves nothing behind
        raise
