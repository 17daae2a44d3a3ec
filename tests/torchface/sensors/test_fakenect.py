"""fakenect layout: round trip, disparity model, broken input, and replay through Debian's real
libfakenect via the ``freenect`` binding in a subprocess."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import FrameDecodeError, SourceError, pnm_bytes
from torchface.sensors.fakenect import (
    DISP_INVALID,
    FakenectSource,
    FakenectUnavailableError,
    FakenectWriter,
    disparity_step_m,
    disparity_to_metres,
    fakenect_env,
    metres_to_disparity,
)

H, W = 480, 640


def make_arrays(i: int) -> tuple[np.ndarray, np.ndarray]:
    """Colour and raw disparity of frame i (disparity covers ~0.5-4 m plus holes)."""
    rng = np.random.default_rng(3000 + i)
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    disp = rng.integers(430, 1000, (H, W)).astype(np.uint16)
    disp[rng.random((H, W)) < 0.05] = DISP_INVALID
    return color, disp


def stamp(i: int) -> float:
    return round(1290000000.25 + i * 0.1, 6)


def write_fk(path: Path, n: int = 3, accel: bool = True) -> None:
    with FakenectWriter(path) as w:
        for i in range(n):
            color, disp = make_arrays(i)
            w.write_raw(color, disp, stamp(i), accel=(10 * i, -819, 5) if accel else None)


def test_raw_round_trip(tmp_path: Path) -> None:
    write_fk(tmp_path, 3)
    assert (tmp_path / "INDEX.txt").read_text().splitlines()[:3] == [
        f"d-{stamp(0):f}-0.pgm",
        f"r-{stamp(0):f}-0.ppm",
        f"a-{stamp(0):f}-0.dump",
    ]
    header = (tmp_path / f"d-{stamp(0):f}-0.pgm").read_bytes()[:17]
    assert header == b"P5 640 480 65535\n"  # one header line: fakenect needs exactly this
    with FakenectSource(tmp_path) as src:
        assert len(src) == 3 and src.skipped == [] and src.intrinsics == Intrinsics.kinect_v1()
        assert src.fps == pytest.approx(10.0, rel=1e-4)
        for i, f in enumerate(src):
            color, disp = make_arrays(i)
            assert f.timestamp == stamp(i) and f.extra["counter"] == i
            assert np.array_equal(f.color, color)
            assert np.array_equal(src.raw_depth(i), disp)
            assert np.array_equal(f.depth, disparity_to_metres(disp))
            assert f.extra["accel"]["raw"] == (10 * i, -819, 5)
            assert f.extra["accel"]["mps2"][1] == pytest.approx(-9.80665)


def test_metric_round_trip_within_disparity_quantisation(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    depth = (0.5 + 3.5 * rng.random((H, W))).astype(np.float32)
    depth[:10] = 0.0
    depth[10:20] = np.nan
    color = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    K = Intrinsics(640, 480, 580.0, 581.0, 320.5, 240.5)
    with FakenectWriter(tmp_path, K) as w:
        w.write((color, depth), timestamp=5.0)
    f = FakenectSource(tmp_path)[0]
    assert f.intrinsics == K
    valid = np.isfinite(depth) & (depth > 0)
    assert np.array_equal(f.depth > 0, valid)
    err = np.abs(f.depth[valid].astype(np.float64) - depth[valid])
    # half a disparity step at that depth (first order), with 2% slack for the curvature
    assert np.all(err <= 0.5 * disparity_step_m(depth[valid].astype(np.float64)) * 1.02 + 1e-6)


def test_disparity_model_values() -> None:
    d = np.array([0, 500, 1000, 2046, 2047])
    z = disparity_to_metres(d)
    assert z[1] == pytest.approx(1 / (-0.0030711016 * 500 + 3.3309495161), rel=1e-6)
    assert z[-1] == 0 and z[-2] == 0  # 2047 = no reading; 2046 is beyond the model's range
    assert np.array_equal(metres_to_disparity(z[1:3]), [500, 1000])
    assert metres_to_disparity(np.array([0.1, 0.0, np.nan, 50.0])).tolist() == [DISP_INVALID] * 4


def test_big_endian_pgm_is_accepted(tmp_path: Path) -> None:
    write_fk(tmp_path, 1)
    color, disp = make_arrays(0)
    (tmp_path / f"d-{stamp(0):f}-0.pgm").write_bytes(pnm_bytes(disp, byteorder=">"))
    src = FakenectSource(tmp_path)
    assert np.array_equal(src.raw_depth(0), disp)


def _write(p: Path, data: bytes) -> None:
    p.write_bytes(data)


@pytest.mark.parametrize(
    "which, data, reason",
    [
        ("d", lambda: pnm_bytes(np.zeros((H, W), np.uint16))[:5000], "truncated"),
        (
            "d",
            lambda: pnm_bytes(np.zeros((H, W, 3), np.uint8)),
            r"expected PGM \(P5\) data, the file holds PPM",
        ),
        (
            "r",
            lambda: pnm_bytes(np.zeros((H, W), np.uint16)),
            r"expected PPM \(P6\) data, the file holds PGM",
        ),
        ("d", lambda: pnm_bytes(np.full((H, W), 40000, np.uint16)), "exceed 11-bit disparity"),
    ],
    ids=["truncated-pgm", "ppm-as-pgm", "pgm-as-ppm", "mm-values"],
)
def test_broken_frame_file(tmp_path: Path, which: str, data, reason: str) -> None:
    write_fk(tmp_path, 3)
    bad = tmp_path / f"{which}-{stamp(1):f}-1.{'pgm' if which == 'd' else 'ppm'}"
    bad.write_bytes(data())
    src = FakenectSource(tmp_path)
    with pytest.raises(FrameDecodeError, match=reason) as e:
        src[1]
    assert bad.name in str(e.value)
    assert [f.extra["counter"] for f in src] == [0, 2]
    assert len(src.skipped) == 1 and src.skipped[0].file == str(bad)


def test_missing_file_and_bad_index_lines(tmp_path: Path) -> None:
    write_fk(tmp_path, 3, accel=False)
    (tmp_path / f"r-{stamp(1):f}-1.ppm").unlink()
    with open(tmp_path / "INDEX.txt", "a") as f:
        f.write("notes.txt\n")
    src = FakenectSource(tmp_path)
    assert [f.extra["counter"] for f in src] == [0, 2]
    reasons = [s.reason for s in src.skipped]
    assert any("missing" in r for r in reasons)
    assert any("not a fakenect file name" in r for r in reasons)
    assert any("no colour frame" in r for r in reasons)


def test_out_of_order_frame_skipped_and_disorder_refused(tmp_path: Path) -> None:
    write_fk(tmp_path, 3, accel=False)
    p = tmp_path / "INDEX.txt"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:2] + lines[4:] + lines[2:4]) + "\n")  # frame 1 moved to the end
    src = FakenectSource(tmp_path)
    # [t0, t2, t1]: dropping either t2 (lines 3-4) or t1 (lines 5-6) restores the order
    assert all("out of time order" in s.reason for s in src.skipped)
    dropped = sorted(s.line for s in src.skipped)
    kept = [f.extra["counter"] for f in src]
    assert (dropped, kept) in (([3, 4], [0, 1]), ([5, 6], [0, 2]))
    write_fk(tmp_path / "b", 5, accel=False)
    p = tmp_path / "b" / "INDEX.txt"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[::-1]) + "\n")
    with pytest.raises(SourceError, match=r"INDEX.txt:\d+: timestamp .* earlier .* 4 of 5 lines"):
        FakenectSource(tmp_path / "b")


def test_writer_rejects_non_vga(tmp_path: Path) -> None:
    from torchface.errors import ShapeError

    with pytest.raises(ShapeError, match="640x480 only"):
        FakenectWriter(tmp_path, Intrinsics(64, 48, 60, 60, 31.5, 23.5))


# ---------------------------------------------------------------------------------------------
# replay through Debian's libfakenect + the real freenect binding, in a subprocess

_REPLAY = """
import json, os, sys
import numpy as np
import freenect
out, last = sys.argv[1], int(sys.argv[2])
depth, video = {}, {}
while not (max(depth, default=-1) >= last and max(video, default=-1) >= last):
    d, td = freenect.sync_get_depth()
    v, tv = freenect.sync_get_video()
    depth[td] = d.copy()
    video[tv] = v.copy()
np.savez(out, **{f"d{k}": a for k, a in depth.items()}, **{f"v{k}": a for k, a in video.items()})
sys.stdout.flush()
os._exit(0)  # Debian's fakenect does not loop: sync_stop()/more reads would block forever
"""


def test_replays_through_real_libfakenect(tmp_path: Path) -> None:
    if importlib.util.find_spec("freenect") is None:
        pytest.skip("the freenect binding is not installed (pip install freenect, against libfreenect-dev)")
    rec = tmp_path / "rec"
    # the sync API hands out the latest frame, so one may be dropped (always the first colour
    # frame, which arrives before the colour stream starts): frames are matched by the counter
    # fakenect returns, and 3 frames past the last one checked keep the reader off the end of
    # the index (Debian's fakenect does not loop, and blocks or crashes there)
    n = 5
    write_fk(rec, n + 3)
    try:
        env = {**os.environ, **fakenect_env(rec)}
    except FakenectUnavailableError as e:
        pytest.skip(f"fakenect replay unavailable: {e}")
    out = tmp_path / "replayed.npz"
    r = subprocess.run(
        [sys.executable, "-c", _REPLAY, str(out), str(n - 1)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    got = np.load(out)
    depth_keys = sorted(int(k[1:]) for k in got.files if k[0] == "d")
    video_keys = sorted(int(k[1:]) for k in got.files if k[0] == "v")
    assert max(depth_keys) >= n - 1 and max(video_keys) >= n - 1 and len(depth_keys) >= n // 2
    for c in depth_keys:
        assert got[f"d{c}"].dtype == np.uint16
        assert np.array_equal(got[f"d{c}"], make_arrays(c)[1]), f"depth of frame {c}"
    for c in video_keys:
        assert np.array_equal(got[f"v{c}"], make_arrays(c)[0]), f"colour of frame {c}"


def test_fakenect_env_variables(tmp_path: Path) -> None:
    write_fk(tmp_path, 1)
    try:
        env = fakenect_env(tmp_path, base={"LD_PRELOAD": "/x.so"})
    except FakenectUnavailableError as e:
        pytest.skip(f"fakenect replay unavailable: {e}")
    assert env["FAKENECT_PATH"] == str(tmp_path.resolve())
    assert env["LD_LIBRARY_PATH"].split(":")[0].endswith("fakenect")
    stub, rest = env["LD_PRELOAD"].split(" ")
    assert Path(stub).is_file() and rest == "/x.so"
    with pytest.raises(SourceError, match="INDEX.txt"):
        fakenect_env(tmp_path / "nothing")
    json.dumps(env)


def test_a_counter_beyond_uint32_or_a_time_beyond_range_is_skipped(tmp_path: Path) -> None:
    write_fk(tmp_path, 3, accel=False)
    p = tmp_path / "INDEX.txt"
    lines = p.read_text().splitlines()
    for k, new in ((2, f"d-{stamp(1):f}-4294967296.pgm"), (5, f"r-{'9' * 20}-2.ppm")):
        (tmp_path / lines[k]).rename(tmp_path / new)
        lines[k] = new
    p.write_text("\n".join(lines) + "\n")
    src = FakenectSource(tmp_path)
    reasons = {s.line: s.reason for s in src.skipped if s.file == str(p)}
    assert "not a uint32" in reasons[3] and "is beyond" in reasons[6]
    assert [f.extra["counter"] for f in src] == [0]


@pytest.mark.parametrize("how", ["missing", "link-out", "wrong-size"])
def test_a_bad_accelerometer_dump_loses_only_itself(tmp_path: Path, how: str) -> None:
    root = tmp_path / "rec"
    write_fk(root, 2, accel=True)
    dump = root / f"a-{stamp(1):f}-1.dump"
    if how == "missing":
        dump.unlink()
    elif how == "link-out":
        (tmp_path / "x.dump").write_bytes(dump.read_bytes())
        dump.unlink()
        dump.symlink_to(tmp_path / "x.dump")
    else:
        dump.write_bytes(b"\0" * 5)
    src = FakenectSource(root)
    frames = list(src)
    assert len(frames) == 2 and frames[0].extra["accel"]["raw"] == (0, -819, 5)
    if how == "wrong-size":
        assert frames[1].extra["accel"] is None
        assert any(s.file == str(dump) and "has 5 bytes" in s.reason for s in src.skipped)
    else:  # the dump line itself is skipped at open; frame 1 falls back to frame 0's sample
        assert frames[1].extra["accel"]["raw"] == (0, -819, 5)
        assert any(s.file == str(dump) for s in src.skipped)
