"""``torchface-track batch`` end to end: a recording in, poses.txt and diagnostics.json out."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests._faces import head_pose, make_face_rig, render_frames
from tests._shared import shared_data
from torchface.models.rig import save_rig
from torchface.render.offscreen import import_pyrender
from torchface.sensors.tum import TumWriter, read_tum_trajectory
from track.cli import main

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)


def _errors(poses: Path, groundtruth: Path) -> tuple[np.ndarray, np.ndarray, int]:
    t, P = read_tum_trajectory(poses)
    tg, G = read_tum_trajectory(groundtruth)
    j = np.array([int(np.argmin(np.abs(tg - ti))) for ti in t])
    assert np.abs(tg[j] - t).max() < 1e-4
    G = G[j]
    dR = np.einsum("nji,njk->nik", P[:, :3, :3], G[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return ang, np.linalg.norm(P[:, :3, 3] - G[:, :3, 3], axis=1) * 1e3, len(t)


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("batch")
    rig = make_face_rig()
    rig_path = save_rig(rig, root / "face.npz")
    poses = [head_pose(15 * math.sin(i / 5), 8 * math.sin(i / 7), 0.0) for i in range(10)]
    frames = render_frames(rig, poses, wall_m=1.6)
    with TumWriter(root / "rec", frames[0].intrinsics) as w:
        for f, p in zip(frames, poses):
            g = np.eye(4)
            g[:3, :3], g[:3, 3] = p.rotation.numpy(), p.translation.numpy()
            w.write(f, timestamp=100.0 + f.timestamp, groundtruth=g)
    return root / "rec", rig_path


def test_batch_writes_poses_and_diagnostics(recording: tuple[Path, Path], tmp_path: Path) -> None:
    rec, rig_path = recording
    out = tmp_path / "out"
    code = main(
        [
            "batch",
            "--source",
            f"tum:{rec}",
            "--rig",
            str(rig_path),
            "--out",
            str(out),
            "--set",
            "filter.window=3",
        ]
    )
    assert code == 0
    ang, tr, n = _errors(out / "poses.txt", rec / "groundtruth.txt")
    assert n == 10
    assert np.median(ang) < 1.5 and np.median(tr) < 3.0, (ang, tr)
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["frames"] == 10 and diag["lost_after_first_lock"] == 0
    assert diag["status_counts"] == {"init": 1, "tracking": 9}
    assert diag["config"]["filter"]["window"] == 3
    f = diag["per_frame"][3]
    assert f["status"] == "tracking" and f["rmse_m"] > 0 and 0 < f["inlier_ratio"] <= 1
    assert {"rigid", "total"} <= set(f["timings_ms"])
    assert not list(out.glob("*.partial*"))


def test_batch_config_errors_are_one_line(
    recording: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rec, rig_path = recording
    bad = tmp_path / "bad.yaml"
    bad.write_text("filter:\n  windw: 3\n")
    code = main(
        [
            "batch",
            "--source",
            str(rec),
            "--rig",
            str(rig_path),
            "--out",
            str(tmp_path / "o"),
            "--config",
            str(bad),
        ]
    )
    assert code == 2
    err = capsys.readouterr().err
    assert "filter.windw" in err and "window" in err
    code = main(
        [
            "batch",
            "--source",
            str(rec),
            "--rig",
            str(rig_path),
            "--out",
            str(tmp_path / "o"),
            "--set",
            "detect.method=yolo",
        ]
    )
    assert code == 2 and "detect.method" in capsys.readouterr().err


def test_batch_on_the_shared_ict_sample(tmp_path: Path) -> None:
    sample = shared_data("sample-tum-ict")
    kit = shared_data("ict-facekit")
    from torchface.io.ict import import_ict

    rig_path = save_rig(import_ict(kit), tmp_path / "ict.npz")
    out = tmp_path / "out"
    code = main(
        [
            "batch",
            "--source",
            f"tum:{sample}",
            "--rig",
            str(rig_path),
            "--out",
            str(out),
            "--max-frames",
            "20",
        ]
    )
    assert code == 0
    ang, tr, n = _errors(out / "poses.txt", sample / "groundtruth.txt")
    assert n == 20
    # the sample's face moves (jaw, blinks, smiles) and the expression is not fitted yet
    assert np.median(ang) < 1.0 and np.median(tr) < 3.0, (ang, tr)


def test_batch_with_two_sources_writes_one_folder_each(recording: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    rec, rig_path = recording
    second = tmp_path / "rec"
    shutil.copytree(rec, second)
    out = tmp_path / "out"
    args = ["batch", "--source", str(rec), "--source", str(second), "--rig", str(rig_path), "--out", str(out)]
    assert main([*args, "--max-frames", "4", "--workers", "2"]) == 0
    for name in ("rec", "rec-2"):
        for f in ("poses.txt", "weights.csv", "weights_rig.csv", "diagnostics.json"):
            assert (out / name / f).is_file(), (name, f)
    a = (out / "rec" / "weights_rig.csv").read_text()
    assert a == (out / "rec-2" / "weights_rig.csv").read_text()  # the same recording, the same result


def test_the_set_up_runs_on_the_configured_threads(
    recording: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Opening the rig and prior (blurs, SVDs) uses ``threads`` too, not every core: with two
    workers a multi-threaded set-up spins against the other process. The caller's setting is
    restored afterwards."""
    import torch

    import track.batch as batch

    rec, rig_path = recording
    seen = []
    real = batch.open_tracker

    def spy(*args: object, **kw: object) -> object:
        seen.append(torch.get_num_threads())
        return real(*args, **kw)  # type: ignore[arg-type]

    monkeypatch.setattr(batch, "open_tracker", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        batch.run(batch.BatchConfig(source=f"tum:{rec}", rig=str(rig_path), out=tmp_path / "o", max_frames=2))
        assert seen == [1] and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def _frame_reader_threads() -> list[str]:
    import threading

    return [t.name for t in threading.enumerate() if t.name == "frame-reader"]


def test_frames_are_decoded_in_the_reader_thread_with_the_same_results(
    recording: tuple[Path, Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Prefetching changes where frames are decoded, not what is tracked: the results equal a
    tracker fed the frames one by one in this thread, and the reader is gone afterwards."""
    import threading

    import track.batch as batch
    from torchface.sensors.sources import open_source
    from torchface.sensors.tum import TumSource
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import open_tracker

    rec, rig_path = recording
    decoded_in: list[str] = []
    real = TumSource._decode

    def spy(self: TumSource, *args: object) -> object:
        decoded_in.append(threading.current_thread().name)
        return real(self, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(TumSource, "_decode", spy)
    # without landmarks: the reference below is fed the frames as they are read
    track_cfg = load_config(None, ["expression.landmarks.enabled=false"])
    cfg = batch.BatchConfig(
        source=f"tum:{rec}", rig=str(rig_path), out=tmp_path / "o", max_frames=6, track=track_cfg
    )
    res = batch.run(cfg)
    assert decoded_in == ["frame-reader"] * 6  # nothing past --max-frames was decoded
    assert _frame_reader_threads() == []
    tracker = open_tracker(str(rig_path), None, track_cfg)
    src = open_source(f"tum:{rec}")
    want = [tracker.process(src[i]) for i in range(6)]
    assert [r.status for r in res.results] == [r.status for r in want]
    for r, w in zip(res.results, want, strict=True):
        assert r.index == w.index and r.timestamp == w.timestamp
        assert r.weights is not None and w.weights is not None
        np.testing.assert_array_equal(r.weights.numpy(), w.weights.numpy())
        assert r.cam_from_head is not None and w.cam_from_head is not None
        t, tw = r.cam_from_head.translation.numpy(), w.cam_from_head.translation.numpy()
        np.testing.assert_array_equal(t, tw)
    diag = json.loads((tmp_path / "o" / "diagnostics.json").read_text())
    assert diag["frames"] == 6 and diag["max_frames"] == 6
    first, cpu = diag["first_result_s"], diag["first_result_cpu_s"]
    assert first is None or first > 0  # seconds since this (long-running) test process started
    assert cpu > 0 and (first is None or cpu < first * 2 + 1)  # two cores at most, plus ticks


def test_a_broken_frame_is_skipped_and_reported(recording: tuple[Path, Path], tmp_path: Path) -> None:
    import shutil

    rec, rig_path = recording
    broken = tmp_path / "rec"
    shutil.copytree(rec, broken)
    victim = sorted((broken / "rgb").iterdir())[4]
    victim.write_bytes(victim.read_bytes()[:100])  # truncated mid-file
    out = tmp_path / "out"
    assert main(["batch", "--source", f"tum:{broken}", "--rig", str(rig_path), "--out", str(out)]) == 0
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["frames"] == 9 and [f["index"] for f in diag["per_frame"]] == [0, 1, 2, 3, 5, 6, 7, 8, 9]
    assert len(diag["source_skipped"]) == 1 and victim.name in diag["source_skipped"][0]
    assert _frame_reader_threads() == []


def test_a_reader_error_is_one_line_naming_the_recording(
    recording: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    rec, rig_path = recording
    broken = tmp_path / "rec"
    shutil.copytree(rec, broken)
    for png in (broken / "depth").iterdir():
        png.write_bytes(b"not a png")
    code = main(["batch", "--source", f"tum:{broken}", "--rig", str(rig_path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "could be decoded" in err and str(broken) in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert _frame_reader_threads() == []


def test_the_detector_is_loaded_beside_the_set_up() -> None:
    """OpenCV and its cascade load in a thread while the tracker is set up, so the first
    frame's detection does not wait for them."""
    from torchface.registration import detect
    from track.batch import preload_detector

    detect._cascade.cache_clear()
    preload_detector().join(timeout=60)
    assert detect._cascade.cache_info().currsize == 1
    assert not detect._cascade().empty()
