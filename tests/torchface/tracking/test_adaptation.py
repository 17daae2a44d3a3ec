"""The tracker adapting the template to a person it was not built for (``torchface.tracking.adaptation``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from torchface.io.table import read_weights_table
from torchface.models import open_rig
from torchface.models.rig import Rig
from torchface.sensors.sources import open_source
from torchface.sensors.tum import read_tum_trajectory
from torchface.synth.user import synthetic_user
from torchface.tracking.config import load_config
from torchface.tracking.tracker import Tracker

FRAMES = 45


def _take(rig: Rig, out: Path, seed: int) -> Path:
    from torchface.render.offscreen import import_pyrender
    from torchface.synth.sequence import SynthConfig, synthesize

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    synthesize(rig, out, SynthConfig(frames=FRAMES, seed=seed, yaw_deg=20.0, pitch_deg=10.0, distance_m=0.7))
    return out


@pytest.fixture(scope="module")
def template() -> Rig:
    return open_rig("default").to(dtype=torch.float32)


@pytest.fixture(scope="module")
def person(template: Rig, tmp_path_factory: pytest.TempPathFactory) -> tuple[Rig, Path]:
    user, _ = synthetic_user(template, seed=5, identity_scale=1.5)
    return user, _take(user, tmp_path_factory.mktemp("person") / "take", seed=5)


def _surface_errors_mm(
    take: Path, truth: Rig, overrides: list[str], template: Rig
) -> tuple[np.ndarray, Tracker]:
    """Per frame, the median distance (mm) of the tracked face surface in the camera frame
    (the rig in use, posed) from the true one."""
    tracker = Tracker(template, load_config(None, overrides))
    _, P = read_tum_trajectory(take / "groundtruth.txt")
    _, W, _ = read_weights_table(take / "weights_gt_rig.csv")
    face = template.regions["face"]
    errs = []
    for f in open_source(str(take)):
        r = tracker.process(f)
        assert r.cam_from_head is not None and r.weights is not None
        est = tracker.rig.evaluate(r.weights)[face].double()
        est = est @ r.cam_from_head.rotation.T + r.cam_from_head.translation
        gt = truth.evaluate(torch.from_numpy(W[f.index]).float())[face].double()
        gt = gt @ torch.from_numpy(P[f.index, :3, :3]).T + torch.from_numpy(P[f.index, :3, 3])
        errs.append(float((est - gt).norm(dim=-1).median()) * 1e3)
    return np.array(errs), tracker


def test_the_template_adapts_to_a_person_and_keeps_its_layout(person, template):
    user, take = person
    off, _ = _surface_errors_mm(take, user, ["adapt.enabled=false"], template)
    on, tracker = _surface_errors_mm(take, user, [], template)
    late = slice(FRAMES * 2 // 3, None)
    assert np.median(on[late]) < 0.7 * np.median(off[late]), (on, off)
    updates = tracker.adaptation_stage.updates
    assert updates and updates[-1]["rows"] > 0
    adapted = tracker.rig
    assert adapted.names == template.names and torch.equal(adapted.triangles, template.triangles)
    assert not torch.allclose(adapted.neutral, template.neutral)
    assert torch.equal(adapted.deltas, template.deltas)


def test_no_adapt_keeps_the_rig(person, template):
    _, take = person
    _, tracker = _surface_errors_mm(take, person[0], ["adapt.enabled=false"], template)
    assert torch.equal(tracker.rig.neutral, template.neutral) and tracker.adaptation_stage.updates == []


def test_a_reshaped_model_equals_one_built_from_the_adapted_rig(template):
    """What the tracker swaps in between frames is what building the models afresh gives."""
    from torchface.registration.face_model import ExpressionModel
    from torchface.tracking.config import TrackConfig
    from torchface.tracking.rigid import IcpModel

    person, _ = synthetic_user(template, seed=2)
    w = torch.zeros(template.num_shapes)
    w[3] = 0.4
    built, reshaped = ExpressionModel.from_rig(person), ExpressionModel.from_rig(template).reshaped(person)
    for name in ("index", "neutral", "deltas", "deltas_cnk", "neutral_normals", "texture_gain", "albedo"):
        a, b = getattr(built, name), getattr(reshaped, name)
        assert (a is None and b is None) or torch.allclose(a, b, atol=1e-6), name
    cfg = TrackConfig().rigid
    icp_built, icp_reshaped = IcpModel(person, cfg, w), IcpModel(template, cfg, w).reshaped(person)
    assert torch.allclose(icp_built.points, icp_reshaped.points, atol=1e-7)
    assert torch.allclose(icp_built.normals, icp_reshaped.normals, atol=1e-6)
    assert torch.equal(icp_built.vertex_weights, icp_reshaped.vertex_weights)
