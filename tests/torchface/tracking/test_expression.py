"""The expression stage alone: a fixed expression, the texture reference, joint refinement."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests._faces import head_pose, make_face_rig, render_frames, rotation_error_deg
from torchface.render.offscreen import import_pyrender
from torchface.tracking.config import ExpressionConfig
from torchface.tracking.expression import ExpressionStage


def test_without_a_fit_the_given_expression_comes_back_as_its_own_tensor() -> None:
    rig = make_face_rig()
    stage = ExpressionStage(rig, ExpressionConfig(fit=False))
    w = torch.full((rig.num_shapes,), 0.3)
    step = stage.fit(np.zeros((4, 4, 3), np.uint8), torch.zeros(4, 4), torch.eye(3), head_pose(), w)
    assert torch.equal(step.weights, w) and step.weights is not w
    assert step.cam_from_head is None and step.stats == {}


def test_a_rig_without_texture_aims_at_the_previous_frame() -> None:
    rig = make_face_rig()
    assert rig.texture is None
    assert ExpressionStage(rig, ExpressionConfig()).reference == "previous"
    assert ExpressionStage(rig, ExpressionConfig(texture_reference="first")).reference == "first"


@pytest.mark.parametrize("joint", [True, False])
def test_a_fit_reports_its_statistics_and_refines_the_pose_only_when_joint(joint: bool) -> None:
    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    rig = make_face_rig()
    truth = head_pose(3.0, 0.0, 0.0)
    frame = render_frames(rig, [truth], noise_seed=None, wall_m=1.6)[0]
    config = dataclasses.replace(ExpressionConfig(), joint=joint)
    stage = ExpressionStage(rig.to(dtype=torch.float32), config)
    depth = torch.from_numpy(np.nan_to_num(frame.depth.astype(np.float32)))
    start = head_pose(2.0, 0.0, 0.0)  # a degree off, as an ICP pose may be
    step = stage.fit(frame.color, depth, frame.intrinsics.K(torch.float32), start, rig.zeros())
    assert set(step.stats) == {
        "geometry_rms_m", "inlier_ratio", "texture_rms", "landmark_rms_px", "landmark_inliers",
        "iterations", "cost",
    }  # fmt: skip
    assert step.weights.shape == (rig.num_shapes,) and bool(((step.weights >= 0) & (step.weights <= 1)).all())
    assert step.stats["geometry_rms_m"] < 0.002  # a noise-free render of the rig itself
    if joint:
        assert step.cam_from_head is not None and step.cam_from_head.rotation.dtype == torch.float64
        # the refinement moves the pose toward the truth the depth shows
        before = float(rotation_error_deg(start.rotation, truth.rotation))
        after = float(rotation_error_deg(step.cam_from_head.rotation, truth.rotation))
        assert after < 0.5 * before, (before, after)
    else:
        assert step.cam_from_head is None


def test_auto_normals_follow_the_model_only_where_the_rig_is_the_persons_and_the_track_runs(
    monkeypatch,
) -> None:
    """``geometry_normals: auto``: the depth's normals for a track's first fit and for a rig the
    adaptation fitted to another face; the model's for any other rig once the track runs (a
    calibrated rig's too, refined or not)."""
    import torchface.tracking.expression as stage_module

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    seen: list[str] = []
    real = stage_module.fit_expression

    def spy(*args, **kwargs):
        seen.append(args[4].geometry_normals)
        return real(*args, **kwargs)

    monkeypatch.setattr(stage_module, "fit_expression", spy)
    rig = make_face_rig().to(dtype=torch.float32)
    pose = head_pose(3.0, 0.0, 0.0)
    frame = render_frames(rig, [pose], noise_seed=None, wall_m=1.6)[0]
    depth = torch.from_numpy(np.nan_to_num(frame.depth.astype(np.float32)))
    K = frame.intrinsics.K(torch.float32)
    config = ExpressionConfig()
    assert config.solver.geometry_normals == "auto"
    adapted = dataclasses.replace(rig, meta={**rig.meta, "adaptation": {"updates": 2}})
    calibrated = dataclasses.replace(adapted, meta={**adapted.meta, "calibration": {}})
    held = dataclasses.replace(rig, meta={**rig.meta, "adaptation": {"updates": 0}})
    want = {"template": "model", "held": "model", "adapted": "data", "calibrated": "model"}
    for name, other in (("template", rig), ("held", held), ("adapted", adapted), ("calibrated", calibrated)):
        stage = ExpressionStage(rig, config)
        seen.clear()
        stage.fit(frame.color, depth, K, pose, rig.zeros())  # the track's first fit
        stage.set_rig(other)  # an adaptation update's rig, taken up between frames
        stage.fit(frame.color, depth, K, pose, rig.zeros())
        assert seen == ["data", want[name]], name
    # without the shapes' normal changes the model's cannot be had: built with every normals option but data
    assert ExpressionStage(rig, config).model.normal_deltas is not None
    data = dataclasses.replace(config, solver=dataclasses.replace(config.solver, geometry_normals="data"))
    assert ExpressionStage(rig, data).model.normal_deltas is None
