"""Rigid registration of a model surface to a depth map: batched projective point-to-plane ICP.

Conventions (``torchface.geometry``): OpenCV camera axes (x right, y down, z forward), metres;
depth maps (..., H, W) in metres along z, 0 or NaN = invalid; poses ``cam_from_model`` as
``Rigid`` (rotation (B, 3, 3), translation (B, 3)); solver updates are axis-angle vectors.

Energy, per problem b of a batch of B:
``E(R, t) = sum_i w_i rho(n_i . (x_i - q_i))`` with ``x_i = R p_i + t`` the posed model point,
``n_i = R m_i`` its posed model normal (or the data normal, ``normals="data"``), ``q_i`` the
depth point it corresponds to and ``rho`` a Huber loss (iteratively reweighted).

Correspondence is *projective* (``torchface.geometry.projective``): ``q_i`` is the depth pixel
the posed point projects to, a gather, never a search. A pair is rejected when the pixel is
outside the image or a hole, lies on a depth edge (a neighbour ``stencil`` pixels away differs
by ``edge_m`` times the centre depth or more: the kernel's ``edge_rel``), is farther than the
iteration's distance gate (which shrinks from ``initial_distance_m`` to ``max_distance_m``), the
model point faces away from the camera, or the model and data normals differ by more than
``max_normal_angle_deg``. Data normals come from
the same gathered neighbours (a cross product of central differences), so no full-image normal
map is computed.

Each Gauss-Newton step solves a (B, 6, 6) system for a left increment ``(w, v)``:
``R <- exp(w) R``, ``t <- exp(w) t + v``. For model normals (which rotate with the pose) the
Jacobian row of residual i is ``[q_i x n_i, n_i]`` exactly; for fixed data normals it is
``[x_i x n_i, n_i]``. Both are checked against ``torch.func.jacfwd`` in the tests.

``icp_kdtree_reference`` is the slow reference: the same energy and rejection with closest-point
correspondence from a scipy k-d tree over the depth map's points, one problem at a time.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged
from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.projective import MIN_DEPTH_M, lookup, project
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, rodrigues

NormalMode = Literal["model", "data"]
NORMAL_MODES: tuple[str, ...] = ("model", "data")


@dataclass(frozen=True)
class IcpOptions:
    """Parameters of projective point-to-plane ICP.

    max_iterations: Gauss-Newton steps at most
    initial_distance_m, max_distance_m: distance gate of the first and of the late iterations
        (it shrinks geometrically by ``gate_decay`` per iteration down to ``max_distance_m``)
    gate_decay: factor in (0, 1] applied to the gate per iteration
    edge_m: depth-edge threshold at 1 m (scaled by depth: noise and steps grow with z)
    stencil_px: neighbour offset for data normals and the edge test
    max_normal_angle_deg: largest angle between model and data normal of a kept pair
    max_view_angle_deg: largest angle between a model normal and the ray to the camera
    huber_m: Huber threshold on point-to-plane residuals (0: plain least squares)
    normals: "model" (posed model normals, noise-free) or "data" (from the depth map)
    converge_rotation_rad, converge_translation_m: a step smaller than both ends the problem
    min_inliers: fewer kept pairs than this: the step is skipped and the problem not converged
    damping: Levenberg-style diagonal added to the normal equations (relative to its trace)
    """

    max_iterations: int = ranged(8, 1, 1000)
    initial_distance_m: float = ranged(0.02, 0, 1, lo_open=True)
    max_distance_m: float = ranged(0.008, 0, 1, lo_open=True)
    gate_decay: float = ranged(0.6, 0, 1, lo_open=True)
    edge_m: float = ranged(0.02, 0, 1, lo_open=True)
    stencil_px: int = ranged(2, 1, 8)
    max_normal_angle_deg: float = ranged(60.0, 0, 180, lo_open=True)
    max_view_angle_deg: float = ranged(80.0, 0, 90, lo_open=True)
    huber_m: float = ranged(0.003, 0, 1)
    normals: NormalMode = "model"
    converge_rotation_rad: float = ranged(5e-4, 0, 1)
    converge_translation_m: float = ranged(1e-4, 0, 1)
    min_inliers: int = ranged(30, 6, 1_000_000)
    damping: float = ranged(1e-6, 0, 1000)

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, want: str) -> None:
            if not ok:
                raise TorchfaceError(f"{name}: expected {want}, got {getattr(self, name)!r}")

        need(
            isinstance(self.max_iterations, int) and self.max_iterations >= 1, "max_iterations", "an int >= 1"
        )
        need(self.max_distance_m > 0, "max_distance_m", "> 0")
        need(self.initial_distance_m >= self.max_distance_m, "initial_distance_m", ">= max_distance_m")
        need(0 < self.gate_decay <= 1, "gate_decay", "a factor in (0, 1]")
        need(self.edge_m > 0, "edge_m", "> 0")
        need(isinstance(self.stencil_px, int) and 1 <= self.stencil_px <= 8, "stencil_px", "an int in [1, 8]")
        need(0 < self.max_normal_angle_deg <= 180, "max_normal_angle_deg", "an angle in (0, 180]")
        need(0 < self.max_view_angle_deg <= 90, "max_view_angle_deg", "an angle in (0, 90]")
        need(self.huber_m >= 0, "huber_m", ">= 0")
        need(self.normals in NORMAL_MODES, "normals", f"one of {list(NORMAL_MODES)}")
        need(self.converge_rotation_rad >= 0, "converge_rotation_rad", ">= 0")
        need(self.converge_translation_m >= 0, "converge_translation_m", ">= 0")
        need(isinstance(self.min_inliers, int) and self.min_inliers >= 6, "min_inliers", "an int >= 6")
        need(self.damping >= 0, "damping", ">= 0")

    def gate(self, iteration: int) -> float:
        """Distance gate (metres) of iteration ``iteration`` (0-based)."""
        return max(self.max_distance_m, self.initial_distance_m * self.gate_decay**iteration)


@dataclass(frozen=True)
class RigidResult:
    """Per-problem outcome of rigid registration (B problems).

    cam_from_model: the estimated poses, rotation (B, 3, 3), translation (B, 3)
    rmse: (B,) root mean square point-to-plane residual of the kept pairs, metres (NaN: none)
    inlier_ratio: (B,) kept pairs / candidate model points (in the image and facing the camera)
    converged: (B,) bool, the last step was below the convergence thresholds
    iterations: (B,) long, Gauss-Newton steps taken
    inliers: (B,) long, kept pairs at the last linearisation
    """

    cam_from_model: Rigid
    rmse: Tensor
    inlier_ratio: Tensor
    converged: Tensor
    iterations: Tensor
    inliers: Tensor


# ------------------------------------------------------------------------------ shared maths
def exp_update(R: Tensor, t: Tensor, delta: Tensor) -> tuple[Tensor, Tensor]:
    """Left increment of a pose: ``R' = exp(w) R``, ``t' = exp(w) t + v``.

    R: (..., 3, 3); t: (..., 3); delta: (..., 6) = (w axis-angle, v metres)
    """
    dR = axis_angle_to_matrix(delta[..., :3])
    return dR @ R, (dR @ t.unsqueeze(-1)).squeeze(-1) + delta[..., 3:]


def point_to_plane_residuals(
    delta: Tensor,
    R: Tensor,
    t: Tensor,
    points: Tensor,
    normals: Tensor,
    targets: Tensor,
    rotate_normals: bool,
) -> Tensor:
    """Residuals after the increment ``delta`` (the function the Jacobians differentiate).

    delta: (6,); R: (3, 3); t: (3,); points, normals: (N, 3) model frame if ``rotate_normals``
    (normals posed with the pose) else camera-frame fixed normals; targets: (N, 3) camera frame
    returns: (N,)
    """
    R1, t1 = exp_update(R, t, delta)
    x = points @ R1.T + t1
    n = normals @ R1.T if rotate_normals else normals
    return (n * (x - targets)).sum(-1)


def point_to_plane_jacobian(x: Tensor, n: Tensor, q: Tensor, rotate_normals: bool) -> Tensor:
    """Jacobian of ``point_to_plane_residuals`` at delta = 0.

    x: (..., N, 3) posed points; n: (..., N, 3) posed normals; q: (..., N, 3) targets
    returns: (..., N, 6), row i = [a x n_i, n_i] with a = q_i (rotating normals) or x_i (fixed)
    """
    a = q if rotate_normals else x
    return torch.cat((torch.linalg.cross(a, n, dim=-1), n), dim=-1)


def _as_batch(name: str, value: Tensor, B: int, trailing: tuple[int, ...]) -> Tensor:
    if value.ndim == len(trailing) + 1 and value.shape[0] in (1, B) and tuple(value.shape[1:]) == trailing:
        return value.expand(B, *trailing)
    if tuple(value.shape) == trailing:
        return value.expand(B, *trailing)
    raise ShapeError(
        f"{name}: expected ({B}, {', '.join(map(str, trailing))}) or without the batch, "
        f"got {tuple(value.shape)}"
    )


def icp_projective(
    points: Tensor,
    normals: Tensor,
    weights: Tensor,
    depth: Tensor,
    K: Tensor,
    init: Rigid,
    options: IcpOptions | None = None,
) -> RigidResult:
    """Register model points to depth maps by projective point-to-plane ICP (batched).

    points: (B, N, 3) or (N, 3) model frame, metres (the current expression, subsampled)
    normals: same shape, unit model-frame normals
    weights: (B, N) or (N,) >= 0 per-point weights (e.g. rigid skull over mouth and eyes)
    depth: (B, H, W) or (H, W) metres, 0/NaN invalid
    K: (3, 3) or (B, 3, 3) intrinsics
    init: ``cam_from_model`` start poses, rotation (B, 3, 3), translation (B, 3)
    returns: ``RigidResult`` with per-problem status
    """
    opt = options or IcpOptions()
    if depth.ndim == 2:
        depth = depth.unsqueeze(0)
    if depth.ndim != 3:
        raise ShapeError(f"depth: expected (B, H, W) or (H, W), got {tuple(depth.shape)}")
    B = depth.shape[0]
    R0 = _as_batch("init.rotation", init.rotation, B, (3, 3))
    t0 = _as_batch("init.translation", init.translation, B, (3,))
    dtype, dev = R0.dtype, R0.device
    N = points.shape[-2]
    # structure of arrays, (B, 3, N): per-component rows keep every op elementwise and
    # contiguous (reductions over a trailing dim of size 3 are slow for small N on CPU); at the
    # tracker's size (B = 1, N = 1500) the time goes into the number of ops, so each line
    # below covers all three components at once
    pT = _as_batch("points", points, B, (N, 3)).to(dtype).transpose(1, 2).contiguous()
    mT = _as_batch("normals", normals, B, (N, 3)).to(dtype).transpose(1, 2).contiguous()
    wts = _as_batch("weights", weights, B, (N,)).to(dtype)
    Kb = _as_batch("K", K, B, (3, 3)).to(dtype)
    weighted = wts > 0
    if opt.huber_m > 0:
        wts_h = wts * opt.huber_m
    cos_normal = math.cos(math.radians(opt.max_normal_angle_deg))
    cos_view = math.cos(math.radians(opt.max_view_angle_deg))
    rotate = opt.normals == "model"
    ones = wts.new_ones(B, 1, N)
    ones_t = ones.transpose(1, 2)
    jac_rows = _jacobian_rows(dtype, dev)

    # The per-problem part (the pose, the 6 x 6 solve, the update and the status) is B-sized:
    # it runs in float64 numpy on the host, whose per-call overhead is a fraction of torch's
    # (at B = 1 each torch op costs more to dispatch than to compute)
    R = R0.detach().cpu().numpy().astype(np.float64)
    t = t0.detach().cpu().numpy().astype(np.float64)
    active = np.ones(B, dtype=bool)
    converged = np.zeros(B, dtype=bool)
    iterations = np.zeros(B, dtype=np.int64)
    # (kept pairs, candidates, sum of squared residuals) at each problem's last linearisation
    stats = np.zeros((B, 3))

    for it in range(opt.max_iterations):
        Rt = torch.from_numpy(np.concatenate((R, t[:, :, None]), axis=2)).to(dtype=dtype, device=dev)
        Rm, tv = Rt.split((3, 1), dim=2)
        X = torch.baddbmm(tv, Rm, pT)  # (B, 3, N) camera frame
        Nm = torch.bmm(Rm, mT)
        proj = project(X.transpose(1, 2), Kb)
        # the depth map is gathered as it is (holes as 0 or NaN): the kernel cleans the 5 N
        # gathered values, not the H W map
        look = lookup(depth, Kb, proj.u, proj.v, stencil_px=opt.stencil_px, edge_rel=opt.edge_m)
        q = look.points.transpose(1, 2)  # (B, 3, N): the pixel centre at its depth
        nd = look.normals.transpose(1, 2)  # unit data normals facing the camera
        d = X - q
        # e the residual's normal, a the point the rotation acts on: Jacobian rows [a x e, e]
        # (see point_to_plane_jacobian)
        e, a = (Nm, q) if rotate else (nd, X)
        # five dot products in one product and one sum: (B, 5, N) =
        # (n . x, x . x, n_data . n, d . d, e . d) with n the posed model normal, d = x - q
        dots = (torch.stack((Nm, X, nd, d, e), dim=1) * torch.stack((X, X, Nm, d, d), dim=1)).sum(2)
        nx, xx, ndn, dd, ed = dots.unbind(1)
        # faces the camera: angle between n and the ray back to the camera (-x / |x|)
        facing = nx < -cos_view * xx.sqrt()
        cand = look.inside & (X.select(1, 2) > MIN_DEPTH_M) & weighted & facing
        gate = opt.gate(it)
        ok = cand & look.valid & (ndn > cos_normal) & (dd < gate * gate)
        okf = ok.to(dtype)
        r = ed * okf
        # IRLS weight of the Huber loss: w inside the threshold, w huber / |r| outside
        w = wts_h * okf / r.abs().clamp_min(opt.huber_m) if opt.huber_m > 0 else wts * okf
        # J (B, 6, N) in one product: [a x e, e] = M (a', e) with (a', e)[b, 3 j + k, n] =
        # a'_j e_k, a' = (a, 1) and M holding the Levi-Civita signs and the identity
        ae = (torch.cat((a, ones), dim=1).unsqueeze(2) * e.unsqueeze(1)).view(B, 12, N)
        J = torch.matmul(jac_rows, ae)
        # [H | g] and this linearisation's statistics in one product, (B, 9, 8):
        # H[b, i, j] = sum_n w J_i J_j, g[b, i] = sum_n w J_i r, then (kept, candidates, sum r^2)
        lhs = torch.cat((J * w.unsqueeze(1), torch.stack((okf, cand.to(dtype), r), dim=1)), dim=1)
        rhs = torch.cat((J.transpose(1, 2), r.unsqueeze(-1), ones_t), dim=2)
        host = torch.bmm(lhs, rhs).detach().cpu().numpy().astype(np.float64)
        Hm, g = host[:, :6, :6], host[:, :6, 6]
        now_h = np.stack((host[:, 6, 7], host[:, 7, 7], host[:, 8, 6]), axis=1)
        stats[active] = now_h[active]
        enough = now_h[:, 0] >= opt.min_inliers
        upd = active & enough
        if not upd.any():
            break
        tr = np.trace(Hm, axis1=1, axis2=2)
        Hm = Hm + (opt.damping * tr + 1e-12)[:, None, None] * np.eye(6)
        delta = np.zeros((B, 6))
        # the + 1e-12 keeps H positive definite even without damping and data (no LinAlgError)
        delta[upd] = -np.linalg.solve(Hm[upd], g[upd, :, None])[..., 0]
        R, t = _exp_update_np(R, t, delta)
        iterations += upd
        small = (np.linalg.norm(delta[:, :3], axis=1) < opt.converge_rotation_rad) & (
            np.linalg.norm(delta[:, 3:], axis=1) < opt.converge_translation_m
        )
        # a problem converges on a small step once the gate has reached its final size
        if gate <= opt.max_distance_m * (1 + 1e-9):
            done = upd & small
            converged |= done
            active &= ~done
        active &= enough
        if not active.any():
            break
    count, ncand, ss = (torch.from_numpy(c).to(dtype=dtype, device=dev) for c in stats.T)
    rmse = torch.where(count > 0, (ss / count.clamp_min(1)).sqrt(), ss.new_tensor(float("nan")))
    return RigidResult(
        Rigid(
            torch.from_numpy(R).to(dtype=dtype, device=dev), torch.from_numpy(t).to(dtype=dtype, device=dev)
        ),
        rmse,
        count / ncand.clamp_min(1),
        torch.from_numpy(converged).to(dev),
        torch.from_numpy(iterations).to(dev),
        count.long(),
    )


@functools.lru_cache(maxsize=8)
def _jacobian_rows(dtype: torch.dtype, device: torch.device) -> Tensor:
    """(6, 12) M with M (a', e) = [a x e, e] for the products (a', e)[3 j + k] = a'_j e_k of
    a' = (a_x, a_y, a_z, 1) and e (never modified: the cache shares it)."""
    M = torch.zeros(6, 12, dtype=torch.float64)
    for i, j, k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # (a x e)_i = a_j e_k - a_k e_j
        M[i, 3 * j + k], M[i, 3 * k + j] = 1.0, -1.0
    for k in range(3):
        M[3 + k, 9 + k] = 1.0  # 1 * e_k
    return M.to(dtype=dtype, device=device)


def _exp_update_np(R: np.ndarray, t: np.ndarray, delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp_update`` in float64 numpy: R (B, 3, 3), t (B, 3), delta (B, 6)."""
    dR = rodrigues(delta[:, :3])
    return dR @ R, (dR @ t[:, :, None])[:, :, 0] + delta[:, 3:]


# ------------------------------------------------------------------------------- reference
def icp_kdtree_reference(
    points: Tensor,
    normals: Tensor,
    weights: Tensor,
    depth: Tensor,
    K: Tensor,
    init: Rigid,
    options: IcpOptions | None = None,
) -> RigidResult:
    """The same energy with closest-point correspondence (scipy ``cKDTree``), one problem at a time.

    Arguments as ``icp_projective``. Data points are the depth map's valid pixels that pass the
    same hole and edge tests; their normals are the same central differences. A pair whose
    sideways offset (perpendicular to the normal) exceeds one pixel's footprint is rejected: on a
    dense cloud that only happens when the model point has no data under it, the case the
    projective lookup rejects as a hole. Float64 inside.
    """
    from scipy.spatial import cKDTree

    opt = options or IcpOptions()
    if depth.ndim == 2:
        depth = depth.unsqueeze(0)
    B, H, W = depth.shape
    R_all = _as_batch("init.rotation", init.rotation, B, (3, 3))
    t_all = _as_batch("init.translation", init.translation, B, (3,))
    N = points.shape[-2]
    P = _as_batch("points", points, B, (N, 3))
    M = _as_batch("normals", normals, B, (N, 3))
    Wt = _as_batch("weights", weights, B, (N,))
    Kb = _as_batch("K", K, B, (3, 3))
    s = opt.stencil_px
    cos_normal = math.cos(math.radians(opt.max_normal_angle_deg))
    cos_view = math.cos(math.radians(opt.max_view_angle_deg))
    rotate = opt.normals == "model"
    footprint_px = 1.0
    out_R, out_t, out_rmse, out_ratio, out_conv, out_it, out_inl = [], [], [], [], [], [], []
    for b in range(B):
        Kn = Kb[b].double().cpu().numpy()
        fx, fy, cx, cy = Kn[0, 0], Kn[1, 1], Kn[0, 2], Kn[1, 2]
        z = np.nan_to_num(depth[b].double().cpu().numpy(), nan=0.0)
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        pts = np.stack(((u - cx) / fx * z, (v - cy) / fy * z, z), axis=-1)
        good = np.zeros((H, W), bool)
        nd = np.zeros((H, W, 3))
        c = (slice(s, H - s), slice(s, W - s))
        zc = z[c]
        zl, zr = z[s : H - s, : W - 2 * s], z[s : H - s, 2 * s :]
        zu, zd = z[: H - 2 * s, s : W - s], z[2 * s :, s : W - s]
        nb = np.stack((zl, zr, zu, zd))
        good[c] = (zc > 0) & (nb > 0).all(0) & (np.abs(nb - zc).max(0) < opt.edge_m * zc)
        du = pts[s : H - s, 2 * s :] - pts[s : H - s, : W - 2 * s]
        dv = pts[2 * s :, s : W - s] - pts[: H - 2 * s, s : W - s]
        n_ = -np.cross(du, dv)
        nd[c] = n_ / np.maximum(np.linalg.norm(n_, axis=-1, keepdims=True), 1e-12)
        cloud, cloud_n = pts[good], nd[good]
        tree = cKDTree(cloud)
        R = R_all[b].double().cpu().numpy()
        t = t_all[b].double().cpu().numpy()
        p = P[b].double().cpu().numpy()
        mn = M[b].double().cpu().numpy()
        wt = Wt[b].double().cpu().numpy()
        conv, its, rm, ra, ninl = False, 0, math.nan, 0.0, 0
        for it in range(opt.max_iterations):
            x = p @ R.T + t
            n = mn @ R.T
            uu = np.round(fx * x[:, 0] / x[:, 2] + cx)
            vv = np.round(fy * x[:, 1] / x[:, 2] + cy)
            inside = (x[:, 2] > 1e-3) & (uu >= s) & (uu <= W - 1 - s) & (vv >= s) & (vv <= H - 1 - s)
            facing = -(n * x).sum(-1) > cos_view * np.linalg.norm(x, axis=-1)
            cand = inside & facing & (wt > 0)
            dist, j = tree.query(x, k=1)
            q = cloud[j]
            ndq = cloud_n[j]
            ok = cand & (dist < opt.gate(it)) & ((ndq * n).sum(-1) > cos_normal)
            nres = n if rotate else ndq
            r = (nres * (x - q)).sum(-1)
            # a dense cloud has a point within a pixel's footprint of any surface point: a
            # larger sideways offset means the model point has no data (a hole or beyond the
            # silhouette) and was paired with the data's border, which projective lookup rejects
            side = np.sqrt(np.maximum(dist**2 - r**2, 0.0))
            ok &= side < x[:, 2] / fx * footprint_px
            cnt = int(ok.sum())
            ninl = cnt
            rm = float(np.sqrt((r[ok] ** 2).mean())) if cnt else math.nan
            ra = cnt / max(int(cand.sum()), 1)
            if cnt < opt.min_inliers:
                break
            w = wt * ok
            if opt.huber_m > 0:
                w = w * np.minimum(1.0, opt.huber_m / np.maximum(np.abs(r), 1e-12))
            a = q if rotate else x
            J = np.concatenate((np.cross(a, nres), nres), axis=1)
            Hm = (J * w[:, None]).T @ J
            g = (J * w[:, None]).T @ np.where(ok, r, 0.0)
            Hm += (opt.damping * np.trace(Hm) + 1e-12) * np.eye(6)
            delta = -np.linalg.solve(Hm, g)
            Rt = exp_update(torch.from_numpy(R), torch.from_numpy(t), torch.from_numpy(delta))
            R, t = Rt[0].numpy(), Rt[1].numpy()
            its += 1
            if (
                np.linalg.norm(delta[:3]) < opt.converge_rotation_rad
                and np.linalg.norm(delta[3:]) < opt.converge_translation_m
                and opt.gate(it) <= opt.max_distance_m * (1 + 1e-9)
            ):
                conv = True
                break
        out_R.append(R)
        out_t.append(t)
        out_rmse.append(rm)
        out_ratio.append(ra)
        out_conv.append(conv)
        out_it.append(its)
        out_inl.append(ninl)
    dt = init.rotation.dtype
    return RigidResult(
        Rigid(torch.tensor(np.stack(out_R), dtype=dt), torch.tensor(np.stack(out_t), dtype=dt)),
        torch.tensor(out_rmse, dtype=dt),
        torch.tensor(out_ratio, dtype=dt),
        torch.tensor(out_conv),
        torch.tensor(out_it),
        torch.tensor(out_inl),
    )


# ------------------------------------------------------------------------------- helpers
@dataclass(frozen=True)
class RegionWeights:
    """Per-vertex ICP weights by rig region (the skull and forehead dominate, the mouth and eyes,
    which move with expression, count little).

    rigid: the rig's ``rigid`` region and the forehead (vertices above the eyes)
    face: every other face vertex (cheeks, nose, jaw line)
    mouth, eyes: the ``mouth`` and ``eye_left``/``eye_right`` (and ``eyeball_*``) regions;
    a ``tongue`` region gets weight 0
    """

    rigid: float = ranged(1.0, 0, 100)
    face: float = ranged(0.5, 0, 100)
    mouth: float = ranged(0.05, 0, 100)
    eyes: float = ranged(0.1, 0, 100)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (isinstance(v, int | float) and 0 <= v <= 100):
                raise TorchfaceError(f"{f.name}: expected a weight in [0, 100], got {v!r}")


def region_weights(neutral: Tensor, regions: dict[str, Tensor], w: RegionWeights | None = None) -> Tensor:
    """(V,) ICP weights of a rig's vertices from its region masks (see ``RegionWeights``).

    neutral: (V, 3) model frame
    regions: the rig's (V,) bool masks (``rigid``, ``mouth``, ``eye_left``, ``eye_right``, ...);
        ``rigid`` is the rig's still upper face (forehead, temples, nose bridge)
    """
    w = w or RegionWeights()
    V = neutral.shape[0]
    out = neutral.new_full((V,), w.face)
    eyes = torch.zeros(V, dtype=torch.bool, device=neutral.device)
    for name in ("eye_left", "eye_right"):
        if name in regions:
            eyes |= regions[name]
    if "rigid" in regions:
        out[regions["rigid"]] = w.rigid
    if "mouth" in regions:
        out[regions["mouth"]] = w.mouth
    for name, mask in regions.items():
        if name.startswith("eyeball"):
            eyes |= mask
    out[eyes] = w.eyes
    if "tongue" in regions:  # inside the mouth: never a surface the sensor sees reliably
        out[regions["tongue"]] = 0.0
    return out


def subsample(weights: Tensor, max_points: int) -> Tensor:
    """Indices (<= max_points,) of vertices with positive weight, evenly strided (deterministic)."""
    idx = torch.nonzero(weights > 0).squeeze(-1)
    if idx.numel() <= max_points:
        return idx
    pick = torch.linspace(0, idx.numel() - 1, max_points, device=idx.device).round().long()
    return idx[pick]
