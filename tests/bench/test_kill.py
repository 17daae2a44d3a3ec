"""A few seeded ``kill -9`` of the result writer and of an atomic prior write (bench/kill.py's
forked rows): every frame reported written reads back with its pose and weights, nothing partial
sits at a final path, and writing again gives the whole result with no leftovers."""

from __future__ import annotations

import json
import random
from pathlib import Path

import numpy as np

from bench.kill import forked_kill, forked_rounds, synthetic_frame
from track.result import load_result


def test_killed_result_writers_leave_every_written_frame(tmp_path: Path) -> None:
    row = forked_rounds(tmp_path, "writer", kills=5, rng=random.Random(7), frames=30)
    assert row["kills"] == 5 and row["frames_written"] > 0
    assert row["frames_readable"] == row["frames_written"]
    assert row["partial_outputs"] == 0 and row["rerun_ok"] == 5


def test_killed_prior_writes_leave_a_whole_file_or_none(tmp_path: Path) -> None:
    row = forked_rounds(tmp_path, "atomic", kills=4, rng=random.Random(3), frames=30)
    assert row["partial_outputs"] == 0 and row["rerun_ok"] == 4
    assert row["frames_readable"] == row["frames_written"]  # a prior there always loads


def test_a_kill_mid_take_reads_as_an_incomplete_result(tmp_path: Path) -> None:
    # a kill known to fall after frame 12 of 30: the reader gives at least those, flagged
    after = random.Random(0).randint(0, 30)  # the frame forked_kill kills after, with this seed
    assert after >= 12
    got = forked_kill("writer", tmp_path, 30, random.Random(0))
    assert got["written"] >= after >= 12 and not got["exited"]
    res = load_result(tmp_path)
    assert not res.complete and res.frames >= got["written"]
    assert json.loads((tmp_path / "incomplete.json").read_text())["source"] == "synthetic"
    for k in range(got["written"]):
        r = synthetic_frame(k)
        assert res.status[k] == r.status
        if r.cam_from_head is not None and r.weights is not None:
            np.testing.assert_allclose(res.weights[k], r.weights.numpy(), atol=1e-6)
            np.testing.assert_allclose(
                res.cam_from_head[k, :3, 3], r.cam_from_head.translation.numpy(), atol=1e-9
            )
    assert not (tmp_path / "poses.txt").exists()  # nothing at a final path before the end
