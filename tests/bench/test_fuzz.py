"""The fuzz harness (bench/fuzz.py) and the OBJ reader's fuzz target (bench/fuzz_targets/meshes.py)."""

from __future__ import annotations

from bench.fuzz import run_target, targets
from bench.fuzz_targets.meshes import fuzz_obj


def test_harness_counts_hangs_crashes_and_failures_and_goes_on() -> None:
    out = run_target("tests.bench._fuzz_misbehaving:fuzz_misbehaving", [0, 1, 2, 3, 4, 5], hang_s=1.0,
                     memory_mb=2048.0)  # fmt: skip
    row = out["row"]
    assert row["inputs"] == 6
    assert row["hang"] == 1  # seed 1, killed; a fresh worker took seed 2
    assert row["failure"] == 3  # the dead worker, the raising target, the silent wrong result
    assert row["clean_error"] == 2  # seeds 0 and 5: the inputs after a kill still ran
    assert any("seed 1: hang" in p for p in out["problems"])
    assert any("seed 4: silently wrong" in p for p in out["problems"])


def test_targets_are_found() -> None:
    assert "obj" in targets()


def test_obj_reader_fuzz_has_no_failures() -> None:
    counts = fuzz_obj(300, seed=11)
    assert counts["failure"] == 0, counts["failures"][:5]
    assert counts["clean_error"] > 0 and counts["handled"] > 0  # the mutations reach both outcomes


def test_result_reader_fuzz_has_no_failures() -> None:
    from bench.fuzz_targets.results import fuzz_results

    counts = fuzz_results(60, seed=5)
    assert counts["failure"] == 0, counts["failures"][:5]
    assert counts["clean_error"] > 0 and counts["handled"] > 0
