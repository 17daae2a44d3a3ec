"""Batch tracking over many recordings: isolation, resuming, Dask = local processes."""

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
from torchface.sensors.recording import RecordingWriter
from torchface.tracking.config import load_config
from track.batch import BatchConfig
from track.many import expand_sources, finished, output_names, run_many

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)

FILES = ("poses.txt", "weights.csv", "weights_rig.csv", "diagnostics.json")


@pytest.fixture(scope="module")
def archive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A folder of two good recordings, one corrupt one and a folder that is no recording."""
    root = tmp_path_factory.mktemp("archive")
    rig = make_face_rig(subdivisions=4)
    rig_path = save_rig(rig, root / "face.npz")
    for k, name in enumerate(("take_a", "take_b")):
        poses = [head_pose(8 * math.sin((i + 3 * k) / 3), 0.0, 0.0) for i in range(5)]
        frames = render_frames(rig, poses, wall_m=None)
        with RecordingWriter(root / "takes" / name, frames[0].intrinsics, fsync=False) as w:
            for f in frames:
                w.write(f)
    bad = root / "takes" / "take_broken"
    bad.mkdir()
    (bad / "recording.json").write_text("{ not json")
    (root / "takes" / "notes").mkdir()
    return root / "takes", rig_path


def _cfg(rig_path: Path, out: Path, **overrides: object) -> BatchConfig:
    track = load_config(None, {"expression.fit": False, **overrides})
    return BatchConfig(source="", rig=str(rig_path), out=out, track=track)


def test_sources_from_folders_and_lists(archive: tuple[Path, Path], tmp_path: Path) -> None:
    takes, _ = archive
    found = expand_sources([str(takes)])
    assert [Path(s).name for s in found] == ["take_a", "take_b", "take_broken"]  # 'notes' left out
    listing = tmp_path / "list.txt"
    listing.write_text(f"# my takes\n{takes / 'take_b'}\nrec:{takes / 'take_a'}  # by scheme\n")
    assert expand_sources([str(listing)]) == [str(takes / "take_b"), f"rec:{takes / 'take_a'}"]
    assert output_names(["rec:/x/take", "/y/take", "tum:/z/other"]) == ["take", "take-2", "other"]
    with pytest.raises(ValueError, match="no such recording, folder or source list"):
        expand_sources([str(tmp_path / "missing")])
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="neither a recording nor a folder holding recordings"):
        expand_sources([str(empty)])


def test_a_corrupt_recording_fails_alone_and_a_rerun_resumes(
    archive: tuple[Path, Path], tmp_path: Path
) -> None:
    takes, rig_path = archive
    out = tmp_path / "out"
    cfg = _cfg(rig_path, out)
    seen: list[str] = []
    events: list[tuple[str, str, int, int]] = []
    results = run_many(
        cfg,
        [str(takes)],
        workers=2,
        on_job=lambda r: (seen.append(r.name), events.append(("job", r.name, 0, 0))),
        on_progress=lambda name, done, total: events.append(("frame", name, done, total)),
    )
    by_name = {r.name: r for r in results}
    assert [r.name for r in results] == ["take_a", "take_b", "take_broken"]
    assert sorted(seen) == ["take_a", "take_b", "take_broken"]
    assert by_name["take_a"].status == by_name["take_b"].status == "done"
    assert by_name["take_a"].frames == 5
    # the worker processes' per-frame progress reaches this process, and never after the job's
    # own result (the CLI would open a new bar for a finished recording)
    for name in ("take_a", "take_b"):
        mine = [e for e in events if e[1] == name]
        assert mine[-1][0] == "job" and len(mine) >= 2
        assert all(e[0] == "frame" and 1 <= e[2] <= e[3] == 5 for e in mine[:-1])
    bad = by_name["take_broken"]
    assert bad.status == "failed" and "recording.json" in bad.error
    for name in ("take_a", "take_b"):
        assert all((out / name / f).is_file() for f in FILES)
    stamp = (out / "take_a" / "weights.csv").stat().st_mtime_ns
    # the rerun skips what finished and tries the broken one again
    again = {r.name: r for r in run_many(cfg, [str(takes)], workers=2)}
    assert again["take_a"].status == again["take_b"].status == "skipped"
    assert again["take_broken"].status == "failed"
    assert (out / "take_a" / "weights.csv").stat().st_mtime_ns == stamp
    # a half-written result (a killed run) or other settings are tracked again
    (out / "take_b" / "incomplete.json").write_text("{}")  # the marker of a run that did not finish
    assert not finished(BatchConfig(str(takes / "take_b"), str(rig_path), out / "take_b", track=cfg.track))
    # a run cut short by --max-frames is not the finished take
    short = run_many(replace(cfg, max_frames=2), [str(takes / "take_a")], workers=1)
    assert short[0].status == "done" and short[0].frames == 2
    assert run_many(cfg, [str(takes / "take_a")], workers=1)[0].status == "done"
    other = _cfg(rig_path, out, **{"filter.window": 3})
    third = {r.name: r for r in run_many(other, [str(takes / "take_a"), str(takes / "take_b")], workers=1)}
    assert third["take_a"].status == third["take_b"].status == "done"
    # a result of an older tracker (same settings, results that have changed since) too
    a = BatchConfig(str(takes / "take_a"), str(rig_path), out / "take_a", track=other.track)
    assert finished(a)
    diag = json.loads((out / "take_a" / "diagnostics.json").read_text())
    (out / "take_a" / "diagnostics.json").write_text(json.dumps({**diag, "results_revision": 1}))
    assert not finished(a)


def test_dask_gives_the_local_outputs(archive: tuple[Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed", reason="the Dask path needs the 'dask' extra")
    takes, rig_path = archive
    sources = [str(takes / "take_a"), str(takes / "take_b")]
    local = run_many(_cfg(rig_path, tmp_path / "local"), sources, workers=1)
    dask = run_many(_cfg(rig_path, tmp_path / "dask"), sources, workers=2, dask="local")
    assert [r.status for r in dask] == ["done", "done"]
    for a, b in zip(local, dask):
        for f in ("poses.txt", "weights_rig.csv"):
            assert (a.out / f).read_text() == (b.out / f).read_text(), f
        assert np.isclose(a.frames, b.frames)


def test_cli_on_a_folder_reports_the_bad_recording(
    archive: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from track.cli import main

    takes, rig_path = archive
    args = ["batch", "--source", str(takes), "--rig", str(rig_path), "--out", str(tmp_path / "o"),
            "--set", "expression.fit=false", "--workers", "1"]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 1
    out = capsys.readouterr().out
    assert "2 tracked, 0 skipped, 1 failed" in out and "failed: take_broken" in out
    assert all((tmp_path / "o" / "take_a" / f).is_file() for f in FILES)
    # a folder holding one recording still gets OUT/<name>/ (the layout does not depend on the count)
    one = tmp_path / "one"
    one.mkdir()
    (one / "take_a").symlink_to(takes / "take_a")
    args[2], args[6] = str(one), str(tmp_path / "o1")
    assert main(args) == 0
    assert (tmp_path / "o1" / "take_a" / "poses.txt").is_file() and not (
        tmp_path / "o1" / "poses.txt"
    ).exists()
