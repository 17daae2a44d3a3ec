"""The tracker learns the person's texture when the rig has none, and leaves a textured rig alone."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from torchface.models import open_rig
from torchface.tracking.config import load_config
from torchface.tracking.expression import ExpressionStage
from torchface.tracking.tracker import Tracker


@pytest.fixture(scope="module")
def rig():
    return open_rig("default").to(dtype=torch.float32)


@pytest.mark.parametrize("adapt", ["true", "false"])
def test_a_textured_rig_keeps_its_texture(rig, adapt):
    sets = [f"adapt.enabled={adapt}", "adapt.albedo.enabled=true", "expression.landmarks.enabled=false"]
    cfg = load_config(None, sets)
    tracker = Tracker(rig, cfg)
    stage = tracker.adaptation_stage
    assert stage.start_rig() is tracker.rig
    assert tracker.rig.texture is rig.texture  # the very texture, not a learnt one
    assert tracker.expression_stage.reference == "rig"
    assert stage.albedo_updates == []
    assert stage._albedo is None
    if adapt == "false":
        assert not stage.active and stage.rig() is None


def test_replace_starts_without_the_rig_texture(rig):
    sets = ["adapt.albedo.enabled=true", "adapt.albedo.replace=true", "expression.landmarks.enabled=false"]
    cfg = load_config(None, sets)
    tracker = Tracker(rig, cfg)
    assert tracker.rig.texture is None and tracker.rig.uvs is not None
    assert tracker.expression_stage.reference == "previous"  # not another person's texture


def test_a_rig_without_texture_or_uvs(rig):
    bare = replace(rig, texture=None)
    cfg = load_config(None, ["expression.landmarks.enabled=false", "adapt.albedo.enabled=true"])
    assert Tracker(bare, cfg).adaptation_stage._albedo is not None
    off = load_config(None, ["expression.landmarks.enabled=false"])  # off by default
    assert Tracker(bare, off).adaptation_stage._albedo is None
    no_adapt = load_config(None, ["adapt.enabled=false", "adapt.albedo.enabled=true"])
    assert Tracker(bare, no_adapt).adaptation_stage._albedo is None  # --no-adapt: nothing changes
    no_uv = Tracker(replace(bare, uvs=None), cfg)
    assert no_uv.adaptation_stage._albedo is None
    assert no_uv.expression_stage.reference == "previous"


def test_expression_stage_aims_at_a_learnt_texture(rig):
    bare = replace(rig, texture=None)
    cfg = load_config(None, [])
    stage = ExpressionStage(bare, cfg.expression)
    assert stage.reference == "previous" and stage.model is not None and stage.model.albedo is None
    stage.set_rig(rig)  # the same geometry, now with a texture
    assert stage.reference == "rig" and stage.model.albedo is not None
    want = ExpressionStage(rig, cfg.expression).model
    assert torch.allclose(stage.model.albedo, want.albedo)
    albedo = stage.model.albedo
    stage.set_rig(replace(rig, neutral=rig.neutral + 0.001))  # new geometry, the same texture
    assert stage.model.albedo is albedo  # not rebuilt
    stage.set_rig(bare)  # the texture goes: back to the previous frame's
    assert stage.reference == "previous" and stage.model.albedo is None
