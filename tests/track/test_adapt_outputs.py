"""A tracking run that adapts the rig leaves the adapted rig in its result, which the other
commands accept as the rig the take was tracked with."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from torchface.models import open_rig
from torchface.models.rig import save_rig
from torchface.synth.user import synthetic_user
from track.cli import main
from track.rig_record import RigMismatchError, check_result_rig, rig_identity


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    from torchface.render.offscreen import import_pyrender
    from torchface.synth.sequence import SynthConfig, synthesize

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    root = tmp_path_factory.mktemp("adapt")
    template = open_rig("default")
    person = _person(template)
    synthesize(person, root / "take", SynthConfig(frames=24, seed=3, yaw_deg=15.0, distance_m=0.7))
    return root / "take", save_rig(template, root / "template.npz")


def _person(template):
    """The take's person, in the template's head frame (its skull where the template's is), so
    that evaluate's head-frame vertex error measures the face and not the skull's offset."""
    from dataclasses import replace

    from torchface.adaptation.basis import head_frame_basis

    in_frame = replace(template, identity=head_frame_basis(template))
    return synthetic_user(in_frame, seed=3, identity_scale=1.5)[0]


def _batch(take: Path, rig: Path, out: Path, *flags: str) -> dict:
    # landmarks off: this is about the rig the run writes, not the landmark term
    args = ["batch", "--source", str(take), "--rig", str(rig), "--out", str(out)]
    assert (
        main([*args, "--set", "expression.landmarks.enabled=false", "--set", "adapt.interval=4", *flags]) == 0
    )
    return json.loads((out / "diagnostics.json").read_text())


def test_batch_writes_the_adapted_rig_and_export_accepts_it(take, tmp_path):
    rec, template_path = take
    out = tmp_path / "out"
    diag = _batch(rec, template_path, out)
    adapted = open_rig(out / "rig.npz")
    template = open_rig(template_path)
    assert adapted.names == template.names and adapted.num_vertices == template.num_vertices
    assert torch.equal(adapted.triangles, template.triangles)
    assert not torch.allclose(adapted.neutral, template.neutral)  # the person's own neutral
    ad = diag["adaptation"]
    assert ad["rig"] == "rig.npz" and ad["rig_identity"] == rig_identity(adapted)
    assert ad["updates"] and all(u["rows"] > 0 for u in ad["updates"])
    assert 0 < ad["applied"] == sum(u["applied"] for u in ad["updates"])
    # the adapted rig and the input rig are both the result's; another rig is not
    check_result_rig(diag, adapted, "rig.npz", out)
    check_result_rig(diag, template, str(template_path), out)
    other = template.with_identity(torch.ones(template.identity.shape[0]))
    with pytest.raises(RigMismatchError):
        check_result_rig(diag, other, "other.npz", out)
    code = main(["export", "--result", str(out), "--rig", str(out / "rig.npz"), "--format", "csv",
                 "--out", str(tmp_path / "take.csv")])  # fmt: skip
    assert code == 0 and (tmp_path / "take.csv").is_file()


def test_a_take_of_the_rig_itself_leaves_it_as_it_is_and_says_so(take, tmp_path, caplog):
    import logging

    rec, template_path = take
    own = save_rig(_person(open_rig(template_path)), tmp_path / "own.npz")  # the take's own rig
    with caplog.at_level(logging.INFO, logger="track.rig_record"):
        diag = _batch(rec, own, tmp_path / "out")
    ad = diag["adaptation"]
    assert ad["updates"] and ad["applied"] == 0 and not any(u["applied"] for u in ad["updates"])
    assert torch.equal(open_rig(tmp_path / "out" / "rig.npz").neutral, open_rig(own).neutral)
    assert any("none applied" in r.getMessage() for r in caplog.records)


def test_no_adapt_writes_no_rig(take, tmp_path):
    rec, template_path = take
    diag = _batch(rec, template_path, tmp_path / "out", "--no-adapt")
    assert "adaptation" not in diag and not (tmp_path / "out" / "rig.npz").exists()
    assert diag["config"]["adapt"]["enabled"] is False


def test_evaluate_uses_the_adapted_rig(take, tmp_path):
    from track.evaluate import evaluate

    rec, template_path = take
    out = tmp_path / "out"
    _batch(rec, template_path, out)
    template = open_rig(template_path)
    truth = _person(template)
    with_adapted = evaluate(out, rec, template, truth_rig=truth)
    adapted = open_rig(out / "rig.npz")
    (out / "rig.npz").rename(tmp_path / "moved.npz")
    # the weights are read on the result's rig: as if that rig had been given, not the template
    told = evaluate(out, rec, adapted, truth_rig=truth)
    without = evaluate(out, rec, template, truth_rig=truth)
    assert with_adapted["vertex_mm"] == told["vertex_mm"]
    assert with_adapted["vertex_mm"]["median"] != pytest.approx(without["vertex_mm"]["median"], rel=1e-3)
