"""Online adaptation's parts: the head-frame basis, keyframe choice and the identity fit."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from tests.conftest import make_tiny_rig
from torchface.adaptation.basis import head_frame_basis, rigid_fields
from torchface.adaptation.identity import IdentityOptions, fit_identity, identity_model
from torchface.adaptation.keyframes import KeyframeOptions, KeyframeSet, crop_keyframe
from torchface.adaptation.online import AdaptOptions, OnlineAdaptation
from torchface.errors import RigError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
from torchface.models import open_rig
from torchface.registration.face_model import ExpressionModel, face_box


@pytest.fixture(scope="module")
def rig():
    return open_rig("default").to(dtype=torch.float32)


def _kabsch(A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, t minimising |R A + t - B| (rows are points)."""
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = np.linalg.svd((A - ca).T @ (B - cb))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca


def test_rigid_fields_are_cross_products_and_unit_translations():
    p = torch.randn(5, 3, dtype=torch.float64)
    G = rigid_fields(p)
    for a in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[a] = 1.0
        assert torch.allclose(G[a], torch.linalg.cross(e.expand_as(p), p))
        assert torch.allclose(G[3 + a], e.expand_as(p))


def test_head_frame_basis_leaves_no_rigid_motion_on_the_rigid_region(rig):
    basis = head_frame_basis(rig).double()
    mask = rig.regions["rigid"].numpy()
    N = rig.neutral.double().numpy()
    raw = rig.identity.double()
    # a reference by numpy's least squares: the rigid region's best infinitesimal rigid motion
    # of every mode of the new basis is zero, and the basis differs from the raw modes by one
    P = N[mask] - N[mask].mean(0)
    G = np.stack(
        [np.cross(np.eye(3)[a], P) for a in range(3)]
        + [np.broadcast_to(np.eye(3)[a], P.shape) for a in range(3)]
    )
    G = G.reshape(6, -1).T
    for j in range(basis.shape[0]):
        a_new = np.linalg.lstsq(G, basis[j].numpy()[mask].ravel(), rcond=None)[0]
        assert np.abs(a_new).max() < 1e-9
        a_raw = np.linalg.lstsq(G, raw[j].numpy()[mask].ravel(), rcond=None)[0]
        Pall = N - N[mask].mean(0)
        field = sum(a_raw[s] * np.cross(np.eye(3)[s], Pall) for s in range(3)) + a_raw[3:]
        assert np.allclose(raw[j].numpy() - field, basis[j].numpy(), atol=1e-9)
    # so a large identity keeps the head frame to second order: the rigid region's Kabsch
    # alignment to the template's moves it far less than the raw modes do
    y = torch.tensor([2.0, -1.5, 1.0, 0.8, -0.7, 0.5, 1.2, -0.9], dtype=torch.float64)[: basis.shape[0]]
    moved = lambda B: N + np.einsum("j,jvc->vc", y.numpy(), B.numpy())
    R_new, t_new = _kabsch(moved(basis)[mask], N[mask])
    R_raw, t_raw = _kabsch(moved(raw)[mask], N[mask])
    angle = lambda R: math.degrees(math.acos(min(1.0, (np.trace(R) - 1) / 2)))
    assert angle(R_new) < 0.05 and np.linalg.norm(t_new) < 1e-4
    assert angle(R_raw) > 4 * angle(R_new) or np.linalg.norm(t_raw) > 4 * np.linalg.norm(t_new)


def test_head_frame_basis_needs_an_identity_basis(rig):
    from dataclasses import replace

    with pytest.raises(RigError, match="identity basis"):
        head_frame_basis(replace(rig, identity=None))


def _kf(weights, yaw_deg=0.0, index=0, version=0):
    R = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(yaw_deg), 0.0]]))[0]
    pose = Rigid(R, torch.tensor([0.0, 0.0, 0.6]))
    depth = torch.ones(48, 64)
    return crop_keyframe(depth, torch.eye(3), (0, 0, 64, 48), pose, torch.tensor(weights), index, version)


def test_keyframes_keep_what_is_new_and_replace_stale_or_redundant_members():
    ks = KeyframeSet(KeyframeOptions(capacity=3, min_novelty=0.3, view_deg=20.0))
    assert ks.offer(_kf([0.0, 0.0]))
    assert not ks.offer(_kf([0.1, 0.0], index=1))  # near the first, same rig version
    assert ks.offer(_kf([0.1, 0.0], index=2, version=1))  # near it but tracked with a newer rig
    assert [f.index for f in ks.frames] == [2]
    assert ks.offer(_kf([1.0, 0.0], index=3))
    assert ks.offer(_kf([0.0, 0.0], yaw_deg=30.0, index=4))  # a new view is new too
    assert len(ks.frames) == 3
    # full: a frame farther from the others than the weakest member replaces it
    assert ks.offer(_kf([1.0, 1.0], index=5))
    assert len(ks.frames) == 3 and 5 in [f.index for f in ks.frames]
    # a naive check of the novelty: the minimum of the distances
    d = [ks.distance(torch.tensor([0.5, 0.5]), torch.eye(3), f) for f in ks.frames]
    assert ks.novelty(torch.tensor([0.5, 0.5]), torch.eye(3)) == pytest.approx(min(d))


def test_crop_keyframe_shifts_the_principal_point():
    depth = torch.arange(48 * 64, dtype=torch.float32).reshape(48, 64)
    K = torch.tensor([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])
    kf = crop_keyframe(depth, K, (10, 5, 30, 20), look_at_head(0.6), torch.zeros(2), 7, 0)
    assert kf.depth.shape == (15, 20) and kf.depth[0, 0] == depth[5, 10]
    assert kf.K[0, 2] == 22 and kf.K[1, 2] == 19
    # a pixel projects to the same depth sample in the crop and in the full image
    p = torch.tensor([0.01, -0.02, 0.6])
    u, v = (K @ p / p[2])[:2]
    uc, vc = (kf.K @ p / p[2])[:2]
    assert float(u - uc) == pytest.approx(10) and float(v - vc) == pytest.approx(5)


def _render_depth(vertices_cam, rig, intr):
    from torchface.render.offscreen import SurfaceRenderer

    with SurfaceRenderer(intr) as r:
        n = rig.normals(vertices_cam)
        out = r.render(vertices_cam.double().numpy(), n.double().numpy(), rig.triangles.numpy())
    depth = np.zeros((intr.height, intr.width), np.float32)
    x0, y0, x1, y1 = out.box
    depth[y0:y1, x0:x1] = out.depth
    return torch.from_numpy(depth)


def _need_renderer():
    from torchface.render.offscreen import import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")


def _person_keyframes(rig, seen, x):
    """Three keyframes (yaw -20, 0, 20 degrees, 0.6 m) of the mesh ``seen`` (V, 3), tracked at
    weights ``x`` with a slightly wrong pose (the per-keyframe correction takes it up), and the
    true poses."""
    _need_renderer()
    intr = Intrinsics.kinect_v1()
    K = intr.K(torch.float32)
    model = ExpressionModel.from_rig(rig)
    frames, truth = [], []
    for i, yaw in enumerate((-20.0, 0.0, 20.0)):
        R = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(yaw), 0.0]]))[0]
        head = look_at_head(0.6)
        pose = Rigid(head.rotation @ R, head.translation)
        depth = _render_depth(pose.apply(seen), rig, intr)
        off = Rigid(pose.rotation, pose.translation + torch.tensor([0.002, -0.001, 0.0]))
        box = face_box(model, Rigid(off.rotation[None], off.translation[None]), x[None], K)
        truth.append(pose)
        frames.append(
            crop_keyframe(depth, K, (box[0] - 16, box[1] - 16, box[2] + 16, box[3] + 16), off, x, i, 0)
        )
    return frames, truth


_TRUE_IDENTITY = torch.tensor([1.0, -0.8, 0.6, 0.5, -0.5, 0.4, -0.3, 0.3])


def test_identity_fit_recovers_a_person_from_noise_free_depth(rig):
    basis = head_frame_basis(rig)
    true = _TRUE_IDENTITY[: basis.shape[0]]
    person = rig.neutral + torch.einsum("j,jvc->vc", true, basis)
    model = ExpressionModel.from_rig(rig)
    frames, truth = _person_keyframes(rig, person, rig.zeros())
    ad = OnlineAdaptation(rig)
    fit = fit_identity(
        model,
        identity_model(model, basis),
        ad.neutral_of,
        frames,
        torch.zeros(basis.shape[0]),
        IdentityOptions(iterations=6, row_correlation=1.0, sigma_m=1e-4, final_rms=True),
    )
    # the surface as the camera sees it, each keyframe at its corrected pose, against the truth
    face = rig.regions["face"]
    est = ad.neutral_of(fit.coeffs.float())[0]
    before, after = [], []
    for kf, c, pose in zip(frames, fit.corrections, truth):
        seen = pose.apply(person)[face]
        before.append(float((kf.cam_from_head[0].apply(rig.neutral)[face] - seen).norm(dim=-1).median()))
        after.append(float((c.compose(kf.cam_from_head)[0].apply(est)[face] - seen).norm(dim=-1).median()))
    # a fraction of a pixel's footprint (1.1 mm at 0.6 m): the projective pairs' own bias
    assert max(after) < 0.35e-3 and min(before) > 2e-3
    assert fit.rms_m[-1] < 0.5 * fit.rms_m[0]


def test_an_expression_the_template_gets_wrong_is_not_learnt_as_the_persons_face(rig):
    # the person opens the jaw further than the template's shape at the same weight: the extra
    # displacement is not identity, and rows where the expression moves the face are trusted less
    basis = head_frame_basis(rig)
    true = _TRUE_IDENTITY[: basis.shape[0]]
    person = rig.neutral + torch.einsum("j,jvc->vc", true, basis)
    j = int(rig.deltas.norm(dim=-1).amax(-1).argmax())  # the shape that moves the face most
    x = rig.zeros()
    x[j] = 0.8
    frames, _ = _person_keyframes(rig, person + 1.5 * 0.8 * rig.deltas[j], x)
    model = ExpressionModel.from_rig(rig)
    ad = OnlineAdaptation(rig)
    face = rig.regions["face"]
    err = {}
    for u in (0.0, 1.0):
        opts = IdentityOptions(
            iterations=6, row_correlation=1.0, sigma_m=1e-3, expression_uncertainty=u, skip_regions=[]
        )
        fit = fit_identity(
            model, identity_model(model, basis), ad.neutral_of, frames, torch.zeros(basis.shape[0]), opts
        )
        est = ad.neutral_of(fit.coeffs.float())[0]
        err[u] = float((est - person)[face].norm(dim=-1).median())
    assert err[1.0] < 0.5 * err[0.0]


def test_an_exact_rig_is_left_as_it_is_and_another_face_is_adapted(rig):
    _need_renderer()
    intr = Intrinsics.kinect_v1()
    K = intr.K(torch.float32)
    basis = head_frame_basis(rig)
    person = rig.neutral + torch.einsum("j,jvc->vc", _TRUE_IDENTITY[: basis.shape[0]], basis)
    gen = torch.Generator().manual_seed(0)
    for seen, other in ((rig.neutral, False), (person, True)):
        # the fit's noise model as the depth's (independent rows of 1.5 mm): the evidence of the
        # exact rig is then chi-square distributed, a wrongly scaled statistic would cross the line
        ident = IdentityOptions(row_correlation=1.0, sigma_m=0.0015)
        ad = OnlineAdaptation(rig, AdaptOptions(min_keyframes=3, interval=1, identity=ident))
        for i, yaw in enumerate((-25.0, 0.0, 25.0)):
            R = axis_angle_to_matrix(torch.tensor([[0.0, math.radians(yaw), 0.0]]))[0]
            head = look_at_head(0.6)
            pose = Rigid(head.rotation @ R, head.translation)
            depth = _render_depth(pose.apply(seen), rig, intr)
            # depth noise as a Kinect's at 0.6 m: the exact rig's fit moves by it, and must not adapt
            noisy = torch.where(depth > 0, depth + 0.0015 * torch.randn(depth.shape, generator=gen), depth)
            assert ad.offer(i, noisy, K, pose, rig.zeros())
        rec = ad.update(2)
        assert rec["applied"] is other and (rec["evidence"] >= rec["evidence_needed"]) is other
        assert ad.rig().meta["adaptation"]["updates"] == int(other)
        moved = float((ad.rig().neutral - rig.neutral).norm(dim=-1).max())
        assert moved > 2e-3 if other else moved == 0.0


def test_the_evidence_is_chi_square_where_the_template_is_exact_and_its_quantile_is_scipys():
    from scipy.stats import chi2

    from torchface.adaptation.identity import chi2_quantile, evidence

    gen = torch.Generator().manual_seed(3)
    k = 10
    Q, _ = torch.linalg.qr(torch.randn(k, k, generator=gen, dtype=torch.float64))
    lam = torch.logspace(-2, 3, k, dtype=torch.float64)  # directions the depth barely sees, and well
    F = Q @ torch.diag(lam) @ Q.T
    # the depth's own estimate where the truth is the template: y_ml ~ N(0, F^-1); the fit's is
    # the MAP under the N(0, I) prior, (I + F) y = F y_ml
    L = torch.linalg.cholesky(torch.linalg.inv(F))
    stats = []
    for _ in range(4000):
        y_ml = L @ torch.randn(k, generator=gen, dtype=torch.float64)
        y = torch.linalg.solve(torch.eye(k, dtype=torch.float64) + F, F @ y_ml)
        shown, dof = evidence(y, F)
        stats.append(shown)
    s = np.array(stats)
    assert dof == k and abs(s.mean() - k) < 0.05 * k and abs(s.var() - 2 * k) < 0.15 * 2 * k
    # the shrunken y F y would fall short of chi-square: the statistic is not that
    assert float((y @ F @ y) / shown) < 1.0
    assert 0.0003 < float((s > chi2_quantile(0.999, k)).mean()) < 0.003
    for dof in (3, 8, 10, 30, 60, 200):
        for p in (0.95, 0.999):
            assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=0.02 if dof < 8 else 0.01)


def test_online_adaptation_updates_only_with_new_keyframes_and_keeps_the_rig_layout(rig):
    ad = OnlineAdaptation(rig, AdaptOptions(min_keyframes=1, interval=1))
    assert not ad.due(0)
    depth = torch.zeros(480, 640)
    K = Intrinsics.kinect_v1().K(torch.float32)
    assert ad.offer(0, depth, K, look_at_head(0.6), rig.zeros())
    assert ad.due(0)
    rec = ad.update(0)  # no depth: no rows, no evidence against the template, which stays
    assert rec["rows"] == 0 and rec["evidence"] == 0 and not rec["applied"] and not ad.due(1)
    out = ad.rig()
    assert out.names == rig.names and out.triangles.shape == rig.triangles.shape
    assert torch.allclose(out.neutral, rig.neutral) and out.meta["adaptation"]["updates"] == 0


def test_align_head_frame_undoes_a_rigid_offset_and_moves_the_shapes_with_it(rig):
    from dataclasses import replace

    from torchface.adaptation.basis import align_head_frame

    R = axis_angle_to_matrix(torch.tensor([[0.05, -0.12, 0.03]], dtype=torch.float64))[0]
    t = torch.tensor([0.004, -0.008, 0.006], dtype=torch.float64)
    moved = replace(
        rig,
        neutral=(rig.neutral.double() @ R.T + t).float(),
        deltas=(rig.deltas.double() @ R.T).float(),
        identity=(rig.identity.double() @ R.T).float(),
    )
    back, R_h, t_h = align_head_frame(moved, rig)
    assert torch.allclose(R_h, R.T, atol=1e-5) and torch.allclose(back.neutral, rig.neutral, atol=2e-6)
    assert torch.allclose(back.deltas, rig.deltas, atol=2e-6)
    assert torch.allclose(back.identity, rig.identity, atol=2e-6)
    # a person's other shape is aligned on the rigid region only, and a proper rotation
    other = rig.with_identity(torch.full((rig.identity.shape[0],), 0.8))
    _, R_o, _ = align_head_frame(other, rig)
    assert float(torch.det(R_o)) == pytest.approx(1.0)
    with pytest.raises(RigError, match="not one mesh"):
        align_head_frame(rig, make_tiny_rig())


def test_data_rows_leave_out_named_regions_and_vertices_an_expression_moves_far(rig):
    from torchface.adaptation.identity import data_rows

    model = ExpressionModel.from_rig(rig)
    rows = data_rows(model, rig.regions, ["mouth"], max_expression_m=0.003)
    idx = model.index.numpy()
    reach = np.zeros(len(idx))
    for d in rig.deltas.numpy():  # shape by shape, in numpy
        reach = np.maximum(reach, np.linalg.norm(d[idx], axis=-1))
    np.testing.assert_array_equal(rows.numpy(), ~rig.regions["mouth"].numpy()[idx] & (reach <= 0.003))
    assert 0 < int(rows.sum()) < rows.numel()


def test_a_calibrated_rig_weighs_the_depth_as_its_own_setting_says(rig):
    from dataclasses import replace

    from torchface.adaptation.identity import IdentityOptions

    opts = AdaptOptions(identity=IdentityOptions(row_correlation=5.0, calibrated_row_correlation=30.0))
    assert OnlineAdaptation(rig, opts).options.identity.row_correlation == 5.0
    user = replace(rig, meta={**rig.meta, "calibration": {"scans": ["neutral"]}})
    assert OnlineAdaptation(user, opts).options.identity.row_correlation == 30.0
    # and is refined from the first update, without waiting for evidence against it
    K = Intrinsics.kinect_v1().K(torch.float32)
    for r, refined in ((rig, False), (user, True)):
        ad = OnlineAdaptation(r, replace(opts, min_keyframes=1))
        ad.offer(0, torch.zeros(480, 640), K, look_at_head(0.6), rig.zeros())
        assert ad.update(0)["applied"] is refined and ad.version == int(refined)


def _with_landmarks(frames, truth, seen, rig, embedding, offset_px=(0.0, 0.0)):
    """The keyframes carrying the landmarks of the mesh ``seen`` (V, 3) at the true poses: its
    embedding points projected (full-image pixels, then into each crop), shifted by ``offset_px``
    (a colour image registered to the depth only approximately)."""
    from dataclasses import replace as dc_replace

    K = Intrinsics.kinect_v1().K(torch.float64)
    pts = torch.from_numpy(embedding.points(seen.double().numpy()))
    out = []
    for kf, pose in zip(frames, truth):
        X = pts @ pose.rotation.double().T + pose.translation.double()
        uv = (X @ K.T)[:, :2] / X[:, 2:] + torch.tensor(offset_px, dtype=torch.float64)
        # the crop's origin: the principal point's shift (``crop_keyframe``)
        origin = torch.stack((K[0, 2] - kf.K[0, 2].double(), K[1, 2] - kf.K[1, 2].double()))
        weight = torch.ones(uv.shape[0])
        out.append(dc_replace(kf, landmarks=(uv - origin).float(), landmark_weight=weight))
    return out


def test_landmark_rows_of_the_identity_fit_are_the_derivatives_of_their_residuals(rig):
    from torchface.adaptation.identity import LandmarkPoints, _landmark_rows
    from torchface.landmarks.embedding import embedding_for
    from torchface.registration.options import LandmarkOptions

    emb = embedding_for(rig, make=False)
    basis = head_frame_basis(rig)
    ad = OnlineAdaptation(rig)
    lopt = LandmarkOptions(robust="none", outlier_px=1e6)
    pts = LandmarkPoints.of(rig, emb, basis, lopt)
    x = rig.zeros()
    x[int(rig.deltas.norm(dim=-1).amax(-1).argmax())] = 0.5  # an expression moves the points too
    pose = look_at_head(0.6)
    kf = crop_keyframe(
        torch.zeros(480, 640), Intrinsics.kinect_v1().K(torch.float32), (100, 50, 500, 400), pose, x, 0, 0
    )
    seen = rig.neutral + torch.einsum("j,jvc->vc", _TRUE_IDENTITY[: basis.shape[0]], basis)
    (kf,) = _with_landmarks([kf], [pose], seen, rig, emb)
    opt = IdentityOptions(landmark_row_correlation=1.0, expression_uncertainty=0.0)
    zero = torch.zeros(2, dtype=torch.float64)

    def rows(y, p=kf.cam_from_head):
        N, n = ad.neutral_of(y.float())
        got = _landmark_rows(pts.at(N, n), pts, kf, p, x[None], zero, opt)
        assert got is not None
        return got

    y = torch.zeros(basis.shape[0], dtype=torch.float64)
    r, w, A_y, d, X, axis = rows(y)
    assert bool((w > 0).all()) and bool((axis[0::2] == 0).all()) and bool((axis[1::2] == 1).all())
    # the identity columns against central differences of the residuals (steps of half a unit:
    # the points are float32 pixels, and only the projection makes the residuals non-linear)
    for j in range(basis.shape[0]):
        e = torch.zeros_like(y)
        e[j] = 0.5
        fd = (rows(y + e)[0] - rows(y - e)[0]) / 1.0
        assert torch.allclose(A_y[:, j], fd, rtol=1e-2, atol=5e-3 * float(fd.abs().max()))
    # the pose columns: a small rotation about the face's centre and a translation, applied to the pose
    from torchface.adaptation.identity import _increment
    from torchface.registration.terms.base import pose_columns

    center = X.mean(0)
    A_p = pose_columns(X, center, d).double()
    for c in range(6):
        dp = torch.zeros(6, dtype=torch.float64)
        dp[c] = 1e-4
        plus = rows(y, _increment(dp, center).compose(kf.cam_from_head))[0]
        minus = rows(y, _increment(-dp, center).compose(kf.cam_from_head))[0]
        fd = (plus - minus) / 2e-4
        assert torch.allclose(A_p[:, c], fd, rtol=1e-2, atol=1e-2 * float(fd.abs().max()))


def test_landmarks_settle_the_identity_the_depth_leaves_open(rig):
    # depth of the nose alone leaves most of the face to the prior; the landmarks (lids, lips,
    # brows, ...) see it, through a colour image registered 3 px off (the offset is eliminated)
    from torchface.adaptation.identity import LandmarkPoints
    from torchface.landmarks.embedding import embedding_for
    from torchface.registration.options import LandmarkOptions

    emb = embedding_for(rig, make=False)
    basis = head_frame_basis(rig)
    true = _TRUE_IDENTITY[: basis.shape[0]]
    person = rig.neutral + torch.einsum("j,jvc->vc", true, basis)
    model = ExpressionModel.from_rig(rig)
    frames, truth = _person_keyframes(rig, person, rig.zeros())
    frames = _with_landmarks(frames, truth, person, rig, emb, offset_px=(3.0, -2.0))
    nose = rig.regions["nose"][model.index]
    ad = OnlineAdaptation(rig)
    pts = LandmarkPoints.of(rig, emb, basis, LandmarkOptions())
    face = rig.regions["face"]
    err = {}
    for rho in (0.0, 1.0):
        opts = IdentityOptions(iterations=6, row_correlation=1.0, sigma_m=1e-3, landmark_row_correlation=rho)
        fit = fit_identity(
            model, identity_model(model, basis), ad.neutral_of, frames, torch.zeros(basis.shape[0]),
            opts, rows=nose, landmarks=pts,
        )  # fmt: skip
        assert (fit.landmark_rows > 0) is (rho > 0)
        est = ad.neutral_of(fit.coeffs.float())[0]
        err[rho] = float((est - person)[face].norm(dim=-1).median())
    assert err[1.0] < 0.3 * err[0.0] and err[1.0] < 0.3e-3


def test_landmarks_join_the_identity_fit_only_once_the_depth_has_shown_another_face(rig):
    # landmarks 4 px off on the lips (a landmarker's bias) do not make an exact rig adapt: the
    # decision is the depth's, and the landmarks join the fit only after it
    from torchface.landmarks.embedding import embedding_for
    from torchface.registration.options import LandmarkOptions

    _need_renderer()
    emb = embedding_for(rig, make=False)
    basis = head_frame_basis(rig)
    person = rig.neutral + torch.einsum("j,jvc->vc", _TRUE_IDENTITY[: basis.shape[0]], basis)
    ident = IdentityOptions(row_correlation=1.0, sigma_m=0.0015, landmark_row_correlation=300.0)
    for seen, other in ((rig.neutral, False), (person, True)):
        frames, truth = _person_keyframes(rig, seen, rig.zeros())
        frames = _with_landmarks(frames, truth, seen, rig, emb)
        ad = OnlineAdaptation(rig, AdaptOptions(min_keyframes=3, interval=1, identity=ident))
        ad.use_landmarks(emb, LandmarkOptions())
        mouth = torch.as_tensor(np.concatenate([emb.groups[g] for g in ("lips_outer", "lips_inner")]))
        for f in frames:
            bias = torch.zeros_like(f.landmarks)
            bias[mouth, 1] = 4.0
            ad.keyframes.frames.append(replace(f, landmarks=f.landmarks + bias))
        ad._new = 3
        first = ad.update(2)
        assert first["landmark_rows"] == 0 and first["applied"] is other
        ad._new = 1
        second = ad.update(3)
        assert (second["landmark_rows"] > 0) is other and second["applied"] is other
        if not other:
            assert torch.equal(ad.rig().neutral, rig.neutral)


def test_the_eliminated_step_is_the_joint_solve_of_the_dense_normal_equations():
    # the coefficients couple the keyframes, no keyframe couples another: eliminating each
    # keyframe's block (Schur complement) must give the dense joint system's solution
    from torchface.adaptation.identity import eliminated_step

    gen = torch.Generator().manual_seed(5)
    k, P = 5, 8
    present = [True, False, True, True]  # a keyframe without rows has no block
    n = k + P * sum(present)
    # the joint normal equations' structure: keyframe f's rows touch y and its own columns only
    A = torch.zeros(n, n, dtype=torch.float64)
    starts = [k + P * i for i in range(sum(present))]
    for s in starts:
        Jf = torch.randn(4 * P, k + P, generator=gen, dtype=torch.float64)
        idx = torch.cat((torch.arange(k), torch.arange(s, s + P)))
        A[idx[:, None], idx[None, :]] += Jf.T @ Jf
    A[:k, :k] += torch.eye(k, dtype=torch.float64)  # the coefficients' prior
    A += torch.diag(torch.cat((torch.zeros(k), torch.full((n - k,), 1e3))).double())  # the blocks' priors
    b = torch.randn(n, generator=gen, dtype=torch.float64)
    dense = -torch.linalg.solve(A, b)
    blocks, it = [], iter(starts)
    for p in present:
        if not p:
            blocks.append(None)
            continue
        s = next(it)
        blocks.append((A[:k, s : s + P], A[s : s + P, s : s + P], b[s : s + P]))
    dy, steps, S = eliminated_step(A[:k, :k], b[:k], blocks)
    torch.testing.assert_close(dy, dense[:k], rtol=1e-10, atol=1e-12)
    it = iter(starts)
    for p, dp in zip(present, steps):
        if not p:
            assert dp is None
            continue
        s = next(it)
        assert dp is not None
        torch.testing.assert_close(dp, dense[s : s + P], rtol=1e-10, atol=1e-12)
    # the Schur complement is the inverse of the dense inverse's coefficient block
    torch.testing.assert_close(S, torch.linalg.inv(torch.linalg.inv(A)[:k, :k]), rtol=1e-8, atol=1e-8)
