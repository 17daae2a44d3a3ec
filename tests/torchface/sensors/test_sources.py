"""open_source / source_info: schemes, auto-detection of bare directories, errors."""

from __future__ import annotations

import json
import math
import os
import re
import signal
from pathlib import Path

import numpy as np
import pytest

from tests._shared import shared_data
from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import FrameDecodeError
from torchface.sensors.fakenect import FakenectSource, FakenectWriter
from torchface.sensors.frame import FrameSource
from torchface.sensors.recording import RecordingSource, RecordingWriter
from torchface.sensors.sources import SourceError, UnknownSourceError, detect_format, open_source, source_info
from torchface.sensors.tum import TumSource, TumWriter

K = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)


def _arrays(K: Intrinsics, i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    return (
        rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8),
        (0.6 + rng.random((K.height, K.width))).astype(np.float32),
    )


def make(fmt: str, path: Path, n: int = 4) -> None:
    if fmt == "rec":
        with RecordingWriter(path, K) as w:
            w.begin_segment("neutral")
            for i in range(n):
                w.write(_arrays(K, i), timestamp=i / 30)
    elif fmt == "tum":
        with TumWriter(path, K) as w:
            for i in range(n):
                w.write(_arrays(K, i), timestamp=10 + i / 30)
    else:
        V = Intrinsics.kinect_v1()
        with FakenectWriter(path) as w:
            for i in range(n):
                w.write(_arrays(V, i), timestamp=10 + i / 30)


CLASSES = {"rec": RecordingSource, "tum": TumSource, "fakenect": FakenectSource}


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
@pytest.mark.parametrize("bare", [False, True], ids=["scheme", "bare"])
def test_open_by_scheme_and_auto_detected(tmp_path: Path, fmt: str, bare: bool) -> None:
    make(fmt, tmp_path)
    uri = str(tmp_path) if bare else f"{fmt}:{tmp_path}"
    with open_source(uri) as src:
        assert type(src) is CLASSES[fmt]
        assert isinstance(src, FrameSource)
        assert len(src) == 4 and len(list(src)) == 4
        assert src[2].index == 2
    assert detect_format(tmp_path) == fmt


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_source_info(tmp_path: Path, fmt: str) -> None:
    make(fmt, tmp_path)
    info = source_info(f"{fmt}:{tmp_path}", verify=True)
    for key in (
        "frames",
        "width",
        "height",
        "fps",
        "intrinsics",
        "skipped",
        "format",
        "duration_s",
        "segments",
    ):
        assert key in info, key
    assert info["frames"] == 4 and info["format"] == fmt and info["skipped"] == []
    assert info["fps"] == pytest.approx(30.0, rel=1e-3)
    assert info["duration_s"] == pytest.approx(0.1, abs=1e-5)
    if fmt == "rec":
        assert info["segments"] == [{"name": "neutral", "first": 0, "last": 3, "frames": 4}]


def test_source_info_reports_broken_frames(tmp_path: Path) -> None:
    make("rec", tmp_path)
    p = tmp_path / "depth" / "000002.png"
    p.write_bytes(p.read_bytes()[:50])
    info = source_info(tmp_path, verify=True)
    assert info["frames"] == 3
    [skip] = info["skipped"]
    assert (
        skip["file"].endswith("depth/000002.png")
        and skip["line"] == 3
        and "cannot be decoded" in skip["reason"]
    )


@pytest.mark.parametrize(
    "uri, match",
    [
        ("kinect2:/tmp", r"unknown source scheme 'kinect2'.*rec:DIR, tum:DIR, fakenect:DIR"),
        ("rec:", r"needs a path"),
    ],
)
def test_unknown_scheme(uri: str, match: str) -> None:
    with pytest.raises(UnknownSourceError, match=match):
        open_source(uri)


def test_undetectable_directory_names_path_and_schemes(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    with pytest.raises(UnknownSourceError) as e:
        open_source(tmp_path)
    msg = str(e.value)
    assert str(tmp_path) in msg and "rec:DIR" in msg and "recording.json" in msg and "INDEX.txt" in msg
    assert isinstance(e.value, TorchfaceError)


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(UnknownSourceError, match="no such directory"):
        open_source(tmp_path / "absent")
    with pytest.raises(SourceError, match="no such directory"):
        open_source(f"tum:{tmp_path / 'absent'}")


def test_unknown_option_is_an_error(tmp_path: Path) -> None:
    make("tum", tmp_path)
    with pytest.raises(SourceError, match="unknown option"):
        open_source(f"tum:{tmp_path}", tolerence=0.1)
    assert len(open_source(f"tum:{tmp_path}", tolerance=0.001)) == 4


def test_shared_sample_info() -> None:
    root = shared_data("sample-tum-ict")
    info = source_info(root)
    assert info["format"] == "tum" and info["frames"] == 60
    assert (info["width"], info["height"]) == (640, 480)
    assert info["groundtruth"] == 60 and info["fps"] == pytest.approx(30.0, rel=1e-3)


# ---------------------------------------------------------------------------------------------
# broken recordings, the same findings in every format (issue 19): a clear error naming file and
# field for broken metadata; a broken frame or index line reported (file, line) and skipped


def _rewrite_json(p: Path, edit) -> None:
    doc = json.loads(p.read_text())
    edit(doc)
    p.write_text(json.dumps(doc))  # allow_nan: NaN/Infinity literals, as a buggy writer would put them


def set_intrinsic(fmt: str, root: Path, key: str, value) -> str:
    """Put ``value`` into field ``key`` of the recording's intrinsics; the file's name."""
    if fmt == "rec":
        _rewrite_json(root / "recording.json", lambda d: d["intrinsics"].__setitem__(key, value))
        return "recording.json"
    if fmt == "tum-camera.txt":
        K = json.loads((root / "intrinsics.json").read_text())
        (root / "intrinsics.json").unlink()
        K[key] = value
        vals = " ".join(str(K[k]) for k in ("fx", "fy", "cx", "cy", "width", "height"))
        (root / "camera.txt").write_text(f"# fx fy cx cy width height\n{vals}\n")
        return "camera.txt:2"
    _rewrite_json(root / "intrinsics.json", lambda d: d.__setitem__(key, value))
    return "intrinsics.json"


INTRINSICS_FILES = ["rec", "tum", "tum-camera.txt", "fakenect"]
BAD_INTRINSICS = [
    ("fx", 0.0),  # issue 19: a ZeroDivisionError in batch
    ("fx", math.nan),  # issue 19: an index error in batch, and NaN in `recording info --json`
    ("fy", -525.0),
    ("fx", 1e30),
    ("fy", math.inf),
    ("cx", math.nan),
    ("cy", -1e30),
    ("width", 0),
    ("height", 1.5),
    ("width", -math.inf),
]


@pytest.mark.parametrize("where", INTRINSICS_FILES)
@pytest.mark.parametrize("key, value", BAD_INTRINSICS, ids=[f"{k}={v}" for k, v in BAD_INTRINSICS])
def test_bad_intrinsics_are_a_clear_error(tmp_path: Path, where: str, key: str, value) -> None:
    fmt = where.split("-")[0]
    make(fmt, tmp_path, 2)
    file = set_intrinsic(where, tmp_path, key, value)
    with pytest.raises(SourceError, match=rf"{re.escape(file)}: intrinsics {key} = "):
        open_source(tmp_path)


@pytest.mark.parametrize("where", ["rec", "tum", "fakenect"])
@pytest.mark.parametrize("value, what", [("525", "str"), (None, "null"), (True, "bool")])
def test_intrinsics_that_are_not_numbers_are_named(tmp_path: Path, where: str, value, what: str) -> None:
    make(where, tmp_path, 2)
    file = set_intrinsic(where, tmp_path, "fx", value)
    with pytest.raises(SourceError, match=rf"{file}: intrinsics fx is a {what}, expected a number"):
        source_info(tmp_path)


@pytest.mark.parametrize("fmt, key", [("rec", "depth_scale_mm"), ("tum", "depth_scale")])
@pytest.mark.parametrize("value", [0, math.nan, -1.0, math.inf, 1e30])
def test_bad_depth_scale_is_a_clear_error(tmp_path: Path, fmt: str, key: str, value) -> None:
    # issue 19: depth scale 0 tracked every frame as lost without a word
    make(fmt, tmp_path, 2)
    _rewrite_json(tmp_path / ("recording.json" if fmt == "rec" else "intrinsics.json"),
                  lambda d: d.__setitem__(key, value))  # fmt: skip
    with pytest.raises(SourceError, match=rf"{key} = .*expected a number in"):
        open_source(tmp_path)


def _index(fmt: str, root: Path) -> Path:
    return root / {"rec": "frames.jsonl", "tum": "associations.txt", "fakenect": "INDEX.txt"}[fmt]


def set_timestamp(fmt: str, root: Path, frame: int, text: str) -> int:
    """Write timestamp ``text`` into frame ``frame``'s index line; that line's number."""
    p = _index(fmt, root)
    lines = p.read_text().splitlines()
    if fmt == "rec":
        d = json.loads(lines[frame])
        d["timestamp"] = "T"
        lines[frame] = json.dumps(d).replace('"T"', text)
        n = frame
    elif fmt == "tum":
        t, rgb, _, depth = lines[frame].split()
        lines[frame] = f"{text} {rgb} {text} {depth}"
        n = frame
    else:  # the time is in the file name: rename the depth file and its line
        n = 2 * frame
        old = lines[n]
        new = old.replace(old.split("-")[1], text, 1)
        (root / old).rename(root / new)
        lines[n] = new
    p.write_text("\n".join(lines) + "\n")
    return n + 1


@pytest.mark.parametrize(
    "fmt, text",
    [
        ("rec", "NaN"),
        ("rec", "-Infinity"),
        ("rec", "1e300"),
        ("rec", "9" * 400),
        ("tum", "nan"),
        ("tum", "inf"),
        ("tum", "-1e300"),
        ("fakenect", "9" * 20),
    ],  # fmt: skip
    ids=lambda v: v[:12],
)
def test_non_finite_timestamp_is_reported_and_skipped(tmp_path: Path, fmt: str, text: str, capsys) -> None:
    # issue 19: a NaN timestamp passed `info` and failed `batch`
    make(fmt, tmp_path, 4)
    line = set_timestamp(fmt, tmp_path, 1, text)
    info = source_info(tmp_path)
    assert info["frames"] == 3
    [skip] = [s for s in info["skipped"] if s["line"] == line]
    assert skip["file"] == str(_index(fmt, tmp_path)) and "timestamp" in skip["reason"]
    with open_source(tmp_path) as src:  # what batch does
        ts = [f.timestamp for f in src]
    assert len(ts) == 3 and all(math.isfinite(t) for t in ts) and ts == sorted(ts)


def _strict_json(text: str):
    def refuse(name: str):
        raise AssertionError(f"{name} in the JSON output")

    return json.loads(text, parse_constant=refuse)


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_recording_info_json_is_always_valid_json(tmp_path: Path, fmt: str, capsys) -> None:
    from torchface.cli import main

    make(fmt, tmp_path, 3)
    set_timestamp(fmt, tmp_path, 2, "nan" if fmt == "tum" else "NaN" if fmt == "rec" else "9" * 20)
    if fmt == "rec":  # free-form header fields that are not strings are left out, not echoed as NaN
        _rewrite_json(tmp_path / "recording.json", lambda d: d.update(sensor=math.nan, created=math.inf))
    assert main(["recording", "info", str(tmp_path), "--json"]) == 0
    info = _strict_json(capsys.readouterr().out)
    assert info["frames"] == 2 and info["skipped"][0]["line"] == (3 if fmt != "fakenect" else 5)
    set_intrinsic(fmt, tmp_path, "fx", math.nan)
    assert main(["recording", "info", str(tmp_path), "--json"]) == 2  # an error, not NaN in JSON
    err = capsys.readouterr().err
    assert "intrinsics fx = nan" in err and "Traceback" not in err


# text files with one stray byte (issue 19, item 8)
STRAY = b"\xff\xfe\x80"


@pytest.mark.parametrize(
    "fmt, file",
    [
        ("tum", "associations.txt"),
        ("tum-lists", "rgb.txt"),
        ("tum-lists", "depth.txt"),
        ("tum", "groundtruth.txt"),
        ("fakenect", "INDEX.txt"),
        ("rec", "frames.jsonl"),
    ],  # fmt: skip
)
def test_a_stray_byte_in_a_list_file_skips_that_line(tmp_path: Path, fmt: str, file: str) -> None:
    make(fmt.split("-")[0], tmp_path, 4)
    if fmt == "tum-lists":
        (tmp_path / "associations.txt").unlink()
    if file == "groundtruth.txt":
        t = [f"{10 + i / 30:.6f} 0 0 0.8 0 0 0 1" for i in range(4)]
        (tmp_path / file).write_text("\n".join(t) + "\n")
    p = tmp_path / file
    lines = p.read_bytes().split(b"\n")
    frame_lines = [i for i, b in enumerate(lines) if b and not b.startswith(b"#")]
    k = frame_lines[1]
    lines[k] = lines[k][:6] + STRAY + lines[k][6:]
    p.write_bytes(b"\n".join(lines))
    src = open_source(tmp_path)
    [skip] = [s for s in src.skipped if s.file == str(p)]
    assert skip.line == k + 1 and "not UTF-8" in skip.reason
    if file == "groundtruth.txt":
        assert len(src) == 4 and src.gt_times.size == 3
    elif file == "INDEX.txt":
        assert len(src) == 3 or len(src) == 4 - (k % 2 == 0)
    else:
        assert len(src) == 3
    assert len(list(src)) == len(src)


@pytest.mark.parametrize(
    "fmt, file, match",
    [
        ("rec", "recording.json", "recording.json: cannot be read as JSON"),
        ("tum", "intrinsics.json", "intrinsics.json: cannot be read as JSON"),
        ("tum-camera.txt", "camera.txt", r"camera.txt:2: not UTF-8"),
        ("fakenect", "intrinsics.json", "intrinsics.json: cannot be read as JSON"),
    ],  # fmt: skip
)
def test_a_stray_byte_in_a_header_is_a_clear_error(tmp_path: Path, fmt: str, file: str, match: str) -> None:
    make(fmt.split("-")[0], tmp_path, 2)
    if fmt == "tum-camera.txt":
        set_intrinsic(fmt, tmp_path, "fx", 60.0)
    p = tmp_path / file
    data = p.read_bytes()
    at = data.index(b"6")  # inside a number
    p.write_bytes(data[:at] + STRAY + data[at:])
    with pytest.raises(SourceError, match=match):
        open_source(tmp_path)


# indexed paths outside the recording (issue 19, item 9)
SECRET = "S3CR3T-never-echo"


def _outside(tmp_path: Path) -> Path:
    out = tmp_path / "outside"
    out.mkdir()
    (out / "secret.txt").write_text(f"{SECRET}\n{SECRET} 1 2\n")
    (out / "secret.png").write_text(SECRET)
    return out


def _frame_file(fmt: str, root: Path, frame: int, depth: bool) -> str:
    if fmt == "rec":
        return f"{'depth' if depth else 'color'}/{frame:06d}.png"
    lines = _index(fmt, root).read_text().splitlines()
    if fmt == "tum":
        return lines[frame].split()[3 if depth else 1]
    return lines[2 * frame + (0 if depth else 1)]


def _point_line_at(fmt: str, root: Path, frame: int, depth: bool, target: str) -> int:
    p = _index(fmt, root)
    lines = p.read_text().splitlines()
    old = _frame_file(fmt, root, frame, depth)
    n = frame if fmt != "fakenect" else 2 * frame + (0 if depth else 1)
    lines[n] = (
        lines[n].replace(old, target) if fmt != "rec" else lines[n].replace(f'"{old}"', json.dumps(target))
    )
    p.write_text("\n".join(lines) + "\n")
    return n + 1


def _all_text(src) -> str:
    return "\n".join(str(s) for s in src.skipped)


@pytest.mark.parametrize("fmt", ["rec", "tum"])
@pytest.mark.parametrize("target", ["/etc/hostname", "ABS/secret.png", "../outside/secret.txt",
                                    "color/../../outside/secret.png"])  # fmt: skip
def test_an_index_path_out_of_the_folder_is_refused(tmp_path: Path, fmt: str, target: str, caplog) -> None:
    out = _outside(tmp_path)
    root = tmp_path / "rec"
    make(fmt, root, 3)
    target = target.replace("ABS", str(out))
    line = _point_line_at(fmt, root, 1, depth=False, target=target)
    with open_source(root) as src:
        frames = list(src)
    assert [f.index for f in frames] == [0, 1] and len(src) == 2
    [skip] = src.skipped
    assert skip.file == str(_index(fmt, root)) and skip.line == line
    assert "absolute path" in skip.reason or "leading out of the recording's folder" in skip.reason
    assert SECRET not in _all_text(src) + caplog.text


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
@pytest.mark.parametrize("target", ["secret.txt", "secret.png", "/etc/hostname", "/dev/zero"])
def test_a_symlink_out_of_the_folder_is_refused(tmp_path: Path, fmt: str, target: str, caplog) -> None:
    out = _outside(tmp_path)
    root = tmp_path / "rec"
    make(fmt, root, 3)
    name = _frame_file(fmt, root, 1, depth=True)
    (root / name).unlink()
    (root / name).symlink_to(target if target.startswith("/") else out / target)
    with open_source(root) as src:
        frames = list(src)
    assert len(frames) == 2 and all(f.index != 1 or f.timestamp != 10 + 1 / 30 for f in frames)
    [skip] = [s for s in src.skipped if s.file == str(root / name)]
    assert "symbolic link leading out of the recording's folder" in skip.reason
    assert SECRET not in _all_text(src) + caplog.text


@pytest.mark.parametrize("fmt", ["rec", "tum"])
def test_an_image_folder_linked_out_of_the_recording_is_refused(tmp_path: Path, fmt: str) -> None:
    root = tmp_path / "rec"
    make(fmt, root, 3)
    sub = "color" if fmt == "rec" else "rgb"
    (root / sub).rename(tmp_path / "elsewhere")
    (root / sub).symlink_to(tmp_path / "elsewhere")
    with pytest.raises(SourceError, match="no usable frame.*symbolic link leading out"):
        open_source(root)


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_links_inside_the_folder_are_followed(tmp_path: Path, fmt: str) -> None:
    root = tmp_path / "rec"
    make(fmt, root, 3)
    a, b = _frame_file(fmt, root, 0, depth=False), _frame_file(fmt, root, 2, depth=False)
    (root / b).unlink()
    (root / b).symlink_to(os.path.relpath(root / a, (root / b).parent))
    (tmp_path / "link").symlink_to(root)  # the folder itself reached through a link: fine too
    with open_source(tmp_path / "link") as src:
        frames = list(src)
    assert src.skipped == [] and len(frames) == 3
    assert np.array_equal(frames[2].color, frames[0].color)


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_index_and_metadata_files_linked_out_are_refused(tmp_path: Path, fmt: str) -> None:
    out = _outside(tmp_path)
    root = tmp_path / "rec"
    make(fmt, root, 2)
    p = _index(fmt, root)
    p.unlink()
    p.symlink_to(out / "secret.txt")
    with pytest.raises(SourceError, match=rf"{p.name}: a symbolic link leading out") as e:
        open_source(root)
    assert SECRET not in str(e.value)


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
@pytest.mark.parametrize("what", ["frame", "index"])
def test_a_fifo_is_never_opened(tmp_path: Path, fmt: str, what: str) -> None:
    make(fmt, tmp_path, 3)
    p = tmp_path / _frame_file(fmt, tmp_path, 1, depth=False) if what == "frame" else _index(fmt, tmp_path)
    p.unlink()
    os.mkfifo(p)

    def hung(signum, frame):
        raise TimeoutError(f"{p} was opened: a FIFO blocks until a writer comes")

    old = signal.signal(signal.SIGALRM, hung)
    signal.alarm(60)  # a guard: fail, don't hang
    try:
        if what == "index":
            with pytest.raises(SourceError, match=f"{p.name}: not a regular file"):
                open_source(f"{fmt}:{tmp_path}")
            return
        with open_source(tmp_path) as src:
            assert len(list(src)) == 2
        [skip] = [s for s in src.skipped if s.file == str(p)]
        assert "not a regular file" in skip.reason
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_file_contents_are_never_echoed_in_errors(tmp_path: Path) -> None:
    # a "PNG" that is text: the error says what it holds, not what it says
    make("rec", tmp_path, 2)
    (tmp_path / "color" / "000001.png").write_text(SECRET)
    src = open_source(tmp_path)
    with pytest.raises(FrameDecodeError, match="expected PNG data, the file holds unrecognised data") as e:
        src[1]
    assert SECRET[:4] not in str(e.value)
    lines = (tmp_path / "frames.jsonl").read_text().splitlines()
    (tmp_path / "frames.jsonl").write_text("\n".join([*lines, f'{{"timestamp": "{SECRET}"}}']) + "\n")
    assert SECRET not in _all_text(RecordingSource(tmp_path))


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_an_empty_recording_is_a_clear_error(tmp_path: Path, fmt: str) -> None:
    make(fmt, tmp_path, 2)
    p = _index(fmt, tmp_path)
    p.write_text("")
    with pytest.raises(SourceError, match=rf"{tmp_path}: no usable frame"):
        source_info(tmp_path)


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_no_decodable_frame_is_a_clear_error_after_iterating(tmp_path: Path, fmt: str) -> None:
    make(fmt, tmp_path, 2)
    for i in range(2):
        (tmp_path / _frame_file(fmt, tmp_path, i, depth=True)).write_bytes(b"")
    src = open_source(tmp_path)
    with pytest.raises(SourceError, match=r"none of the 2 indexed frames could be decoded; skipped: .*"):
        list(src)
    assert len(src.skipped) == 2


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_a_duplicated_index_line_is_reported_and_skipped(tmp_path: Path, fmt: str) -> None:
    make(fmt, tmp_path, 3)
    p = _index(fmt, tmp_path)
    lines = p.read_text().splitlines()
    k = 0 if fmt != "fakenect" else 2  # fakenect: frame 1's depth line
    p.write_text("\n".join([*lines[: k + 1], lines[k], *lines[k + 1 :]]) + "\n")
    with open_source(tmp_path) as src:
        assert len(list(src)) == 3
    [skip] = src.skipped
    assert skip.line == k + 2 and f"same file(s) as line {k + 1}" in skip.reason


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
@pytest.mark.parametrize("which", ["depth", "colour"])
def test_an_image_of_another_size_is_reported_and_skipped(tmp_path: Path, fmt: str, which: str) -> None:
    from torchface.sensors._images import png_bytes, pnm_bytes

    make(fmt, tmp_path, 3)
    name = _frame_file(fmt, tmp_path, 1, depth=which == "depth")
    if fmt == "fakenect":
        data = pnm_bytes(np.zeros((240, 320), np.uint16)) if which == "depth" else pnm_bytes(
            np.zeros((240, 320, 3), np.uint8))  # fmt: skip
        size = "320x240"
    else:
        data = png_bytes(
            np.zeros((24, 32), np.uint16) if which == "depth" else np.zeros((24, 32, 3), np.uint8)
        )
        size = "32x24"
    (tmp_path / name).write_bytes(data)
    with open_source(tmp_path) as src:
        assert [f.index for f in src] == [0, 2]
    [skip] = src.skipped
    assert skip.file == str(tmp_path / name) and f"size {size} differs from the intrinsics'" in skip.reason


@pytest.mark.parametrize("fmt", ["rec", "tum", "fakenect"])
def test_a_huge_index_line_is_reported_and_skipped(tmp_path: Path, fmt: str) -> None:
    make(fmt, tmp_path, 2)
    p = _index(fmt, tmp_path)
    p.write_bytes(p.read_bytes() + b"9" * (2 << 20) + b"\n")
    with open_source(tmp_path) as src:
        assert len(src) == 2
    [skip] = src.skipped
    assert skip.file == str(p) and "more than the 1048576 a line may have" in skip.reason
