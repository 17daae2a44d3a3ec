"""The projective kernel against a per-point numpy loop: projection, stencil lookup (holes, edges,
image borders, normals), nearest-pixel depth and the projected box; batch vs per sample."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from tests.conftest import TOLERANCE
from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.projective import MIN_DEPTH_M, bounding_box, depth_at, lookup, project

H, W = 24, 32


def _K(B: int, dtype: torch.dtype) -> torch.Tensor:
    # per-sample intrinsics that differ, so a mixed-up batch index shows
    K = torch.zeros(B, 3, 3, dtype=dtype)
    for b in range(B):
        K[b] = torch.tensor([[40.0 + 3 * b, 0, 15.5 + b], [0, 41.0 - b, 11.5 - 0.5 * b], [0, 0, 1]])
    return K


def _depth(B: int, seed: int) -> torch.Tensor:
    """Depth maps with a slope, a depth step (edge), zero holes, NaN holes and a noisy patch;
    values on a 1/4096 m grid (exact in float32)."""
    g = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    out = []
    for b in range(B):
        z = 0.6 + 0.004 * u + 0.002 * v + 0.05 * b
        z[:, 20:] += 0.25  # a step: an edge at column 20
        z += g.uniform(-0.004, 0.004, z.shape) * (u < 8)  # rough patch: some neighbours exceed edge_rel
        z = np.round(z * 4096) / 4096
        z[g.random(z.shape) < 0.04] = 0.0
        z[g.random(z.shape) < 0.03] = np.nan
        z[5:8, 10:13] = 0.0
        out.append(z)
    return torch.tensor(np.stack(out))


def _uv(B: int, N: int, seed: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Subpixel coordinates over the image and a pixel or two beyond it, never near a rounding tie."""
    g = np.random.default_rng(seed)
    u = g.integers(-2, W + 2, (B, N)) + g.uniform(-0.45, 0.45, (B, N))
    v = g.integers(-2, H + 2, (B, N)) + g.uniform(-0.45, 0.45, (B, N))
    return torch.tensor(u, dtype=dtype), torch.tensor(v, dtype=dtype)


def naive_lookup(depth: np.ndarray, K: np.ndarray, u: np.ndarray, v: np.ndarray, s: int, edge_rel: float):
    """Per-point loop over one sample, float64: (points, normals, valid, ambiguous, inside) where
    ``ambiguous`` marks a neighbour within rounding of the edge threshold (skipped in checks)."""
    z = np.nan_to_num(depth, nan=0.0)
    Hh, Ww = z.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    n_pts = len(u)
    P = np.zeros((n_pts, 3))
    Nn = np.zeros((n_pts, 3))
    ok = np.zeros(n_pts, bool)
    amb = np.zeros(n_pts, bool)
    ins = np.zeros(n_pts, bool)
    for i in range(n_pts):
        c, r = int(np.floor(u[i] + 0.5)), int(np.floor(v[i] + 0.5))
        if not (s <= c <= Ww - 1 - s and s <= r <= Hh - 1 - s):
            continue
        ins[i] = True
        zc = z[r, c]
        nb = [z[r, c - s], z[r, c + s], z[r - s, c], z[r + s, c]]
        if zc <= 0 or min(nb) <= 0:
            continue
        diffs = [abs(n - zc) for n in nb]
        amb[i] = any(abs(d - edge_rel * zc) < 1e-6 * zc for d in diffs)
        if max(diffs) >= edge_rel * zc:
            continue
        ok[i] = True
        # P(u, v) = z(u, v) ray(u, v): the tangents by the product rule, dz by central
        # differences over 2 s pixels, the ray's derivative exact; the normal -(P_u x P_v)
        ray = np.array([(c - cx) / fx, (r - cy) / fy, 1.0])
        P[i] = ray * zc
        du = (z[r, c + s] - z[r, c - s]) / (2 * s) * ray + zc * np.array([1 / fx, 0.0, 0.0])
        dv = (z[r + s, c] - z[r - s, c]) / (2 * s) * ray + zc * np.array([0.0, 1 / fy, 0.0])
        n = -np.cross(du, dv)
        Nn[i] = n / np.linalg.norm(n)
    return P, Nn, ok, amb, ins


@pytest.mark.parametrize(
    ("stencil", "edge_rel"),
    # the slope stays under 0.01 s, the rough patch and the step do not; above 1 only holes count
    [(1, 0.01), (2, 0.02), (3, 0.03), (2, 1.5)],
)
def test_lookup_matches_the_naive_loop(stencil: int, edge_rel: float, dtype: torch.dtype) -> None:
    B, N = 3, 600
    depth = _depth(B, seed=stencil).to(dtype)
    K = _K(B, dtype)
    u, v = _uv(B, N, seed=10 + stencil, dtype=dtype)
    out = lookup(depth, K, u, v, stencil_px=stencil, edge_rel=edge_rel)
    assert out.points.shape == (B, N, 3) and out.normals.shape == (B, N, 3)
    assert out.valid.shape == (B, N) and out.valid.dtype == torch.bool
    assert out.points.dtype == dtype and out.pixel.dtype == torch.long
    rtol, atol = TOLERANCE[dtype]
    for b in range(B):
        P, Nn, ok, amb, ins = naive_lookup(
            depth[b].double().numpy(),
            K[b].double().numpy(),
            u[b].double().numpy(),
            v[b].double().numpy(),
            stencil,
            edge_rel,
        )
        sure = ~amb
        assert sure.sum() > N * 0.9
        np.testing.assert_array_equal(out.valid[b].numpy()[sure], ok[sure])
        np.testing.assert_array_equal(out.inside[b].numpy(), ins)
        # every case shows up: valid pixels, holes/edges inside the image, outside the margin
        assert 0.1 * N < ok.sum() < 0.9 * N
        m = torch.from_numpy(ok & sure)
        torch.testing.assert_close(
            out.points[b][m].double(), torch.from_numpy(P[ok & sure]), rtol=rtol, atol=atol
        )
        # float32 normals: differences of nearby depths lose digits, hence a looser bound
        tol = 1e-4 if dtype == torch.float32 else 1e-9
        torch.testing.assert_close(
            out.normals[b][m].double(), torch.from_numpy(Nn[ok & sure]), rtol=0, atol=tol
        )
        # the flat index is the rounded pixel's wherever valid
        uu, vv = torch.round(u[b][m]).long(), torch.round(v[b][m]).long()
        assert torch.equal(out.pixel[b][m], vv * W + uu)


def test_lookup_batch_equals_per_sample_and_shared_K() -> None:
    B, N = 4, 300
    depth = _depth(B, seed=3)
    K = _K(B, torch.float64)
    u, v = _uv(B, N, seed=4, dtype=torch.float64)
    whole = lookup(depth, K, u, v, stencil_px=2, edge_rel=0.02)
    for b in range(B):
        one = lookup(depth[b : b + 1], K[b], u[b : b + 1], v[b : b + 1], stencil_px=2, edge_rel=0.02)
        assert torch.equal(one.valid[0], whole.valid[b])
        assert torch.equal(one.points[0], whole.points[b])
        assert torch.equal(one.normals[0], whole.normals[b])
        assert torch.equal(one.pixel[0], whole.pixel[b])


def test_lookup_plane_gives_its_normal_and_the_points_on_it() -> None:
    # the plane n.X = d seen by the camera: depth z(u, v) = d / (n . r(u, v)); every valid pixel's
    # point lies on the plane and its data normal is n (facing the camera) up to the central
    # difference's error (z is not linear in u on a tilted plane)
    K = torch.tensor([[50.0, 0, 15.5], [0, 50.0, 11.5], [0, 0, 1]], dtype=torch.float64)
    n = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    n = n / n.norm()
    d = -0.8
    v, u = torch.meshgrid(
        torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij"
    )
    r = torch.stack(((u - 15.5) / 50.0, (v - 11.5) / 50.0, torch.ones_like(u)), -1)
    depth = (d / (r @ n))[None]
    uq, vq = _uv(1, 400, seed=5, dtype=torch.float64)
    out = lookup(depth, K, uq, vq, stencil_px=2, edge_rel=0.05)
    assert out.valid.sum() > 200
    torch.testing.assert_close(out.normals[out.valid], n.expand(int(out.valid.sum()), 3), rtol=0, atol=2e-4)
    torch.testing.assert_close(
        out.points[out.valid] @ n, torch.full((int(out.valid.sum()),), d, dtype=torch.float64)
    )


@pytest.mark.parametrize("factor", [0.9, 1.1])
def test_edge_threshold_is_relative_to_the_centre_depth(factor: float) -> None:
    # a neighbour off by factor * edge_rel * z_centre: kept below the threshold, rejected above,
    # at 0.5 m and at 2 m alike (the threshold scales with depth)
    edge_rel = 0.02
    K = torch.tensor([[30.0, 0, 4.0], [0, 30.0, 4.0], [0, 0, 1]], dtype=torch.float64)
    for zc in (0.5, 2.0):
        depth = torch.full((1, 9, 9), zc, dtype=torch.float64)
        depth[0, 4, 6] = zc * (1 + factor * edge_rel)  # the right neighbour at stencil 2
        out = lookup(
            depth,
            K,
            torch.tensor([[4.0]], dtype=torch.float64),
            torch.tensor([[4.0]], dtype=torch.float64),
            stencil_px=2,
            edge_rel=edge_rel,
        )
        assert bool(out.valid[0, 0]) == (factor < 1)


def test_lookup_borders_nan_points_and_tiny_images() -> None:
    K = torch.tensor([[30.0, 0, 4.0], [0, 30.0, 4.0], [0, 0, 1]])
    depth = torch.ones(1, 9, 9)
    # the stencil margin: with s = 2 pixels 2..6 are inside, 1 and 7 are not
    u = torch.tensor([[2.0, 6.0, 1.0, 7.0, 4.0, float("nan"), float("inf"), -1e30]])
    v = torch.full_like(u, 4.0)
    out = lookup(depth, K, u, v, stencil_px=2, edge_rel=0.05)
    assert out.valid.tolist() == [[True, True, False, False, True, False, False, False]]
    assert bool(torch.isfinite(out.points).all()) and bool(torch.isfinite(out.normals).all())
    # an image too small for the stencil: nothing valid, no error
    small = lookup(
        torch.ones(1, 3, 3), K, torch.tensor([[1.0]]), torch.tensor([[1.0]]), stencil_px=2, edge_rel=0.05
    )
    assert not bool(small.valid.any())


def test_lookup_indexes_exactly_beyond_float32_integers() -> None:
    # 4100 x 4100 pixels: flat indices past 2^24, which float32 cannot count; a float32 lookup
    # must still read the right pixels
    H2 = W2 = 4100
    depth = torch.zeros(1, H2, W2)
    vv, uu = 4095, 4093  # flat index 16_793_593 > 2^24 = 16_777_216
    depth[0, vv - 1 : vv + 2, uu - 1 : uu + 2] = torch.tensor(
        [[1.0, 1.001, 1.0], [1.002, 1.003, 1.004], [1.0, 1.005, 1.0]]
    )
    K = torch.tensor([[3000.0, 0, 2049.5], [0, 3000.0, 2049.5], [0, 0, 1]])
    out = lookup(
        depth, K, torch.tensor([[uu + 0.2]]), torch.tensor([[vv - 0.3]]), stencil_px=1, edge_rel=0.05
    )
    assert bool(out.valid[0, 0]) and int(out.pixel[0, 0]) == vv * W2 + uu
    assert float(out.points[0, 0, 2]) == pytest.approx(1.003)


def test_lookup_checks_its_arguments() -> None:
    K = torch.eye(3)
    z = torch.ones(2, 5, 5)
    uv = torch.zeros(2, 3)
    with pytest.raises(ShapeError, match="depth"):
        lookup(z[0], K, uv, uv, edge_rel=0.1)
    with pytest.raises(ShapeError, match="u, v"):
        lookup(z, K, uv[:1], uv[:1], edge_rel=0.1)
    with pytest.raises(ShapeError, match="K"):
        lookup(z, torch.eye(3).expand(3, 3, 3), uv, uv, edge_rel=0.1)
    with pytest.raises(TorchfaceError, match="stencil_px"):
        lookup(z, K, uv, uv, stencil_px=0, edge_rel=0.1)
    with pytest.raises(TorchfaceError, match="edge_rel"):
        lookup(z, K, uv, uv, edge_rel=0.0)


def test_project_matches_the_pinhole_formula(dtype: torch.dtype) -> None:
    g = torch.Generator().manual_seed(0)
    B, N = 3, 50
    X = (torch.rand(B, N, 3, generator=g, dtype=torch.float64) - 0.5) * torch.tensor([0.4, 0.3, 1.0])
    X[..., 2] += 1.0
    X[0, 0, 2] = 0.0  # at the camera: clamped, finite
    X[0, 1, 2] = -0.5  # behind it: clamped too
    K = _K(B, torch.float64)
    p = project(X.to(dtype), K.to(dtype))
    rtol, atol = TOLERANCE[dtype]
    for b in range(B):
        for i in range(N):
            x, y, z = X[b, i].tolist()
            z = max(z, MIN_DEPTH_M)
            fx, fy, cx, cy = K[b, 0, 0].item(), K[b, 1, 1].item(), K[b, 0, 2].item(), K[b, 1, 2].item()
            want = torch.tensor([fx * x / z + cx, fy * y / z + cy, 1 / z], dtype=torch.float64)
            got = torch.stack((p.u[b, i], p.v[b, i], p.iz[b, i])).double()
            torch.testing.assert_close(got, want, rtol=rtol * 10, atol=atol)
    # a shared K is the same as the per-sample copies of it
    shared = project(X, K[1])
    torch.testing.assert_close(shared.u, project(X, K[1].expand(B, 3, 3)).u, rtol=0, atol=0)
    # a transposed (B, 3, N) block (the layout ICP keeps) gives the same numbers
    torch.testing.assert_close(project(X.transpose(1, 2).contiguous().transpose(1, 2), K).u, project(X, K).u)
    with pytest.raises(ShapeError, match="X"):
        project(X[0], K)


def test_depth_at_matches_the_naive_loop() -> None:
    B, N = 2, 400
    depth = _depth(B, seed=7)
    u, v = _uv(B, N, seed=8, dtype=torch.float64)
    z, inside = depth_at(depth, u, v)
    for b in range(B):
        for i in range(N):
            c, r = math.floor(u[b, i].item() + 0.5), math.floor(v[b, i].item() + 0.5)
            ins = 0 <= c < W and 0 <= r < H
            assert bool(inside[b, i]) == ins
            want = float(np.nan_to_num(depth[b, r, c].item(), nan=0.0)) if ins else 0.0
            assert z[b, i].item() == want
    assert bool((~inside).any()) and bool((inside & (z == 0)).any()) and bool((z > 0).any())


def test_bounding_box_against_a_loop() -> None:
    g = np.random.default_rng(2)
    u = torch.tensor(g.uniform(-3.0, 40.0, (2, 30)))
    v = torch.tensor(g.uniform(5.0, 20.0, (2, 30)))
    mask = torch.tensor(g.random((2, 30)) < 0.5)
    for m in (None, mask):
        uu = u.flatten().tolist() if m is None else u[m].tolist()
        vv = v.flatten().tolist() if m is None else v[m].tolist()
        want = (
            math.floor(min(uu)) - 3,
            math.floor(min(vv)) - 3,
            math.floor(max(uu)) + 4,
            math.floor(max(vv)) + 4,
        )
        assert bounding_box(u, v, m, margin_px=3) == want
    # exclusive upper end: a point at pixel 7 exactly gives the box [7, 8)
    assert bounding_box(torch.tensor([7.0]), torch.tensor([2.2])) == (7, 2, 8, 3)
    with pytest.raises(TorchfaceError, match="no point"):
        bounding_box(u, v, torch.zeros_like(mask))
    with pytest.raises(TorchfaceError, match="non-finite"):
        bounding_box(torch.tensor([float("nan")]), torch.tensor([1.0]))
    with pytest.raises(ShapeError):
        bounding_box(u, v[:1])
