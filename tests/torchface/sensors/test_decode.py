"""Frame decoding by OpenCV gives the very arrays Pillow gives, and the same errors.

Each case decodes one file twice through the readers: with OpenCV (when installed) and with it
hidden, as on a machine without the ``detect`` extra, where Pillow decodes everything.
"""

from __future__ import annotations

import io
import re
import struct
import sys
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from torchface.sensors import _images
from torchface.sensors._images import FrameDecodeError, png_bytes, read_color, read_depth_png

cv2 = pytest.importorskip("cv2")

SAMPLE = Path(__file__).resolve().parents[3].parent / "shared" / "data" / "sample-tum-ict"


@pytest.fixture
def without_cv2(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """OpenCV not importable, as where the detect extra is not installed."""
    _images._cv2.cache_clear()
    monkeypatch.setitem(sys.modules, "cv2", None)  # `import cv2` raises ImportError
    yield
    _images._cv2.cache_clear()


@pytest.fixture
def imdecode_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Counts OpenCV's decodes, so a case that silently fell back to Pillow is seen."""
    calls: list[int] = []
    real = cv2.imdecode

    def spy(buf: np.ndarray, flags: int) -> np.ndarray | None:
        calls.append(flags)
        return real(buf, flags)

    _images._cv2.cache_clear()
    monkeypatch.setattr(cv2, "imdecode", spy)
    return calls


def _both(read: Callable[[], np.ndarray], monkeypatch: pytest.MonkeyPatch) -> tuple[object, object]:
    """``read()``'s outcome (an array or the error's message) with OpenCV, then with Pillow only."""

    def outcome() -> object:
        try:
            return read()
        except FrameDecodeError as e:  # Pillow names its BytesIO by address: not a difference
            return re.sub(r" at 0x[0-9a-f]+", "", f"error: {e}")

    _images._cv2.cache_clear()
    fast = outcome()
    with monkeypatch.context() as m:
        m.setitem(sys.modules, "cv2", None)
        _images._cv2.cache_clear()
        slow = outcome()
    _images._cv2.cache_clear()
    return fast, slow


def _assert_same(fast: object, slow: object) -> None:
    if isinstance(slow, np.ndarray):
        assert isinstance(fast, np.ndarray), fast
        assert fast.dtype == slow.dtype and fast.shape == slow.shape
        assert fast.flags.c_contiguous
        np.testing.assert_array_equal(fast, slow)
    else:
        assert isinstance(fast, str), f"decoded where Pillow says {slow}"
        assert fast == slow


def _png(im: Image.Image, **kw: object) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="PNG", **kw)
    return buf.getvalue()


def _jpeg(im: Image.Image, **kw: object) -> bytes:
    buf = io.BytesIO()
    im.save(buf, format="JPEG", **kw)
    return buf.getvalue()


def _cv2_png(arr: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", arr)
    assert ok
    return bytes(data.tobytes())


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))


def _raw_png(arr: np.ndarray, colour_type: int, interlaced: bool = False) -> bytes:
    """A PNG of a (H, W[, C]) uint8 or uint16 array written by hand: unfiltered rows, Adam7
    passes (x0, y0, dx, dy of the PNG standard) when ``interlaced`` (no encoder here writes them)."""
    h, w = arr.shape[:2]
    big = arr.astype(arr.dtype.newbyteorder(">"))
    passes = [big[y0::dy, x0::dx] for x0, y0, dx, dy in _ADAM7] if interlaced else [big]
    rows = b"".join(b"\0" + row.tobytes() for sub in passes if sub.size for row in sub)
    ihdr = struct.pack(">IIBBBBB", w, h, 8 * arr.dtype.itemsize, colour_type, 0, 0, int(interlaced))
    body = _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(rows)) + _chunk(b"IEND", b"")
    return b"\x89PNG\r\n\x1a\n" + body


def _with_chunk(png: bytes, kind: bytes, body: bytes) -> bytes:
    """``png`` with an ancillary chunk inserted right after IHDR (8 + 25 bytes)."""
    return png[:33] + _chunk(kind, body) + png[33:]


_RNG = np.random.default_rng(16)
_RGB = _RNG.integers(0, 256, (19, 27, 3), dtype=np.uint8)  # odd sizes: no row happens to align
_IM = Image.fromarray(_RGB)
_ORIENTED = Image.Exif()
_ORIENTED[0x0112] = 6  # "rotate 90°": Pillow ignores it, OpenCV would apply it unless told not to

# each colour layout the readers accept; name -> (file bytes, OpenCV expected to decode it)
COLOUR_FILES: dict[str, tuple[bytes, bool]] = {
    "png rgb8": (_png(_IM), True),
    "png rgba8 (alpha dropped)": (_png(Image.fromarray(np.dstack([_RGB, _RGB[..., 0]]))), True),
    "png grey8": (_png(_IM.convert("L")), True),
    "png grey4": (_png(_IM.convert("L"), bits=4), True),
    "png grey2": (_png(_IM.convert("L"), bits=2), True),
    "png grey+alpha8": (_png(_IM.convert("LA")), True),
    "png palette8": (_png(_IM.convert("P")), True),
    "png palette8 with tRNS": (_png(_IM.convert("P"), transparency=3), True),
    "png palette4": (_png(_IM.convert("P", palette=Image.Palette.ADAPTIVE, colors=16), bits=4), True),
    "png palette2": (_png(_IM.convert("P", palette=Image.Palette.ADAPTIVE, colors=4), bits=2), True),
    "png palette1": (_png(_IM.convert("P", palette=Image.Palette.ADAPTIVE, colors=2), bits=1), True),
    "png grey8 with tRNS": (_png(_IM.convert("L"), transparency=7), True),
    "png rgb8 with tRNS": (_png(_IM, transparency=(1, 2, 3)), True),
    "png rgb16 (high bytes)": (_cv2_png(_RNG.integers(0, 65536, (19, 27, 3), dtype=np.uint16)), True),
    "png rgba16": (_cv2_png(_RNG.integers(0, 65536, (19, 27, 4), dtype=np.uint16)), True),
    "png rgb8 with EXIF orientation": (_png(_IM, exif=_ORIENTED), True),
    "png rgb8 with gAMA and sRGB": (
        _with_chunk(_with_chunk(_png(_IM), b"gAMA", struct.pack(">I", 100000)), b"sRGB", b"\0"),
        True,
    ),
    "png rgb8 interlaced": (_raw_png(_RGB, 2, interlaced=True), True),
    "png rgb8 written by png_bytes": (png_bytes(_RGB), True),
    "png rgb8 stored (level 0)": (png_bytes(_RGB, 0), True),
    "png grey+alpha16 (Pillow)": (_raw_png(_RNG.integers(0, 65536, (19, 27, 2), dtype=np.uint16), 4), False),
    # JPEG stays with Pillow (damaged JPEGs that OpenCV decodes and Pillow refuses: see below)
    "jpeg 4:2:0": (_jpeg(_IM, quality=90), False),
    "jpeg 4:4:4": (_jpeg(_IM, quality=95, subsampling=0), False),
    "jpeg 4:2:2": (_jpeg(_IM, quality=80, subsampling=1), False),
    "jpeg progressive": (_jpeg(_IM, quality=85, progressive=True), False),
    "jpeg grey": (_jpeg(_IM.convert("L"), quality=90), False),
    "jpeg with EXIF orientation": (_jpeg(_IM, quality=90, exif=_ORIENTED), False),
}


@pytest.mark.parametrize("name", sorted(COLOUR_FILES))
def test_colour_decodes_bit_for_bit_as_pillow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, imdecode_calls: list[int], name: str
) -> None:
    data, by_cv2 = COLOUR_FILES[name]
    p = tmp_path / ("c.jpg" if name.startswith("jpeg") else "c.png")
    p.write_bytes(data)
    fast, slow = _both(lambda: read_color(p, size=(27, 19)), monkeypatch)
    assert isinstance(slow, np.ndarray) and slow.shape == (19, 27, 3) and slow.dtype == np.uint8
    _assert_same(fast, slow)
    assert bool(imdecode_calls) == by_cv2  # the fast path was taken (or, for these, declined)


def test_depth_decodes_bit_for_bit_as_pillow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, imdecode_calls: list[int]
) -> None:
    depth = _RNG.integers(0, 65536, (19, 27), dtype=np.uint16)
    depth[0, :3] = (0, 1, 65535)  # both ends of the range and a byte-order witness (1 = 0x0001)
    depth[1, :2] = (0x0100, 0x00FF)
    files = (png_bytes(depth), png_bytes(depth, 0), _png(Image.fromarray(depth)), _raw_png(depth, 0, True))
    for i, data in enumerate(files):
        p = tmp_path / f"d{i}.png"
        p.write_bytes(data)
        fast, slow = _both(lambda p=p: read_depth_png(p, size=(27, 19)), monkeypatch)  # type: ignore[misc]
        assert isinstance(slow, np.ndarray)
        np.testing.assert_array_equal(slow, depth)  # Pillow's decode is the reference it always was
        _assert_same(fast, slow)
    assert len(imdecode_calls) == 4


@pytest.mark.skipif(not SAMPLE.is_dir(), reason="shared/data/sample-tum-ict is not here")
def test_sample_take_frames_decode_as_pillow(
    monkeypatch: pytest.MonkeyPatch, imdecode_calls: list[int]
) -> None:
    """A real 640x480 frame pair from a renderer outside the project (its own PNG encoder)."""
    rgb = sorted((SAMPLE / "rgb").glob("*.png"))[0]
    depth = sorted((SAMPLE / "depth").glob("*.png"))[0]
    _assert_same(*_both(lambda: read_color(rgb, size=(640, 480)), monkeypatch))
    _assert_same(*_both(lambda: read_depth_png(depth, size=(640, 480)), monkeypatch))
    assert len(imdecode_calls) == 2


def _damaged(data: bytes, seed: int, step: int) -> Iterator[bytes]:
    """``data`` cut at every ``step``-th length, and with single bytes changed at 150 places."""
    for n in range(0, len(data), step):
        yield data[:n]
    rng = np.random.default_rng(seed)
    for i in rng.integers(8, len(data), 150):
        b = bytearray(data)
        b[i] ^= int(rng.integers(1, 256))
        yield bytes(b)


@pytest.mark.parametrize("kind", ["png colour", "jpeg colour", "png depth"])
def test_damaged_files_fail_or_decode_as_with_pillow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    """Truncated and corrupted files: the same error message (naming the file) or the same array."""
    small = _RGB[:6, :9]
    if kind == "png colour":
        data, read = png_bytes(small), read_color
    elif kind == "jpeg colour":
        data, read = _jpeg(Image.fromarray(small), quality=90), read_color
    else:
        data, read = png_bytes(small[..., 0].astype(np.uint16) * 257), read_depth_png
    p = tmp_path / ("x.jpg" if kind.startswith("jpeg") else "x.png")
    errors = 0
    for bad in _damaged(data, seed=len(kind), step=5 if kind.startswith("jpeg") else 1):
        p.write_bytes(bad)
        fast, slow = _both(lambda: read(p, size=(9, 6)), monkeypatch)
        _assert_same(fast, slow)
        if isinstance(slow, str):
            assert slow.startswith(f"error: {p}: ")
            errors += 1
    assert errors > 100  # most of the damaged files are refused, not just decoded


def test_sizes_are_refused_before_opencv_decodes(tmp_path: Path, imdecode_calls: list[int]) -> None:
    p = tmp_path / "d.png"
    p.write_bytes(png_bytes(np.zeros((48, 64), np.uint16)))
    with pytest.raises(FrameDecodeError, match=r"size 64x48 differs from the intrinsics' 32x24"):
        read_depth_png(p, size=(32, 24))
    p.write_bytes(png_bytes(np.zeros((48, 64, 3), np.uint8)))
    with pytest.raises(FrameDecodeError, match=r"size 64x48 differs from the intrinsics' 32x24"):
        read_color(p, size=(32, 24))
    assert imdecode_calls == []


def test_readers_work_without_opencv(tmp_path: Path, without_cv2: None) -> None:
    assert _images._cv2() is None
    p = tmp_path / "c.png"
    p.write_bytes(png_bytes(_RGB))  # png_bytes falls back to Pillow's encoder as well
    np.testing.assert_array_equal(read_color(p), _RGB)
    depth = _RNG.integers(0, 65536, (5, 7), dtype=np.uint16)
    p.write_bytes(png_bytes(depth))
    np.testing.assert_array_equal(read_depth_png(p), depth)
    p.write_bytes(png_bytes(_RGB)[:200])
    with pytest.raises(FrameDecodeError, match=rf"{p}: cannot be decoded"):
        read_color(p)


def test_opencv_without_rgb_decoding_converts_from_bgr(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, imdecode_calls: list[int]
) -> None:
    """OpenCV before 4.11 has no IMREAD_COLOR_RGB: its BGR decode is converted."""
    monkeypatch.delattr(cv2, "IMREAD_COLOR_RGB", raising=False)
    p = tmp_path / "c.png"
    p.write_bytes(png_bytes(_RGB))
    np.testing.assert_array_equal(read_color(p), _RGB)
    assert imdecode_calls == [cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION]


def test_a_chunk_claiming_more_bytes_than_the_file_goes_to_pillow(
    tmp_path: Path, imdecode_calls: list[int]
) -> None:
    """OpenCV spent seconds and gigabytes on such a file; Pillow decodes what is there, as before."""
    data = bytearray(png_bytes(_RGB))
    assert data[37:41] == b"IDAT"
    data[33] ^= 0x80  # the IDAT chunk's length: 2^31 more bytes
    p = tmp_path / "c.png"
    p.write_bytes(bytes(data))
    np.testing.assert_array_equal(read_color(p, size=(27, 19)), _RGB)
    assert imdecode_calls == []


def _filter_types(png: bytes) -> set[int]:
    """The filter-type bytes of a non-interlaced PNG's rows."""
    pos, idat = 8, b""
    w, h, depth, colour = struct.unpack(">IIBB", png[16:26])
    while pos < len(png):
        (length,) = struct.unpack(">I", png[pos : pos + 4])
        if png[pos + 4 : pos + 8] == b"IDAT":
            idat += png[pos + 8 : pos + 8 + length]
        pos += 12 + length
    raw = zlib.decompress(idat)
    stride = 1 + w * {0: 1, 2: 3}[colour] * depth // 8
    assert len(raw) == h * stride
    return {raw[i * stride] for i in range(h)}


@pytest.mark.parametrize("level", [0, 1])
def test_png_bytes_stores_level_0_rows_unfiltered(level: int) -> None:
    """Live recordings (level 0) are written without row filters: faster both ways, same pixels."""
    y, x = np.mgrid[0:40, 0:50]
    smooth = (x * 5 + y * 3).astype(np.uint8)  # a gradient: the filters an encoder picks are not "none"
    for arr in (np.dstack([smooth, smooth[::-1], 255 - smooth]), smooth.astype(np.uint16) * 250):
        data = png_bytes(arr, level)
        got = np.asarray(Image.open(io.BytesIO(data)))  # Pillow's decode, independent of OpenCV
        np.testing.assert_array_equal(got, arr)
        assert (_filter_types(data) == {0}) == (level == 0)
