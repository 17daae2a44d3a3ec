"""The wink take: independent left and right lids, every other shape of the source kept."""

from __future__ import annotations

import numpy as np
import pytest

from torchface.io.livelink import read_weights, write_livelink_csv
from torchface.models.names import ARKIT52
from torchface.synth.animation import generate_take
from torchface.synth.winks import WinkError, wink_curves, with_winks, write_wink_take

L, R = ARKIT52.index("eyeBlinkLeft"), ARKIT52.index("eyeBlinkRight")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_left_and_right_lids_move_on_their_own(seed: int) -> None:
    t = np.arange(3600) / 30.0  # two minutes
    s = wink_curves(t, seed)
    left, right = s.curves[:, 0], s.curves[:, 1]
    assert s.curves.min() >= 0.0 and s.curves.max() <= 1.0
    assert left.max() > 0.8 and right.max() > 0.8
    assert abs(np.corrcoef(left, right)[0, 1]) < 0.6
    # winks both ways: one lid closed while the other is open
    assert ((left > 0.75) & (right < 0.2)).sum() >= 30
    assert ((right > 0.75) & (left < 0.2)).sum() >= 30
    assert ((left > 0.75) & (right > 0.75)).sum() >= 5  # and ordinary blinks
    kinds = {k.split("-")[0] for k, _, _ in s.events}
    assert kinds == {"left", "right", "both", "half"}
    # the lids move in every 5 s window (a benchmark segment's length)
    for start in range(0, 3600 - 150, 150):
        assert left[start : start + 150].std() + right[start : start + 150].std() >= 0.1


def test_other_shapes_are_kept(tmp_path) -> None:
    times, w = generate_take(20.0, fps=30.0, seed=4)
    src = write_livelink_csv(tmp_path / "src.csv", times, w, names=ARKIT52, fps=30.0)
    sched = write_wink_take(src, tmp_path / "winks.csv", seed=3)
    before, after = read_weights(src), read_weights(tmp_path / "winks.csv")
    np.testing.assert_allclose(after.times, before.times, atol=1e-6)
    keep = [j for j in range(len(ARKIT52)) if j not in (L, R)]
    np.testing.assert_allclose(after.weights[:, keep], before.weights[:, keep], atol=1e-6)
    np.testing.assert_allclose(after.weights[:, [L, R]], sched.curves, atol=1e-6)
    assert after.weights[:, L].std() >= 0.05 and after.weights[:, R].std() >= 0.05


def test_bad_input_is_refused() -> None:
    with pytest.raises(WinkError, match="times"):
        wink_curves(np.array([0.0, 0.0, 1.0]))
    with pytest.raises(WinkError, match="52"):
        with_winks(np.arange(5.0), np.zeros((5, 10)))
