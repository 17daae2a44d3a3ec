"""The README's first command (``torchface-demo``): the demo runs on the embedded default rig
and writes its artifacts."""

from __future__ import annotations

import json

import pytest

from torchface.render.offscreen import import_pyrender

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"the demo renders: needs the 'render' extra ({e})", allow_module_level=True)


def test_demo_writes_what_it_prints(tmp_path, capsys) -> None:
    from torchface.io.gltf import read_glb_summary
    from torchface.sensors.sources import open_source
    from train.demo import main

    assert main(["--out", str(tmp_path), "--frames", "4", "--no-calibrate"]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert summary["rig"]["shapes"] == 52
    glb = read_glb_summary(tmp_path / "animation.glb")
    assert glb["targets"] == 52
    assert (tmp_path / "rig_sheet.png").stat().st_size > 10_000
    assert len(open_source(str(tmp_path / "performance"))) == 4
    assert (tmp_path / "qa.mp4").stat().st_size > 1000 and (tmp_path / "summary.png").is_file()
    for path in summary["outputs"].values():
        assert path in printed
    # it tracked the performance and compared it with the ground truth it synthesised
    assert summary["tracking"]["tracked"] == 4 and summary["tracking"]["lost"] == 0
    assert summary["tracking"]["rotation_deg"]["median"] < 2.0
    assert "against the ground truth" in printed
