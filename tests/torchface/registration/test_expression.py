"""Expression fitting: hand-written Jacobian rows against autograd, and recovery of weights."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
from torchface.registration.expression import fit_expression, start_scores
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionError, ExpressionOptions
from torchface.registration.shading import capture_texture, shaded_albedo
from torchface.registration.terms.base import jacobian
from torchface.registration.terms.geometry import associate, geometry_rows
from torchface.registration.terms.texture import texture_rows
from torchface.registration.view import View
from torchface.registration.visibility import visibility
from torchface.render.offscreen import Renderer, import_pyrender

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"these tests render: needs the 'render' extra ({e})", allow_module_level=True)

K = Intrinsics.kinect_v1().scaled(0.5)
SHAPES = {"jawOpen": 0.35, "mouthSmileLeft": 0.6, "eyeBlinkRight": 0.8, "browInnerUp": 0.5}


@pytest.fixture(scope="module")
def rig():
    from torchface.models import open_rig

    return open_rig("default")


def true_weights(rig) -> torch.Tensor:
    w = torch.zeros(rig.num_shapes)
    for name, value in SHAPES.items():
        w[rig.index(name)] = value
    return w


def pose_at(yaw: float = 0.25, pitch: float = 0.1) -> Rigid:
    base = look_at_head(0.7)
    R = base.rotation @ axis_angle_to_matrix(torch.tensor([pitch, yaw, 0.0]))
    return Rigid(R[None], base.translation[None])


@pytest.fixture(scope="module")
def frames(rig):
    pose = pose_at()
    with Renderer(K) as r:
        neutral = r.render_rig(rig, None, pose[0])
        posed = r.render_rig(rig, true_weights(rig), pose[0])
    return pose, neutral, posed


def images_of(out, dtype=torch.float32) -> FrameImages:
    return FrameImages.prepare(torch.from_numpy(out.depth), torch.from_numpy(out.color), K.K(), dtype=dtype)


def test_geometry_rows_are_the_jacobian_of_point_to_plane(rig, frames) -> None:
    pose, _, posed = frames
    pose64 = Rigid(pose.rotation.double(), pose.translation.double())
    model = ExpressionModel.from_rig(rig.to(torch.float64), ExpressionOptions(max_vertices=800))
    model = model.to(torch.float64)
    images = images_of(posed, torch.float64)
    x0 = true_weights(rig).double()[None] * 0.8
    corr = associate(model, pose64, x0, images, ExpressionOptions())
    rows = geometry_rows(corr, View.of(model, pose64, x0, images.K), ExpressionOptions())
    A, b = jacobian(model, pose64, rows), rows.b
    assert corr.valid.float().mean() > 0.5

    def residual(x: torch.Tensor) -> torch.Tensor:
        X = model.vertices(x[None]) @ pose64.rotation.mT + pose64.translation.unsqueeze(1)
        r = ((X - corr.points) * corr.normals).sum(-1)
        return torch.where(corr.valid, r, torch.zeros_like(r))[0]

    J = torch.func.jacfwd(residual)(x0[0])
    torch.testing.assert_close(A[0] * corr.valid[0, :, None], J, rtol=1e-10, atol=1e-12)
    x = torch.rand(1, rig.num_shapes, dtype=torch.float64)
    torch.testing.assert_close(((A @ x[0]) - b)[0] * corr.valid[0], residual(x[0]), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("regions_only", [False, True], ids=["all-rows", "mouth-eye-rows"])
def test_texture_rows_are_the_jacobian_of_the_linearised_photometric_residual(
    rig, frames, regions_only: bool
) -> None:
    pose, _, posed = frames
    pose64 = Rigid(pose.rotation.double(), pose.translation.double())
    model = ExpressionModel.from_rig(
        rig, ExpressionOptions(max_vertices=800, texture_regions_only=regions_only)
    )
    model = model.to(torch.float64)
    rows = model.texture_rows if model.texture_rows is not None else slice(None)
    images = images_of(posed, torch.float64)
    x0 = true_weights(rig).double()[None] * 0.8
    N = model.index.numel()
    T = torch.rand(1, N, dtype=torch.float64)
    ones = torch.ones(1, N, dtype=torch.bool)
    rows_ = texture_rows(model, pose64, x0, T, ones, ones, images, ExpressionOptions())
    A, b = jacobian(model, pose64, rows_), rows_.b
    Kd = images.K

    def project(x: torch.Tensor) -> torch.Tensor:
        X = model.vertices(x[None]) @ pose64.rotation.mT + pose64.translation.unsqueeze(1)
        u = Kd[:, 0, 0, None] * X[..., 0] / X[..., 2] + Kd[:, 0, 2, None]
        v = Kd[:, 1, 1, None] * X[..., 1] / X[..., 2] + Kd[:, 1, 2, None]
        return torch.stack((u, v), -1)[0]

    p0 = project(x0[0])
    s0 = images.sample(p0[None, :, 0], p0[None, :, 1])[0]
    I0, g0 = s0[0], s0[1:].T  # (N,), (N, 2)

    def linearised(x: torch.Tensor) -> torch.Tensor:
        return (I0 + ((project(x) - p0) * g0).sum(-1) - T[0])[rows]

    J = torch.func.jacfwd(linearised)(x0[0])
    torch.testing.assert_close(A[0], J, rtol=1e-8, atol=1e-10)
    # at the linearisation point the rows reproduce the photometric residual
    torch.testing.assert_close((A[0] @ x0[0]) - b[0], (I0 - T[0])[rows], rtol=1e-10, atol=1e-12)


def test_sobel_gradient_is_the_image_derivative() -> None:
    H, W = 48, 64
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    grey = 0.5 + 0.3 * torch.sin(u / 7.0) * torch.cos(v / 9.0)
    colour = (grey * 255).unsqueeze(-1).expand(H, W, 3)
    img = FrameImages.prepare(
        torch.ones(H, W), colour, Intrinsics(W, H, 50, 50, 31.5, 23.5).K(), torch.float64
    )
    du = 0.3 / 7.0 * torch.cos(u / 7.0) * torch.cos(v / 9.0)
    dv = -0.3 / 9.0 * torch.sin(u / 7.0) * torch.sin(v / 9.0)
    inner = (slice(2, -2), slice(2, -2))
    assert torch.allclose(img.planes[0, 1][inner], du[inner], atol=2e-3)
    assert torch.allclose(img.planes[0, 2][inner], dv[inner], atol=2e-3)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_grey_planes_equal_kornias_sobel(dtype) -> None:
    """The planes' gradient is kornia's normalised Sobel with a replicated border, everywhere."""
    import kornia.filters as kf

    from torchface.registration.images import grey_planes

    grey = torch.rand(2, 17, 23, generator=torch.Generator().manual_seed(4), dtype=torch.float64).to(dtype)
    ref = kf.spatial_gradient(grey.unsqueeze(1), mode="sobel", normalized=True)[:, 0]
    got = grey_planes(grey)
    assert torch.equal(got[:, 0], grey)
    torch.testing.assert_close(got[:, 1:], ref)


def test_sampling_is_bilinear_at_pixel_centres() -> None:
    """``sample_bilinear`` against a naive loop: pixel centres at integers, border beyond."""
    from torchface.registration.images import sample_bilinear

    img = torch.rand(1, 2, 6, 9, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    u = torch.tensor([[0.0, 3.25, 8.0, -2.0, 4.5, 10.0]], dtype=torch.float64)
    v = torch.tensor([[0.0, 1.75, 5.0, 2.5, -1.0, 7.0]], dtype=torch.float64)
    got = sample_bilinear(img, u, v)
    for n in range(u.shape[1]):
        uu, vv = min(max(float(u[0, n]), 0.0), 8.0), min(max(float(v[0, n]), 0.0), 5.0)
        u0, v0 = min(int(uu), 7), min(int(vv), 4)
        fu, fv = uu - u0, vv - v0
        ref = (
            img[0, :, v0, u0] * (1 - fu) * (1 - fv) + img[0, :, v0, u0 + 1] * fu * (1 - fv)
            + img[0, :, v0 + 1, u0] * (1 - fu) * fv + img[0, :, v0 + 1, u0 + 1] * fu * fv
        )  # fmt: skip
        torch.testing.assert_close(got[0, :, n], ref)


@pytest.mark.parametrize("target", ["none", "neutral frame", "rig texture"])
def test_warm_started_fit_recovers_the_rendered_expression(rig, frames, target: str) -> None:
    """From a perturbed start (every shape off by up to 0.1): without texture, with the texture
    seen in a frame of the neutral (model-based flow from it), and with the rig's own shaded
    texture. Rows where the depth sees through the model are left out (``texture_free_space``
    is for tracking, where the start is the last frame's solution, not a start this far off)."""
    pose, neutral, posed = frames
    opt = ExpressionOptions(use_texture=target != "none", outer_iterations=3, texture_free_space=False)
    model = ExpressionModel.from_rig(rig, opt)
    texture = capture_texture(model, pose, torch.zeros(1, rig.num_shapes), images_of(neutral))
    truth = true_weights(rig)[None]
    start = (truth + 0.1 * torch.rand(1, rig.num_shapes, generator=torch.Generator().manual_seed(1))).clamp(
        0, 1
    )
    res = fit_expression(
        model, images_of(posed), pose, start, opt, texture="rig" if target == "rig texture" else texture
    )
    err = (rig.evaluate(res.weights[0]) - rig.evaluate(truth[0])).norm(dim=-1)
    start_err = (rig.evaluate(start[0]) - rig.evaluate(truth[0])).norm(dim=-1)
    assert float(err.median()) < 2e-4
    assert float(err.quantile(0.95)) < 0.5 * float(start_err.quantile(0.95))
    assert float(res.geometry_rms_m[0]) < 1e-3
    assert ((res.weights >= 0) & (res.weights <= 1)).all()


def test_depth_holes_as_nan_fit_as_holes_as_zero(rig, frames) -> None:
    # a frame's depth map reaches the fit as it is (not copied): NaN holes must read as 0 ones
    # in every term and in the start scores
    pose, _, posed = frames
    opt = ExpressionOptions()
    model = ExpressionModel.from_rig(rig, opt)
    depth = torch.from_numpy(posed.depth).clone()
    holes = torch.rand(depth.shape, generator=torch.Generator().manual_seed(2)) < 0.05
    depth[holes] = 0.0
    assert int((holes & (torch.from_numpy(posed.depth) > 0)).sum()) > 100  # holes in the face
    with_nan = torch.where(depth > 0, depth, torch.nan)
    color = torch.from_numpy(posed.color)
    zero, nan = (FrameImages.prepare(d, color, K.K()) for d in (depth, with_nan))
    assert bool(nan.depth.isnan().any())
    start = 0.8 * true_weights(rig)[None]
    a = fit_expression(model, zero, pose, start, opt, texture="rig", joint=True)
    b = fit_expression(model, nan, pose, start, opt, texture="rig", joint=True)
    assert torch.equal(a.weights, b.weights) and torch.equal(a.cost, b.cost)
    assert torch.equal(
        start_scores(model, pose, start, zero, opt), start_scores(model, pose, start, nan, opt)
    )


@pytest.mark.parametrize("texture, joint", [(None, False), ("rig", False), ("rig", True)])
def test_batched_fit_equals_per_sample(rig, frames, texture, joint: bool) -> None:
    pose, _, posed = frames
    opt = ExpressionOptions(use_texture=texture is not None, max_vertices=1500)
    model = ExpressionModel.from_rig(rig, opt)
    img = images_of(posed)
    imgs = img.repeat(2)
    poses = Rigid(pose.rotation.expand(2, 3, 3), pose.translation.expand(2, 3))
    x0 = torch.stack((torch.zeros(rig.num_shapes), true_weights(rig) * 0.5))
    both = fit_expression(model, imgs, poses, x0, opt, texture=texture, joint=joint)
    for i in range(2):
        one = fit_expression(model, img, pose, x0[i : i + 1], opt, texture=texture, joint=joint)
        assert torch.equal(both.weights[i], one.weights[0])


def test_options_are_checked() -> None:
    with pytest.raises(ExpressionError, match="sigma_geo_m: expected > 0"):
        ExpressionOptions(sigma_geo_m=0)
    with pytest.raises(ExpressionError, match="max_normal_angle_deg"):
        ExpressionOptions(max_normal_angle_deg=math.inf)


def test_pose_columns_are_the_jacobian_of_the_pose_increment(rig, frames) -> None:
    from torchface.registration.terms.base import pose_columns

    pose, neutral, posed = frames
    pose64 = Rigid(pose.rotation.double(), pose.translation.double())
    opt = ExpressionOptions(max_vertices=600, texture_regions_only=False)
    model = ExpressionModel.from_rig(rig.to(torch.float64), opt).to(torch.float64)
    images = images_of(posed, torch.float64)
    x = true_weights(rig).double()[None] * 0.8
    X = model.vertices(x) @ pose64.rotation.mT + pose64.translation.unsqueeze(1)
    c = X.mean(1)

    def moved(xi: torch.Tensor) -> torch.Tensor:
        # X' = exp([w]) (X - c) + c + tau
        return (X - c[:, None]) @ axis_angle_to_matrix(xi[:3]).mT + c[:, None] + xi[3:]

    # point-to-plane: r = n . (X' - q)
    corr = associate(model, pose64, x, images, opt)
    J = torch.func.jacfwd(lambda xi: ((moved(xi) - corr.points) * corr.normals).sum(-1)[0])(
        torch.zeros(6, dtype=torch.float64)
    )
    torch.testing.assert_close(pose_columns(X, c, corr.normals)[0], J, rtol=1e-9, atol=1e-12)
    # texture: r = I(pi(X')) - T, linearised: the rows' directions are d I / d X
    T = capture_texture(model, pose64, x, images_of(neutral, torch.float64))
    vis = visibility(View.of(model, pose64, x, images.K), images, opt.max_distance_m).on_surface
    jcam = texture_rows(model, pose64, x, T[0], T[1], vis, images, opt).directions
    fx, fy, cx, cy = (float(images.K[0, i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))

    def intensity_step(xi: torch.Tensor) -> torch.Tensor:
        # the linearised photometric residual: grad I(p(X)) . (p(X') - p(X))
        Y = moved(xi)[0]
        p = torch.stack((fx * Y[:, 0] / Y[:, 2] + cx, fy * Y[:, 1] / Y[:, 2] + cy), -1)
        p0 = torch.stack((fx * X[0, :, 0] / X[0, :, 2] + cx, fy * X[0, :, 1] / X[0, :, 2] + cy), -1)
        g = images.sample(p0[None, :, 0], p0[None, :, 1])[0, 1:].T
        return (g * (p - p0)).sum(-1)

    Jt = torch.func.jacfwd(intensity_step)(torch.zeros(6, dtype=torch.float64))
    torch.testing.assert_close(pose_columns(X, c, jcam)[0], Jt, rtol=1e-8, atol=1e-10)


def test_joint_fit_corrects_a_pose_error(rig, frames) -> None:
    pose, _, posed = frames
    opt = ExpressionOptions(use_texture=False, outer_iterations=4, max_vertices=2000)
    model = ExpressionModel.from_rig(rig, opt)
    truth = true_weights(rig)[None]
    off = Rigid(pose.rotation @ axis_angle_to_matrix(torch.tensor([0.0, 0.01, 0.0])), pose.translation + 1e-3)
    fixed = fit_expression(model, images_of(posed), off, truth * 0.8, opt)
    joint = fit_expression(model, images_of(posed), off, truth * 0.8, opt, joint=True)
    assert fixed.cam_from_head is None and joint.cam_from_head is not None
    t_err = float((joint.cam_from_head.translation - pose.translation).norm())
    assert t_err < 0.5e-3, t_err
    err = lambda r: float((rig.evaluate(r.weights[0]) - rig.evaluate(truth[0])).norm(dim=-1).median())  # noqa: E731
    assert err(joint) < err(fixed)


@pytest.mark.parametrize("sigma_deg, sigma_m, moves", [(1e-6, 1e-9, False), (0.0, 0.0, True)])
def test_pose_prior_holds_the_start_pose(rig, frames, sigma_deg, sigma_m, moves) -> None:
    """A tight prior on the pose increment keeps the start pose; none lets the data move it."""
    pose, _, posed = frames
    opt = ExpressionOptions(
        use_texture=False, max_vertices=2000, joint_pose_sigma_deg=sigma_deg, joint_pose_sigma_m=sigma_m
    )
    model = ExpressionModel.from_rig(rig, opt)
    off = Rigid(pose.rotation, pose.translation + 1e-3)
    res = fit_expression(model, images_of(posed), off, true_weights(rig)[None], opt, joint=True)
    assert res.cam_from_head is not None
    shift = float((res.cam_from_head.translation - off.translation).norm())
    assert (shift > 5e-4) if moves else (shift < 1e-5), shift


def test_start_scores_prefer_the_rendered_expression(rig, frames) -> None:
    from torchface.registration.expression import start_scores

    pose, _, posed = frames
    opt = ExpressionOptions()
    model = ExpressionModel.from_rig(rig, ExpressionOptions(max_vertices=2000))
    truth = true_weights(rig)[None]
    x = torch.cat((truth, torch.zeros_like(truth)))
    img = images_of(posed)
    imgs = img.repeat(2)
    poses = Rigid(pose.rotation.expand(2, 3, 3), pose.translation.expand(2, 3))
    s = start_scores(model, poses, x, imgs, opt, group=2)
    assert float(s[0]) < float(s[1])


def test_prepare_with_a_roi_equals_the_full_gradient_inside(frames) -> None:
    _, _, posed = frames
    full = images_of(posed)
    H, W = full.depth.shape[-2:]
    roi = (W // 4, H // 4, 3 * W // 4, 3 * H // 4)
    part = FrameImages.prepare(torch.from_numpy(posed.depth), torch.from_numpy(posed.color), K.K(), roi=roi)
    u0, v0, u1, v1 = roi
    inner = (slice(None), slice(None), slice(v0 + 1, v1 - 1), slice(u0 + 1, u1 - 1))
    torch.testing.assert_close(part.full()[inner], full.planes[inner])
    assert float(part.full()[:, :, :v0].abs().max()) == 0.0
    assert part.planes.shape[-2:] == (v1 - v0, u1 - u0)


def test_albedo_levels_are_the_texture_low_passed_at_each_sigma(rig) -> None:
    from scipy.ndimage import gaussian_filter, map_coordinates

    model = ExpressionModel.from_rig(rig, ExpressionOptions(max_vertices=500))
    assert model.albedo is not None and model.albedo_sigma is not None
    grey = rig.texture.double().numpy() @ [0.299, 0.587, 0.114] / 255.0
    H, W = grey.shape
    uv = rig.uvs[model.index].double().numpy()
    rows, cols = (1 - uv[:, 1]) * (H - 1), uv[:, 0] * (W - 1)  # UV origin bottom-left
    for level, sigma in zip(model.albedo, model.albedo_sigma.tolist()):
        low = gaussian_filter(grey, sigma, mode="nearest") if sigma > 0 else grey
        ref = map_coordinates(low, [rows, cols], order=1, mode="nearest")
        assert float(abs(level.double().numpy() - ref).max()) < 0.01, sigma


def test_texture_resolution_of_a_flat_square() -> None:
    from torchface.models.rig import Rig
    from torchface.registration.face_model import _albedo_fields

    side = 0.1  # m, the whole 64 x 32 texture on it
    neutral = torch.tensor([[0.0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0]])
    rig = Rig(
        neutral=neutral,
        deltas=torch.zeros(1, 4, 3),
        triangles=torch.tensor([[0, 1, 2], [0, 2, 3]]),
        names=("jawOpen",),
        regions={},
        landmarks={},
        uvs=torch.tensor([[0.0, 0], [1, 0], [1, 1], [0, 1]]),
        texture=torch.full((32, 64, 3), 128, dtype=torch.uint8),
    )
    got = _albedo_fields(rig, torch.arange(4))
    torch.testing.assert_close(got["texels_per_m"], torch.full((4,), math.sqrt(64 * 32) / side))
    torch.testing.assert_close(got["albedo"], torch.full_like(got["albedo"], 128 / 255), atol=1e-5, rtol=0)
    assert _albedo_fields(replace(rig, texture=None, uvs=None), torch.arange(4)) == {}


def test_albedo_levels_interpolate_linearly_in_sigma() -> None:
    import numpy as np

    from torchface.registration.shading import interpolate_levels as _interpolate_levels

    at = torch.tensor([0.0, 1.0, 2.0, 4.0])
    levels = torch.rand(4, 5, generator=torch.Generator().manual_seed(0))
    sigma = torch.tensor([[0.5, 3.0, 9.0, -1.0, 2.0], [1.0, 0.0, 3.9, 0.25, 4.0]])
    got = _interpolate_levels(levels, at, sigma)
    for b in range(2):
        for n in range(5):
            ref = np.interp(float(sigma[b, n]), at.numpy(), levels[:, n].numpy())
            assert float(got[b, n]) == pytest.approx(ref)


def test_shaded_albedo_predicts_the_rendered_texture(rig, frames) -> None:
    pose, _, posed = frames
    opt = ExpressionOptions()
    model = ExpressionModel.from_rig(rig, opt)
    images = images_of(posed)
    truth = true_weights(rig)[None]
    seen, ok = capture_texture(model, pose, truth, images, opt)
    T, valid = shaded_albedo(model, pose, truth, images, opt)
    assert torch.equal(valid, ok)
    err = (T - seen)[ok].abs()
    # the best single gain on the albedo (no shading model) for comparison
    a = model.albedo[0][None].expand_as(seen)[ok]
    gain = float((a * seen[ok]).sum() / (a * a).sum())
    flat = (gain * a - seen[ok]).abs()
    assert float(err.median()) < 0.02
    assert float(err.median()) < 0.6 * float(flat.median())
    # the target knows the expression: where the expression moves the face by over a
    # millimetre, the neutral's target misses the image by far more than the truth's
    neutral = torch.zeros_like(truth)
    seen0, ok0 = capture_texture(model, pose, neutral, images, opt)
    T0, _ = shaded_albedo(model, pose, neutral, images, opt)
    moved = (model.vertices(truth) - model.vertices(neutral)).norm(dim=-1) > 1e-3
    both = ok & ok0 & moved
    assert int(both.sum()) > 50
    assert float((T0 - seen0)[both].abs().median()) > 2 * float((T - seen)[both].abs().median())


def test_capture_given_the_surface_samples_the_texture_rows_as_the_full_capture(rig, frames) -> None:
    # the tracker's capture (its fit's on_surface given) samples only the texture term's rows:
    # there it must equal the capture of every vertex, elsewhere be invalid
    pose, _, posed = frames
    opt = ExpressionOptions()
    model = ExpressionModel.from_rig(rig, opt)
    assert model.texture_rows is not None and 0 < len(model.texture_rows) < len(model.index)
    images = images_of(posed)
    x = true_weights(rig)[None]
    full, on = capture_texture(model, pose, x, images, opt)
    T, valid = capture_texture(model, pose, x, images, opt, on)
    rows = model.texture_rows
    assert torch.equal(T[:, rows], full[:, rows]) and torch.equal(valid[:, rows], on[:, rows])
    others = torch.ones(len(model.index), dtype=torch.bool)
    others[rows] = False
    assert not bool(valid[:, others].any()) and int(valid.sum()) > 100
    # what the texture term reads of either is the same
    assert torch.equal(texture_rows(model, pose, x, T, valid, on, images, opt).b,
                       texture_rows(model, pose, x, full, on, on, images, opt).b)  # fmt: skip


def test_shaded_albedo_needs_a_textured_rig(rig, frames) -> None:
    pose, _, posed = frames
    model = ExpressionModel.from_rig(replace(rig, texture=None), ExpressionOptions(max_vertices=500))
    assert model.albedo is None
    with pytest.raises(ExpressionError, match="no texture"):
        shaded_albedo(model, pose, torch.zeros(1, rig.num_shapes), images_of(posed))


@pytest.mark.parametrize("depth_m, strict, free", [(5.0, False, True), (0.3, False, False)])
def test_free_space_visibility(rig, frames, depth_m: float, strict: bool, free: bool) -> None:
    """Depth behind the face (the camera sees through the model there): hidden by the strict
    test, visible with ``free_space``; depth in front of it (an occluder): hidden by both."""
    pose, _, posed = frames
    opt = ExpressionOptions(max_vertices=500)
    model = ExpressionModel.from_rig(rig, opt)
    img = images_of(posed)
    x = true_weights(rig)[None]
    view = View.of(model, pose, x, img.K)
    on_face = visibility(view, img, opt.max_distance_m).on_surface
    assert int(on_face.sum()) > 100
    wall = visibility(view, replace(img, depth=torch.full_like(img.depth, depth_m)), opt.max_distance_m)
    assert bool(wall.on_surface[on_face].any()) == strict
    assert bool(wall.seen[on_face].all()) == free
    assert bool(wall.seen[on_face].any()) == free


def test_rig_target_is_fitted_at_the_start_and_gated_by_visibility_only(rig, frames) -> None:
    """``texture="rig"`` = the target ``shaded_albedo`` gives at the start, valid wherever the
    texture rows see the vertex (free space included): the albedo is known everywhere."""
    pose, _, posed = frames
    opt = ExpressionOptions(outer_iterations=2, max_vertices=1500)
    model = ExpressionModel.from_rig(rig, opt)
    images = images_of(posed)
    start = true_weights(rig)[None] * 0.5
    T, _ = shaded_albedo(model, pose, start, images, opt)
    given = fit_expression(model, images, pose, start, opt, texture=(T, torch.ones_like(T, dtype=torch.bool)))
    fitted = fit_expression(model, images, pose, start, opt, texture="rig")
    assert torch.equal(given.weights, fitted.weights)
    with pytest.raises(ExpressionError, match="expected 'rig'"):
        fit_expression(model, images, pose, start, opt, texture="previous")  # type: ignore[arg-type]
    bare = ExpressionModel.from_rig(replace(rig, texture=None), opt)
    with pytest.raises(ExpressionError, match="no texture"):
        fit_expression(bare, images, pose, start, opt, texture="rig")


def _round_state(rig, frames, joint: bool):
    """A first round's state in float64 (the true weights x 0.7 on the posed frame): model,
    pose, x, the pose increment's centre and the ``FitState``."""
    from torchface.registration.terms.base import FitState, Unknowns

    pose, _, posed = frames
    pose64 = Rigid(pose.rotation.double(), pose.translation.double())
    opt = ExpressionOptions(max_vertices=900)
    model = ExpressionModel.from_rig(rig.to(torch.float64), opt).to(torch.float64)
    images = images_of(posed, torch.float64)
    x = true_weights(rig).double()[None] * 0.7
    view = View.of(model, pose64, x, images.K)
    center = view.X.mean(1)
    unknowns = Unknowns(rig.num_shapes, joint)
    state = FitState(model, images, opt, pose64, x, view, unknowns, center, x.new_zeros(1, 6), True, False)
    return model, pose64, x, center, state


@pytest.mark.parametrize("joint", [False, True])
def test_row_terms_normal_equations_equal_the_dense_rows(rig, frames, joint: bool) -> None:
    """A row term builds its Jacobian over the accepted rows only: its normal equations equal
    those of the dense rows (every vertex, rejected ones at weight 0) with the pose columns."""
    from torchface.registration.terms.base import pose_columns
    from torchface.registration.terms.geometry import GeometryTerm
    from torchface.registration.terms.texture import TextureTerm
    from torchface.solvers.terms import gauss_newton_system

    model, pose64, x, center, state = _round_state(rig, frames, joint)
    for term in (GeometryTerm(), TextureTerm("rig")):
        got = term.normal_equations(state)
        rows = term.rows(state)
        J = jacobian(model, pose64, rows)
        if joint:
            J = torch.cat((J, pose_columns(rows.points, center, rows.directions)), -1)
        z = state.z
        ref = gauss_newton_system((J @ z[0]) - rows.b, J, rows.weight)
        assert int((rows.weight > 0).sum()) > 50
        torch.testing.assert_close(got.hessian, ref.hessian, rtol=1e-9, atol=1e-6)
        torch.testing.assert_close(got.gradient, ref.gradient, rtol=1e-9, atol=1e-8)
        torch.testing.assert_close(got.cost, ref.cost, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("joint", [False, True])
def test_stacked_row_terms_equal_the_sum_of_their_dense_rows(rig, frames, joint: bool) -> None:
    """Geometry and texture in one product (``stacked_normal_equations``, the fit's path) give
    the sum of each term's dense normal equations, and each term's statistics are those of its
    own rows (its residual RMS and accepted share as when built alone)."""
    from torchface.registration.terms.base import pose_columns, stacked_normal_equations
    from torchface.registration.terms.geometry import GeometryTerm
    from torchface.registration.terms.texture import TextureTerm
    from torchface.solvers.terms import gauss_newton_system

    model, pose64, x, center, state = _round_state(rig, frames, joint)
    terms = (GeometryTerm(), TextureTerm("rig"))
    got = stacked_normal_equations(terms, state)
    ref = None
    for term in terms:
        rows = term.rows(state)
        J = jacobian(model, pose64, rows)
        if joint:
            J = torch.cat((J, pose_columns(rows.points, center, rows.directions)), -1)
        part = gauss_newton_system((J @ state.z[0]) - rows.b, J, rows.weight)
        ref = part if ref is None else ref + part
        # the statistics of the term's own rows: dense, rejected rows left out
        keep = rows.weight[0] > 0
        r = (J[0, :, : rig.num_shapes] @ x[0] - rows.b[0])[keep]
        rms, share = term.rms(x)
        torch.testing.assert_close(rms, (r * r).mean().sqrt()[None], rtol=1e-9, atol=1e-12)
        torch.testing.assert_close(share, keep.double().mean()[None].float())
    assert ref is not None
    torch.testing.assert_close(got.hessian, ref.hessian, rtol=1e-9, atol=1e-6)
    torch.testing.assert_close(got.gradient, ref.gradient, rtol=1e-9, atol=1e-8)
    torch.testing.assert_close(got.cost, ref.cost, rtol=1e-9, atol=1e-12)


def test_min3x3_is_the_neighbourhood_minimum() -> None:
    """The z-buffer's 3 x 3 minimum against a naive loop (borders: only the pixels inside)."""
    from torchface.registration.visibility import _min3x3

    img = torch.rand(2, 5, 7, generator=torch.Generator().manual_seed(3))
    img[0, 2, 3] = math.inf
    got = _min3x3(img)
    for b in range(2):
        for i in range(5):
            for j in range(7):
                ref = img[b, max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2].min()
                assert float(got[b, i, j]) == float(ref)


def test_blended_normals_are_each_shapes_normals_and_near_the_blended_meshs(rig) -> None:
    opt = ExpressionOptions(max_vertices=800, geometry_normals="model")
    model = ExpressionModel.from_rig(rig, opt)
    assert model.normal_deltas is not None and model.normal_deltas.shape == model.deltas.shape
    assert ExpressionModel.from_rig(rig, ExpressionOptions(max_vertices=800)).normal_deltas is None
    idx = model.index
    k = rig.index("jawOpen")
    x = torch.zeros(1, rig.num_shapes)
    x[0, k] = 1.0
    # one shape at full weight: that shape's own normals (the rig's normal computation, a reference)
    want = rig.normals(rig.neutral + rig.deltas[k])[idx]
    torch.testing.assert_close(model.blended_normals(x)[0], want.float(), rtol=0, atol=1e-5)
    # a mix: within a few degrees of the blended mesh's normals where the face moves
    w = true_weights(rig)[None]
    mesh = rig.normals(rig.evaluate(w[0]))[idx].float()
    cos = (model.blended_normals(w)[0] * mesh).sum(-1).clamp(-1, 1)
    moved = (rig.evaluate(w[0]) - rig.neutral)[idx].norm(dim=-1) > 1e-3
    assert float(torch.rad2deg(torch.acos(cos[moved])).median()) < 2.0
    neutral_cos = (model.neutral_normals * mesh).sum(-1).clamp(-1, 1)
    assert float(cos[moved].mean()) > float(neutral_cos[moved].mean())
    # a rig of other geometry keeps them (``reshaped``)
    assert model.reshaped(rig).normal_deltas is model.normal_deltas


def test_model_normal_rows_point_along_the_posed_expressions_normals(rig, frames) -> None:
    pose, _, posed = frames
    opt = ExpressionOptions(max_vertices=800, geometry_normals="model")
    model = ExpressionModel.from_rig(rig, opt)
    images = images_of(posed)
    x0 = true_weights(rig)[None] * 0.8
    view = View.of(model, pose, x0, images.K)
    corr = associate(model, pose, x0, images, opt, view)
    from torchface.registration.terms.base import FitState, Unknowns
    from torchface.registration.terms.geometry import GeometryTerm

    def rows_of(model, opt, first=False):
        state = FitState(
            model, images, opt, pose, x0, view, Unknowns(rig.num_shapes, False), x0.new_zeros(1, 3),
            x0.new_zeros(1, 6), first, False,
        )  # fmt: skip
        return GeometryTerm().rows(state)

    # a frame's first round (the previous frame's weights) takes the depth's normals
    torch.testing.assert_close(rows_of(model, opt, first=True).directions, corr.normals)
    rows = rows_of(model, opt)
    # the posed mesh's own normals at x0 (the rig's normal computation), camera frame
    mesh = rig.normals(rig.evaluate(x0[0]))[model.index].float() @ pose.rotation[0].T
    ok = corr.valid[0]
    cos = (rows.directions[0] * mesh).sum(-1).clamp(-1, 1)
    assert float(torch.rad2deg(torch.acos(cos[ok])).median()) < 2.0
    assert not torch.allclose(rows.directions[0, ok], corr.normals[0, ok], atol=1e-2)  # not the data's
    # the residual at x0 is the distance along that normal
    r = ((view.X - corr.points) * rows.directions).sum(-1)[0]
    A = jacobian(model, pose, rows)[0]
    torch.testing.assert_close((A @ x0[0] - rows.b[0])[ok], r[ok], rtol=1e-4, atol=1e-6)
    # a model made without the shapes' normal changes cannot give them: an error, not the neutral's
    bare = ExpressionModel.from_rig(rig, ExpressionOptions(max_vertices=800))
    with pytest.raises(ExpressionError, match="normal_deltas"):
        rows_of(bare, opt)


@pytest.mark.parametrize("normals", ["data", "model"])
def test_model_normals_fit_the_rendered_expression(rig, frames, normals: str) -> None:
    """As ``test_warm_started_fit_recovers_the_rendered_expression`` (depth only), with either
    normal as the rows' direction: the same answer from the same start."""
    pose, _, posed = frames
    truth = true_weights(rig)[None]
    gen = torch.Generator().manual_seed(1)
    start = (truth + 0.1 * torch.rand(1, rig.num_shapes, generator=gen)).clamp(0, 1)
    opt = ExpressionOptions(use_texture=False, outer_iterations=3, geometry_normals=normals)  # type: ignore[arg-type]
    res = fit_expression(ExpressionModel.from_rig(rig, opt), images_of(posed), pose, start, opt)
    err = (rig.evaluate(res.weights[0]) - rig.evaluate(truth[0])).norm(dim=-1)
    assert float(err.median()) < 2e-4
    assert float(res.geometry_rms_m[0]) < 1e-3
