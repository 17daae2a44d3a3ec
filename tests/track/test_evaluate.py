"""evaluate() on a tiny hand-made result: known errors in, the same figures out."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests._faces import make_face_rig, small_intrinsics
from torchface.io.livelink import write_livelink_csv
from torchface.io.table import write_weights_table
from torchface.models.names import ARKIT52, mapping_for
from torchface.sensors.tum import write_tum_trajectory
from torchface.synth.sequence import SynthConfig, synthesize
from track.evaluate import evaluate, evaluate_many, write_truth_result


def _write(d: Path, rig, times: np.ndarray, w: np.ndarray, poses: np.ndarray, gt: bool) -> None:
    d.mkdir()
    arkit = mapping_for(rig.names).rig_to_arkit(torch.from_numpy(w)).numpy()
    write_tum_trajectory(d / ("groundtruth.txt" if gt else "poses.txt"), times, poses)
    write_livelink_csv(d / ("weights_gt.csv" if gt else "weights.csv"), times, arkit, names=ARKIT52, fps=30.0)
    write_weights_table(d / ("weights_gt_rig.csv" if gt else "weights_rig.csv"), times, w, rig.names)


def test_evaluate_reports_known_errors(tmp_path: Path) -> None:
    rig = make_face_rig().to(torch.float64)
    T = 12
    times = np.arange(T) / 30.0
    w_gt = np.clip(0.5 + 0.4 * np.sin(np.arange(T) / 3.0), 0, 1)[:, None].repeat(rig.num_shapes, 1)
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, 2, 3] = 0.75
    _write(tmp_path / "truth", rig, times, w_gt, P, gt=True)
    P_est = P.copy()
    P_est[:, 0, 3] += 0.002  # 2 mm off in x
    _write(tmp_path / "est", rig, times, w_gt, P_est, gt=False)
    ev = evaluate(tmp_path / "est", tmp_path / "truth", rig)
    assert ev["tracked"] == T and ev["lost"] == 0
    assert ev["translation_mm"]["median"] == pytest.approx(2.0, abs=1e-6)
    assert ev["rotation_deg"]["median"] == pytest.approx(0.0, abs=1e-4)
    assert ev["vertex_mm"]["median"] == pytest.approx(0.0, abs=1e-6)
    assert ev["surface_mm"]["median"] == pytest.approx(2.0, abs=1e-6)  # the camera sees the pose's
    assert ev["arkit_mae"] == pytest.approx(0.0, abs=1e-6)
    j = ev["jitter_mm_per_frame2"]
    assert j["tracked"] == pytest.approx(j["truth"])
    # the same weights plus an offset: a vertex error, a correlation of 1 where the truth moves
    _write(tmp_path / "est3", rig, times, np.clip(w_gt + 0.05, 0, 1), P, gt=False)
    ev = evaluate(tmp_path / "est3", tmp_path / "truth", rig)
    assert ev["vertex_mm"]["mean"] > 0
    moving = [v for v in ev["correlation"].values() if v is not None]
    assert moving and min(moving) > 0.99


def test_the_camera_frame_surface_error_is_each_side_posed_by_its_own_pose(tmp_path: Path) -> None:
    rig = make_face_rig().to(torch.float64)
    T = 6
    times = np.arange(T) / 30.0
    rng = np.random.default_rng(0)
    w_gt = rng.uniform(0, 1, (T, rig.num_shapes))
    w_est = np.clip(w_gt + rng.normal(0, 0.1, w_gt.shape), 0, 1)
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, 2, 3] = 0.75
    P_est = P.copy()
    for i in range(T):  # a turn about y growing with the frame, and a shift
        a = np.radians(0.5 * i)
        P_est[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        P_est[i, :3, 3] += [0.001 * i, -0.0005, 0.0]
    _write(tmp_path / "truth", rig, times, w_gt, P, gt=True)
    # the result lost frame 2: no pose there, and no weights either
    keep = np.arange(T) != 2
    _write(tmp_path / "est", rig, times[keep], w_est[keep], P_est[keep], gt=False)
    ev = evaluate(tmp_path / "est", tmp_path / "truth", rig)
    face = rig.regions.get("face", torch.ones(rig.num_vertices, dtype=torch.bool)).numpy()
    dists = []  # a naive loop: frame by frame, vertex by vertex
    for i in np.flatnonzero(keep):
        ve = rig.evaluate(torch.from_numpy(w_est[i])).numpy()[face]
        vg = rig.evaluate(torch.from_numpy(w_gt[i])).numpy()[face]
        for a, b in zip(ve, vg):
            ca = P_est[i, :3, :3] @ a + P_est[i, :3, 3]
            cb = P[i, :3, :3] @ b + P[i, :3, 3]
            dists.append(np.linalg.norm(ca - cb) * 1e3)
    # the files' decimals apart
    assert ev["surface_mm"]["mean"] == pytest.approx(np.mean(dists), rel=1e-6)
    assert ev["surface_mm"]["median"] == pytest.approx(np.median(dists), rel=1e-6)


def test_evaluate_many_pools_the_takes(tmp_path: Path) -> None:
    """Two takes: the pooled figures are those of the frames together, and a shape that does not
    move in one take still gets its correlation from the pooled series."""
    rig = make_face_rig().to(torch.float64)
    T = 10
    times = np.arange(T) / 30.0
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, 2, 3] = 0.75
    still = np.full((T, rig.num_shapes), 0.3)
    moving = np.clip(0.5 + 0.4 * np.sin(np.arange(T) / 2.0), 0, 1)[:, None].repeat(rig.num_shapes, 1)
    P_off = P.copy()
    P_off[:, 0, 3] += 0.004
    _write(tmp_path / "gt1", rig, times, still, P, gt=True)
    _write(tmp_path / "est1", rig, times, still + 0.02, P, gt=False)  # still: no correlation alone
    _write(tmp_path / "gt2", rig, times, moving, P, gt=True)
    _write(tmp_path / "est2", rig, times, moving, P_off, gt=False)
    alone = evaluate(tmp_path / "est1", tmp_path / "gt1", rig)
    assert all(v is None for v in alone["correlation"].values())
    ev = evaluate_many([(tmp_path / "est1", tmp_path / "gt1"), (tmp_path / "est2", tmp_path / "gt2")], rig)
    assert ev["takes"] == 2 and ev["frames"] == 2 * T and ev["tracked"] == 2 * T
    # translation errors: T frames of 0 mm and T of 4 mm
    assert ev["translation_mm"]["mean"] == pytest.approx(2.0, abs=1e-6)
    a1, a2 = alone["arkit_mae"], evaluate(tmp_path / "est2", tmp_path / "gt2", rig)["arkit_mae"]
    assert ev["arkit_mae"] == pytest.approx((a1 + a2) / 2)
    pooled = [v for v in ev["correlation"].values() if v is not None]
    assert pooled and min(pooled) > 0.9
    with pytest.raises(ValueError, match="no takes"):
        evaluate_many([], rig)


def test_the_truth_as_a_result_evaluates_to_no_error(tmp_path: Path) -> None:
    """``write_truth_result`` of a synthetic take: a result folder the evaluation (and QA) read
    like a tracker's, with zero error, and the frames named lost reported lost."""
    rig = make_face_rig()
    synthesize(rig, tmp_path / "take", SynthConfig(frames=6, intrinsics=small_intrinsics(), seed=1))
    out = write_truth_result(tmp_path / "take", tmp_path / "truth", lost={2})
    ev = evaluate(out, tmp_path / "take", rig)
    assert ev["frames"] == 6 and ev["tracked"] == 5 and ev["lost"] == 1
    assert ev["vertex_mm"]["median"] == pytest.approx(0.0, abs=1e-3)
    assert ev["rotation_deg"]["median"] == pytest.approx(0.0, abs=1e-3)
    assert ev["translation_mm"]["median"] == pytest.approx(0.0, abs=1e-3)
    assert ev["arkit_mae"] == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError, match=r"frames \[9\] are not in"):
        write_truth_result(tmp_path / "take", tmp_path / "other", lost={9})


# ------------------------------------------------------------------------------- the command
@pytest.fixture(scope="module")
def tracked_take(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A synthetic take of the test face, the tracker's result of it (the rig named in its
    diagnostics.json), and the truth written as a result with one frame lost."""
    from torchface.models.rig import save_rig
    from torchface.tracking.config import load_config
    from track.batch import BatchConfig
    from track.batch import run as track

    root = tmp_path_factory.mktemp("evaluate")
    rig = make_face_rig()
    rig_path = save_rig(rig, root / "face.npz")
    synthesize(rig, root / "take", SynthConfig(frames=6, intrinsics=small_intrinsics(), seed=1))
    track(BatchConfig(source=str(root / "take"), rig=str(rig_path), out=root / "tracked",
                      track=load_config(None, ["expression.fit=false"])))  # fmt: skip
    truth = write_truth_result(root / "take", root / "truth", lost={2})
    names = {"take": root / "take", "tracked": root / "tracked", "truth": truth}
    return {"root": root, "rig": rig, "rig_path": rig_path, **names}


def test_the_command_prints_the_figures_of_evaluate(
    tracked_take: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    """JSON: exactly ``evaluate``'s figures; the table: the same numbers, one row each; the rig
    comes from the result's diagnostics.json when not given."""
    import json

    from track.cli import main

    t = tracked_take
    assert main(["evaluate", "--result", str(t["tracked"]), "--truth", str(t["take"]), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    ref = evaluate(t["tracked"], t["take"], t["rig"])
    assert printed["frames"] == ref["frames"] == 6 and printed["tracked"] == ref["tracked"]
    for key in ("rotation_deg", "translation_mm", "vertex_mm"):
        assert printed[key] == pytest.approx(ref[key], nan_ok=True)
    assert printed["arkit_mae"] == pytest.approx(ref["arkit_mae"])
    assert main(["evaluate", "--result", str(t["truth"]), "--truth", str(t["take"]),
                 "--rig", str(t["rig_path"])]) == 0  # fmt: skip
    table = capsys.readouterr().out
    rows = {line.split("  ")[0]: line for line in table.splitlines()}
    assert "tracked 5, lost 1" in rows["takes / frames"]
    assert "median   0.000" in rows["translation"] and "ARKit MAE" in rows
    assert rows["corr jawOpen"].split()[-1] in ("-", "1.000")


def test_the_command_refuses_what_it_cannot_evaluate(
    tracked_take: dict, capsys: pytest.CaptureFixture[str]
) -> None:
    from dataclasses import replace

    from torchface.models.rig import save_rig
    from track.cli import main

    t = tracked_take
    # the truth written as a result names no rig: --rig is needed
    assert main(["evaluate", "--result", str(t["truth"]), "--truth", str(t["take"])]) == 2
    assert "pass the tracked rig with --rig" in capsys.readouterr().err
    other = save_rig(replace(t["rig"], neutral=t["rig"].neutral * 1.1), t["root"] / "other.npz")
    assert (
        main(["evaluate", "--result", str(t["tracked"]), "--truth", str(t["take"]), "--rig", str(other)]) == 2
    )
    assert "was tracked with" in capsys.readouterr().err
    assert main(["evaluate", "--result", str(t["tracked"]), "--truth", str(t["root"])]) == 2
    assert "groundtruth.txt: missing" in capsys.readouterr().err
    assert main(["evaluate", "--result", str(t["tracked"]), "--truth", str(t["take"]), "--truth", "x"]) == 2
    assert "one truth per result" in capsys.readouterr().err
