"""bench/settings.py's pieces: a row on tiny synthetic sequences, and the criterion's verdict."""

from __future__ import annotations

import json
import math

import pytest

from bench.settings import judge, setting_row
from tests._faces import make_face_rig, small_intrinsics
from torchface.synth.sequence import SynthConfig, synthesize


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    rig = make_face_rig(4)
    root = tmp_path_factory.mktemp("settings")
    seqs = []
    for k in range(2):
        out = root / f"seq{k}"
        synthesize(rig, out, SynthConfig(frames=4, seed=k, intrinsics=small_intrinsics(), overwrite=True))
        seqs.append(out)
    return rig, seqs, root


def test_row_runs_the_setting_on_every_sequence(tiny) -> None:
    rig, seqs, root = tiny
    setting = {"mv": 300, "outer": 1, "inner": 2, "rp": 400, "null": ["expression.solver.sigma_geo_m=0.002"]}
    row = setting_row("tiny", rig, seqs, None, setting, root)
    assert 150 < row["fit_verts"] <= 300  # every k-th vertex: at most max_vertices
    assert len(row["seq_vert_med"]) == len(row["seq_mae"]) == 2
    assert row["tracked"] > 0 and row["cpu_med"] > 0 and row["cpu_p95"] >= row["cpu_med"]
    assert all(math.isfinite(v) for v in (row["vert_med"], row["vert_p95"], row["mae"]))
    # the tracker really ran with the setting (the config each output records)
    out = root / "out" / "tiny_mv300_outer1_inner2_rp400_null_expression.solver.sigma_geo_m-0.002_1"
    cfg = json.loads((out / "diagnostics.json").read_text())["config"]
    assert cfg["expression"]["solver"]["max_vertices"] == 300
    assert cfg["expression"]["solver"]["outer_iterations"] == 1
    assert cfg["rigid"]["max_points"] == 400
    assert cfg["expression"]["solver"]["sigma_geo_m"] == 0.002


def _row(vert: list[float], mae: list[float], p95: float) -> dict:
    return {"rig": "r", "seq_vert_med": vert, "seq_mae": mae, "vert_p95": p95}


def test_criterion_holds_on_every_sequence() -> None:
    base = _row([1.0, 2.0], [0.030, 0.040], 1.0)
    fine = _row([1.02, 1.9], [0.031, 0.041], 1.04)  # within on both sequences
    one_bad = _row([0.9, 2.1], [0.020, 0.030], 1.0)  # better pooled, but +5 % on the second
    mae_bad = _row([1.0, 2.0], [0.030, 0.0425], 1.0)
    p95_bad = _row([1.0, 2.0], [0.030, 0.040], 1.06)
    rows = [base, fine, one_bad, mae_bad, p95_bad]
    judge(rows)
    assert [r["ok"] for r in rows] == ["yes", "yes", "no", "no", "no"]
    assert one_bad["worst_dvert_%"] == pytest.approx(5.0)
    assert mae_bad["worst_dmae"] == pytest.approx(0.0025)
