"""Corpus loading: resampling, name mapping with an explicit missing policy, windows, split by take."""

from __future__ import annotations

import numpy as np
import pytest

from tests._shared import shared_data
from torchface.io.livelink import write_livelink_csv, write_weights
from torchface.models.names import ARKIT52
from train.corpus import (
    CorpusError,
    load_corpus,
    load_take,
    resample,
    side_columns,
    split_by_take,
    window_stack,
    with_sides_apart,
)


def smooth_take(T: int, fps: float, seed: int, m: int = len(ARKIT52)) -> np.ndarray:
    """(T, m) smooth weights in [0, 1]: a few slow sinusoids mixed through a random matrix."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / fps
    latent = np.sin(2 * np.pi * t * rng.uniform(0.2, 1.5, 4) + rng.uniform(0, 6, 4))  # (T, 4)
    return 1 / (1 + np.exp(-(latent @ rng.normal(0, 1.5, (4, m)) - 1.5)))


def test_window_stack_is_oldest_first_within_the_take() -> None:
    frames = np.arange(10.0).reshape(5, 2)
    w = window_stack(frames, 2)
    assert w.shape == (3, 6)
    np.testing.assert_array_equal(w[0], [0, 1, 2, 3, 4, 5])  # frames 0, 1, 2; current (2) last
    np.testing.assert_array_equal(w[-1], frames[2:].reshape(-1))
    assert window_stack(frames[:2], 2).shape == (0, 6)


@pytest.mark.parametrize("src_fps", [30.0, 60.0])
def test_csv_take_resampled_to_30_hz(tmp_path, src_fps) -> None:
    w = smooth_take(int(4 * src_fps), src_fps, seed=1)
    path = write_livelink_csv(tmp_path / "a.csv", None, w, ARKIT52, fps=src_fps)
    take = load_take(path, fps=30.0)
    assert take.source_fps == src_fps and take.fps == 30.0
    assert abs(take.frames - 120) <= 1 and len(take.segments) == 1
    # resampled values are the source at the grid times (the source is smooth)
    step = int(src_fps / 30)
    np.testing.assert_allclose(take.segments[0][:100], w[::step][:100], atol=2e-3)


def test_skipped_rows_are_counted_with_file_and_line(tmp_path) -> None:
    path = write_livelink_csv(tmp_path / "a.csv", None, smooth_take(60, 30, seed=2), ARKIT52, fps=30)
    lines = path.read_text().splitlines()
    lines[5] = lines[5][:40]  # truncated row, file line 6
    path.write_text("\n".join(lines) + "\n")
    corpus = load_corpus([path])
    assert len(corpus.skipped) == 1 and corpus.skipped[0].line == 6 and str(path) in str(corpus.skipped[0])
    assert corpus.takes[0].frames == 60  # the gap of one row is bridged by interpolation


def test_long_gap_splits_the_take_so_windows_never_cross_it() -> None:
    times = np.concatenate([np.arange(30) / 30, 5 + np.arange(30) / 30])
    segs = resample(times, np.ones((60, 2)), 30.0, max_gap_s=0.5)
    assert [len(s) for s in segs] == [30, 30]


RIG_NAMES = ("jawOpen", "eyeBlink_L", "eyeBlink_R", "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L")


def test_mapping_onto_rig_names_with_zero_fill(tmp_path) -> None:
    w = smooth_take(40, 30, seed=3)
    path = write_livelink_csv(tmp_path / "a.csv", None, w, ARKIT52, fps=30)
    take = load_take(path, names=RIG_NAMES, missing="zero")
    assert take.missing == ("cheekRaiser_L",)  # reported, not silent
    seg = take.segments[0]
    j = {n: i for i, n in enumerate(ARKIT52)}
    np.testing.assert_allclose(seg[:, 0], w[:, j["jawOpen"]], atol=1e-9)
    np.testing.assert_allclose(seg[:, 1], w[:, j["eyeBlinkLeft"]], atol=1e-9)
    np.testing.assert_allclose(seg[:, 3], seg[:, 4])  # split halves both get browInnerUp
    assert np.all(seg[:, 5] == 0)


def test_missing_shape_is_an_error_by_default(tmp_path) -> None:
    # an NPZ take with only two shapes: the rig's others have no data
    path = write_weights(
        tmp_path / "b.npz", None, smooth_take(40, 30, seed=4, m=2), ["jawOpen", "EyeBlinkLeft"], 30.0
    )
    with pytest.raises(CorpusError, match=r"b\.npz: no data for the target shape\(s\) \['eyeBlink_R'"):
        load_take(path, names=RIG_NAMES[:3])
    with pytest.raises(CorpusError, match="missing: expected one of"):
        load_take(path, names=RIG_NAMES[:3], missing="ignore")  # type: ignore[arg-type]


def test_json_takes_load(tmp_path) -> None:
    path = write_weights(tmp_path / "c.json", None, smooth_take(40, 25, seed=5), ARKIT52, 25.0)
    take = load_take(path, fps=30.0)
    assert take.source_fps == 25.0 and take.frames == 47


def test_split_by_take_not_by_frame(tmp_path) -> None:
    paths = [
        write_weights(tmp_path / f"t{i}.npz", None, smooth_take(50, 30, seed=i), ARKIT52, 30.0)
        for i in range(3)
    ]
    corpus = load_corpus(paths)
    train, held = split_by_take(corpus)
    assert [t.name for t in train.takes] == ["t0", "t1"] and [t.name for t in held.takes] == ["t2"]
    train, held = split_by_take(corpus, ["t0"])
    assert [t.name for t in held.takes] == ["t0"]
    with pytest.raises(CorpusError, match="unknown take"):
        split_by_take(corpus, ["nope"])
    with pytest.raises(CorpusError, match="every take is held out"):
        split_by_take(corpus, ["t0", "t1", "t2"])
    # windows of the corpus never straddle two takes
    assert corpus.windows(2).shape[0] == 3 * (50 - 2)


def test_real_takes_load() -> None:
    folder = shared_data("arkit-takes")
    corpus = load_corpus(sorted(folder.glob("*.csv")))
    assert len(corpus.takes) == 3 and corpus.frames > 7000
    rates = {t.name: t.source_fps for t in corpus.takes}
    assert rates["jmtechart_myslate_3"] == 60.0 and rates["alex_rom_3"] == 30.0
    Y = corpus.windows(2)
    assert Y.shape[1] == 3 * 52 and float(Y.min()) >= 0 and float(Y.max()) <= 1


@pytest.mark.parametrize("suffix", [".npz", ".json", ".csv"])
def test_damaged_takes_are_errors_naming_the_file(tmp_path, suffix) -> None:
    from torchface.errors import TorchfaceError

    p = write_weights(tmp_path / f"t{suffix}", None, smooth_take(40, 30.0, seed=2), ARKIT52, fps=30.0)
    data = p.read_bytes()
    for cut in (0, 7, len(data) // 3):
        p.write_bytes(data[:cut])
        if suffix == ".csv" and cut > 7:  # a cut CSV keeps its whole rows; the cut one is reported
            take = load_take(p)
            assert take.skipped and "truncated row" in take.skipped[-1].reason
            continue
        with pytest.raises(TorchfaceError, match=f"t{suffix}: ") as e:
            load_take(p)
        assert str(p) in str(e.value)


@pytest.mark.parametrize("where", [0, 5, 9])
def test_one_wild_timestamp_costs_rows_not_the_take(where) -> None:
    times = np.arange(10) / 30.0
    times[where] = 1e300
    segs = resample(times, np.ones((10, 2)), 30.0)
    assert sum(len(s) for s in segs) == where + 1  # the rows it overtakes are dropped
    assert all(np.all(np.isfinite(s)) for s in segs)


def test_damaged_time_axis_is_an_error_not_a_huge_grid() -> None:
    with pytest.raises(CorpusError, match="x.npz: a segment spans .* the times are damaged"):
        resample(np.arange(10) * 1e9, np.ones((10, 2)), 30.0, max_gap_s=1e12, what="x.npz")


# ------------------------------------------------------------------------------ sides apart
def test_side_columns_are_right_sides_in_any_spelling() -> None:
    names = ("eyeBlinkLeft", "eyeBlinkRight", "EyeSquint_L", "EyeSquint_R", "eyeWideRight", "jawOpen")
    # eyeWideRight has no left partner: nothing to move it against
    assert side_columns(names, ["eyeblink", "EyeSquint", "eyeWide"]) == [1, 3]
    assert side_columns(ARKIT52, ["jawOpen"]) == []


def blink_take(T: int, seed: int) -> np.ndarray:
    """(T, 52) a take whose lids blink together (left = right), every other shape smooth."""
    w = smooth_take(T, 30.0, seed)
    t = np.arange(T)
    blink = np.zeros(T)
    for t0 in np.random.default_rng(seed).choice(T - 10, size=T // 60, replace=False):
        blink = np.maximum(blink, np.exp(-0.5 * ((t - t0 - 4) / 1.5) ** 2))
    for name in ("eyeBlinkLeft", "eyeBlinkRight"):
        w[:, ARKIT52.index(name)] = blink
    return w


def test_sides_apart_copies_move_one_side_in_turn_and_keep_each_lids_own_motion(tmp_path) -> None:
    path = write_livelink_csv(tmp_path / "a.csv", None, blink_take(600, seed=4), ARKIT52, fps=30)
    corpus = load_corpus([path])
    seg = corpus.takes[0].segments[0]
    out = with_sides_apart(corpus, ["eyeBlink"], copies=3)
    assert [t.name for t in out.takes] == ["a", "a~sides1", "a~sides2", "a~sides3"]
    assert out.takes[0] is corpus.takes[0]
    L, R = ARKIT52.index("eyeBlinkLeft"), ARKIT52.index("eyeBlinkRight")
    for c, take in enumerate(out.takes[1:], start=1):
        side = R if c % 2 else L  # the right side in odd copies, the left in even ones
        others = [i for i in range(len(ARKIT52)) if i != side]
        moved = np.concatenate(take.segments)
        assert moved.shape == seg.shape and len(take.segments) == 2  # split where the wrap falls
        np.testing.assert_array_equal(moved[:, others], seg[:, others])
        s = round(c * len(seg) / 4)
        np.testing.assert_array_equal(moved[:, side], np.roll(seg[:, side], -s))
        for part in take.segments:  # no window of a copy jumps: each part is a stretch of the take
            starts = range(len(seg) - len(part) + 1)
            assert any(np.array_equal(seg[j : j + len(part), side], part[:, side]) for j in starts)
    frames = np.concatenate([s for t in out.takes for s in t.segments])
    assert np.corrcoef(seg[:, L], seg[:, R])[0, 1] > 0.99
    assert abs(np.corrcoef(frames[:, L], frames[:, R])[0, 1]) < 0.4  # a quarter coupled


def test_sides_apart_with_nothing_to_move_is_the_corpus(tmp_path) -> None:
    path = write_livelink_csv(tmp_path / "a.csv", None, blink_take(120, seed=5), ARKIT52, fps=30)
    corpus = load_corpus([path])
    assert with_sides_apart(corpus, ["eyeBlink"], copies=0) is corpus
    assert with_sides_apart(corpus, ["cheekRaiser"], copies=2) is corpus
    with pytest.raises(CorpusError, match="copies"):
        with_sides_apart(corpus, ["eyeBlink"], copies=-1)
