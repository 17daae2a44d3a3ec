"""Reading a tracking result back: frames aligned by timestamp, lost frames kept as NaN."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from tests._faces import head_pose, make_face_rig, render_frames
from torchface.models.rig import save_rig
from torchface.render.offscreen import import_pyrender
from torchface.sensors.tum import TumWriter, read_tum_trajectory
from track.result import ResultError, load_result

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)


@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from torchface.tracking.config import load_config
    from track.batch import BatchConfig, run

    root = tmp_path_factory.mktemp("result")
    rig = make_face_rig()
    rig_path = save_rig(rig, root / "face.npz")
    poses = [head_pose(10 * math.sin(i / 4), 0.0, 0.0) for i in range(8)]
    frames = render_frames(rig, poses, wall_m=None)
    with TumWriter(root / "rec", frames[0].intrinsics) as w:
        for i, f in enumerate(frames):
            if i in (3, 4):  # the face leaves: no depth, these frames are lost
                f = replace(f, depth=np.zeros_like(f.depth))
            w.write(f, timestamp=50.0 + f.timestamp)
    cfg = BatchConfig(source=f"tum:{root / 'rec'}", rig=str(rig_path), out=root / "out",
                      track=load_config(None, ["expression.fit=false"]))  # fmt: skip
    run(cfg)
    return root / "out"


def test_frames_align_with_the_files(tracked: Path) -> None:
    r = load_result(tracked)
    assert r.frames == 8
    assert r.status[3] == "lost" and r.status[4] == "lost"
    assert list(r.has_pose) == [s != "lost" for s in r.status]
    assert np.isnan(r.cam_from_head[3]).all() and np.isnan(r.weights[4]).all()
    t, P = read_tum_trajectory(tracked / "poses.txt")
    np.testing.assert_allclose(r.times[r.posed()], t, atol=1e-6)
    np.testing.assert_allclose(r.cam_from_head[r.posed()], P, atol=1e-9)
    assert r.weights.shape == (8, len(r.names)) and np.isfinite(r.weights[r.posed()]).all()
    assert r.fps == pytest.approx(30.0, rel=0.01)
    assert r.meta["frames"] == 8 and len(r.per_frame) == 8


def test_broken_results_name_the_file(tracked: Path, tmp_path: Path) -> None:
    with pytest.raises(ResultError, match="no such tracking result folder"):
        load_result(tmp_path / "nothing")
    bad = tmp_path / "bad"
    bad.mkdir()
    for name in ("poses.txt", "weights_rig.csv", "diagnostics.json"):
        (bad / name).write_bytes((tracked / name).read_bytes())
    (bad / "weights_rig.csv").unlink()
    with pytest.raises(ResultError, match="weights_rig.csv: missing"):
        load_result(bad)
    (bad / "weights_rig.csv").write_bytes((tracked / "weights_rig.csv").read_bytes())
    diag = json.loads((bad / "diagnostics.json").read_text())
    diag["per_frame"] = diag["per_frame"][:5]  # poses of frames 5-7 now match no frame
    (bad / "diagnostics.json").write_text(json.dumps(diag))
    with pytest.raises(ResultError, match="poses match no frame"):
        load_result(bad)
    (bad / "diagnostics.json").write_text("{")
    with pytest.raises(ResultError, match="diagnostics.json: not readable JSON"):
        load_result(bad)


def test_a_run_killed_before_its_first_frame_is_an_empty_incomplete_result(tmp_path: Path) -> None:
    from torchface.tracking.config import TrackConfig
    from track.outputs import PARTIAL_DIAGNOSTICS, ResultWriter

    ResultWriter(tmp_path, ["jawOpen"], "s", "r", None, TrackConfig()).close()
    (tmp_path / PARTIAL_DIAGNOSTICS).unlink()  # killed before it opened its last stream
    (tmp_path / "weights_rig.csv.partial").unlink()
    r = load_result(tmp_path)
    assert not r.complete and r.frames == 0 and "0 frame(s) written" in r.incomplete_reason()
    (tmp_path / "incomplete.json").write_text("{")
    with pytest.raises(ResultError, match="incomplete.json: not readable JSON"):
        load_result(tmp_path)
