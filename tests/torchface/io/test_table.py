"""Weights tables in a rig's own names: round trip, and every damaged table named by file and line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from torchface.io.table import WeightsTableError, read_weights_table, write_weights_table


def test_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    times, w = np.arange(5) / 30.0, rng.uniform(0, 1, (5, 3))
    path = write_weights_table(tmp_path / "w.csv", times, w, ["jawOpen", "browInnerUp_L", "a,b"])
    t2, w2, names = read_weights_table(path)
    assert names == ("jawOpen", "browInnerUp_L", "a,b")
    np.testing.assert_allclose(t2, times, atol=1e-6)
    np.testing.assert_allclose(w2, w, atol=1e-6)


GOOD = "time_s,a,b\n0.000000,0.1,0.2\n0.033333,0.3,0.4\n"


@pytest.mark.parametrize(
    ("data", "what"),
    [
        (GOOD.encode().replace(b"0.3", b"\xff.3"), "line 3: not UTF-8"),
        (GOOD.replace("0.3", "nan").encode(), "line 3: a time or weight is not finite"),
        (GOOD.replace("0.033333", "inf").encode(), "line 3: a time or weight is not finite"),
        (GOOD.replace("0.4", "1.5").encode(), "line 3: a weight outside [0, 1]"),
        (GOOD.replace("0.2", "-0.01").encode(), "line 2: a weight outside [0, 1]"),
        (GOOD.replace("0.4", "x").encode(), "line 3: a value is not a number"),
        (GOOD.replace(",0.4", "").encode(), "line 3: expected 3 fields"),
        (GOOD.replace("time_s", "t").encode(), "line 1: expected a header"),
        (GOOD.encode() + b"0.1," + b"1" * 200_000 + b",0.1\n", "not a CSV table"),
    ],
    ids=[
        "not-utf8",
        "nan",
        "inf-time",
        "above-one",
        "below-zero",
        "not-a-number",
        "short-row",
        "header",
        "huge-field",
    ],  # fmt: skip
)
def test_damaged_tables_name_file_and_line(tmp_path: Path, data: bytes, what: str) -> None:
    path = tmp_path / "w.csv"
    path.write_bytes(data)
    with pytest.raises(WeightsTableError) as e:
        read_weights_table(path)
    assert str(path) in str(e.value) and what in str(e.value)
