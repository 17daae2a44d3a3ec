"""The smooth corrections of the neutral: the cotangent Laplacian, its harmonics, their use in the fit."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from torchface.adaptation.basis import without_rigid_motion
from torchface.adaptation.correctives import corrective_basis, cotangent_laplacian, face_harmonics
from torchface.errors import RigError
from torchface.models.rig import Rig


def _grid(n: int = 12, jitter: float = 0.3, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n planar grid over [0, 0.1]^2 m, interior vertices jittered in the plane."""
    rng = np.random.default_rng(seed)
    h = 0.1 / (n - 1)
    xs, ys = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="xy")
    P = np.stack((xs.ravel(), ys.ravel(), np.zeros(n * n)), 1)
    inner = (xs.ravel() > 0) & (xs.ravel() < 0.1 - 1e-9) & (ys.ravel() > 0) & (ys.ravel() < 0.1 - 1e-9)
    P[inner, :2] += rng.uniform(-jitter, jitter, (int(inner.sum()), 2)) * h
    tris = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            tris += [(a, b, e), (a, e, d)]
    return P, np.asarray(tris)


def _grid_rig(face: np.ndarray | None = None) -> Rig:
    P, T = _grid()
    V = len(P)
    regions = {n: torch.zeros(V, dtype=torch.bool) for n in ("mouth", "eye_left", "eye_right", "rigid")}
    regions["rigid"][:30] = True  # not collinear: every rigid motion shows on it
    if face is not None:
        regions["face"] = torch.from_numpy(face)
    return Rig(
        neutral=torch.from_numpy(P).double(),
        deltas=torch.zeros(1, V, 3, dtype=torch.float64),
        triangles=torch.from_numpy(T),
        names=("jawOpen",),
        regions=regions,
        landmarks={},
        meta={"name": "grid"},
    )


def test_cotangent_laplacian_gives_the_dirichlet_energy_of_a_linear_field():
    P, T = _grid()
    L, mass = cotangent_laplacian(P, T)
    a = np.array([0.7, -1.3, 0.0])
    f = P @ a
    # the energy of the piecewise-linear interpolant of a linear field: |grad f|^2 times the area
    assert f @ (L @ f) == pytest.approx(float(a @ a) * 0.01, rel=1e-9)
    assert np.abs(L @ np.ones(len(P))).max() < 1e-9  # constants cost nothing
    assert mass.sum() == pytest.approx(0.01, rel=1e-12)  # the lumped areas add up to the grid's


def test_face_harmonics_match_a_dense_generalised_eigensolve_and_fade_out_at_the_region():
    P, T = _grid()
    V = len(P)
    face = np.ones(V, bool)
    face[:24] = False  # the first two rows of the grid are "the rest of the head"
    rig = _grid_rig(face)
    phi, lam = face_harmonics(rig, 6)
    # the independent reference: every region triangle, pinned vertices removed, dense eigh
    tri = T[face[T].all(1)]
    L, mass = cotangent_laplacian(P, tri)
    pinned = np.zeros(V, bool)
    pinned[T[~face[T].all(1)].ravel()] = True
    used = np.zeros(V, bool)
    used[tri.ravel()] = True
    idx = np.flatnonzero(used & ~pinned)
    ref = scipy.linalg.eigh(L.toarray()[np.ix_(idx, idx)], np.diag(mass[idx]), eigvals_only=True)[:6]
    np.testing.assert_allclose(lam.numpy(), ref, rtol=1e-6)
    out = phi.numpy()
    assert np.abs(out[~face | pinned]).max() == 0.0  # nothing outside, zero where it meets the rest
    rms = np.sqrt((out[idx] ** 2 * mass[idx, None]).sum(0) / mass[idx].sum())
    np.testing.assert_allclose(rms, 1.0, rtol=1e-6)
    assert lam[0] > 0  # pinned: no constant mode
    with pytest.raises(RigError, match="free vertices"):
        face_harmonics(rig, 200)


def test_corrective_modes_are_axis_aligned_harmonics_whose_std_falls_with_frequency():
    rig = _grid_rig()
    modes = corrective_basis(rig, 5, 0.002)
    phi, lam = face_harmonics(rig, 5)
    assert modes.shape == (15, rig.num_vertices, 3)
    for j in range(5):
        for c in range(3):
            m = modes[3 * j + c]
            others = [d for d in range(3) if d != c]
            assert m[:, others].abs().max() == 0
            ratio = (m[:, c] / phi[:, j])[phi[:, j].abs() > 1e-6]
            assert torch.allclose(ratio, ratio[0].expand_as(ratio))  # the harmonic, scaled
    std = modes[0::3, :, 0].abs().amax(1) / phi.abs().amax(0)
    assert bool((std[1:] < std[:-1]).all()) and float(std[0]) == pytest.approx(0.002)  # lam_0 = 0: no pin


def test_corrections_without_rigid_motion_leave_the_rigid_region_in_place_to_first_order():
    rig = _grid_rig()
    P = rig.neutral
    # a mode that is rigid plus something: its rigid part on the rigid region goes
    w = torch.tensor([0.0, 0.0, 0.3], dtype=torch.float64)
    rigid_mode = torch.linalg.cross(w.expand_as(P), P) + torch.tensor([0.001, 0.0, 0.0], dtype=torch.float64)
    out = without_rigid_motion(rig, rigid_mode[None])
    assert out[0][rig.regions["rigid"]].abs().max() < 1e-12


def test_correctives_recover_a_smooth_shape_the_identity_basis_cannot_say():
    import math

    from tests.torchface.adaptation.test_adaptation import _render_depth
    from torchface.adaptation.correctives import CorrectiveOptions
    from torchface.adaptation.identity import IdentityOptions, fit_identity, identity_model
    from torchface.adaptation.keyframes import crop_keyframe
    from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
    from torchface.geometry.camera import Intrinsics
    from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
    from torchface.models import open_rig
    from torchface.registration.face_model import ExpressionModel, face_box
    from torchface.render.offscreen import import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    rig = open_rig("default").to(dtype=torch.float32)
    face = rig.regions["face"]
    # a 4 mm bulge of one cheek, 3 cm wide: no identity mode of the rig is like it
    N = rig.neutral
    centre = N[face].mean(0) + torch.tensor([0.035, -0.01, 0.0])
    bump = 0.004 * torch.exp(-((N - centre) ** 2).sum(-1) / (2 * 0.03**2)) * face
    person = N + bump[:, None] * torch.tensor([0.0, 0.0, 1.0])
    intr = Intrinsics.kinect_v1()
    K = intr.K(torch.float32)
    model = ExpressionModel.from_rig(rig)
    x = rig.zeros()
    frames, truth = [], []
    for i, yaw in enumerate((-25.0, 0.0, 25.0)):
        R = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(yaw), 0.0]]))[0]
        head = look_at_head(0.6)
        pose = Rigid(head.rotation @ R, head.translation)
        depth = _render_depth(pose.apply(person), rig, intr)
        box = face_box(model, Rigid(pose.rotation[None], pose.translation[None]), x[None], K)
        truth.append(pose)
        frames.append(
            crop_keyframe(depth, K, (box[0] - 16, box[1] - 16, box[2] + 16, box[3] + 16), pose, x, i, 0)
        )
    sel = bump > 0.001  # where the cheek bulges
    errors = {}
    for count in (0, 30):
        opts = AdaptOptions(correctives=CorrectiveOptions(count=count, amplitude_m=0.004))
        ad = OnlineAdaptation(rig, opts)
        ad._add_correctives()
        fit = fit_identity(
            model,
            identity_model(model, ad.basis),
            ad.neutral_of,
            frames,
            ad.coeffs,
            IdentityOptions(iterations=5, row_correlation=1.0, sigma_m=2e-4, skip_regions=[]),
        )
        est = ad.neutral_of(fit.coeffs.float())[0]
        err = [
            float(
                (c.compose(kf.cam_from_head)[0].apply(est)[sel] - p.apply(person)[sel]).norm(dim=-1).median()
            )
            for kf, c, p in zip(frames, fit.corrections, truth)
        ]
        errors[count] = max(err)
    before = float(bump[sel].median())
    # measured: 2.2 mm before, 1.0 mm in the identity basis alone, 0.3 mm with the correctives
    assert errors[30] < 0.5 * errors[0] and errors[0] < before


def test_a_rig_without_an_identity_basis_adapts_through_its_correctives():
    from dataclasses import replace

    from torchface.adaptation.correctives import CorrectiveOptions
    from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
    from torchface.geometry.camera import Intrinsics
    from torchface.geometry.transforms import look_at_head
    from torchface.models import open_rig
    from torchface.registration.options import ExpressionOptions
    from torchface.tracking.adaptation import AdaptationStage

    rig = replace(open_rig("default").to(dtype=torch.float32), identity=None)
    opts = AdaptOptions(min_keyframes=1, interval=1, correctives=CorrectiveOptions(count=4))
    assert AdaptationStage(rig, opts, ExpressionOptions(), prepare=lambda r: r).active
    assert not AdaptationStage(
        rig, replace(opts, correctives=CorrectiveOptions(count=0)), ExpressionOptions(), prepare=lambda r: r
    ).active
    ad = OnlineAdaptation(rig, opts)
    K = Intrinsics.kinect_v1().K(torch.float32)
    assert ad.offer(0, torch.zeros(480, 640), K, look_at_head(0.6), rig.zeros())
    rec = ad.update(0)  # no depth, no rows: the prior keeps the neutral
    assert rec["coeffs"] == [] and rec["corrective_mm"] == 0.0
    assert ad.basis.shape[0] == 12 and torch.allclose(ad.rig().neutral, rig.neutral)
