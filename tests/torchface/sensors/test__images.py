"""Image-file helpers: regular files only, sizes refused from headers, no file contents in errors."""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest

from torchface.sensors._images import (
    FrameDecodeError,
    SourceError,
    png_bytes,
    pnm_bytes,
    read_color,
    read_depth_png,
    read_pnm,
    read_regular,
)


def test_read_regular_refuses_what_is_not_a_regular_file(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)  # opening it for reading without O_NONBLOCK would block until a writer comes
    with pytest.raises(FrameDecodeError, match=r"fifo.png: not a regular file"):
        read_regular(fifo, 100)
    with pytest.raises(SourceError, match=rf"{tmp_path}: not a regular file"):
        read_regular(tmp_path, 100, SourceError)
    big = tmp_path / "big.png"
    big.write_bytes(b"\0" * 101)
    with pytest.raises(FrameDecodeError, match=r"big.png: 101 bytes, more than the 100"):
        read_regular(big, 100)
    with pytest.raises(FrameDecodeError, match=r"absent.png: file is missing"):
        read_regular(tmp_path / "absent.png", 100)
    assert read_regular(big, 101) == b"\0" * 101


def _png_header_only(width: int, height: int) -> bytes:
    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 8))
        + chunk(b"IEND", b"")
    )


def test_a_png_claiming_gigapixels_is_refused_from_its_header(tmp_path: Path) -> None:
    p = tmp_path / "bomb.png"
    # under PIL's bomb limit (179 Mpx), so PIL itself would decode 288 MB of pixels
    p.write_bytes(_png_header_only(12000, 12000))
    with pytest.raises(FrameDecodeError, match=r"size 12000x12000 differs from the intrinsics' 64x48"):
        read_depth_png(p, size=(64, 48))
    p.write_bytes(_png_header_only(60000, 60000))  # over it: PIL refuses, and so do we
    with pytest.raises(FrameDecodeError, match=r"bomb.png: cannot be decoded \(DecompressionBombError"):
        read_depth_png(p)


def test_pnm_sizes_and_depths(tmp_path: Path) -> None:
    p = tmp_path / "x.ppm"
    p.write_bytes(b"P6 1000000000000 1 255\n" + bytes(30))
    with pytest.raises(FrameDecodeError, match="more than 9 digits"):
        read_pnm(p, "P6")
    p.write_bytes(pnm_bytes(np.zeros((4, 5, 3), np.uint8)))
    with pytest.raises(FrameDecodeError, match=r"size 5x4 differs from the intrinsics' 6x4"):
        read_pnm(p, "P6", size=(6, 4))
    p.write_bytes(b"P6 2 2 65535\n" + bytes(24))  # 16-bit colour: not the 8-bit RGB promised
    with pytest.raises(FrameDecodeError, match="expected an 8-bit PPM"):
        read_color(p)


def test_errors_describe_files_without_quoting_them(tmp_path: Path) -> None:
    p = tmp_path / "x.png"
    p.write_bytes(b"HUNTER2-password-file\n")
    with pytest.raises(FrameDecodeError) as e:
        read_color(p)
    assert "HUNTER" not in str(e.value) and "unrecognised data" in str(e.value)
    p.write_bytes(b"P5 HUNTER2 is not a header\n")
    with pytest.raises(FrameDecodeError) as e:
        read_pnm(p, "P5")
    assert "HUNTER" not in str(e.value) and "malformed P5 header" in str(e.value)


@pytest.mark.parametrize("mode", ["L", "RGBA", "P", "LA"])
def test_colour_modes_that_convert_to_rgb(tmp_path: Path, mode: str) -> None:
    from PIL import Image

    rgb = np.random.default_rng(0).integers(0, 256, (6, 8, 3)).astype(np.uint8)
    p = tmp_path / "c.png"
    Image.fromarray(rgb).convert(mode).save(p)
    got = read_color(p, size=(8, 6))
    assert got.shape == (6, 8, 3) and got.dtype == np.uint8
    assert np.array_equal(got, np.asarray(Image.fromarray(rgb).convert(mode).convert("RGB")))


def test_depth_png_of_another_mode_is_named(tmp_path: Path) -> None:
    p = tmp_path / "d.png"
    p.write_bytes(png_bytes(np.zeros((4, 5, 3), np.uint8)))
    with pytest.raises(
        FrameDecodeError, match="expected a 16-bit single-channel depth PNG, got PIL mode 'RGB'"
    ):
        read_depth_png(p)
