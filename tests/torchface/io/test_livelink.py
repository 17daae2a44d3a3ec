"""Live Link Face CSV and NPZ/JSON weights: round trips, real takes, malformed rows, spellings."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests._shared import shared_data
from torchface.io.livelink import (
    LIVELINK_EXTRA,
    LIVELINK_HEADER,
    LIVELINK_SHAPES,
    WeightsFileError,
    eye_yaw_pitch_roll,
    format_timecode,
    head_rotation,
    head_yaw_pitch_roll,
    livelink_rotations,
    parse_timecode,
    read_livelink_csv,
    read_weights,
    write_livelink_csv,
    write_weights,
)
from torchface.models.names import ARKIT52

TAKES = ["alex_rom_3.csv", "alex_rom_4.csv", "jmtechart_myslate_3.csv"]


def _random_take(T: int = 90, seed: int = 0) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    times = np.arange(T) / 30.0
    weights = rng.random((T, 52))
    extra = {n: rng.uniform(-0.5, 0.5, T) for n in LIVELINK_EXTRA}
    return times, weights, extra


def test_round_trip_csv(tmp_path: Path) -> None:
    times, weights, extra = _random_take()
    weights[0, 3] = 1.7  # clipped on write
    weights[1, 4] = -0.2
    p = write_livelink_csv(tmp_path / "take.csv", times, weights, extra=extra)
    take = read_livelink_csv(p)
    assert take.names == ARKIT52
    assert take.skipped == [] and take.missing == ()
    assert take.fps == 30.0 and take.timecode_fps == 60
    np.testing.assert_allclose(take.times, times, atol=2e-5)  # timecode keeps 1/1000 of a frame
    np.testing.assert_allclose(take.weights, np.clip(weights, 0, 1), atol=1e-9)
    assert set(take.extra) == set(LIVELINK_EXTRA)
    for n in LIVELINK_EXTRA:
        np.testing.assert_allclose(take.extra[n], extra[n], atol=1e-9)


def test_written_layout_is_the_apps(tmp_path: Path) -> None:
    times, weights, extra = _random_take(T=3)
    p = write_livelink_csv(tmp_path / "take.csv", times, weights, extra=extra, start_s=13 * 3600 + 5.5)
    lines = p.read_text().splitlines()
    header = lines[0].split(",")
    assert header[:2] == ["Timecode", "BlendShapeCount"]
    assert tuple(header[2:54]) == LIVELINK_SHAPES and tuple(header[54:]) == LIVELINK_EXTRA
    assert header.index("JawRight") < header.index("JawLeft")  # the app's order, not ARKit's
    first = lines[1].split(",")
    assert first[0] == "13:00:05:30.000" and first[1] == "61" and len(first) == 63


def test_write_is_atomic(tmp_path: Path) -> None:
    times, weights, _ = _random_take(T=5)
    p = write_livelink_csv(tmp_path / "take.csv", times, weights)
    before = p.read_text()
    with pytest.raises(ValueError):
        write_livelink_csv(p, times[:3], weights)  # wrong times length: nothing replaced
    assert p.read_text() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["take.csv"]


@pytest.mark.parametrize(
    "text,expected",
    [
        ("13:13:04:31.652", (13, 13, 4, 31.652)),
        ("00:00:59:59", (0, 0, 59, 59.0)),
        ("1:02:03:04.5", (1, 2, 3, 4.5)),
    ],
)
def test_parse_timecode(text: str, expected: tuple) -> None:
    assert parse_timecode(text) == pytest.approx(expected)


@pytest.mark.parametrize("tc_fps", [24, 25, 30, 60])
def test_timecode_base_inferred_across_second_wraps(tmp_path: Path, tc_fps: int) -> None:
    T = 3 * tc_fps
    times = np.arange(T) / tc_fps
    w = np.full((T, 52), 0.25)
    p = write_livelink_csv(tmp_path / "t.csv", times, w, fps=tc_fps, timecode_fps=tc_fps, start_s=59.0)
    take = read_livelink_csv(p)
    assert take.timecode_fps == tc_fps and take.fps == tc_fps
    np.testing.assert_allclose(np.diff(take.times), 1.0 / tc_fps, atol=2e-5)
    assert take.start_s == pytest.approx(59.0)


def test_midnight_wrap(tmp_path: Path) -> None:
    times = np.arange(60) / 30.0
    p = write_livelink_csv(tmp_path / "t.csv", times, np.zeros((60, 52)), start_s=86400.0 - 1.0)
    take = read_livelink_csv(p)
    np.testing.assert_allclose(take.times, times, atol=2e-5)


def test_format_timecode_carries() -> None:
    # 0.99996 of a frame rounds to the next frame, never to "FF.1000"
    assert format_timecode((59 + 0.99996) / 60, 60) == "00:00:01:00.000"


def test_malformed_rows_are_skipped_with_line_numbers(tmp_path: Path) -> None:
    times, weights, extra = _random_take(T=6)
    p = write_livelink_csv(tmp_path / "t.csv", times, weights, extra=extra)
    lines = p.read_text().splitlines()
    cells = lines[2].split(",")
    cells[10] = "abc"
    lines[2] = ",".join(cells)  # line 3: a non-numeric cell
    lines[3] = ",".join(lines[3].split(",")[:-2])  # line 4: wrong column count
    cells = lines[4].split(",")
    cells[20] = "nan"
    lines[4] = ",".join(cells)  # line 5: NaN
    lines[-1] = lines[-1][:40]  # line 7: truncated last line, no newline
    p.write_text("\n".join(lines))
    take = read_livelink_csv(p)
    assert len(take) == 2  # lines 2 and 6
    assert [s.line for s in take.skipped] == [3, 4, 5, 7]
    assert all(s.file == str(p) for s in take.skipped)
    reasons = [s.reason for s in take.skipped]
    assert "not a number" in reasons[0] and LIVELINK_SHAPES[8] in reasons[0]
    assert "expected 63 fields, got 61" in reasons[1]
    assert "not finite" in reasons[2]
    assert "truncated" in reasons[3]
    np.testing.assert_allclose(take.weights, weights[[0, 4]], atol=1e-9)


def test_pascal_and_camel_headers_read_the_same(tmp_path: Path) -> None:
    times, weights, extra = _random_take(T=10)
    p = write_livelink_csv(tmp_path / "pascal.csv", times, weights, extra=extra)
    text = p.read_text().splitlines()
    header = text[0].split(",")
    camel = [h[0].lower() + h[1:] if h in LIVELINK_SHAPES else h for h in header]
    q = tmp_path / "camel.csv"
    q.write_text("\n".join([",".join(camel), *text[1:]]) + "\n")
    a, b = read_livelink_csv(p), read_livelink_csv(q)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.times, b.times)
    assert a.extra.keys() == b.extra.keys()


def test_subset_of_columns_reports_missing(tmp_path: Path) -> None:
    p = tmp_path / "t.csv"
    p.write_text("Timecode,JawOpen,EyeBlinkLeft\n00:00:00:00.000,0.5,0.1\n00:00:00:02.000,0.6,0.2\n")
    take = read_livelink_csv(p)
    assert take.weights.shape == (2, 52)
    np.testing.assert_allclose(take.weights[:, ARKIT52.index("jawOpen")], [0.5, 0.6])
    assert "jawOpen" not in take.missing and "tongueOut" in take.missing and len(take.missing) == 50


def test_no_blendshape_columns_is_an_error_naming_the_file(tmp_path: Path) -> None:
    p = tmp_path / "other.csv"
    p.write_text("Timecode,Foo,Bar\n00:00:00:00.000,1,2\n")
    with pytest.raises(WeightsFileError, match="other.csv.*no blendshape columns"):
        read_livelink_csv(p)


def test_all_rows_bad_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "bad.csv"
    p.write_text("Timecode,JawOpen\n00:00:00:00.000,x\n")
    with pytest.raises(WeightsFileError, match="bad.csv.*no readable rows"):
        read_livelink_csv(p)


@pytest.mark.parametrize("name", TAKES)
def test_real_takes(name: str) -> None:
    take = read_livelink_csv(shared_data("arkit-takes", name))
    print(f"{name}: {len(take)} frames, {take.fps} rows/s on a {take.timecode_fps} fps timecode, "
          f"{take.times[-1]:.1f} s, {len(take.skipped)} skipped")  # fmt: skip
    assert take.weights.shape == (len(take), 52) and len(take) > 300
    assert take.timecode_fps == 60
    assert take.fps == (60.0 if name.startswith("jmtechart") else 30.0)
    assert take.missing == ()
    assert np.all(np.diff(take.times) > 0)
    assert set(LIVELINK_EXTRA) <= set(take.extra)
    assert take.weights.min() >= 0.0 and take.weights.max() <= 1.0
    assert take.weights.std(axis=0).max() > 0.05  # the face moves


@pytest.mark.parametrize("suffix", [".npz", ".json", ".csv"])
def test_weights_formats_round_trip(tmp_path: Path, suffix: str) -> None:
    times, weights, _ = _random_take(T=20, seed=3)
    # a rig-ordered subset in other spellings: read back in ARKit order
    names = ["JawOpen", "eyeBlink_L", "mouthSmileRight"]
    sub = weights[:, :3]
    p = write_weights(tmp_path / f"w{suffix}", times, sub, names=names, fps=30.0)
    take = read_weights(p)
    assert take.fps == 30.0 and take.names == ARKIT52
    np.testing.assert_allclose(take.times, times, atol=2e-5)
    for k, n in enumerate(["jawOpen", "eyeBlinkLeft", "mouthSmileRight"]):
        np.testing.assert_allclose(take.weights[:, ARKIT52.index(n)], sub[:, k], atol=1e-9)
    # NPZ/JSON keep the names as given; the CSV layout always has all 52 columns (zeros)
    assert len(take.missing) == (0 if suffix == ".csv" else 49)


def test_read_weights_errors(tmp_path: Path) -> None:
    p = tmp_path / "w.json"
    p.write_text(json.dumps({"names": ["jawOpen"], "times": [0.0]}))
    with pytest.raises(WeightsFileError, match=r"w.json.*lacks the fields \['weights', 'fps'\]"):
        read_weights(p)
    with pytest.raises(WeightsFileError, match="unknown weights format"):
        read_weights(tmp_path / "w.txt")


# ------------------------------------------------------------------------- rotation columns
FACING = np.diag([1.0, -1.0, -1.0])  # cam_from_head of a face looking straight into the camera


def _turned(axis: list[float], angle: float) -> np.ndarray:
    """cam_from_head of the facing head rotated by ``angle`` about its own model-frame ``axis``."""
    from scipy.spatial.transform import Rotation

    return FACING @ Rotation.from_rotvec(np.asarray(axis) * angle).as_matrix()


@pytest.mark.parametrize(
    "axis,angle,expected",
    [
        ([0, 1, 0], -0.3, [0.3, 0, 0]),  # the face turns toward the subject's right (-x): yaw +
        ([1, 0, 0], 0.2, [0, 0.2, 0]),  # face direction (+z) toward -y: chin down, pitch +
        ([0, 0, 1], -0.25, [0, 0, 0.25]),  # the subject's left (+x) toward -y: left ear down, roll +
    ],
)
def test_head_angles_meaning(axis: list[float], angle: float, expected: list[float]) -> None:
    np.testing.assert_allclose(head_yaw_pitch_roll(_turned(axis, angle)), expected, atol=1e-12)


def test_head_angles_against_unreal_rotator_reference() -> None:
    # reference: Unreal's rotator is yaw about Z, then pitch about -Y, then roll about -X
    # (intrinsic, in its own axes), built here with scipy; the axes map X=-z, Y=x, Z=y of ARKit's
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(1)
    a = np.stack([rng.uniform(-3, 3, 40), rng.uniform(-1.5, 1.5, 40), rng.uniform(-3, 3, 40)], axis=1)
    Q = Rotation.from_euler("ZYX", np.stack([a[:, 0], -a[:, 1], -a[:, 2]], axis=1)).as_matrix()
    U = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = FACING @ (U.T @ Q @ U)
    np.testing.assert_allclose(head_yaw_pitch_roll(R), a, atol=1e-9)
    np.testing.assert_allclose(head_rotation(a), R, atol=1e-12)
    pose = np.tile(np.eye(4), (40, 1, 1))
    pose[:, :3, :3] = R
    np.testing.assert_allclose(head_yaw_pitch_roll(pose), a, atol=1e-9)  # 4x4 poses too


def test_head_angles_bad_shape_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"expected \(\.\.\., 3, 3\)"):
        head_yaw_pitch_roll(np.eye(2))


@pytest.mark.parametrize("name", TAKES)
def test_eye_columns_match_the_apps(name: str) -> None:
    # the app writes eye rotations beside the gaze shapes; ours from the shapes must match them
    take = read_livelink_csv(shared_data("arkit-takes", name))
    eyes = eye_yaw_pitch_roll(take.weights)
    for k, col in enumerate(LIVELINK_EXTRA[3:]):
        if col.endswith("Roll"):
            assert np.all(eyes[:, k] == 0.0)
            continue
        err = eyes[:, k] - take.extra[col]
        rms = float(np.sqrt(np.mean(err**2)))
        assert rms < 0.008, f"{col}: rms {rms:.4f} rad"
        assert rms < 0.2 * float(np.std(take.extra[col])) or np.std(take.extra[col]) < 0.02


@pytest.mark.parametrize("held_out", TAKES)
def test_the_eye_model_fitted_on_two_takes_predicts_the_third(held_out: str) -> None:
    # EYE_* were fitted on all three takes, so the test above is in-sample; here the same linear
    # model (yaw from In/Out, pitch from Down/Up, one rest angle) is fitted on two takes of
    # other people and sessions and must predict the third's eye columns
    takes = {n: read_livelink_csv(shared_data("arkit-takes", n)) for n in TAKES}

    def design(take: Any, side: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        col = {n: take.weights[:, j] for j, n in enumerate(ARKIT52)}
        sign = 1.0 if side == "Left" else -1.0  # toward the subject's right is positive
        yaw_x = sign * np.stack([col[f"eyeLookIn{side}"], -col[f"eyeLookOut{side}"], -np.ones(len(take))], 1)
        pitch_x = np.stack([col[f"eyeLookDown{side}"], -col[f"eyeLookUp{side}"]], 1)
        return yaw_x, take.extra[f"{side}EyeYaw"], pitch_x, take.extra[f"{side}EyePitch"]

    rows = [design(takes[n], side) for n in TAKES if n != held_out for side in ("Left", "Right")]
    k_yaw = np.linalg.lstsq(np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]))[0]
    k_pitch = np.linalg.lstsq(np.concatenate([r[2] for r in rows]), np.concatenate([r[3] for r in rows]))[0]
    for side in ("Left", "Right"):
        yaw_x, yaw, pitch_x, pitch = design(takes[held_out], side)
        for pred, truth, what in ((yaw_x @ k_yaw, yaw, "yaw"), (pitch_x @ k_pitch, pitch, "pitch")):
            rms = float(np.sqrt(np.mean((pred - truth) ** 2)))
            assert rms < 0.2 * float(np.std(truth)) or np.std(truth) < 0.02, f"{side} {what}: rms {rms:.4f}"


def test_eye_signs() -> None:
    w = np.zeros((2, 52))
    w[0, ARKIT52.index("eyeLookInLeft")] = w[0, ARKIT52.index("eyeLookOutRight")] = 1.0  # both look right
    w[1, ARKIT52.index("eyeLookDownLeft")] = w[1, ARKIT52.index("eyeLookDownRight")] = 1.0
    e = eye_yaw_pitch_roll(w)
    assert e[0, 0] > 0.4 and e[0, 3] > 0.4  # yaw toward the subject's right: positive, both eyes
    assert e[1, 1] > 0.4 and e[1, 4] > 0.4  # gaze down: positive pitch
    r = livelink_rotations(None, w)
    assert r.shape == (2, 9) and np.all(r[:, :3] == 0) and np.array_equal(r[:, 3:], e)


@pytest.mark.parametrize("name", TAKES)
def test_round_trip_of_real_takes_is_byte_identical(tmp_path: Path, name: str) -> None:
    # the app's take, read and written again: the same header, timecodes, counts and values;
    # the only cells allowed to differ are the app's shape weights above 1, which we clip
    src = shared_data("arkit-takes", name)
    take = read_livelink_csv(src)
    out = write_livelink_csv(tmp_path / name, take.times, take.weights, extra=take.extra,
                             start_s=take.start_s, timecode_fps=take.timecode_fps)  # fmt: skip
    ours, theirs = out.read_text().splitlines(), src.read_text().splitlines()
    assert ours[0] == theirs[0] == LIVELINK_HEADER
    assert len(ours) == len(theirs)  # no truncated rows in these takes
    clipped = 0
    for a, b in zip(ours[1:], theirs[1:]):
        if a == b:
            continue
        for x, y in zip(a.split(","), b.split(",")):
            if x != y:
                assert float(y) > 1.0 and x == "1.0000000000", (x, y)
                clipped += 1
    assert clipped == int((read_raw_values(src) > 1.0).sum())


def read_raw_values(path: Path) -> np.ndarray:
    rows = [line.split(",") for line in path.read_text().splitlines()[1:]]
    return np.array([[float(v) for v in r[2:54]] for r in rows])


def test_newer_count_header_spelling_is_read(tmp_path: Path) -> None:
    src = shared_data("arkit-takes", "jmtechart_myslate_3.csv")
    q = tmp_path / "newer.csv"
    q.write_text(src.read_text().replace("Timecode,BlendShapeCount,", "Timecode,BlendshapeCount,", 1))
    a, b = read_livelink_csv(src), read_livelink_csv(q)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.times, b.times)
    assert a.extra.keys() == b.extra.keys() and "BlendshapeCount" not in b.extra


def test_eye_columns_default_to_the_gaze_shapes(tmp_path: Path) -> None:
    times, weights, _ = _random_take(T=8)
    take = read_livelink_csv(write_livelink_csv(tmp_path / "t.csv", times, weights))
    np.testing.assert_allclose(
        np.stack([take.extra[n] for n in LIVELINK_EXTRA], axis=1),
        livelink_rotations(None, weights), atol=1e-9,
    )  # fmt: skip
    with pytest.raises(ValueError, match="only"):
        write_livelink_csv(tmp_path / "u.csv", times, weights, extra={"Foo": np.zeros(8)})


# ----------------------------------------------------------------------- damaged takes (reader side)
def _csv(tmp_path: Path, T: int = 30) -> Path:
    times, weights, extra = _random_take(T=T, seed=5)
    return write_livelink_csv(tmp_path / "t.csv", times, weights, ARKIT52, extra=extra)


@pytest.mark.parametrize(
    ("cell", "reason"),
    [
        ("9" * (200 << 10), "line of .* characters, longer than"),
        ("0.1\x00", "is not a number"),
        ("9" * 400 + ":00:00:00.000", "is not HH:MM:SS:FF.fff"),
        ("0.1" + "\x10" * 5000, "is not a number"),
    ],
    ids=["field-over-128KiB", "nul", "400-digit-hour", "long-junk-cell"],
)
def test_damaged_line_is_skipped_and_the_rest_read(tmp_path: Path, cell: str, reason: str) -> None:
    p = _csv(tmp_path)
    lines = p.read_text().split("\n")
    cells = lines[5].split(",")
    cells[0 if "HH" in reason else 7] = cell
    lines[5] = ",".join(cells)
    p.write_text("\n".join(lines))
    take = read_livelink_csv(p)
    assert len(take) == 29
    assert [(s.line, s.file) for s in take.skipped] == [(6, str(p))]
    assert __import__("re").search(reason, take.skipped[0].reason), take.skipped[0].reason
    assert len(take.skipped[0].reason) < 200  # the bad value abbreviated, never echoed whole
    # line numbers after the damaged line still match the file's
    assert take.times.shape == (29,)


def test_damaged_header_is_an_error_naming_the_file(tmp_path: Path) -> None:
    p = _csv(tmp_path)
    text = p.read_text()
    p.write_text("Timecode," + "x" * 70_000 + text)
    with pytest.raises(WeightsFileError, match=r"t.csv: line 1 \(the header\)"):
        read_livelink_csv(p)
    p.write_bytes(b"\xff\xfe" + text.encode())
    with pytest.raises(WeightsFileError, match="t.csv: cannot read"):
        read_livelink_csv(p)


@pytest.mark.parametrize("frac", [0.0, 0.2, 0.5, 0.9, 0.99])
def test_truncated_npz_take(tmp_path: Path, frac: float) -> None:
    times, weights, _ = _random_take(T=40)
    p = write_weights(tmp_path / "w.npz", times, weights)
    data = p.read_bytes()
    p.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(WeightsFileError, match="w.npz: "):
        read_weights(p)


@pytest.mark.parametrize(
    ("member", "value", "match"),
    [
        ("weights", np.full((40, 52), np.nan), "frame 0 has a NaN or inf"),
        ("weights", np.zeros((41, 52)), r"member 'weights': expected shape \(40, 52\)"),
        ("fps", np.array(0.0), "fps must be a finite number > 0"),
        ("fps", np.array("30"), "member 'fps': expected a integer or float array"),
        ("names", np.arange(52), "member 'names': expected a string array"),
        ("times", np.zeros((40, 2)), r"member 'times': expected 1 dimension"),
    ],
)
def test_bad_npz_take_fields(tmp_path: Path, member: str, value: np.ndarray, match: str) -> None:
    from bench.fuzz_targets.files import npy_of, replace_member

    times, weights, _ = _random_take(T=40)
    p = write_weights(tmp_path / "w.npz", times, weights)
    p.write_bytes(replace_member(p.read_bytes(), member, npy_of(value)))
    with pytest.raises(WeightsFileError, match=match) as e:
        read_weights(p)
    assert str(p) in str(e.value)


def test_object_npz_take_is_not_unpickled(tmp_path: Path) -> None:
    import pickle

    from bench.fuzz_targets.files import npy_member, replace_member

    times, weights, _ = _random_take(T=10)
    p = write_weights(tmp_path / "w.npz", times, weights)
    p.write_bytes(replace_member(p.read_bytes(), "names", npy_member((52,), "|O", pickle.dumps(ARKIT52))))
    with pytest.raises(WeightsFileError, match="Python objects"):
        read_weights(p)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"extra": "DEEP"}, "nested too deeply"),
        ({"fps": 0}, "fps must be a finite number > 0"),
        ({"fps": "30"}, "fps must be a number"),
        ({"names": "jawOpen"}, "names must be a list of strings"),
        ({"weights": {"a": 1}}, "times and weights must be lists"),
        ({"weights": [[0.1, 0.2], [0.3]]}, "bad field"),
        ({"times": [], "weights": []}, "expected times|no frames"),
    ],
)
def test_bad_json_take_fields(tmp_path: Path, change: dict, match: str) -> None:
    times, weights, _ = _random_take(T=10)
    p = write_weights(tmp_path / "w.json", times, weights[:, :2], names=["jawOpen", "eyeBlinkLeft"])
    d = json.loads(p.read_text())
    d.update(change)
    text = json.dumps(d)
    if change.get("extra") == "DEEP":
        text = text.replace('"DEEP"', "[" * 100_000 + "]" * 100_000)
    p.write_text(text.replace("NaN", "NaN"))
    with pytest.raises(WeightsFileError, match=match) as e:
        read_weights(p)
    assert str(p) in str(e.value)


def test_json_take_with_nan_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "w.json"
    p.write_text('{"names": ["jawOpen"], "times": [0, 0.1], "weights": [[0.1], [NaN]], "fps": 10}')
    with pytest.raises(WeightsFileError, match="w.json: frame 1 has a NaN or inf"):
        read_weights(p)
