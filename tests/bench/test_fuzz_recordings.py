"""bench/fuzz_targets/recordings.py: 50 mutated recordings through the public reader, no failure;
and the harness itself catches a reader that reads outside its folder or accepts NaN intrinsics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bench.fuzz_targets import recordings as fz
from torchface.sensors.sources import open_source


@pytest.fixture(scope="module")
def seeds() -> dict[str, Path]:
    return fz.seed_recordings()


@pytest.fixture()
def work(tmp_path: Path, seeds: dict[str, Path]) -> tuple[dict[str, Path], dict[str, Path], Path]:
    return seeds, fz.outside_folders(seeds), tmp_path


@pytest.mark.parametrize("fmt", fz.FORMATS)
def test_seeds_read_cleanly(seeds: dict[str, Path], fmt: str) -> None:
    with open_source(seeds[fmt]) as src:
        frames = list(src)
    assert len(frames) == fz.SEED_FRAMES and src.skipped == []
    for f in frames:
        assert fz._frame_problem(f, -math.inf) is None
        assert np.isfinite(f.depth).all() and (f.depth > 0).any()


def test_fifty_mutated_recordings_without_a_failure(seeds: dict[str, Path]) -> None:
    counts = fz.fuzz_recordings(50, seed=0)
    assert counts["clean_error"] + counts["handled"] + counts["failure"] == 50
    assert counts["failure"] == 0, "\n".join(counts["failures"])
    assert counts["clean_error"] > 5 and counts["handled"] > 5, counts  # both paths exercised


def test_one_input_per_call_as_bench_fuzz_runs_it() -> None:
    counts = fz.fuzz_recordings(1, seed=12345)
    assert counts["clean_error"] + counts["handled"] == 1 and counts["failures"] == []


def test_cases_replay_alone(work) -> None:
    seeds, outside, tmp = work
    a = fz.run_case(seeds, outside, tmp, seed=3, i=7)
    b = fz.run_case(seeds, outside, tmp, seed=3, i=7)
    assert a.fmt == b.fmt and a.mutations == b.mutations and a.kind == b.kind


def test_the_harness_flags_a_reader_that_follows_links_out(work, monkeypatch) -> None:
    from torchface.sensors import recording

    seeds, outside, tmp = work
    monkeypatch.setattr(recording.Folder, "problem", lambda self, name: None)  # no confinement
    o = fz.run_case(seeds, outside, tmp, seed=0, i=0, fmt="rec", mutations=("symlink.dir",))
    assert o.kind == "failure" and "marker image planted outside" in o.detail, o


def test_the_harness_flags_accepted_nan_intrinsics(work, monkeypatch) -> None:
    from torchface.geometry.camera import Intrinsics
    from torchface.sensors import recording

    seeds, outside, tmp = work

    def fx_nan(ctx: fz.Ctx) -> str:
        p = ctx.root / "recording.json"
        doc = json.loads(p.read_text())
        doc["intrinsics"]["fx"] = math.nan
        fz._put(p, json.dumps(doc).encode())
        ctx.expect_error = True
        return "fx = NaN"

    monkeypatch.setitem(fz.MUTATIONS, "test.fx_nan", (("rec",), fx_nan))
    monkeypatch.setattr(recording, "intrinsics_from_json", lambda where, d: Intrinsics.from_dict(d))
    o = fz.run_case(seeds, outside, tmp, seed=0, i=0, fmt="rec", mutations=("test.fx_nan",))
    assert o.kind == "failure" and "not valid JSON" in o.detail, o
