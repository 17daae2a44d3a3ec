"""The tracker adapting the template to a person it was not built for (``torchface.tracking.adaptation``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor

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


def _run_recording_rigs(
    take: Path, template: Rig, overrides: list[str]
) -> tuple[list[int], list[Tensor], Tracker]:
    """Track the take; per frame the adapted rig's version in use for it and the weights."""
    tracker = Tracker(template, load_config(None, overrides))
    versions, weights = [], []
    for f in open_source(str(take)):
        r = tracker.process(f)
        # the identity update whose rig tracked the frame (0: the template)
        versions.append(tracker.rig.meta.get("adaptation", {}).get("updates", 0))
        weights.append(r.weights)
    return versions, weights, tracker


def test_an_update_is_taken_up_lag_frames_later_whatever_it_takes(person, template, monkeypatch):
    """An update due after frame k runs beside frames k+1.. and its rig tracks frame k + lag
    on, whether the update is quick or slow: the results do not depend on timing."""
    import time

    from torchface.adaptation.online import OnlineAdaptation

    _, take = person
    lag = 3
    quick_versions, quick_w, quick = _run_recording_rigs(take, template, [f"adapt.lag_frames={lag}"])
    starts = [u["frame"] for u in quick.adaptation_stage.updates if u["applied"]]  # a held one swaps nothing
    assert len(starts) >= 2
    # the rig in use changes exactly at frame k + lag of each update k (and at no other frame)
    changes = [i for i in range(1, len(quick_versions)) if quick_versions[i] != quick_versions[i - 1]]
    assert changes == [k + lag for k in starts if k + lag < len(quick_versions)]

    update = OnlineAdaptation.update

    def slow(self, index):  # an update that outlasts several frames
        time.sleep(0.15)
        return update(self, index)

    monkeypatch.setattr(OnlineAdaptation, "update", slow)
    slow_versions, slow_w, slow_tracker = _run_recording_rigs(take, template, [f"adapt.lag_frames={lag}"])
    assert slow_versions == quick_versions
    assert [u["frame"] for u in slow_tracker.adaptation_stage.updates] == starts
    for a, b in zip(quick_w, slow_w):
        assert torch.equal(a, b)


def test_frames_tracked_during_an_update_are_offered_after_it_in_order(person, template, monkeypatch):
    from torchface.tracking.adaptation import AdaptationStage

    _, take = person
    offered: list[int] = []
    offer = AdaptationStage._offer

    def record(self, frame):
        offered.append(frame.index)
        return offer(self, frame)

    monkeypatch.setattr(AdaptationStage, "_offer", record)
    tracker = Tracker(template, load_config(None, ["adapt.lag_frames=4"]))
    tracked = [f.index for f in open_source(str(take)) if tracker.process(f).status == "tracking"]
    tracker.adaptation_stage.close()
    stage = tracker.adaptation_stage
    assert len(stage.updates) >= 2
    queued = [i for i in tracked if i not in offered]
    # every tracked frame is offered once, in order, but those after the last update started
    assert offered == sorted(set(offered)) and set(offered) <= set(tracked)
    last = stage.updates[-1]["frame"]
    assert all(i > last for i in queued), (queued, last)


def test_lag_zero_runs_the_update_in_the_loop(person, template):
    """``lag_frames: 0``: the update runs between frames k and k + 1 (no worker thread)."""
    _, take = person
    versions, _, tracker = _run_recording_rigs(take, template, ["adapt.lag_frames=0"])
    starts = [u["frame"] for u in tracker.adaptation_stage.updates]
    changes = [i for i in range(1, len(versions)) if versions[i] != versions[i - 1]]
    assert starts and changes == [k + 1 for k in starts if k + 1 < len(versions)]
    assert tracker.adaptation_stage._worker is None


@pytest.mark.parametrize("settled_mm", [0.0, 1000.0])
def test_a_settled_identity_is_refitted_less_and_less_often(person, template, settled_mm):
    """An update that moves the fit's vertices less than ``settled_mm`` doubles the frames to
    the next (``moved_mm``, ``next_in`` in its record); one that moves them more keeps the
    interval."""
    _, take = person
    _, _, tracker = _run_recording_rigs(
        take, template, [f"adapt.settled_mm={settled_mm}", "adapt.interval=6", "adapt.lag_frames=0"]
    )
    ups = tracker.adaptation_stage.updates
    assert len(ups) >= 2
    interval = 6
    for u in ups:
        interval = min(2 * interval, 300) if u["moved_mm"] < settled_mm else 6
        assert u["next_in"] == interval
    for a, b in zip(ups, ups[1:]):
        assert b["frame"] - a["frame"] >= a["next_in"]
    if settled_mm > 0:
        assert [u["next_in"] for u in ups] == [12 * 2**i for i in range(len(ups))]
    else:
        assert all(u["next_in"] == 6 for u in ups)


def test_an_update_whose_rig_cannot_be_prepared_leaves_the_rig_and_says_why(person, template, monkeypatch):
    _, take = person

    def broken(self, rig):
        raise RuntimeError("no memory for the new models")

    monkeypatch.setattr(Tracker, "prepare_rig", broken)
    versions, weights, tracker = _run_recording_rigs(take, template, ["adapt.lag_frames=2"])
    stage = tracker.adaptation_stage
    assert stage.updates and set(versions) == {0}  # updates ran, none was taken up
    assert stage.errors and all("(prepare): no memory for the new models" in e for e in stage.errors)
    assert tracker.rig is template or torch.equal(tracker.rig.neutral, template.neutral)
    assert all(w is not None and torch.isfinite(w).all() for w in weights)


def test_the_persons_own_rig_is_left_as_it_is_and_no_update_builds_a_rig(person, monkeypatch):
    user, take = person
    prepared = []
    prepare = Tracker.prepare_rig

    def counting(self, rig):
        prepared.append(rig)
        return prepare(self, rig)

    monkeypatch.setattr(Tracker, "prepare_rig", counting)
    versions, weights, tracker = _run_recording_rigs(take, user, ["adapt.lag_frames=1"])
    ups = tracker.adaptation_stage.updates
    # the depth never shows the exact rig wrong: every update held, nothing prepared or swapped
    assert len(ups) >= 2 and not any(u["applied"] for u in ups)
    assert all(u["evidence"] < u["evidence_needed"] for u in ups) and set(versions) == {0}
    assert prepared == [] and torch.equal(tracker.rig.neutral, user.neutral)


def test_live_mode_takes_an_update_up_once_it_has_finished_and_never_waits(person, template, monkeypatch):
    """``background``: while an update runs the frames are tracked with the rig before it (the
    loop does not wait for it); the first frame after it has finished has its rig, and the frames
    tracked meanwhile are offered then."""
    import threading

    from torchface.adaptation.online import OnlineAdaptation

    _, take = person
    gate = threading.Event()
    update = OnlineAdaptation.update

    def held(self, index):  # an update that cannot finish until the test says so
        assert gate.wait(timeout=60)
        return update(self, index)

    monkeypatch.setattr(OnlineAdaptation, "update", held)
    tracker = Tracker(template, load_config(None, ["adapt.background=true", "adapt.lag_frames=1"]))
    stage = tracker.adaptation_stage
    frames = list(open_source(str(take)))
    it = iter(frames)
    while stage._worker is None:  # track until the first update starts
        tracker.process(next(it))
    for _ in range(5):  # these frames do not wait for it, and keep the template
        tracker.process(next(it))
        assert tracker.rig.meta.get("adaptation") is None
    queued = len(stage._queued)
    assert queued == 5
    gate.set()
    stage._worker.join()
    tracker.process(next(it))  # the first frame after it finished takes it up
    assert tracker.rig.meta["adaptation"]["updates"] == 1
    assert stage._queued == []  # offered at the take-up (the next update is not due yet)
