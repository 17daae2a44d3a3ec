"""The tracker's frame loop on short synthetic sequences: accuracy, status, loss and recovery."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests._faces import head_pose, make_face_rig, render_frames, rotation_error_deg
from torchface.render.offscreen import import_pyrender
from torchface.tracking.config import load_config
from torchface.tracking.status import STATUSES
from torchface.tracking.tracker import Tracker

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)


def _poses(n: int) -> list:
    # a turn of up to ~20 degrees yaw and ~10 pitch with a little translation, 30 fps
    return [
        head_pose(20 * math.sin(i / 6), 10 * math.sin(i / 9), 0.0, (0.01 * math.sin(i / 7), 0.0, 0.75))
        for i in range(n)
    ]


@pytest.fixture(scope="module")
def sequence() -> tuple[list, list]:
    poses = _poses(12)
    return poses, render_frames(make_face_rig(), poses, wall_m=1.6)


def test_tracks_a_turning_head(sequence: tuple[list, list]) -> None:
    poses, frames = sequence
    tr = Tracker(make_face_rig(), load_config(None, ["filter.window=1"]))
    results = [tr.process(f) for f in frames]
    assert results[0].status == "init"
    assert all(r.status == "tracking" for r in results[1:]), [(r.status, r.reason) for r in results]
    rot = [float(rotation_error_deg(r.cam_from_head.rotation, p.rotation)) for r, p in zip(results, poses)]
    tr_mm = [
        float((r.cam_from_head.translation - p.translation).norm()) * 1e3 for r, p in zip(results, poses)
    ]
    # half-resolution test images and a 2,300-vertex test face: looser than the VGA figures
    assert np.median(rot) < 1.5 and np.median(tr_mm) < 3.0, (rot, tr_mm)
    r = results[-1]
    assert set(r.timings_ms) >= {"preprocess", "rigid", "filter", "expression", "total", "cpu"}
    assert r.timings_ms["cpu"] > 0
    assert r.weights is not None and r.weights.shape == (1,)
    assert 0 < r.inlier_ratio <= 1 and r.rmse_m < 0.004 and r.iterations >= 1
    d = r.as_dict()
    assert d["status"] in STATUSES and isinstance(d["timings_ms"]["rigid"], float)


def test_reports_loss_and_recovers(sequence: tuple[list, list]) -> None:
    rig = make_face_rig()
    poses = _poses(16)
    empty = set(range(5, 10))
    frames = render_frames(rig, poses, empty=empty, wall_m=1.6, noise_seed=1)
    tr = Tracker(rig)
    results = [tr.process(f) for f in frames]
    status = [r.status for r in results]
    assert status[:5] == ["init"] + ["tracking"] * 4
    assert status[5:10] == ["lost"] * 5
    assert all(results[i].cam_from_head is None for i in empty)
    assert "inlier" in results[5].reason or "residual" in results[5].reason
    assert "no face" in results[6].reason
    assert status[10] == "recovered", [(r.status, r.reason) for r in results]
    assert status[11:] == ["tracking"] * 5
    err = float(rotation_error_deg(results[12].cam_from_head.rotation, poses[12].rotation))
    assert err < 2.0


def test_waits_for_a_face_before_init() -> None:
    rig = make_face_rig()
    frames = render_frames(rig, _poses(3), empty={0})
    tr = Tracker(rig)
    s = [tr.process(f).status for f in frames]
    assert s == ["lost", "init", "tracking"]


def test_fixed_expression_from_config() -> None:
    rig = make_face_rig()
    tr = Tracker(rig, load_config(None, {"expression.weights": {"jawOpen": 0.5}, "expression.fit": False}))
    frames = render_frames(rig, _poses(1), noise_seed=None)
    r = tr.process(frames[0])
    assert r.weights is not None and float(r.weights[0]) == 0.5
    from torchface.config import ConfigError

    no_shape = r"^expression\.weights\.nope: rig has no shape 'nope'; .*'jawOpen'"
    with pytest.raises(ConfigError, match=no_shape):
        Tracker(rig, load_config(None, {"expression.weights": {"nope": 0.5}}))


def test_a_lost_track_forgets_its_expression(sequence: tuple[list, list]) -> None:
    rig = make_face_rig()
    tr = Tracker(rig, load_config(None, {"expression.weights": {"jawOpen": 0.2}}))
    tr.process(sequence[1][0])
    tr.set_expression(np.full(rig.num_shapes, 0.9, dtype=np.float32))
    tr.reset()
    # re-detection registers the configured start, not the lost track's 0.9s
    start = tr.expression
    assert float(start[rig.index("jawOpen")]) == pytest.approx(0.2) and float(start.max()) == pytest.approx(
        0.2
    )
    r = tr.process(sequence[1][1])
    assert r.status in ("init", "recovered") and r.weights is not None


def test_a_prior_without_history_runs(sequence: tuple[list, list]) -> None:
    """n = 0 (a per-frame prior) is a valid prior file: the tracker gives it an empty history."""
    import torch

    from torchface.priors.mppca import MPPCAParams
    from torchface.priors.runtime import WindowPrior

    rig = make_face_rig()
    m = rig.num_shapes
    params = MPPCAParams(
        pi=torch.ones(1, dtype=torch.float64),
        mu=torch.full((1, m), 0.1, dtype=torch.float64),
        W=torch.eye(m, 2, dtype=torch.float64)[None] * 0.1,
        sigma2=torch.full((1,), 0.01, dtype=torch.float64),
    )
    prior = WindowPrior(params, n=0, names=rig.names, fps=30.0)
    tr = Tracker(rig, load_config(None), prior=prior)
    results = [tr.process(f) for f in sequence[1][:3]]
    assert all(r.weights is not None for r in results)


def test_the_first_frame_of_a_track_has_the_prior(sequence: tuple[list, list]) -> None:
    """With fewer than n previous solutions the fit uses the prior's marginal over the frames
    there are: a sharp prior at 0.5 holds the very first frame there, not only later ones, and
    again the first frames after a reset (a recovery starts a new track)."""
    import torch

    from torchface.priors.mppca import MPPCAParams
    from torchface.priors.runtime import WindowPrior

    rig = make_face_rig()
    m, n = rig.num_shapes, 2
    params = MPPCAParams(
        pi=torch.ones(1, dtype=torch.float64),
        mu=torch.full((1, (n + 1) * m), 0.5, dtype=torch.float64),
        W=torch.eye((n + 1) * m, 1, dtype=torch.float64)[None] * 1e-3,
        sigma2=torch.full((1,), 1e-6, dtype=torch.float64),
    )
    prior = WindowPrior(params, n=n, names=rig.names, fps=30.0)
    tr = Tracker(rig, load_config(None), prior=prior)
    results = []
    for i, frame in enumerate(sequence[1][:5]):
        if i == 3:
            tr.reset()
        results.append(tr.process(frame))
    assert [r.status for r in results] == ["init", "tracking", "tracking", "recovered", "tracking"]
    for r in results:
        assert r.weights is not None
        torch.testing.assert_close(r.weights, torch.full((m,), 0.5), atol=0.02, rtol=0)
    free = Tracker(rig, load_config(None)).process(sequence[1][0])
    assert free.weights is not None
    assert float((free.weights - 0.5).abs().max()) > 0.2  # the data alone is elsewhere


def _expression_frames(rig, n: int) -> tuple[list, list]:
    """n noise-free frames of ``rig`` turning while it blinks and opens the jaw: (frames, weights)."""
    from tests._faces import small_intrinsics
    from torchface.geometry.transforms import Rigid
    from torchface.render.offscreen import Renderer
    from torchface.sensors.frame import Frame

    K = small_intrinsics()
    weights, frames = [], []
    with Renderer(K) as r:
        for i, pose in enumerate(_poses(n)):
            w = rig.zeros()
            w[rig.index("eyeBlinkLeft")] = 0.9 * i / (n - 1)
            w[rig.index("jawOpen")] = 0.3 * i / (n - 1)
            out = r.render_rig(rig, w, Rigid(pose.rotation.float(), pose.translation.float()))
            depth = np.where(out.depth > 0, out.depth, 1.6).astype(np.float32)
            color = np.where((out.depth > 0)[..., None], out.color, 90).astype(np.uint8)
            frames.append(Frame(timestamp=i / 30, color=color, depth=depth, intrinsics=K, index=i))
            weights.append(w)
    return frames, weights


def test_a_textured_rig_tracks_its_expression_against_its_texture() -> None:
    """The default rig has a texture: the texture term aims at it (``rig``, the default), so a
    blink and a jaw opening are followed to their end; aiming at the previous frame instead
    lags behind a fast blink (each frame's target is the last, slightly-too-open, solution)."""
    from torchface.models import open_rig

    rig = open_rig("default")
    frames, truth = _expression_frames(rig, 8)
    errors = {}
    for reference in ("rig", "previous"):
        tr = Tracker(rig, load_config(None, [f"expression.texture_reference={reference}"]))
        results = [tr.process(f) for f in frames]
        assert all(r.status in ("init", "tracking") for r in results), [r.reason for r in results]
        last = results[-1].weights
        assert last is not None and math.isfinite(results[-1].expression["texture_rms"])
        errors[reference] = {
            n: abs(float(last[rig.index(n)] - truth[-1][rig.index(n)])) for n in ("eyeBlinkLeft", "jawOpen")
        }
    assert max(errors["rig"].values()) < 0.15, errors
    assert errors["rig"]["eyeBlinkLeft"] < errors["previous"]["eyeBlinkLeft"], errors


def test_a_rig_without_texture_aims_at_the_previous_frame(sequence: tuple[list, list], caplog) -> None:
    import logging

    rig = make_face_rig()
    assert rig.texture is None
    with caplog.at_level(logging.INFO, logger="torchface.tracking.expression"):
        tr = Tracker(rig, load_config(None))
    assert "no texture" in caplog.text
    results = [tr.process(f) for f in sequence[1][:3]]
    assert math.isfinite(results[-1].expression["texture_rms"])


def test_a_prior_in_arkit_names_tracks_the_ict_rig(tmp_path) -> None:
    """A prior fitted on Live Link Face takes in ARKit's 52 names, with the ICT rig (53 shapes:
    split brows and cheeks, ``_L``/``_R`` names, no tongue): accepted, carried through the name
    mapping, and it helps: the shared ICT sample's ARKit error is well under the no-prior
    run's (measured on 10 frames: 0.069 with the prior vs 0.152 without; rig-named 0.068)."""
    from tests._shared import shared_data
    from torchface.io.ict import import_ict
    from torchface.io.livelink import read_livelink_csv
    from torchface.models.rig import save_rig
    from torchface.priors.prior_file import load_prior
    from track.batch import BatchConfig
    from track.batch import run as track
    from train.prior import PriorConfig
    from train.prior import run as fit_prior

    sample = shared_data("sample-tum-ict")
    kit = shared_data("ict-facekit")
    take = shared_data("arkit-takes", "alex_rom_4.csv")
    rig_path = save_rig(import_ict(kit), tmp_path / "ict.npz")
    prior_path = tmp_path / "prior.npz"
    fit_prior(PriorConfig(corpus=[str(take)], out=str(prior_path), holdout=[], q=8, max_iter=30))
    assert len(load_prior(prior_path).names) == 52  # ARKit names, no rig given
    truth = read_livelink_csv(sample / "weights_gt.csv").weights
    mae = {}
    for label, prior in (("arkit", str(prior_path)), ("none", None)):
        out = tmp_path / label
        cfg = BatchConfig(source=f"tum:{sample}", rig=str(rig_path), out=out, prior=prior, max_frames=10)
        res = track(cfg)
        assert res.status_counts == {"init": 1, "tracking": 9}
        est = read_livelink_csv(out / "weights.csv").weights
        mae[label] = float(np.abs(est - truth[: len(est)]).mean())
    assert mae["arkit"] < 0.1 < mae["none"], mae


def test_a_prior_whose_names_map_nowhere_is_refused_naming_the_file(tmp_path) -> None:
    import torch

    from torchface.models.rig import save_rig
    from torchface.priors.mppca import MPPCAParams
    from torchface.priors.prior_file import Prior, PriorFileError, save_prior
    from torchface.tracking.tracker import open_tracker

    params = MPPCAParams(
        pi=torch.ones(1, dtype=torch.float64),
        mu=torch.full((1, 2), 0.1, dtype=torch.float64),
        W=torch.eye(2, 1, dtype=torch.float64)[None] * 0.1,
        sigma2=torch.full((1,), 0.01, dtype=torch.float64),
    )
    path = save_prior(tmp_path / "other.npz", Prior(params, 0, ("cheekRaiser_L", "lipCornerPuller"), 30.0))
    rig = save_rig(make_face_rig(), tmp_path / "face.npz")  # one shape: jawOpen
    with pytest.raises(PriorFileError, match=r"other\.npz: the prior's 2 shapes do not map onto the rig's 1"):
        open_tracker(str(rig), str(path), load_config(None))
