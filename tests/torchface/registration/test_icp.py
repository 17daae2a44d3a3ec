"""Projective point-to-plane ICP: Jacobians, accuracy on renders, batching, status, k-d reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests._faces import head_pose, make_face_rig, rotation_error_deg, small_intrinsics
from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix
from torchface.registration.icp import (
    IcpOptions,
    icp_kdtree_reference,
    icp_projective,
    point_to_plane_jacobian,
    point_to_plane_residuals,
    region_weights,
    subsample,
)
from torchface.render.offscreen import Renderer, import_pyrender

try:
    import_pyrender()
    HAVE_RENDER = True
except ImportError:
    HAVE_RENDER = False
needs_render = pytest.mark.skipif(not HAVE_RENDER, reason="rendering needs the 'render' extra")


@pytest.mark.parametrize("rotate", [True, False], ids=["model-normals", "data-normals"])
def test_jacobian_matches_jacfwd(rotate: bool) -> None:
    g = torch.Generator().manual_seed(1)
    dt = torch.float64
    R = axis_angle_to_matrix(torch.randn(3, generator=g, dtype=dt))
    t = torch.randn(3, generator=g, dtype=dt)
    p = torch.randn(40, 3, generator=g, dtype=dt) * 0.1
    n = torch.nn.functional.normalize(torch.randn(40, 3, generator=g, dtype=dt), dim=-1)
    q = p @ R.T + t + 0.01 * torch.randn(40, 3, generator=g, dtype=dt)
    normals_arg = n if rotate else n @ R.T  # fixed camera-frame normals in the data mode
    f = lambda d: point_to_plane_residuals(d, R, t, p, normals_arg, q, rotate)
    J_ref = torch.func.jacfwd(f)(torch.zeros(6, dtype=dt))
    J = point_to_plane_jacobian(p @ R.T + t, n @ R.T, q, rotate)
    torch.testing.assert_close(J, J_ref, rtol=1e-10, atol=1e-12)


def _render(poses: list[Rigid], noise_seed: int | None = None, **noise: object) -> torch.Tensor:
    rig = make_face_rig()
    K = small_intrinsics()
    out = []
    with Renderer(K) as r:
        for pose in poses:
            d = r.render_rig(
                rig, None, Rigid(pose.rotation.float(), pose.translation.float()), depth_only=True
            ).depth
            if noise_seed is not None:
                from torchface.synth.noise import KinectNoise

                # VGA noise parameters on a half-size image: jitter in half the pixels
                kn = KinectNoise(**{"lateral_px": 0.4, **noise})  # type: ignore[arg-type]
                d = kn.apply(d, K.K().numpy(), np.random.default_rng(noise_seed))
            out.append(torch.from_numpy(np.asarray(d, dtype=np.float32)))
    return torch.stack(out)


def _perturb(pose: Rigid, aa: tuple[float, float, float], dt: tuple[float, float, float]) -> Rigid:
    R = axis_angle_to_matrix(torch.tensor(aa, dtype=torch.float64)) @ pose.rotation
    return Rigid(R, pose.translation + torch.tensor(dt, dtype=torch.float64))


def _inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    rig = make_face_rig()
    return (
        rig.neutral.double(),
        rig.normals(rig.neutral).double(),
        region_weights(rig.neutral, rig.regions).double(),
    )


def _errors(a: Rigid, b: Rigid) -> tuple[torch.Tensor, torch.Tensor]:
    return rotation_error_deg(a.rotation.double(), b.rotation.double()), (
        (a.translation.double() - b.translation.double()).norm(dim=-1) * 1e3
    )


POSES = [(0.0, 0.0), (20.0, 0.0), (-15.0, 10.0)]


@needs_render
@pytest.mark.parametrize("yaw,pitch", POSES)
def test_converges_on_clean_render(yaw: float, pitch: float) -> None:
    gt = head_pose(yaw, pitch, 3.0)
    depth = _render([gt])
    p, n, w = _inputs()
    init = _perturb(gt, (0.03, -0.04, 0.02), (0.006, -0.004, 0.008))
    opt = IcpOptions(max_iterations=30, initial_distance_m=0.04)
    res = icp_projective(
        p,
        n,
        w,
        depth,
        small_intrinsics().K(torch.float64),
        Rigid(init.rotation[None], init.translation[None]),
        opt,
    )
    rot, tr = _errors(res.cam_from_model, Rigid(gt.rotation[None], gt.translation[None]))
    assert rot.item() < 0.1 and tr.item() < 0.3, (rot, tr)
    assert bool(res.converged.item())
    assert res.rmse.item() < 5e-4 and res.inlier_ratio.item() > 0.5


@needs_render
def test_batch_equals_per_sample_loop_and_status_is_per_sample() -> None:
    gts = [head_pose(y, p, 0.0) for y, p in POSES]
    depth = _render(gts)
    depth = torch.cat((depth, torch.zeros_like(depth[:1])))  # a fourth problem: nothing to see
    gts.append(gts[0])
    inits = [_perturb(g, (0.02, 0.03, -0.01), (0.004, 0.003, -0.005)) for g in gts]
    init = Rigid(torch.stack([i.rotation for i in inits]), torch.stack([i.translation for i in inits]))
    p, n, w = _inputs()
    K = small_intrinsics().K(torch.float64)
    opt = IcpOptions(max_iterations=20, initial_distance_m=0.03)
    batched = icp_projective(p, n, w, depth, K, init, opt)
    for b in range(4):
        one = icp_projective(p, n, w, depth[b], K, init[b : b + 1], opt)
        torch.testing.assert_close(batched.cam_from_model.rotation[b], one.cam_from_model.rotation[0])
        torch.testing.assert_close(batched.cam_from_model.translation[b], one.cam_from_model.translation[0])
        assert batched.iterations[b] == one.iterations[0]
    assert batched.converged.tolist() == [True, True, True, False]
    assert batched.inlier_ratio[3] == 0 and math.isnan(batched.rmse[3].item())
    # the empty problem keeps its start pose
    torch.testing.assert_close(batched.cam_from_model.rotation[3], init.rotation[3])


@needs_render
@pytest.mark.parametrize("noisy", [False, True], ids=["clean", "quantised-holes"])
def test_matches_kdtree_reference(noisy: bool) -> None:
    # With full random noise the two pick different noisy samples (closest point prefers the
    # samples nearest the model), so they agree only statistically: bench/rigid.py reports that
    # case on the real rigs at VGA. Here: deterministic depth steps, holes and shadows.
    pytest.importorskip("scipy")
    if noisy:
        pytest.importorskip("torchface.synth.noise")
    gt = head_pose(15.0, -8.0, 0.0)
    noise = {"axial": False, "lateral_px": 0.0}
    depth = _render([gt], noise_seed=3, **noise) if noisy else _render([gt])
    p, n, w = _inputs()
    K = small_intrinsics().K(torch.float64)
    init = _perturb(gt, (0.01, -0.015, 0.01), (0.002, -0.002, 0.003))
    init = Rigid(init.rotation[None], init.translation[None])
    # tight convergence so that both report their optimum, not an early stop
    opt = IcpOptions(max_iterations=40, converge_rotation_rad=1e-6, converge_translation_m=1e-7)
    a = icp_projective(p, n, w, depth, K, init, opt)
    b = icp_kdtree_reference(p, n, w, depth, K, init, opt)
    rot, tr = _errors(a.cam_from_model, b.cam_from_model)
    assert rot.item() < 0.1 and tr.item() < 0.5, (rot, tr)


@needs_render
@pytest.mark.parametrize("normals", ["model", "data"])
def test_nan_holes_are_zero_holes(normals: str) -> None:
    # the depth map is read as given (the kernel cleans the gathered pixels): NaN holes must
    # give exactly what zero holes give, with finite results
    gt = head_pose(10.0, 5.0, 0.0)
    depth = _render([gt])
    g = torch.Generator().manual_seed(0)
    holes = torch.rand(depth.shape, generator=g) < 0.15
    holes[:, 20:40, 30:50] = True  # and a large one on the face
    zero, nan = depth.masked_fill(holes, 0.0), depth.masked_fill(holes, float("nan"))
    p, n, w = _inputs()
    K = small_intrinsics().K(torch.float64)
    init = _perturb(gt, (0.01, -0.01, 0.01), (0.002, -0.002, 0.003))
    init = Rigid(init.rotation[None], init.translation[None])
    opt = IcpOptions(max_iterations=10, normals=normals)  # type: ignore[arg-type]
    a = icp_projective(p, n, w, zero, K, init, opt)
    b = icp_projective(p, n, w, nan, K, init, opt)
    assert torch.equal(a.cam_from_model.rotation, b.cam_from_model.rotation)
    assert torch.equal(a.cam_from_model.translation, b.cam_from_model.translation)
    assert torch.equal(a.inliers, b.inliers) and torch.equal(a.rmse, b.rmse)
    assert bool(torch.isfinite(b.cam_from_model.rotation).all()) and int(b.inliers[0]) > 100


def test_options_are_checked() -> None:
    with pytest.raises(TorchfaceError, match="normals"):
        IcpOptions(normals="bogus")  # type: ignore[arg-type]
    with pytest.raises(TorchfaceError, match="max_iterations"):
        IcpOptions(max_iterations=0)
    with pytest.raises(TorchfaceError, match="initial_distance_m"):
        IcpOptions(initial_distance_m=0.001, max_distance_m=0.01)


def test_region_weights_and_subsample() -> None:
    rig = make_face_rig()
    w = region_weights(rig.neutral, rig.regions)
    assert float(w[rig.regions["rigid"]].min()) > float(w[rig.regions["mouth"]].max())
    assert float(w[rig.regions["eye_left"]].max()) < float(w[rig.regions["rigid"]].min())
    idx = subsample(w, 500)
    assert idx.numel() == 500 and bool((idx[1:] > idx[:-1]).all())
    assert subsample(w, 10**6).numel() == int((w > 0).sum())
