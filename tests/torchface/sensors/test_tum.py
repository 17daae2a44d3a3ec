"""TUM RGB-D layout: round trip, association, ground truth, trajectories, broken input, shared sample."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests._shared import shared_data
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import FrameDecodeError, SourceError, jpeg_bytes
from torchface.sensors.recording import Entry
from torchface.sensors.tum import (
    TumSource,
    TumWriter,
    associate,
    matrix_to_quat_xyzw,
    quat_xyzw_to_matrix,
    read_tum_trajectory,
    write_tum_trajectory,
)

K = Intrinsics(64, 48, 60.0, 61.0, 31.5, 23.5)


def make_arrays(i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(2000 + i)
    color = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    depth = (0.4 + 3.0 * rng.random((K.height, K.width))).astype(np.float32)
    depth[rng.random((K.height, K.width)) < 0.05] = np.nan
    return color, depth


def stamp(i: int) -> float:
    return round(1305031102.175304 + i / 30.0, 6)


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = quat_xyzw_to_matrix(q)
    P[:, :3, 3] = rng.normal(size=(n, 3))
    return P


def write_tum(path: Path, n: int = 5, gt: bool = True) -> np.ndarray:
    poses = random_poses(n)
    with TumWriter(path, K) as w:
        for i in range(n):
            w.write(make_arrays(i), timestamp=stamp(i), groundtruth=poses[i] if gt else None)
    return poses


@pytest.mark.parametrize("with_associations", [True, False])
def test_round_trip(tmp_path: Path, with_associations: bool) -> None:
    poses = write_tum(tmp_path, 5)
    if not with_associations:
        (tmp_path / "associations.txt").unlink()
    with TumSource(tmp_path) as src:
        assert len(src) == 5 and src.intrinsics == K and src.skipped == []
        assert src.fps == pytest.approx(30.0, rel=1e-3)
        for i, f in enumerate(src):
            color, depth = make_arrays(i)
            assert f.timestamp == stamp(i) and f.index == i
            assert np.array_equal(f.color, color)
            want = np.nan_to_num(depth, nan=0.0)
            assert np.array_equal(f.depth == 0, want == 0)
            assert np.abs(f.depth - want).max() <= 0.5 / 5000 + 1e-6  # 0.2 mm steps
            np.testing.assert_allclose(f.extra["groundtruth"], poses[i], atol=1e-8)
        info = src.info()
    assert info["intrinsics_source"] == "intrinsics.json" and info["groundtruth"] == 5


def test_default_intrinsics_are_kinect_and_said_so(tmp_path: Path) -> None:
    write_tum(tmp_path, 1)
    (tmp_path / "intrinsics.json").unlink()
    src = TumSource(tmp_path)
    assert src.intrinsics == Intrinsics.kinect_v1()
    assert "default (Kinect v1" in src.info()["intrinsics_source"]


def test_camera_txt(tmp_path: Path) -> None:
    write_tum(tmp_path, 1)
    (tmp_path / "intrinsics.json").unlink()
    (tmp_path / "camera.txt").write_text("# fx fy cx cy width height\n60 61 31.5 23.5 64 48\n")
    src = TumSource(tmp_path)
    assert src.intrinsics == K and len(list(src)) == 1


def _entries(times: list[float]) -> list[Entry]:
    return [Entry(t, (f"{t}",), n + 1) for n, t in enumerate(times)]


def test_associate_nearest_one_to_one_within_tolerance() -> None:
    rgb = _entries([0.000, 0.034, 0.066, 0.100, 0.500])
    depth = _entries([0.010, 0.030, 0.070, 0.300])
    pairs, lone_rgb, lone_depth = associate(rgb, depth, 0.02)
    got = [(r.timestamp, d.timestamp) for r, d in pairs]
    assert got == [(0.0, 0.01), (0.034, 0.03), (0.066, 0.07)]
    assert [e.timestamp for e in lone_rgb] == [0.1, 0.5]
    assert [e.timestamp for e in lone_depth] == [0.3]


def test_unpaired_frames_are_reported(tmp_path: Path) -> None:
    write_tum(tmp_path, 3)
    (tmp_path / "associations.txt").unlink()
    lines = (tmp_path / "rgb.txt").read_text().splitlines()
    t, f = lines[-1].split()
    lines[-1] = f"{float(t) + 0.5:.6f} {f}"
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    src = TumSource(tmp_path)
    assert len(src) == 2
    reasons = sorted(s.reason for s in src.skipped)
    assert reasons == ["no depth frame within 0.02 s", "no rgb frame within 0.02 s"]


@pytest.mark.parametrize("as_rt", [False, True])
def test_trajectory_round_trip(tmp_path: Path, as_rt: bool) -> None:
    P = random_poses(7, seed=3)
    t = np.array([stamp(i) for i in range(7)])
    write_tum_trajectory(tmp_path / "gt.txt", t, (P[:, :3, :3], P[:, :3, 3]) if as_rt else P)
    t2, P2 = read_tum_trajectory(tmp_path / "gt.txt")
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_allclose(P2, P, atol=1e-8)


def test_quaternion_order_is_xyzw() -> None:
    # 90 degrees about z: (x, y, z, w) = (0, 0, sin 45, cos 45)
    R = quat_xyzw_to_matrix(np.array([0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)]))
    np.testing.assert_allclose(R, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_xyzw(R), [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)


def test_groundtruth_interpolated_between_samples(tmp_path: Path) -> None:
    write_tum(tmp_path, 3, gt=False)
    # rotation about z from 0 to 90 degrees, translation 0 -> (1, 0, 0), bracketing frame 1
    t0, t1 = stamp(1) - 0.01, stamp(1) + 0.01
    R1 = quat_xyzw_to_matrix(np.array([0, 0, math.sqrt(0.5), math.sqrt(0.5)]))
    P = np.tile(np.eye(4), (2, 1, 1))
    P[1, :3, :3], P[1, :3, 3] = R1, (1, 0, 0)
    write_tum_trajectory(tmp_path / "groundtruth.txt", np.array([t0, t1]), P)
    src = TumSource(tmp_path)
    g = src[1].extra["groundtruth"]
    np.testing.assert_allclose(g[:3, 3], [0.5, 0, 0], atol=1e-6)
    np.testing.assert_allclose(
        matrix_to_quat_xyzw(g[:3, :3]), [0, 0, math.sin(math.pi / 8), math.cos(math.pi / 8)], atol=1e-6
    )
    assert "groundtruth" not in src[0].extra  # 33 ms before the first sample: beyond the tolerance


@pytest.mark.parametrize(
    "damage, reason",
    [
        (lambda d: d.write_bytes(d.read_bytes()[:100]), "cannot be decoded"),
        (lambda d: d.write_bytes(jpeg_bytes(np.zeros((48, 64, 3), np.uint8))), "the file holds JPEG"),
        (lambda d: d.write_bytes(b"P6 64 48 255\n" + bytes(64 * 48 * 3)), "the file holds PPM"),
    ],
    ids=["truncated", "jpeg-renamed-png", "ppm-header"],
)
def test_broken_depth_png(tmp_path: Path, damage, reason: str) -> None:
    write_tum(tmp_path, 3)
    bad = tmp_path / "depth" / f"{stamp(1):.6f}.png"
    damage(bad)
    src = TumSource(tmp_path)
    with pytest.raises(FrameDecodeError, match=reason) as e:
        src[1]
    assert bad.name in str(e.value)
    assert [f.timestamp for f in src] == [stamp(0), stamp(2)]
    assert len(src.skipped) == 1 and src.skipped[0].file == str(bad)


def test_missing_file_named_in_index(tmp_path: Path) -> None:
    write_tum(tmp_path, 3)
    (tmp_path / "rgb" / f"{stamp(2):.6f}.png").unlink()
    src = TumSource(tmp_path)
    assert len(src) == 2 and "missing" in src.skipped[0].reason and src.skipped[0].line == 3


@pytest.mark.parametrize("index", ["associations.txt", "depth.txt"])
def test_out_of_order_frame_skipped_and_disorder_refused(tmp_path: Path, index: str) -> None:
    write_tum(tmp_path, 5)
    if index == "depth.txt":
        (tmp_path / "associations.txt").unlink()
    p = tmp_path / index
    text = p.read_text()
    lines = text.splitlines()
    lines[-1], lines[-2] = lines[-2], lines[-1]
    p.write_text("\n".join(lines) + "\n")
    src = TumSource(tmp_path)
    [skip] = [s for s in src.skipped if "out of time order" in s.reason]
    assert skip.file == str(p) and skip.line in (len(lines) - 1, len(lines))
    assert len(src) == 4 and [f.timestamp for f in src] == sorted(f.timestamp for f in src)
    # most lines out of order: not one take in time order; refused, naming the file and line
    frames = [x for x in text.splitlines() if x and not x.startswith("#")]
    heads = [x for x in text.splitlines() if not x or x.startswith("#")]
    p.write_text("\n".join(heads + frames[::-1]) + "\n")
    with pytest.raises(SourceError, match=rf"{index}:{len(heads) + 2}: timestamp .* earlier"):
        TumSource(tmp_path)


def test_bad_groundtruth_line_is_reported_and_skipped(tmp_path: Path) -> None:
    poses = write_tum(tmp_path, 2)
    gt = tmp_path / "groundtruth.txt"
    n = len(gt.read_text().splitlines()) + 1
    with open(gt, "a") as f:
        f.write("1.0 2.0 3.0\n")
    src = TumSource(tmp_path)
    [skip] = src.skipped
    assert skip.file == str(gt) and skip.line == n and "expected 8 values" in skip.reason
    np.testing.assert_allclose(src[1].extra["groundtruth"], poses[1], atol=1e-6)
    with pytest.raises(SourceError, match=rf"groundtruth.txt:{n}: expected 8 values"):
        read_tum_trajectory(gt)  # read on its own (an evaluation's input): strict


def test_refuses_overwrite(tmp_path: Path) -> None:
    write_tum(tmp_path, 1)
    with pytest.raises(SourceError, match="already holds"):
        TumWriter(tmp_path, K)


def test_shared_sample_reads() -> None:
    root = shared_data("sample-tum-ict")
    with TumSource(root) as src:
        assert len(src) == 60 and src.skipped == []
        assert src.intrinsics == Intrinsics.kinect_v1()
        assert src.fps == pytest.approx(30.0, rel=1e-3)
        frames = list(src)
    assert len(frames) == 60
    for f in frames:
        assert f.color.shape == (480, 640, 3) and f.depth.shape == (480, 640)
        assert f.extra["groundtruth"].shape == (4, 4)
        valid = f.depth[f.depth > 0]
        assert valid.size > 0 and valid.min() > 0.3 and valid.max() < 2.0  # face ~0.86 m, wall 1.6 m


# ---------------------------------------------------------------------------------------------
# issue 19: metadata refused naming file, line and field; ground truth loses only its bad lines


@pytest.mark.parametrize(
    "text, match",
    [
        ("0 61 31.5 23.5 64 48", r"camera.txt:2: intrinsics fx = 0.0"),
        ("nan 61 31.5 23.5 64 48", r"camera.txt:2: intrinsics fx = nan"),
        ("60 61 31.5 23.5 64.5 48", r"camera.txt:2: intrinsics width = 64.5"),
        ("60 61 abc 23.5", r"camera.txt:2: expected 'fx fy cx cy \[width height\]': not numbers"),
        ("60 61 31.5", r"camera.txt:2: expected .* got 3 values"),
        ("# only a comment", r"camera.txt: no intrinsics line"),
    ],
)
def test_bad_camera_txt_is_a_clear_error(tmp_path: Path, text: str, match: str) -> None:
    write_tum(tmp_path, 1)
    (tmp_path / "intrinsics.json").unlink()
    (tmp_path / "camera.txt").write_text(f"# fx fy cx cy width height\n{text}\n")
    with pytest.raises(SourceError, match=match):
        TumSource(tmp_path)


@pytest.mark.parametrize(
    "row, reason",
    [
        ("nan 0 0 0 0 0 0 1", "timestamp nan is not finite"),
        ("{t} 0 0 1e300 0 0 0 1", "a pose value that is not finite or beyond"),
        ("{t} 0 0 0 1e200 1e200 0 1", "a pose value that is not finite or beyond"),
        ("{t} 0 0 0 0 0 inf 1", "a pose value that is not finite or beyond"),
        ("{t} 0 0 0 0 0 0 0", "a zero quaternion"),
        ("{t} 0 0 0 0 0 0 \xff", "not UTF-8 text"),
    ],
)
def test_bad_groundtruth_rows(tmp_path: Path, row: str, reason: str) -> None:
    poses = write_tum(tmp_path, 3)
    gt = tmp_path / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    n = len(lines) - 1  # frame 1's row
    lines[n - 1] = row.format(t=f"{stamp(1):.6f}")
    gt.write_bytes("\n".join(lines).encode("latin-1") + b"\n")
    src = TumSource(tmp_path)
    [skip] = src.skipped
    assert skip.file == str(gt) and skip.line == n and reason in skip.reason
    assert src.gt_times.size == 2 and len(list(src)) == 3
    np.testing.assert_allclose(src[2].extra["groundtruth"], poses[2], atol=1e-6)
    with pytest.raises(SourceError, match=rf"groundtruth.txt:{n}: "):
        read_tum_trajectory(gt)


def test_groundtruth_linked_out_is_ignored_and_said_so(tmp_path: Path) -> None:
    root = tmp_path / "take"
    write_tum(root, 2)
    gt = root / "groundtruth.txt"
    gt.rename(tmp_path / "elsewhere.txt")
    gt.symlink_to(tmp_path / "elsewhere.txt")
    src = TumSource(root)
    [skip] = src.skipped
    assert (
        skip.file == str(gt)
        and "symbolic link leading out" in skip.reason
        and "ground truth ignored" in skip.reason
    )
    assert src.gt_times.size == 0 and len(list(src)) == 2 and "groundtruth" not in src[0].extra


def test_a_list_line_with_one_field_or_a_bad_time_is_named(tmp_path: Path) -> None:
    write_tum(tmp_path, 3)
    (tmp_path / "associations.txt").unlink()
    p = tmp_path / "rgb.txt"
    p.write_text(p.read_text() + "rgb/only-a-name.png\nsoon rgb/x.png\n")
    src = TumSource(tmp_path)
    n = len(p.read_text().splitlines())
    got = {(s.line, s.reason) for s in src.skipped if s.file == str(p)}
    assert got == {
        (n - 1, "expected 'timestamp filename', got 1 field"),
        (n, "expected 'timestamp filename': the timestamp is not a number"),
    }
    assert len(list(src)) == 3


@pytest.mark.parametrize("scale", [0.0, float("nan"), -5000.0])
def test_writer_refuses_a_depth_scale_the_reader_would_refuse(tmp_path: Path, scale: float) -> None:
    with pytest.raises(SourceError, match="depth_scale"):
        TumWriter(tmp_path, K, depth_scale=scale)
