"""The landmark term: rows against autograd of the full projection, normal equations against the
dense rows, and what it brings to a fit where depth cannot see the lids.

The embeddings here are made directly (triangles of the rig in chosen regions, random
barycentric weights): the term must not depend on how an embedding was made.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
from torchface.landmarks.types import LANDMARK_COUNT, LandmarkEmbedding, Landmarks
from torchface.registration.expression import fit_expression
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionError, ExpressionOptions, LandmarkOptions
from torchface.registration.terms.base import FitState, Unknowns, jacobian, pose_columns
from torchface.registration.terms.landmarks import (
    IRIS_FIRST,
    LandmarkRig,
    LandmarkTarget,
    LandmarkTerm,
    landmark_model,
    landmark_rows,
    robust_weights,
)
from torchface.registration.view import View

K = Intrinsics.kinect_v1()
TRUTH = {"jawOpen": 0.25, "mouthSmileLeft": 0.4, "eyeBlinkLeft": 0.85, "browInnerUp": 0.3}
"""A wink: the left lid nearly closed, the right open."""


@pytest.fixture(scope="module")
def rig():
    from torchface.models import open_rig

    return open_rig("default")


# regions of the default rig -> (embedding group, triangles); lids are the eye regions without
# the eyeball, and only their part that a blink moves (the lid's edge)
PLAN = {
    "eye_left": 8,
    "eye_right": 8,
    "brow_left": 4,
    "brow_right": 4,
    "mouth": 10,
    "nose": 6,
    "contour": 4,
    "iris_left": 2,
    "iris_right": 2,
}


def make_embedding(rig, seed: int = 0) -> LandmarkEmbedding:
    """Triangles of the rig spread over each group's region, facing forward, random barycentric
    weights; ids in order (irises from ``IRIS_FIRST``)."""
    gen = torch.Generator().manual_seed(seed)
    tri = rig.triangles.long()
    n = rig.normals(rig.neutral)[tri].mean(1)
    front = n[:, 2] > 0.5  # the head frame's face looks along +z
    blink = {s: rig.deltas[rig.index(f"eyeBlink{s.title()}")].norm(dim=-1) for s in ("left", "right")}
    tris, groups, ids = [], {}, []
    next_id, next_iris = 0, IRIS_FIRST
    for group, count in PLAN.items():
        side = group.rsplit("_", 1)[-1]
        if group.startswith("eye_"):
            mask = rig.regions[group] & ~rig.regions[f"eyeball_{side}"]
            ok = mask[tri].all(1) & (blink[side][tri].min(1).values > 4e-3)
        elif group.startswith("iris_"):
            ok = rig.regions[f"eyeball_{side}"][tri].all(1)
        elif group == "contour":
            ok = rig.regions["jaw"][tri].all(1) & ~rig.regions["mouth"][tri].any(1)
        else:
            ok = rig.regions[group][tri].all(1)
        cand = (ok & front).nonzero().squeeze(-1)
        assert cand.numel() >= count, group
        pick = cand[torch.linspace(0, cand.numel() - 1, count).round().long()]
        groups[group] = np.arange(len(tris), len(tris) + count)
        tris.extend(pick.tolist())
        for _ in range(count):
            if group.startswith("iris_"):
                ids.append(next_iris)
                next_iris += 1
            else:
                ids.append(next_id)
                next_id += 1
    # a quality group across the others (as the embedding maker's ``unstable``)
    groups["unstable"] = np.array([groups["mouth"][0], groups["mouth"][1], groups["nose"][0]])
    w = torch.rand(len(tris), 3, generator=gen, dtype=torch.float64) + 0.2
    return LandmarkEmbedding(
        ids=np.asarray(ids, dtype=np.int64),
        vertices=tri[tris].numpy().astype(np.int64),
        weights=(w / w.sum(1, keepdim=True)).numpy(),
        groups=groups,
    )


@pytest.fixture(scope="module")
def embedding(rig):
    return make_embedding(rig)


def truth_weights(rig, values=TRUTH) -> torch.Tensor:
    w = torch.zeros(rig.num_shapes)
    for name, v in values.items():
        w[rig.index(name)] = v
    return w


def pose_at(yaw: float = 0.2, pitch: float = 0.1, dtype=torch.float32) -> Rigid:
    base = look_at_head(0.7, dtype)
    R = base.rotation @ axis_angle_to_matrix(torch.tensor([pitch, yaw, 0.0], dtype=dtype))
    return Rigid(R[None], base.translation[None])


def projected(
    rig, embedding: LandmarkEmbedding, weights: torch.Tensor, pose: Rigid, camera: Intrinsics = K
) -> np.ndarray:
    """The embedding's points on the rig at (weights, pose) projected: (K, 2) pixels."""
    X = embedding.points(rig.evaluate(weights).double().numpy())
    Xc = X @ pose.rotation[0].double().numpy().T + pose.translation[0].double().numpy()
    Kd = camera.K(torch.float64).numpy()
    return np.stack(
        (Kd[0, 0] * Xc[:, 0] / Xc[:, 2] + Kd[0, 2], Kd[1, 1] * Xc[:, 1] / Xc[:, 2] + Kd[1, 2]), -1
    )


def landmarks_of(embedding: LandmarkEmbedding, uv: np.ndarray, confidence: float = 1.0) -> Landmarks:
    """A landmarker's output holding ``uv`` at the embedding's ids (their centroid elsewhere: a
    landmarker gives every point)."""
    points = np.tile(uv.mean(0), (LANDMARK_COUNT, 1))
    points[embedding.ids] = uv
    return Landmarks(points, np.full(LANDMARK_COUNT, confidence), presence=0.95)


def blank_images(dtype=torch.float64) -> FrameImages:
    depth = torch.zeros(K.height, K.width)
    color = np.zeros((K.height, K.width, 3), np.uint8)
    return FrameImages.prepare(depth, color, K.K(), dtype=dtype)


# ------------------------------------------------------------------ the rows


@pytest.mark.parametrize("seed", [0, 1])
def test_rows_are_the_jacobian_of_the_projected_rig_points(rig, embedding, seed: int) -> None:
    """Weight and pose columns and the residual at the linearisation point against autograd of
    pi(R p_k(x) + t) - u_k, p_k taken from the full rig (not the point model), all in float64."""
    rig64 = rig.to(torch.float64)
    model = landmark_model(rig64, embedding, torch.float64)
    pose = pose_at(dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    m = rig.num_shapes
    x = 0.5 * torch.rand(1, m, generator=gen, dtype=torch.float64)
    Kd = K.K(torch.float64)[None]
    obs = torch.from_numpy(projected(rig, embedding, truth_weights(rig), pose))[None]
    obs = obs + torch.randn(obs.shape, generator=gen, dtype=torch.float64)
    opt = LandmarkOptions(back_facing=True, outlier_px=1e4)
    target = LandmarkTarget(model, obs, torch.ones(obs.shape[:2], dtype=torch.float64), opt)
    view = View.of(model, pose, x, Kd)
    rows, res = landmark_rows(target, view, Kd)
    assert bool(res.kept.all())
    c = view.X.mean(1)
    A = torch.cat((jacobian(model, pose, rows), pose_columns(rows.points, c, rows.directions)), -1)[0]
    V = torch.as_tensor(embedding.vertices)
    W = torch.as_tensor(embedding.weights)

    def residual(z: torch.Tensor) -> torch.Tensor:
        # the rig's blended vertices (only those of the landmarks' triangles), then their points
        verts = rig64.neutral[V] + torch.einsum("s,svjc->vjc", z[:m], rig64.deltas[:, V])
        P = torch.einsum("kj,kjc->kc", W, verts)
        X = P @ pose.rotation[0].mT + pose.translation[0]
        X = (X - c) @ axis_angle_to_matrix(z[m : m + 3]).mT + c + z[m + 3 :]  # the pose increment
        uv = torch.stack(
            (Kd[0, 0, 0] * X[:, 0] / X[:, 2] + Kd[0, 0, 2], Kd[0, 1, 1] * X[:, 1] / X[:, 2] + Kd[0, 1, 2]), -1
        )
        return (uv - obs[0]).reshape(-1)  # u, v of landmark 0, then of landmark 1, ...

    z0 = torch.cat((x[0], torch.zeros(6, dtype=torch.float64)))
    J = torch.func.jacfwd(residual)(z0)
    torch.testing.assert_close(A, J, rtol=1e-8, atol=1e-8)
    torch.testing.assert_close(A[:, :m] @ x[0] - rows.b[0], residual(z0), rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("offset_px", [0.0, 3.0], ids=["no-offset", "offset"])
@pytest.mark.parametrize("joint", [False, True])
def test_normal_equations_equal_the_dense_rows(rig, embedding, joint: bool, offset_px: float) -> None:
    """Over the kept rows only (an outlier and a zero-weight landmark among them at weight 0),
    the term's normal equations equal those of the dense rows with the pose columns; with the
    shared offset, those of the dense rows with two more columns (the offset's u and v) and its
    prior, the offset eliminated by the Schur complement."""
    from torchface.solvers.terms import gauss_newton_system

    rig64 = rig.to(torch.float64)
    model = ExpressionModel.from_rig(rig64, ExpressionOptions(max_vertices=300)).to(torch.float64)
    pose = pose_at(dtype=torch.float64)
    x = truth_weights(rig).double()[None] * 0.7
    points = landmark_model(rig64, embedding, torch.float64)
    obs = torch.from_numpy(projected(rig, embedding, truth_weights(rig), pose))[None]
    obs[0, 3] += 40.0
    weight = torch.rand(obs.shape[:2], generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    weight[0, 5] = 0.0
    target = LandmarkTarget(points, obs, weight, LandmarkOptions(offset_px=offset_px))
    images = blank_images()
    view = View.of(model, pose, x, images.K)
    unknowns = Unknowns(rig.num_shapes, joint)
    center = view.X.mean(1)
    opt = ExpressionOptions(max_vertices=300)
    state = FitState(model, images, opt, pose, x, view, unknowns, center, x.new_zeros(1, 6), True, False)
    term = LandmarkTerm(target)
    got = term.normal_equations(state)
    rows = term.rows(state)
    J = jacobian(model, pose, rows)
    if joint:
        J = torch.cat((J, pose_columns(rows.points, center, rows.directions)), -1)
    P = J.shape[-1]
    if offset_px > 0:
        E = torch.zeros(1, J.shape[1], 2, dtype=J.dtype)
        E[0, 0::2, 0] = E[0, 1::2, 1] = 1.0  # r_n + delta_u (u rows), r_n + delta_v (v rows)
        J = torch.cat((J, E), -1)
    z = torch.cat((state.z, state.z.new_zeros(1, J.shape[-1] - P)), -1)  # the offset's start: 0
    ref = gauss_newton_system((J @ z[0]) - rows.b, J, rows.weight)
    if offset_px > 0:
        H, g = ref.hessian[0], ref.gradient[0]
        Hdd = H[P:, P:] + torch.eye(2, dtype=H.dtype) / offset_px**2
        Hzd = H[:P, P:]
        ref = type(ref)(
            (H[:P, :P] - Hzd @ torch.linalg.solve(Hdd, Hzd.T))[None],
            (g[:P] - Hzd @ torch.linalg.solve(Hdd, g[P:]))[None],
            ref.cost - 0.5 * g[P:] @ torch.linalg.solve(Hdd, g[P:]),
        )
    kept = rows.weight > 0
    assert not bool(kept[0, 6:8].any()) and not bool(kept[0, 10:12].any())  # the outlier, the zero weight
    assert int(kept.sum()) > 60
    torch.testing.assert_close(got.hessian, ref.hessian, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got.gradient, ref.gradient, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(got.cost, ref.cost, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("joint", [False, True])
def test_rows_on_their_own_points_stack_with_the_subsamples(rig, embedding, joint: bool) -> None:
    """``stacked_normal_equations`` of the geometry term (the subsample's rows) and a landmark
    term without the offset (rows on the landmarks' own point model: a product of their own)
    equal the sum of each term's normal equations built alone, and each term's statistics
    are those of its own rows, in float64."""
    from torchface.registration.terms.base import stacked_normal_equations
    from torchface.registration.terms.geometry import GeometryTerm

    rig64 = rig.to(torch.float64)
    opt = ExpressionOptions(max_vertices=300, max_distance_m=0.5)
    model = ExpressionModel.from_rig(rig64, opt).to(torch.float64)
    pose = pose_at(dtype=torch.float64)
    x = truth_weights(rig).double()[None] * 0.7
    points = landmark_model(rig64, embedding, torch.float64)
    obs = torch.from_numpy(projected(rig, embedding, truth_weights(rig), pose))[None] + 1.5
    target = LandmarkTarget(
        points, obs, torch.ones(obs.shape[:2], dtype=torch.float64), LandmarkOptions(offset_px=0.0)
    )
    view = View.of(model, pose, x, blank_images().K)
    # a wall at the face's depth: the vertices facing the camera find it within the gate
    depth = torch.full((K.height, K.width), float(view.X[..., 2].median()))
    images = FrameImages.prepare(
        depth, np.zeros((K.height, K.width, 3), np.uint8), K.K(), dtype=torch.float64
    )
    unknowns = Unknowns(rig.num_shapes, joint)
    state = FitState(
        model, images, opt, pose, x, view, unknowns, view.X.mean(1), x.new_zeros(1, 6), True, False
    )
    terms = (GeometryTerm(), LandmarkTerm(target))
    got = stacked_normal_equations(terms, state)
    alone = (GeometryTerm(), LandmarkTerm(target))
    ref = alone[0].normal_equations(state) + alone[1].normal_equations(state)
    for term, own in zip(terms, alone):
        assert own.accepted is not None and float(own.accepted[0]) > 0.2
        for a, b in zip(term.rms(x), own.rms(x)):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-15)
    torch.testing.assert_close(got.hessian, ref.hessian, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(got.gradient, ref.gradient, rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(got.cost, ref.cost, rtol=1e-12, atol=1e-12)


def test_landmark_model_is_the_barycentric_point_of_the_rig(rig, embedding) -> None:
    model = landmark_model(rig.to(torch.float64), embedding, torch.float64)
    x = torch.rand(2, rig.num_shapes, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    ref = embedding.points(rig.to(torch.float64).evaluate(x).numpy())
    np.testing.assert_allclose(model.vertices(x).numpy(), ref, rtol=0, atol=1e-12)


def test_robust_weights() -> None:
    e = torch.tensor([0.0, 2.0, 5.0, 40.0])
    gm = robust_weights(e, LandmarkOptions(robust_scale_px=5.0))
    torch.testing.assert_close(gm, torch.tensor([1.0, (25 / 29) ** 2, 0.25, (25 / 1625) ** 2]))
    hub = robust_weights(e, LandmarkOptions(robust="huber", robust_scale_px=5.0))
    torch.testing.assert_close(hub, torch.tensor([1.0, 1.0, 1.0, 0.125]))
    assert torch.equal(robust_weights(e, LandmarkOptions(robust="none")), torch.ones(4))


# ------------------------------------------------------------------ the observation


def test_groups_irises_and_confidence_weigh_the_landmarks(rig, embedding) -> None:
    opt = LandmarkOptions()
    lr = LandmarkRig.of(rig, embedding, opt)
    g = embedding.groups
    assert bool((lr.prior[g["contour"]] == 0).all())  # silhouette points: left out by default
    assert bool((lr.prior[g["eye_left"]] == 1).all()) and bool((lr.prior[g["nose"][1:]] == 1).all())
    assert bool((lr.prior[g["unstable"]] == 0.25).all())
    # the default rig's eyes turn (eyeLook* move the eyeballs): irises on under ``auto``
    iris = torch.as_tensor(np.concatenate((g["iris_left"], g["iris_right"])))
    assert bool((lr.prior[iris] == 1).all())
    assert bool((LandmarkRig.of(rig, embedding, replace(opt, irises="off")).prior[iris] == 0).all())
    fixed_eyes = replace(
        rig, deltas=rig.deltas * ~(rig.regions["eyeball_left"] | rig.regions["eyeball_right"])[:, None]
    )
    assert bool((LandmarkRig.of(fixed_eyes, embedding, opt).prior[iris] == 0).all())
    assert bool((LandmarkRig.of(fixed_eyes, embedding, replace(opt, irises="on")).prior[iris] == 1).all())
    # a point's weight: the product over the listed groups it is in
    groups = {"mouth": 0.5, "unstable": 0.25, "no_such_group": 0.0}
    weighed = LandmarkRig.of(rig, embedding, replace(opt, groups=groups)).prior
    assert bool((weighed[g["mouth"][2:]] == 0.5).all()) and bool((weighed[g["mouth"][:2]] == 0.125).all())
    assert float(weighed[g["nose"][0]]) == 0.25 and bool((weighed[g["contour"]] == 1).all())

    uv = projected(rig, embedding, truth_weights(rig), pose_at())
    lm = landmarks_of(embedding, uv, confidence=0.8)
    t = lr.observe(lm)
    assert t is not None and t.points.shape == (1, len(embedding.ids), 2)
    torch.testing.assert_close(t.weight[0], 0.8 * lr.prior)
    conf = lm.confidence.copy()
    conf[embedding.ids[0]] = 0.1
    low = LandmarkRig.of(rig, embedding, replace(opt, min_confidence=0.5)).observe(
        replace(lm, confidence=conf)
    )
    assert low is not None and float(low.weight[0, 0]) == 0.0 and float(low.weight[0, 1]) > 0
    assert lr.observe(None) is None
    assert lr.observe(replace(lm, presence=0.2)) is None  # under min_presence: no face to trust


def test_back_facing_landmarks_are_not_offered(rig, embedding) -> None:
    model = landmark_model(rig, embedding)
    pose = pose_at(yaw=1.4)  # 80 degrees: the far half of the face looks away
    uv = torch.from_numpy(projected(rig, embedding, rig.zeros(), pose)).float()[None]
    target = LandmarkTarget(model, uv, torch.ones(uv.shape[:2]))
    view = View.of(model, pose, rig.zeros(1), K.K()[None])
    facing = (view.X * view.n_cam).sum(-1) < 0
    assert 0 < int(facing.sum()) < facing.numel()
    _, res = landmark_rows(target, view, K.K()[None])
    assert torch.equal(res.offered, facing)
    _, both = landmark_rows(replace(target, options=LandmarkOptions(back_facing=True)), view, K.K()[None])
    assert bool(both.offered.all())


def test_options_are_checked() -> None:
    with pytest.raises(ExpressionError, match="landmarks.sigma_px: expected > 0"):
        LandmarkOptions(sigma_px=0)
    with pytest.raises(ExpressionError, match="landmarks.robust: expected one of"):
        LandmarkOptions(robust="cauchy")  # type: ignore[arg-type]
    with pytest.raises(ExpressionError, match="landmarks.groups.lips"):
        LandmarkOptions(groups={"lips": 2.0})


def test_target_shapes_are_checked(rig, embedding) -> None:
    model = landmark_model(rig, embedding)
    Kp = len(embedding.ids)
    with pytest.raises(ExpressionError, match=f"expected points \\(B, {Kp}, 2\\)"):
        LandmarkTarget(model, torch.zeros(1, Kp, 3), torch.ones(1, Kp))
    bad = replace(embedding, vertices=embedding.vertices + rig.num_vertices)
    with pytest.raises(ExpressionError, match="vertex indices outside"):
        landmark_model(rig, bad)


# ------------------------------------------------------------------ fits where depth cannot see the lids


@pytest.fixture(scope="module")
def wink(rig):
    from torchface.render.offscreen import import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"renders: needs the 'render' extra ({e})")
    return (*render_wink(rig), ExpressionModel.from_rig(rig, ExpressionOptions()))


def render_wink(rig):
    """A wink rendered, the depth cut out wherever a lid is, open or closed (every vertex a
    blink moves by over 0.5 mm, 3 px around it): no depth on the lids."""
    from torchface.render.offscreen import Renderer

    pose = pose_at()
    truth = truth_weights(rig)
    with Renderer(K) as r:
        out = r.render_rig(rig, truth, pose[0])
    depth = torch.from_numpy(out.depth).clone()
    lids = (rig.deltas[rig.index("eyeBlinkLeft")].norm(dim=-1) > 5e-4) | (
        rig.deltas[rig.index("eyeBlinkRight")].norm(dim=-1) > 5e-4
    )
    for w in (truth, rig.zeros(), truth_weights(rig, {"eyeBlinkLeft": 1.0, "eyeBlinkRight": 1.0})):
        X = pose[0].apply(rig.evaluate(w))[lids]
        u = (K.fx * X[:, 0] / X[:, 2] + K.cx).round().long()
        v = (K.fy * X[:, 1] / X[:, 2] + K.cy).round().long()
        for du in range(-3, 4):
            for dv in range(-3, 4):
                depth[(v + dv).clamp(0, K.height - 1), (u + du).clamp(0, K.width - 1)] = 0.0
    images = FrameImages.prepare(depth, torch.from_numpy(out.color), K.K())
    return pose, truth, images


class Ridge:
    """A weak Gaussian prior on the weights, ``lam / 2 |x|^2``, standing in for the animation
    prior: on a few lid points the rig's eye shapes are nearly collinear (blink against squint
    plus wide plus a downward look), and neither data term tells them apart."""

    n = 0

    def __init__(self, lam: float = 0.3) -> None:
        self.lam = lam

    def gauss_newton_terms(self, x: torch.Tensor, history: torch.Tensor):
        B, m = x.shape
        H = self.lam * torch.eye(m, dtype=x.dtype).expand(B, m, m)
        return H, self.lam * x, 0.5 * self.lam * (x * x).sum(-1)


def wink_fit(rig, embedding, wink, landmarks: Landmarks | None, lopt: LandmarkOptions | None = None):
    pose, truth, images, model = wink
    opt = ExpressionOptions(use_texture=False, outer_iterations=3)
    x0 = truth.clone()
    for name in ("eyeBlinkLeft", "eyeBlinkRight"):
        x0[rig.index(name)] = 0.0
    target = LandmarkRig.of(rig, embedding, lopt or LandmarkOptions()).observe(landmarks)
    history = x0.new_zeros(1, 0, rig.num_shapes)
    return fit_expression(
        model, images, pose, x0[None], opt, landmarks=target, prior=Ridge(), history=history
    )


def noisy_landmarks(rig, embedding, wink, sigma_px: float = 0.5, seed: int = 0) -> np.ndarray:
    pose, truth = wink[:2]
    uv = projected(rig, embedding, truth, pose)
    return uv + sigma_px * np.random.default_rng(seed).standard_normal(uv.shape)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_landmarks_recover_a_wink_depth_cannot_see(rig, embedding, wink, seed: int) -> None:
    """From the truth with both blinks at 0, landmarks with 0.5 px noise: the left blink is
    found, the right eye stays open, and the lids' vertices land near the truth's."""
    truth = wink[1]
    left, right = rig.index("eyeBlinkLeft"), rig.index("eyeBlinkRight")
    without = wink_fit(rig, embedding, wink, None)
    lm = landmarks_of(embedding, noisy_landmarks(rig, embedding, wink, seed=seed))
    with_ = wink_fit(rig, embedding, wink, lm)
    assert float(without.weights[0, left]) < 0.2  # depth alone: the lid stays where it started
    assert abs(float(with_.weights[0, left]) - TRUTH["eyeBlinkLeft"]) < 0.1
    assert float(with_.weights[0, right]) < 0.1  # a wink stays a wink

    def lid_error(x: torch.Tensor) -> float:
        eyes = rig.regions["eye_left"] | rig.regions["eye_right"]
        return float((rig.evaluate(x) - rig.evaluate(truth)).norm(dim=-1)[eyes].max())

    assert lid_error(with_.weights[0]) < 1.5e-3 < 0.5 * lid_error(without.weights[0])
    assert math.isnan(float(without.landmark_rms_px[0]))
    assert float(with_.landmark_rms_px[0]) < 1.5 and float(with_.landmark_inliers[0]) == 1.0


def test_an_outlier_landmark_is_rejected(rig, embedding, wink) -> None:
    """One lid landmark 40 px off: the robust fit's weights move by under 0.01; without
    robustness (no reweighting, no gate) the same landmark pulls them much further."""
    clean_uv = noisy_landmarks(rig, embedding, wink)
    bad_uv = clean_uv.copy()
    k = int(embedding.groups["eye_left"][0])
    bad_uv[k, 1] += 40.0
    clean = wink_fit(rig, embedding, wink, landmarks_of(embedding, clean_uv))
    robust = wink_fit(rig, embedding, wink, landmarks_of(embedding, bad_uv))
    assert float((robust.weights - clean.weights).abs().max()) < 0.01
    assert float(robust.landmark_inliers[0]) < 1.0
    plain = LandmarkOptions(robust="none", outlier_px=1e4)
    naive_clean = wink_fit(rig, embedding, wink, landmarks_of(embedding, clean_uv), plain)
    naive = wink_fit(rig, embedding, wink, landmarks_of(embedding, bad_uv), plain)
    assert float((naive.weights - naive_clean.weights).abs().max()) > 0.05


def test_a_shared_offset_of_the_landmarks_is_absorbed(rig, embedding, wink) -> None:
    """Every landmark 3 px to the right and 2 px down (colour misregistered to depth): with the
    shared offset eliminated the weights stay within 0.01 of the fit without it; without the
    offset the eye shapes take it up."""
    uv = noisy_landmarks(rig, embedding, wink)
    shifted = uv + np.array([3.0, 2.0])
    ref = wink_fit(rig, embedding, wink, landmarks_of(embedding, uv))
    moved = wink_fit(rig, embedding, wink, landmarks_of(embedding, shifted))
    assert float((moved.weights - ref.weights).abs().max()) < 0.01
    plain = LandmarkOptions(offset_px=0.0)
    ref0 = wink_fit(rig, embedding, wink, landmarks_of(embedding, uv), plain)
    moved0 = wink_fit(rig, embedding, wink, landmarks_of(embedding, shifted), plain)
    assert float((moved0.weights - ref0.weights).abs().max()) > 0.2


def test_without_landmarks_the_fit_is_the_fit_without_the_term(rig, embedding, wink) -> None:
    lm = landmarks_of(embedding, noisy_landmarks(rig, embedding, wink))
    ref = wink_fit(rig, embedding, wink, None)
    off = wink_fit(rig, embedding, wink, lm, LandmarkOptions(enabled=False))
    for a, b in ((ref, off),):
        assert torch.equal(a.weights, b.weights) and torch.equal(a.cost, b.cost)
    assert math.isnan(float(off.landmark_rms_px[0])) and math.isnan(float(off.landmark_inliers[0]))


@pytest.mark.parametrize("joint", [False, True])
def test_batched_landmark_fit_equals_per_sample(rig, embedding, wink, joint: bool) -> None:
    pose, truth, images, model = wink
    opt = ExpressionOptions(use_texture=False)
    lr = LandmarkRig.of(rig, embedding, LandmarkOptions())
    ta = lr.observe(landmarks_of(embedding, noisy_landmarks(rig, embedding, wink, seed=1)))
    tb = lr.observe(landmarks_of(embedding, noisy_landmarks(rig, embedding, wink, sigma_px=2.0, seed=2)))
    assert ta is not None and tb is not None
    both = LandmarkTarget(
        lr.model, torch.cat((ta.points, tb.points)), torch.cat((ta.weight, tb.weight)), ta.options
    )
    x0 = torch.stack((torch.zeros(rig.num_shapes), truth * 0.5))
    poses = Rigid(pose.rotation.expand(2, 3, 3), pose.translation.expand(2, 3))
    got = fit_expression(model, images.repeat(2), poses, x0, opt, joint=joint, landmarks=both)
    for i, t in enumerate((ta, tb)):
        one = fit_expression(model, images, pose, x0[i : i + 1], opt, joint=joint, landmarks=t)
        assert torch.equal(got.weights[i], one.weights[0])
        assert torch.equal(got.landmark_rms_px[i], one.landmark_rms_px[0])


# ------------------------------------------------------------------ the tracker


@pytest.fixture(scope="module")
def wink_take(rig, embedding):
    """Four frames (QVGA) of the default rig turning a little while the left lid closes (a
    wink), each carrying landmarks: the embedding's points projected, 0.3 px noise.
    (frames, truths)"""
    from torchface.render.offscreen import Renderer, import_pyrender
    from torchface.sensors.frame import Frame

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"renders: needs the 'render' extra ({e})")
    rng = np.random.default_rng(7)
    frames, truths = [], []
    cam = K.scaled(0.5)
    with Renderer(cam) as r:
        for i in range(4):
            w = truth_weights(rig, {"eyeBlinkLeft": 0.9 * i / 3, "jawOpen": 0.1})
            pose = pose_at(yaw=0.1 + 0.01 * i)
            out = r.render_rig(rig, w, pose[0])
            depth = np.where(out.depth > 0, out.depth, 1.6).astype(np.float32)
            color = np.where((out.depth > 0)[..., None], out.color, 90).astype(np.uint8)
            uv = projected(rig, embedding, w, pose, cam) + 0.3 * rng.standard_normal((len(embedding.ids), 2))
            frames.append(Frame(i / 30, color, depth, cam, index=i, landmarks=landmarks_of(embedding, uv)))
            truths.append(w)
    return frames, truths


def test_the_tracker_uses_the_frames_landmarks(rig, embedding, wink_take) -> None:
    """With the rig's embedding the frames' landmarks join the fit (their statistics per frame);
    without an embedding, or with the term off, the tracker gives the same weights bit for bit
    (a frame without landmarks: ``test_the_embedding_is_got_once...``, the fit's own test)."""
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import Tracker

    frames, truths = wink_take
    # a first frame's fit with one start and fewer rounds: the wiring is what is tested here
    quick = ["expression.solver.use_texture=false", "expression.solver.init_starts=0"]
    cfg = load_config(None, [*quick, "expression.solver.init_outer_iterations=4"])

    def run(config, take, emb):
        tracker = Tracker(rig, config, embedding=emb)
        return [tracker.process(f) for f in take]

    used = run(cfg, frames, embedding)
    plain = run(cfg, frames, None)
    assert all(r.status in ("init", "tracking") for r in used + plain)
    for r in used:
        assert r.expression["landmark_rms_px"] < 2.0 and r.expression["landmark_inliers"] > 0.9
        assert r.as_dict()["expression"]["landmark_rms_px"] is not None
    for r in plain:
        assert (
            math.isnan(r.expression["landmark_rms_px"])
            and r.as_dict()["expression"]["landmark_inliers"] is None
        )
    # the term off: the same as without an embedding (the frames' landmarks still reach the
    # rigid stage's detection, so both runs get them)
    off = load_config(
        None, [*quick, "expression.solver.init_outer_iterations=4", "expression.landmarks.enabled=false"]
    )
    for a, b in zip(plain, run(off, frames, embedding), strict=True):
        assert a.weights is not None and b.weights is not None and torch.equal(a.weights, b.weights)
    left = rig.index("eyeBlinkLeft")
    assert max(abs(float(r.weights[left] - t[left])) for r, t in zip(used, truths)) < 0.15


def test_the_adaptation_keeps_each_keyframes_landmarks(rig, embedding, wink_take) -> None:
    """The frames' landmarks reach the adaptation's keyframes, in the embedding's order and in
    the keyframe crop's pixels (the identity fit's landmark rows read them)."""
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import Tracker

    frames, _ = wink_take
    quick = ["expression.solver.use_texture=false", "expression.solver.init_starts=0"]
    cfg = load_config(None, [*quick, "expression.solver.init_outer_iterations=4", "adapt.min_keyframes=10"])
    tracker = Tracker(rig, cfg, embedding=embedding)
    for f in frames:
        tracker.process(f)
    online = tracker.adaptation_stage._online
    assert online is not None and online._landmarks is not None and online._landmarks[0] is embedding
    kept = online.keyframes.frames
    assert kept
    for kf in kept:
        full = frames[kf.index].intrinsics.K(torch.float32)
        origin = (full[:2, 2] - kf.K[:2, 2]).numpy()
        assert kf.landmarks is not None and kf.landmark_weight is not None
        want = frames[kf.index].landmarks.points[embedding.ids]
        assert np.allclose(kf.landmarks.numpy() + origin, want, atol=1e-3)
        assert kf.landmark_weight.shape == (len(embedding.ids),) and bool((kf.landmark_weight > 0).any())


def test_the_embedding_is_got_once_at_the_first_frame_with_landmarks(rig, embedding, caplog) -> None:
    """A callable embedding is asked for at the first frame with landmarks, once; one that
    cannot be had turns the term off for the run, with a warning, and is not asked again."""
    from torchface.errors import TorchfaceError
    from torchface.tracking.config import ExpressionConfig
    from torchface.tracking.expression import ExpressionStage

    bare = replace(rig, texture=None)  # no albedo levels to make: a faster stage
    calls = []

    def found() -> LandmarkEmbedding:
        calls.append("found")
        return embedding

    def missing() -> LandmarkEmbedding:
        calls.append("missing")
        raise TorchfaceError("no stored embedding and no landmark runtime")

    lm = landmarks_of(embedding, projected(rig, embedding, rig.zeros(), pose_at()))
    stage = ExpressionStage(bare, ExpressionConfig(), embedding=found)
    assert stage.landmark_target(None) is None and calls == []
    assert stage.landmark_target(lm) is not None and stage.landmark_target(lm) is not None
    assert calls == ["found"]
    off = ExpressionStage(bare, ExpressionConfig(landmarks=LandmarkOptions(enabled=False)), embedding=found)
    assert off.landmark_target(lm) is None and calls == ["found"]
    failing = ExpressionStage(bare, ExpressionConfig(), embedding=missing)
    with caplog.at_level("WARNING"):
        assert failing.landmark_target(lm) is None and failing.landmark_target(lm) is None
    assert calls == ["found", "missing"]
    assert "landmark term is off for this run: no stored embedding" in caplog.text


def test_the_other_group_weighs_the_mesh_points_no_named_group_has(rig, embedding) -> None:
    # MediaPipe's ids: 386 a lid point, 13 a lip, 10 the face oval's top, 50 and 205 on the
    # cheeks (in no named group), 473 the left iris centre
    from torchface.landmarks.groups import GROUP_NAMES, group_ids

    ids = np.array([386, 13, 10, 50, 205, 473], dtype=np.int64)
    named = np.concatenate([group_ids(g) for g in GROUP_NAMES])
    assert list(np.isin(ids, named)) == [True, True, True, False, False, True]
    emb = replace(embedding, ids=ids, vertices=embedding.vertices[:6], weights=embedding.weights[:6])
    emb = replace(emb, groups={})
    opt = LandmarkOptions(groups={"other": 0.5}, irises="on")
    torch.testing.assert_close(LandmarkRig.of(rig, emb, opt).prior, torch.tensor([1, 1, 1, 0.5, 0.5, 1.0]))
    # an embedding with a group of that name: it is that group
    own = replace(emb, groups={"other": np.array([0])})
    torch.testing.assert_close(LandmarkRig.of(rig, own, opt).prior, torch.tensor([0.5, 1, 1, 1, 1, 1.0]))
