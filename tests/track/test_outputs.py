"""``track.outputs.ResultWriter``: per-frame partial files, then the batch artifacts read back."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.io.livelink import LIVELINK_EXTRA, LIVELINK_HEADER, head_yaw_pitch_roll, read_livelink_csv
from torchface.io.table import read_weights_table
from torchface.models.names import mapping_for
from torchface.sensors.tum import read_tum_trajectory
from torchface.tracking.config import TrackConfig
from torchface.tracking.tracker import FrameResult
from track.outputs import INCOMPLETE, PARTIAL_DIAGNOSTICS, PARTIAL_POSES, PARTIAL_WEIGHTS, ResultWriter
from track.result import ResultError, load_result

NAMES = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight"]


def _result(i: int, lost: bool = False) -> FrameResult:
    rng = np.random.default_rng(i)
    R = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix()
    t = np.array([0.01 * i, -0.02, 0.7])
    pose = None if lost else Rigid(torch.from_numpy(R), torch.from_numpy(t))
    w = None if lost else torch.tensor(rng.uniform(0, 1, 3), dtype=torch.float32)
    status = "lost" if lost else ("init" if i == 0 else "tracking")
    return FrameResult(
        index=i, timestamp=100.0 + i / 30, status=status, cam_from_head=pose, cam_from_head_raw=pose,
        weights=w, rmse_m=math.nan if lost else 0.001 * (i + 1), inlier_ratio=0.0 if lost else 0.9,
        iterations=3, converged=not lost, reason="no face" if lost else "",
        timings_ms={"rigid": 1.0 + i, "total": 2.0 + i},
    )  # fmt: skip


def test_writer_round_trip(tmp_path: Path) -> None:
    results = [_result(i, lost=(i == 2)) for i in range(5)]
    w = ResultWriter(tmp_path, NAMES, "tum:x", "rigfile", None, TrackConfig())
    for r in results:
        w.write(r)
    # while running: the partial files hold every frame so far
    partial = (tmp_path / PARTIAL_POSES).read_text().splitlines()
    assert len([x for x in partial if not x.startswith("#")]) == 4
    assert len((tmp_path / PARTIAL_DIAGNOSTICS).read_text().splitlines()) == 5
    # weights stream like poses; the Live Link CSV has a row a frame, the lost one holding
    assert len(read_livelink_csv(tmp_path / PARTIAL_WEIGHTS)) == 5
    out = w.finish(fps=30.0, wall_s=1.5, skipped=["a: b"], extra={"live": {"dropped": 3}})
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "diagnostics.json", "poses.txt", "weights.csv", "weights_rig.csv"
    ]  # fmt: skip
    times, P = read_tum_trajectory(out.poses)
    kept = [r for r in results if r.has_pose]
    assert np.allclose(times, [r.timestamp for r in kept], atol=1e-6)
    for p, r in zip(P, kept):
        assert r.cam_from_head is not None
        assert np.allclose(p[:3, :3], r.cam_from_head.rotation.numpy(), atol=1e-7)
        assert np.allclose(p[:3, 3], r.cam_from_head.translation.numpy(), atol=1e-9)
    t2, W, names = read_weights_table(out.weights_rig)
    assert names == tuple(NAMES) and np.allclose(t2, times)
    assert np.allclose(W, np.stack([r.weights.numpy() for r in kept if r.weights is not None]), atol=1e-6)
    take = read_livelink_csv(out.weights)
    held = [0, 1, 1, 2, 3]  # frame 2 is lost: it holds frame 1's values
    expected = mapping_for(NAMES).rig_to_arkit(torch.from_numpy(W)).numpy()[held]
    assert np.allclose(take.weights, expected, atol=1e-4)
    # the app's layout, with the head's rotation from the tracked pose
    assert out.weights.read_text().splitlines()[0] == LIVELINK_HEADER
    head = np.stack([take.extra[n] for n in LIVELINK_EXTRA[:3]], axis=1)
    R = np.stack([r.cam_from_head.rotation.numpy() for r in kept if r.cam_from_head is not None])
    np.testing.assert_allclose(head, head_yaw_pitch_roll(R)[held], atol=1e-8)
    assert take.start_s == pytest.approx(100.0, abs=1e-4)  # timecode: the frames' own times
    diag = json.loads(out.diagnostics.read_text())
    assert diag["frames"] == 5 and diag["frames_with_pose"] == 4 and diag["lost_after_first_lock"] == 1
    assert diag["status_counts"] == {"init": 1, "tracking": 3, "lost": 1}
    assert diag["timings_ms"]["rigid"]["median"] == pytest.approx(3.0)
    assert diag["live"] == {"dropped": 3} and diag["source_skipped"] == ["a: b"]
    assert [f["status"] for f in diag["per_frame"]] == [r.status for r in results]


def test_closed_without_finish_keeps_the_partial_files(tmp_path: Path) -> None:
    with ResultWriter(tmp_path, NAMES, "s", "r", None, TrackConfig()) as w:
        w.write(_result(0))
        w.write(_result(1))
    lines = (tmp_path / PARTIAL_DIAGNOSTICS).read_text().splitlines()
    assert [json.loads(x)["index"] for x in lines] == [0, 1]
    assert not (tmp_path / "poses.txt").exists()
    assert (tmp_path / INCOMPLETE).is_file()


def _same_frames(res, results: list[FrameResult]) -> None:  # type: ignore[no-untyped-def]
    assert [int(i) for i in res.indices] == [r.index for r in results]
    for k, r in enumerate(results):
        assert res.has_pose[k] == r.has_pose
        if r.cam_from_head is not None and r.weights is not None:
            R = r.cam_from_head.rotation.numpy()
            np.testing.assert_allclose(res.cam_from_head[k, :3, :3], R, atol=1e-7)
            np.testing.assert_allclose(res.weights[k], r.weights.numpy(), atol=1e-6)


def test_an_unfinished_result_reads_as_incomplete_with_every_written_frame(tmp_path: Path) -> None:
    results = [_result(i, lost=(i == 1)) for i in range(4)]
    w = ResultWriter(tmp_path, NAMES, "s", "r", None, TrackConfig())
    for r in results:
        w.write(r)
    res = load_result(tmp_path)  # while running, or after a kill: the frames so far
    assert not res.complete and "incomplete" in res.incomplete_reason()
    assert res.meta["source"] == "s" and res.meta["pid"] > 0
    _same_frames(res, results)
    # a kill inside a write: a pose and weights streamed, their diagnostics line torn
    with open(tmp_path / PARTIAL_POSES, "a") as f:
        f.write("100.2 0.1 0.2 0.7 0 0 0 1\n")
    with open(tmp_path / PARTIAL_DIAGNOSTICS, "a") as f:
        f.write('{"index": 4, "timest')
    res = load_result(tmp_path)
    _same_frames(res, results)  # frame 4 is not counted: nothing of it is read
    w.close()


def test_a_rerun_replaces_the_old_result_before_writing(tmp_path: Path) -> None:
    old = ResultWriter(tmp_path, NAMES, "old", "r", None, TrackConfig())
    for i in range(5):
        old.write(_result(i))
    old.finish(fps=30.0, wall_s=1.0)
    assert load_result(tmp_path).complete
    leftover = tmp_path / ".weights_rig.000000.1.abcd1234.tmp.csv"  # a temporary of a killed write
    leftover.write_text("half")
    os.utime(leftover, (0, 0))
    new = ResultWriter(tmp_path, NAMES, "new", "r", None, TrackConfig())
    new.write(_result(0))
    new.close()  # killed: never finished
    res = load_result(tmp_path)
    assert not res.complete and res.meta["source"] == "new" and res.frames == 1
    assert not (tmp_path / "poses.txt").exists() and not (tmp_path / "diagnostics.json").exists()
    assert not leftover.exists()


@pytest.mark.parametrize(
    ("stream", "find", "replace", "what"),
    [
        (PARTIAL_POSES, " 0.700000000 ", " nan ", "not finite"),
        (PARTIAL_POSES, " 0.700000000 ", " 1e300 ", "not finite or beyond"),
        ("weights_rig.csv.partial", "100.066667", "nan", "not finite"),
        ("weights_rig.csv.partial", ",0.", ",1.5", "a weight outside [0, 1]"),
        ("weights_rig.csv.partial", ",0.", ",x", "a value is not a number"),
    ],
    ids=["nan-pose", "huge-pose", "nan-time", "weight-above-one", "not-a-number"],
)
def test_an_incomplete_result_with_damaged_streams_names_the_file_and_line(
    tmp_path: Path, stream: str, find: str, replace: str, what: str
) -> None:
    w = ResultWriter(tmp_path, NAMES, "s", "r", None, TrackConfig())
    for i in range(3):
        w.write(_result(i))
    w.close()
    path = tmp_path / stream
    lines = path.read_text().splitlines(keepends=True)
    assert find in lines[-1]
    lines[-1] = lines[-1].replace(find, replace, 1)
    path.write_text("".join(lines))
    with pytest.raises(ResultError) as e:
        load_result(tmp_path)
    assert f"{path}:{len(lines)}:" in str(e.value) and what in str(e.value)


def test_a_run_killed_as_it_starts_over_a_killed_run_never_shows_the_old_frames(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import track.outputs as outputs

    old = ResultWriter(tmp_path, NAMES, "old", "r", None, TrackConfig())
    for i in range(3):
        old.write(_result(i))
    old.close()  # killed: its marker and streams stay

    class Killed(Exception):
        pass

    def killed_here(out: Path) -> list[Path]:
        raise Killed  # the new run dies right after its marker went down

    monkeypatch.setattr(outputs, "leftovers", killed_here)
    with pytest.raises(Killed):
        ResultWriter(tmp_path, NAMES, "new", "r", None, TrackConfig())
    res = load_result(tmp_path)
    assert res.meta["source"] == "new" and res.frames == 0  # not the old run's 3 frames as the new one's


def test_diagnostics_refuse_a_per_frame_key_in_extra(tmp_path: Path) -> None:
    w = ResultWriter(tmp_path, NAMES, "s", "r", None, TrackConfig())
    w.write(_result(0))
    with pytest.raises(TorchfaceError, match="per_frame"):
        w.finish(fps=30.0, wall_s=1.0, extra={"per_frame": []})
