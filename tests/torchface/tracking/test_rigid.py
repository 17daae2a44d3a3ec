"""The rigid stage alone: the ICP model follows the expression, the loss tests refuse a pose."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests._faces import head_pose, render_frames
from torchface.errors import TorchfaceError
from torchface.models import open_rig
from torchface.render.offscreen import import_pyrender
from torchface.tracking.config import TrackConfig
from torchface.tracking.rigid import _NORMALS_REFRESH_M, IcpModel, RigidStage


@pytest.fixture(scope="module")
def rig():
    return open_rig("default").to(dtype=torch.float32)


def _full(rig, model: IcpModel, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The reference: the whole mesh evaluated, then the model's subset picked."""
    verts = rig.evaluate(w)
    idx = model._idx
    return verts[idx], rig.normals(verts)[idx]


def test_the_points_follow_the_expression_and_the_normals_refresh_past_a_millimetre(rig) -> None:
    model = IcpModel(rig, TrackConfig().rigid, rig.zeros())
    jaw = rig.index("jawOpen")
    small, big = rig.zeros(), rig.zeros()
    # a jaw opening of weight 1 moves the chin by centimetres: 1e-3 of it by well under a mm
    small[jaw], big[jaw] = 1e-3, 0.5
    normals_before = model.normals.clone()
    model.set_expression(small)
    pts, nrm = _full(rig, model, small)
    torch.testing.assert_close(model.points, pts, atol=1e-6, rtol=0)
    assert float((pts - _full(rig, model, rig.zeros())[0]).norm(dim=-1).max()) < _NORMALS_REFRESH_M
    assert torch.equal(model.normals, normals_before)  # under the refresh distance: kept
    model.set_expression(big)
    pts, nrm = _full(rig, model, big)
    torch.testing.assert_close(model.points, pts, atol=1e-6, rtol=0)
    torch.testing.assert_close(model.normals, nrm, atol=1e-6, rtol=0)
    assert not torch.equal(model.normals, normals_before)


def test_follow_needs_a_pose(rig) -> None:
    c = TrackConfig()
    stage = RigidStage(rig, c.rigid, c.loss, c.detect, rig.zeros())
    with pytest.raises(TorchfaceError, match="no previous pose"):
        stage.follow(torch.zeros(4, 4), torch.eye(3))


def test_the_jump_test_refuses_a_pose_and_keeps_the_previous_one(rig) -> None:
    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    truth = head_pose(5.0, 0.0, 0.0)
    frame = render_frames(rig, [truth], noise_seed=None)[0]
    depth = torch.from_numpy(np.nan_to_num(frame.depth.astype(np.float32)))
    K = frame.intrinsics.K(torch.float32)
    start = head_pose(0.0, 0.0, 0.0)  # 5 degrees off: ICP moves the pose by about that much
    c = TrackConfig()
    for max_jump_deg, accepted in ((15.0, True), (0.5, False)):
        loss = dataclasses.replace(c.loss, max_jump_deg=max_jump_deg)
        stage = RigidStage(rig, c.rigid, loss, c.detect, rig.zeros())
        stage.pose = start
        step = stage.follow(depth, K)
        assert step.icp is not None
        if accepted:
            assert step.pose is not None and step.why == "" and stage.pose is step.pose
        else:
            assert step.pose is None and "implausible jump" in step.why and stage.pose is start


@pytest.mark.parametrize(("face_m", "yaw"), [(0.6, 25.0), (1.2, 45.0), (1.2, -45.0)])
def test_acquisition_from_depth_alone_locks_a_turned_head(rig, face_m: float, yaw: float) -> None:
    """A dressed person (torso, chair, hair and eye holes, flying pixels) in the dark: the head
    found in depth, ICP from several yaws, the best start kept."""
    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    from tests._faces import rotation_error_deg, small_intrinsics
    from torchface.geometry.transforms import Rigid
    from torchface.render.offscreen import Renderer
    from torchface.synth.person import dress

    K = small_intrinsics()
    truth = head_pose(yaw, 0.0, 0.0, (0.01, 0.02, 0.0))
    nose = rig.neutral[int(torch.argmax(rig.neutral[:, 2]))].double()
    truth = Rigid(
        truth.rotation,
        truth.translation
        + torch.tensor([0.0, 0.0, face_m - float((truth.rotation @ nose)[2])], dtype=torch.float64),
    )
    with Renderer(K) as r:
        img = r.render_rig(
            rig, None, Rigid(truth.rotation.float(), truth.translation.float()), depth_only=True
        )
    depth = dress(rig, truth, img.depth, None, K, np.random.default_rng(7)).depth
    c = TrackConfig()
    stage = RigidStage(rig, c.rigid, c.loss, dataclasses.replace(c.detect, method="depth"), rig.zeros())
    dark = np.zeros((K.height, K.width, 3), np.uint8)
    got = stage.acquire(dark, depth, K, torch.from_numpy(depth), K.K(), lambda _: None)
    assert got.detection is not None and got.detection.method == "depth"
    assert got.pose is not None, got.step
    assert float(rotation_error_deg(got.pose.rotation, truth.rotation)) < 5.0
    assert float((got.pose.translation - truth.translation).norm()) < 0.012


def test_a_pose_that_turns_the_face_away_is_refused() -> None:
    from torchface.tracking.rigid import _MAX_FACING_DEG, _facing_away_deg

    assert _facing_away_deg(head_pose(0.0, 0.0, 0.0, (0.0, 0.0, 0.8))) < 1.0
    assert _facing_away_deg(head_pose(45.0, 0.0, 0.0, (0.0, 0.0, 0.8))) == pytest.approx(45.0, abs=0.1)
    assert _facing_away_deg(head_pose(104.0, 0.0, 0.0, (0.0, 0.0, 0.8))) > _MAX_FACING_DEG
