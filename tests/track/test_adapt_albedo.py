"""A batch run on a rig without a texture learns the person's and writes it in the adapted rig."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from torchface.adaptation.albedo import texture_colors
from torchface.models import open_rig
from torchface.models.rig import save_rig
from torchface.registration.images import LUMA
from torchface.synth.user import synthetic_user
from track.cli import main


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, object]:
    from torchface.render.offscreen import import_pyrender
    from torchface.synth.sequence import SynthConfig, synthesize

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    root = tmp_path_factory.mktemp("albedo")
    template = open_rig("default")
    person, _ = synthetic_user(template, seed=4)
    synthesize(person, root / "take", SynthConfig(frames=20, seed=4, yaw_deg=15.0, distance_m=0.7))
    # the tracker gets the template without its texture: the person's is what it must learn
    return root / "take", save_rig(replace(template, texture=None), root / "bare.npz"), person


def _batch(take: Path, rig: Path, out: Path, *flags: str) -> dict:
    args = ["batch", "--source", str(take), "--rig", str(rig), "--out", str(out)]
    sets = ["expression.landmarks.enabled=false", "adapt.albedo.enabled=true", "adapt.albedo.start=0",
            "adapt.albedo.every=2", "adapt.albedo.frames=6"]  # fmt: skip
    assert main([*args, *(x for s in sets for x in ("--set", s)), *flags]) == 0
    return json.loads((out / "diagnostics.json").read_text())


def test_the_adapted_rig_carries_the_learnt_texture(take, tmp_path):
    rec, bare, person = take
    diag = _batch(rec, bare, tmp_path / "out")
    ups = diag["adaptation"]["albedo_updates"]
    assert ups and ups[-1]["seen_vertices"] > 1000
    adapted = open_rig(tmp_path / "out" / "rig.npz")
    assert adapted.texture is not None and adapted.meta["albedo"]["learnt"]
    assert torch.equal(adapted.uvs, open_rig(bare).uvs)
    # the texture at the vertices is the person's (the renders' texture), up to the shading's scale
    got = (texture_colors(adapted) @ torch.tensor(LUMA)).numpy()
    want = (texture_colors(person) @ torch.tensor(LUMA)).numpy()
    face = person.regions["face"].numpy() if "face" in person.regions else np.ones(len(got), bool)
    assert np.corrcoef(got[face], want[face])[0, 1] > 0.5


def test_no_adapt_learns_no_texture(take, tmp_path):
    rec, bare, _ = take
    diag = _batch(rec, bare, tmp_path / "out", "--no-adapt")
    assert "adaptation" not in diag and not (tmp_path / "out" / "rig.npz").exists()
