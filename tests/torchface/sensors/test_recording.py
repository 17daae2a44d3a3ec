"""torchface's own recording format: round trips, segments, crash safety (real SIGKILL), broken input."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import FrameDecodeError, SourceError, jpeg_bytes
from torchface.sensors.frame import Frame, FrameSource
from torchface.sensors.recording import RecordingSource, RecordingWriter

K = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)
REPO = Path(__file__).resolve().parents[3]


def make_arrays(i: int, K: Intrinsics = K) -> tuple[np.ndarray, np.ndarray]:
    """Frame i's colour (H, W, 3) uint8 and depth (H, W) float32 metres, from i alone."""
    rng = np.random.default_rng(1000 + i)
    color = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    depth = (0.5 + 1.5 * rng.random((K.height, K.width))).astype(np.float32)
    depth[rng.random((K.height, K.width)) < 0.05] = 0.0
    return color, depth


def stamp(i: int) -> float:
    return round(100.0 + i / 30.0, 6)


def write_rec(path: Path, n: int = 5, color_format: str = "png", **kw) -> None:
    with RecordingWriter(path, K, sensor="synthetic", color_format=color_format, **kw) as w:
        for i in range(n):
            w.write(make_arrays(i), timestamp=stamp(i), extra={"pose": np.eye(4) * (i + 1), "i": i})


def assert_depth_close(got: np.ndarray, want: np.ndarray, step: float) -> None:
    assert np.array_equal(got == 0, want == 0)
    assert np.abs(got.astype(np.float64) - want).max() <= step / 2 + 1e-6


@pytest.mark.parametrize("color_format", ["png", "jpg"])
def test_round_trip(tmp_path: Path, color_format: str) -> None:
    write_rec(tmp_path, 6, color_format)
    with RecordingSource(tmp_path) as src:
        assert isinstance(src, FrameSource)
        assert len(src) == 6 and src.intrinsics == K and src.skipped == []
        assert src.fps == pytest.approx(30.0, rel=1e-4)
        frames = list(src)
        for i, f in enumerate(frames):
            color, depth = make_arrays(i)
            assert f.index == i and f.timestamp == stamp(i) and f.intrinsics == K
            assert f.depth.dtype == np.float32 and f.depth.shape == (48, 64)
            assert_depth_close(f.depth, depth, 1e-3)
            if color_format == "png":
                assert np.array_equal(f.color, color)
            else:  # lossy: equals what the same JPEG encoding decodes to
                want = np.asarray(Image.open(io.BytesIO(jpeg_bytes(color, 95))).convert("RGB"))
                assert np.array_equal(f.color, want)
            np.testing.assert_array_equal(f.extra["pose"], np.eye(4) * (i + 1))
            assert f.extra["i"] == i
        assert np.array_equal(src[-1].color, frames[-1].color)
        info = src.info()
    assert info["frames"] == 6 and info["format"] == "rec" and info["sensor"] == "synthetic"
    assert info["duration_s"] == pytest.approx(5 / 30, abs=1e-5)


def test_write_frame_objects_and_depth_scale(tmp_path: Path) -> None:
    color, depth = make_arrays(0)
    f = Frame(1.5, color, depth, K, segment="smile", extra={"note": "x"})
    with RecordingWriter(tmp_path, K, depth_scale_mm=0.25) as w:
        w.write(f)
    g = RecordingSource(tmp_path)[0]
    assert g.timestamp == 1.5 and g.segment == "smile" and g.extra["note"] == "x"
    assert_depth_close(g.depth, depth, 0.25e-3)


def test_segments(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path, K) as w:
        w.write(make_arrays(0), timestamp=0.0)
        w.begin_segment("neutral")
        for i in range(1, 4):
            w.write(make_arrays(i), timestamp=i / 30)
        w.begin_segment("jawOpen")
        w.write(make_arrays(4), timestamp=4 / 30)
        w.write(make_arrays(5), timestamp=5 / 30, segment="smile")
        w.end_segment()
        w.write(make_arrays(6), timestamp=6 / 30)
    src = RecordingSource(tmp_path)
    assert [f.segment for f in src] == [None, "neutral", "neutral", "neutral", "jawOpen", "smile", None]
    assert src.info()["segments"] == [
        {"name": "neutral", "first": 1, "last": 3, "frames": 3},
        {"name": "jawOpen", "first": 4, "last": 4, "frames": 1},
        {"name": "smile", "first": 5, "last": 5, "frames": 1},
    ]


def test_refuses_overwrite(tmp_path: Path) -> None:
    write_rec(tmp_path, 2)
    with pytest.raises(SourceError, match="already holds a recording"):
        RecordingWriter(tmp_path, K)
    write_rec(tmp_path, 1, overwrite=True)
    assert len(RecordingSource(tmp_path)) == 1


@pytest.mark.parametrize(
    "kwargs, match",
    [({"color_format": "bmp"}, "color_format"), ({"depth_scale_mm": 0}, "depth_scale_mm")],
)
def test_writer_rejects_bad_options(tmp_path: Path, kwargs: dict, match: str) -> None:
    with pytest.raises(TorchfaceError, match=match):
        RecordingWriter(tmp_path, K, **kwargs)


@pytest.mark.parametrize(
    "arrays, ts, match",
    [
        ((np.zeros((48, 64, 3), np.uint8), np.zeros((10, 10))), 1.0, "depth: expected"),
        ((np.zeros((48, 64), np.uint8), np.zeros((48, 64))), 1.0, "color: expected"),
        ((np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64))), None, "timestamp is required"),
        ((np.zeros((48, 64, 3), np.uint8), np.zeros((48, 64))), -1.0, "earlier than"),
    ],
)
def test_writer_rejects_bad_frames(tmp_path: Path, arrays, ts, match: str) -> None:
    with RecordingWriter(tmp_path, K) as w:
        w.write(make_arrays(0), timestamp=0.0)
        with pytest.raises(TorchfaceError, match=match):
            w.write(arrays, timestamp=ts)


# ---------------------------------------------------------------------------------------------
# crash safety: a real SIGKILL of a writer process mid-take

_WRITER = """
import sys, numpy as np
sys.path.insert(0, {repo!r})
from tests.torchface.sensors.test_recording import K, make_arrays, stamp
from torchface.sensors.recording import RecordingWriter
w = RecordingWriter({path!r}, K, sensor="crash-test")
i = 0
while True:  # until killed
    w.write(make_arrays(i), timestamp=stamp(i), segment="seg%d" % (i // 7), extra={{"i": i}})
    i += 1
"""


def _indexed_lines(index: Path) -> int:
    try:
        return index.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


@pytest.mark.parametrize("n_before_kill", [1, 9, 24])
def test_sigkill_mid_take_leaves_every_indexed_frame_readable(tmp_path: Path, n_before_kill: int) -> None:
    rec = tmp_path / "take"
    code = _WRITER.format(repo=str(REPO), path=str(rec))
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120  # a guard against a hung child, not a timing assert
        while _indexed_lines(rec / "frames.jsonl") < n_before_kill:
            if proc.poll() is not None:
                pytest.fail(f"writer exited early: {proc.stderr.read().decode()[-2000:]}")
            if time.monotonic() > deadline:
                pytest.fail("writer indexed too few frames before the guard deadline")
            time.sleep(0.005)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    src = RecordingSource(rec)
    assert len(src) >= n_before_kill
    assert all("truncated last index line" in s.reason for s in src.skipped)
    got = list(src)
    assert len(got) == len(src), src.skipped
    for f in got:
        i = f.extra["i"]
        assert f.index == i and f.timestamp == stamp(i) and f.segment == f"seg{i // 7}"
        color, depth = make_arrays(i)
        assert np.array_equal(f.color, color)
        assert_depth_close(f.depth, depth, 1e-3)


def test_truncated_last_index_line_is_reported_and_ignored(tmp_path: Path) -> None:
    write_rec(tmp_path, 3)
    index = tmp_path / "frames.jsonl"
    data = index.read_bytes()
    index.write_bytes(data[: len(data) - 25])  # cut inside the last line
    src = RecordingSource(tmp_path)
    assert len(src) == 2
    assert len(src.skipped) == 1 and src.skipped[0].line == 3
    assert "truncated last index line" in src.skipped[0].reason
    assert len(list(src)) == 2


# ---------------------------------------------------------------------------------------------
# broken input


def _truncate(p: Path) -> None:
    p.write_bytes(p.read_bytes()[:200])


def _jpeg_as_png(p: Path) -> None:
    p.write_bytes(jpeg_bytes(make_arrays(0)[0]))


def _garbage(p: Path) -> None:
    p.write_bytes(b"P6 64 48 255\n" + bytes(64 * 48 * 3))


@pytest.mark.parametrize(
    "file, damage, reason",
    [
        ("depth/000001.png", _truncate, "cannot be decoded"),
        ("color/000001.png", _truncate, "cannot be decoded"),
        ("color/000001.png", _jpeg_as_png, "the file holds JPEG data"),
        ("depth/000001.png", _garbage, "the file holds PPM"),
    ],
)
def test_broken_frame_file(tmp_path: Path, file: str, damage, reason: str) -> None:
    write_rec(tmp_path, 3)
    damage(tmp_path / file)
    src = RecordingSource(tmp_path)
    assert len(src) == 3
    with pytest.raises(FrameDecodeError, match=reason) as e:
        src[1]
    assert file in str(e.value)
    frames = list(src)
    assert [f.index for f in frames] == [0, 2]
    assert len(src.skipped) == 1 and src.skipped[0].file.endswith(file) and src.skipped[0].line == 2


def test_missing_file_named_in_index(tmp_path: Path) -> None:
    write_rec(tmp_path, 3)
    (tmp_path / "color/000001.png").unlink()
    src = RecordingSource(tmp_path)
    assert len(src) == 2 and [f.extra["i"] for f in src] == [0, 2]
    assert src.skipped[0].file.endswith("color/000001.png") and src.skipped[0].line == 2
    assert "missing" in src.skipped[0].reason


def test_a_frame_out_of_time_order_is_skipped_naming_its_line(tmp_path: Path) -> None:
    write_rec(tmp_path, 3)
    index = tmp_path / "frames.jsonl"
    lines = index.read_text().splitlines()
    lines[1], lines[2] = lines[2], lines[1]
    index.write_text("\n".join(lines) + "\n")
    src = RecordingSource(tmp_path)
    [skip] = src.skipped
    assert skip.file == str(index) and skip.line in (2, 3) and "out of time order" in skip.reason
    ts = [f.timestamp for f in src]
    assert len(ts) == 2 and ts == sorted(ts)  # kept, never reordered


def test_an_index_mostly_out_of_order_is_refused_naming_the_line(tmp_path: Path) -> None:
    write_rec(tmp_path, 5)
    index = tmp_path / "frames.jsonl"
    lines = index.read_text().splitlines()
    index.write_text("\n".join(reversed(lines)) + "\n")
    with pytest.raises(SourceError, match=r"frames.jsonl:2: timestamp .* earlier.* 4 of 5 lines"):
        RecordingSource(tmp_path)


def test_garbled_index_line_in_the_middle(tmp_path: Path) -> None:
    write_rec(tmp_path, 3)
    index = tmp_path / "frames.jsonl"
    lines = index.read_text().splitlines()
    lines[1] = lines[1][:30]
    index.write_text("\n".join(lines) + "\n")
    src = RecordingSource(tmp_path)
    assert len(src) == 2 and src.skipped[0].line == 2 and "unreadable index line" in src.skipped[0].reason


@pytest.mark.parametrize(
    "header, match",
    [(None, "missing"), ("{not json", "cannot be read as JSON"), ({"format": "other"}, "format is 'other'")],
)
def test_bad_header(tmp_path: Path, header, match: str) -> None:
    write_rec(tmp_path, 1)
    hp = tmp_path / "recording.json"
    if header is None:
        hp.unlink()
    else:
        hp.write_text(header if isinstance(header, str) else json.dumps(header))
    with pytest.raises(SourceError, match=match):
        RecordingSource(tmp_path)


def test_index_out_of_range(tmp_path: Path) -> None:
    write_rec(tmp_path, 2)
    with pytest.raises(IndexError, match="out of range"):
        RecordingSource(tmp_path)[2]


def test_png_levels_decode_to_the_same_pixels() -> None:
    """Stored (level 0, live capture) and compressed PNGs hold the same pixels, in RGB order."""
    from torchface.sensors._images import png_bytes

    rng = np.random.default_rng(7)
    rgb = rng.integers(0, 256, (24, 32, 3), dtype=np.uint8)
    rgb[:, :16] = (255, 0, 0)  # a red left half: a swapped channel order would show
    depth = rng.integers(0, 65535, (24, 32)).astype(np.uint16)
    for arr in (rgb, depth):
        stored, packed = png_bytes(arr, 0), png_bytes(arr, 6)
        for data in (stored, packed):
            np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(data))), arr)
    with pytest.raises(TorchfaceError, match="png_compress_level"):
        RecordingWriter(
            "/nonexistent-never-created", Intrinsics(4, 3, 5.0, 5.0, 1.5, 1.0), png_compress_level=12
        )


# ---------------------------------------------------------------------------------------------
# malformed index fields (issue 19): a bad extra or label loses only itself; a bad timestamp or
# file name skips its line; every one is reported with the file and line


def _set_field(path: Path, line: int, key: str, raw: str) -> None:
    """Put the JSON text ``raw`` as field ``key`` of index line ``line`` (1-based)."""
    index = path / "frames.jsonl"
    lines = index.read_text().splitlines()
    d = json.loads(lines[line - 1])
    d[key] = "__V__"
    lines[line - 1] = json.dumps(d).replace('"__V__"', raw)
    index.write_text("\n".join(lines) + "\n")


BAD_EXTRAS = [
    ("[1, 2]", "extra is a list, expected an object"),
    ('"text"', "extra is a str, expected an object"),
    ('{"k": {"__ndarray__": "abc"}}', "extra 'k': array data is a str"),
    ('{"k": {"__ndarray__": [[1], [1, 2]]}}', "extra 'k': array data is ragged"),
    ('{"k": {"__ndarray__": [1], "dtype": "bogus"}}', "extra 'k': array dtype is not a numeric"),
    ('{"k": {"__ndarray__": [1], "dtype": "object"}}', "extra 'k': array dtype is not a numeric"),
    ('{"k": {"__ndarray__": [1], "dtype": 5}}', "extra 'k': array dtype is not a numeric"),
    (
        '{"k": {"__ndarray__": [100000000000000000000000000000], "dtype": "int64"}}',
        "does not fit dtype int64",
    ),
    ('{"k": {"__ndarray__": ["a", "b"]}}', "extra 'k': array data is ragged or does not fit"),
    ('{"k": ' + "[" * 50_000 + "]" * 50_000 + "}", "unreadable index line"),
]


@pytest.mark.parametrize("raw, reason", BAD_EXTRAS, ids=[r for _, r in BAD_EXTRAS])
def test_a_malformed_extra_is_reported_and_the_frame_kept(tmp_path: Path, raw: str, reason: str) -> None:
    write_rec(tmp_path, 3)
    _set_field(tmp_path, 2, "extra", raw)
    src = RecordingSource(tmp_path)
    [skip] = src.skipped
    assert skip.file == str(tmp_path / "frames.jsonl") and skip.line == 2 and reason in skip.reason
    frames = list(src)
    if "unreadable" in reason:  # nested past JSON's own limit: the line itself is unreadable
        assert [f.index for f in frames] == [0, 1]
        return
    assert len(frames) == 3 and np.array_equal(frames[1].color, make_arrays(1)[0])
    assert frames[0].extra["i"] == 0 and "k" not in frames[1].extra


def test_good_keys_of_an_extra_survive_a_bad_one(tmp_path: Path) -> None:
    write_rec(tmp_path, 2)
    _set_field(tmp_path, 1, "extra", '{"i": 0, "bad": {"__ndarray__": "x"}, "nan": {"__ndarray__": [NaN]}}')
    f = RecordingSource(tmp_path)[0]
    assert f.extra["i"] == 0 and "bad" not in f.extra and np.isnan(f.extra["nan"]).all()


@pytest.mark.parametrize(
    "key, raw, reason, kept",
    [
        ("segment", "[1]", "segment label is a list", True),
        ("segment", "5", "segment label is a int", True),
        ("index", '"x"', "field 'index' is a str", True),
        ("index", "1.5", "field 'index' is a float", True),
        ("timestamp", '"0.5"', "timestamp is a str, expected a number", False),
        ("timestamp", "true", "timestamp is a bool", False),
        ("timestamp", "null", "timestamp is a null", False),
        ("timestamp", "9" * 400, "timestamp inf is not finite", False),
        ("timestamp", "1e13", "is beyond", False),
        ("depth", "5", "depth is a int, expected a file name", False),
        ("color", '["a"]', "color is a list, expected a file name", False),
    ],
)
def test_malformed_index_fields(tmp_path: Path, key: str, raw: str, reason: str, kept: bool) -> None:
    write_rec(tmp_path, 3)
    _set_field(tmp_path, 2, key, raw)
    src = RecordingSource(tmp_path)
    [skip] = src.skipped
    assert skip.line == 2 and reason in skip.reason, skip
    frames = list(src)
    assert len(frames) == (3 if kept else 2)
    if kept and key == "segment":
        assert frames[1].segment is None and src.segments() is not None
    if kept and key == "index":
        assert frames[1].extra["recording_index"] is None


@pytest.mark.parametrize("raw", ["[1, 2]", "7", '"text"', "null"])
def test_an_index_line_that_is_not_an_object_is_skipped(tmp_path: Path, raw: str) -> None:
    write_rec(tmp_path, 3)
    index = tmp_path / "frames.jsonl"
    lines = index.read_text().splitlines()
    lines[1] = raw
    index.write_text("\n".join(lines) + "\n")
    src = RecordingSource(tmp_path)
    [skip] = src.skipped
    assert skip.line == 2 and "expected an object" in skip.reason and len(list(src)) == 2


@pytest.mark.parametrize(
    "key, value, match",
    [
        ("version", "1", "version a str unsupported"),
        ("version", True, "version a bool unsupported"),
        ("version", 2, "version 2 unsupported"),
        ("format", ["x"], "format is a list"),
        ("intrinsics", [525, 525], "intrinsics are a list"),
        ("depth_scale_mm", "1", "depth_scale_mm is a str"),
    ],
)
def test_header_fields_of_the_wrong_type(tmp_path: Path, key: str, value, match: str) -> None:
    write_rec(tmp_path, 1)
    hp = tmp_path / "recording.json"
    doc = json.loads(hp.read_text())
    doc[key] = value
    hp.write_text(json.dumps(doc))
    with pytest.raises(SourceError, match=f"recording.json: {match}"):
        RecordingSource(tmp_path)


def test_nan_in_free_form_header_fields_stays_out_of_info(tmp_path: Path) -> None:
    write_rec(tmp_path, 2)
    hp = tmp_path / "recording.json"
    doc = json.loads(hp.read_text())
    doc.update(sensor=float("nan"), created={"x": float("inf")}, color_format=7, meta=[float("nan")])
    hp.write_text(json.dumps(doc))
    info = RecordingSource(tmp_path).info()
    assert info["sensor"] is None and info["created"] is None and info["color_format"] is None
    json.dumps(info, allow_nan=False)


@pytest.mark.parametrize(
    "K",
    [
        Intrinsics(64, 48, 0.0, 61.0, 31.5, 23.5),
        Intrinsics(64, 48, float("nan"), 61.0, 31.5, 23.5),
        Intrinsics(64, 48, 60.0, 61.0, float("inf"), 23.5),
        Intrinsics(0, 48, 60.0, 61.0, 31.5, 23.5),
    ],
)
def test_writer_refuses_intrinsics_the_reader_would_refuse(tmp_path: Path, K: Intrinsics) -> None:
    with pytest.raises(TorchfaceError, match="intrinsics"):
        RecordingWriter(tmp_path, K)
    assert not (tmp_path / "recording.json").exists()
