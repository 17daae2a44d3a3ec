"""Expression reconstruction: warp the (identity-fitted) template onto one fused expression scan.

Three steps per expression scan, all in the frame of the scans (the template model frame after
the identity fit's rigid refinement; metres):

1. ``align_rigid``: a small rigid correction of the scan from point-to-plane ICP on the rig's
   ``rigid`` region (each segment of a capture is aligned on its own, so scans may disagree by a
   fraction of a millimetre/degree).
2. ``fit_weights``: the template's blendshape weights that best explain the scan (closest-point,
   point-to-plane rows ``A[v, k] = n_p . delta_kv``) with a Gaussian prior towards the protocol's
   generic weights, solved in [0, 1] by the box-constrained Gauss-Newton of ``torchface.solvers``,
   all expressions as one batch.
3. ``register``: non-rigid ICP from the blendshape fit to the scan. Unknowns are the vertex
   positions X (V, 3) (``mode: free``) or, by default (``mode: normal``), offsets d (V,) along
   the source's vertex normals, ``X = X0 + d n0`` (no tangential drift: depth cannot tell where
   along the surface a vertex belongs, and the vertex error counts it); the energy

       sum_v w_v c_v [ (n_p . (x_v - p_v))^2 + eps |x_v - p_v|^2 ]     data (plane + a little point)
     + stiffness |L (X - X0)|^2                                         smoothness of the displacement
     + sum_v prior_v |x_v - x0_v|^2                                     blendshape prior (X0 = step 2)

   with L the uniform graph Laplacian of the mesh, p_v the closest scan point of vertex v (k-d
   tree), c_v its confidence; pairs farther than ``max_distance_m`` or with normals more than
   ``max_normal_deg`` apart are rejected. The stiffness decreases over the schedule (coarse to
   fine). Each iteration is one sparse symmetric positive definite solve per scan, all scans of a
   capture in one conjugate-gradient run (``register_batch``); ``register_direct`` is the
   assembled-matrix SuperLU reference.

Mouth and eyes: depth is unreliable there (lips and lids are thin, the mouth opening and the
eyeballs give holes and flying pixels). What this module does there is *down-weight depth and
rely on the blendshape prior*: in the ``mouth``, ``eye_left`` and ``eye_right`` regions the data
weight is multiplied by ``region_data_weight`` and the prior weight by ``region_prior_gain``, so
those vertices follow the weight fit of step 2 (the template's own shape at the fitted weights)
more than the raw depth. No colour landmarks (lip contour, eyelids) are detected: on the
synthetic captures no detector here is reliable enough, so no texture constraint is claimed.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from torchface.config import ranged, ranged_items
from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.mesh import vertex_normals
from torchface.solvers import QuadraticTerm, solve_box

log = logging.getLogger(__name__)

UNRELIABLE_REGIONS = ("mouth", "eye_left", "eye_right")
MODES = ("normal", "free")


@dataclass
class NonrigidConfig:
    """Settings of the non-rigid registration (``configs/rig.yaml``, section ``nonrigid``)."""

    mode: str = "normal"  # "normal": displacement along the source's vertex normals; "free": 3-D
    stiffness: list[float] = ranged_items(lambda: [30.0, 10.0, 3.0], 0, 1e6, lo_open=True, max_items=16)
    iterations: int = ranged(3, 1, 100)  # correspondence updates per stiffness level
    point_to_point: float = ranged(0.1, 0, 1)  # eps: weight of the point-to-point part of the data term
    max_distance_m: float = ranged(0.008, 0, 1, lo_open=True)
    max_normal_deg: float = ranged(60.0, 0, 180, lo_open=True)
    prior: float = ranged(1.0, 0, 1e6)  # weight of |x_v - x0_v|^2 outside the unreliable regions
    region_data_weight: float = ranged(0.2, 0, 100)  # data weight in mouth/eyes (depth unreliable)
    region_prior_gain: float = ranged(20.0, 0, 1e6)  # prior weight multiplier in mouth/eyes
    # depth noise of a fused scan: scales the weight fit's data term
    sigma_m: float = ranged(0.001, 0, 1, lo_open=True)
    # std of the weight fit's Gaussian prior around the generic weights
    weight_sigma: float = ranged(0.3, 0, 100, lo_open=True)
    weight_iterations: int = ranged(3, 1, 100)  # correspondence updates of the weight fit
    rigid_iterations: int = ranged(5, 0, 1000)  # ICP iterations of the per-scan rigid correction (0: off)
    cg_rtol: float = ranged(1.0e-6, 0, 1, lo_open=True, hi_open=True)  # conjugate-gradient relative residual
    cg_max_iter: int = ranged(400, 1, 100_000)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise TorchfaceError(f"nonrigid.mode: expected one of {list(MODES)}, got {self.mode!r}")


@dataclass(frozen=True)
class NonrigidResult:
    """vertices: (V, 3) registered mesh; rms_m: point-to-plane RMS of the accepted pairs per
    iteration (last = final); inlier_ratio: accepted pairs / vertices at the end."""

    vertices: np.ndarray
    rms_m: list[float]
    inlier_ratio: float
    iterations: int


def uniform_laplacian(triangles: np.ndarray, V: int) -> sp.csr_matrix:
    """Uniform graph Laplacian ``L = I - D^-1 A`` (V, V) of a triangle mesh (rows of unused
    vertices are zero). ``(L X)_v`` is the vertex minus the mean of its one-ring."""
    t = np.asarray(triangles, dtype=np.int64)
    i = np.concatenate([t[:, 0], t[:, 1], t[:, 2], t[:, 1], t[:, 2], t[:, 0]])
    j = np.concatenate([t[:, 1], t[:, 2], t[:, 0], t[:, 0], t[:, 1], t[:, 2]])
    A = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(V, V)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(axis=1)).ravel()
    used = deg > 0
    inv = np.where(used, 1.0 / np.maximum(deg, 1.0), 0.0)
    L = sp.diags(used.astype(np.float64)) - sp.diags(inv) @ A
    return sp.csr_matrix(L)


def _normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    return vertex_normals(torch.from_numpy(vertices), torch.from_numpy(triangles)).numpy()


def _pairs(
    tree: cKDTree,
    scan_normals: np.ndarray,
    X: np.ndarray,
    nX: np.ndarray,
    max_distance: float,
    max_normal_deg: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Closest scan point of each vertex and whether the pair is accepted -> (idx (V,), ok (V,))."""
    d, idx = tree.query(X, distance_upper_bound=max_distance)
    ok = np.isfinite(d)
    idx = np.where(ok, idx, 0)
    ok &= (scan_normals[idx] * nX).sum(-1) > math.cos(math.radians(max_normal_deg))
    return idx, ok


def _check_scan(points: np.ndarray, normals: np.ndarray, confidence: np.ndarray | None, what: str) -> None:
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise ShapeError(f"{what}: points and normals must be (N, 3), got {points.shape}, {normals.shape}")
    if confidence is not None and confidence.shape != (points.shape[0],):
        raise ShapeError(f"{what}: confidence must be (N={points.shape[0]},), got {confidence.shape}")
    if points.shape[0] < 10:
        raise TorchfaceError(f"{what}: only {points.shape[0]} scan points, too few to register")


def align_rigid(
    vertices: np.ndarray,
    triangles: np.ndarray,
    mask: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    iterations: int = 5,
    max_distance_m: float = 0.01,
) -> np.ndarray:
    """Rigid ``model_from_scan`` (4, 4) that moves the scan onto the mesh's ``mask`` vertices.

    Point-to-plane ICP (mesh normals, closest scan point of each masked vertex); identity when too
    few pairs are found.
    """
    T = np.eye(4)
    nX = _normals(vertices, triangles)
    sel = np.flatnonzero(mask)
    if len(sel) < 6 or iterations <= 0:
        return T
    for _ in range(iterations):
        P = points @ T[:3, :3].T + T[:3, 3]
        tree = cKDTree(P)
        d, idx = tree.query(vertices[sel], distance_upper_bound=max_distance_m)
        ok = np.isfinite(d)
        if ok.sum() < 6:
            break
        x, n = vertices[sel[ok]], nX[sel[ok]]
        p = P[idx[ok]]
        # r = n . (p + w x p + dt - x): rows [p x n, n] (scan point moved by a small rotation w)
        J = np.concatenate([np.cross(p, n), n], axis=1)
        r = ((p - x) * n).sum(-1)
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        R = _rodrigues(delta[:3])
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = delta[3:]
        T = step @ T
        if np.linalg.norm(delta) < 1e-7:
            break
    return T


def _rodrigues(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-12:
        return np.eye(3)
    k = w / th
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * Kx + (1 - math.cos(th)) * Kx @ Kx


def fit_weights(
    neutral: np.ndarray,
    deltas: np.ndarray,
    triangles: np.ndarray,
    scans: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    generic: np.ndarray,
    vertex_weight: np.ndarray,
    cfg: NonrigidConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """Blendshape weights of the template for each scan, all scans in one batch.

    neutral: (V, 3); deltas: (m, V, 3); scans: E tuples (points (N, 3), normals (N, 3), conf (N,))
    generic: (E, m) protocol weights (start and prior centre); vertex_weight: (V,) data weights
    returns: (weights (E, m) in [0, 1], rms (E,) point-to-plane RMS in metres at the end)
    """
    E, m = generic.shape
    V = neutral.shape[0]
    trees = [cKDTree(p) for p, _, _ in scans]
    x = torch.from_numpy(np.clip(generic, 0, 1).astype(np.float64))
    flat = deltas.reshape(m, V * 3)
    generic = np.clip(generic, 0.0, 1.0).astype(np.float64)
    rms = np.zeros(E)
    for _ in range(max(1, cfg.weight_iterations)):
        A = np.zeros((E, V, m))
        b = np.zeros((E, V))
        w = np.zeros((E, V))
        for e, (pts, nrm, conf) in enumerate(scans):
            X = neutral + (x[e].numpy() @ flat).reshape(V, 3)
            idx, ok = _pairs(trees[e], nrm, X, _normals(X, triangles), cfg.max_distance_m, cfg.max_normal_deg)
            n = nrm[idx]
            # r_v = n_p . (neutral_v + sum_k x_k delta_kv - p):  A[v, k] = n_p . delta_kv
            A[e] = np.einsum("vc,kvc->vk", n, deltas)
            b[e] = ((pts[idx] - neutral) * n).sum(-1)
            w[e] = np.where(ok, vertex_weight * conf[idx], 0.0)
        # normal form per scan: E(x) = sum_v w_v (A_v x - b_v)^2 / sigma^2 + |x - generic|^2 / sigma_w^2
        Aw = A * (w / cfg.sigma_m**2)[..., None]
        H = 2.0 * (np.einsum("evk,evl->ekl", Aw, A) + np.eye(m) / cfg.weight_sigma**2)
        g = -2.0 * (np.einsum("evk,ev->ek", Aw, b) + generic / cfg.weight_sigma**2)
        term = QuadraticTerm(torch.from_numpy(H), torch.from_numpy(g))
        x = solve_box(term, x, 0.0, 1.0, max_iter=30).x
        r = np.einsum("evk,ek->ev", A, x.numpy()) - b
        rms = np.sqrt((w * r**2).sum(1) / np.maximum(w.sum(1), 1e-12))
    return x.numpy(), rms


def block_cg(
    apply: Callable[[np.ndarray], np.ndarray],
    b: np.ndarray,
    x0: np.ndarray,
    precondition: Callable[[np.ndarray], np.ndarray],
    rtol: float = 1e-6,
    max_iter: int = 500,
) -> tuple[np.ndarray, int, float]:
    """Preconditioned conjugate gradients for one SPD system on arrays of any shape.

    apply: x -> A x; precondition: r -> M^-1 r (SPD); b, x0: arrays of one shape
    returns: (x, iterations, relative residual |b - A x| / |b|)
    """
    x = x0.copy()
    r = b - apply(x)
    z = precondition(r)
    p = z.copy()
    rz = float((r * z).sum())
    nb = max(float(np.linalg.norm(b)), 1e-300)
    it = 0
    rel = float(np.linalg.norm(r)) / nb
    while it < max_iter and rel > rtol:
        Ap = apply(p)
        a = rz / float((p * Ap).sum())
        x += a * p
        r -= a * Ap
        rel = float(np.linalg.norm(r)) / nb
        it += 1
        z = precondition(r)
        rz_new = float((r * z).sum())
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, it, rel


def register_batch(
    sources: np.ndarray,
    triangles: np.ndarray,
    scans: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    cfg: NonrigidConfig | None = None,
    *,
    unreliable: np.ndarray | None = None,
    laplacian: sp.csr_matrix | None = None,
    labels: Sequence[str] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[NonrigidResult]:
    """Non-rigid ICP of E meshes onto E scans at once (energy in the module docstring).

    sources: (E, V, 3) start meshes (the blendshape fits); scans: E tuples (points (N, 3),
    normals (N, 3), confidence (N,) or None); unreliable: (V,) bool, vertices where depth is
    down-weighted and the prior raised (mouth, eyes); laplacian: (V, V) (default
    ``uniform_laplacian``).

    The E problems are independent; they share the Laplacian, so each iteration is one
    block-diagonal SPD system over all of them, solved by conjugate gradients (3x3 block-Jacobi
    preconditioner, warm-started at the previous iterate): one sparse (V, V) times dense
    (V, 3E) product per CG step.
    """
    cfg = cfg or NonrigidConfig()
    E, V, _ = sources.shape
    if len(scans) != E:
        raise ShapeError(f"register_batch: {E} sources but {len(scans)} scans")
    names = list(labels) if labels is not None else [f"scan {e}" for e in range(E)]
    confs = []
    for (p, n, c), what in zip(scans, names):
        _check_scan(p, n, c, what)
        confs.append(np.ones(len(p)) if c is None else np.asarray(c, dtype=np.float64))
    L = uniform_laplacian(triangles, V) if laplacian is None else laplacian
    LtL = sp.csr_matrix(L.T @ L)
    diag_LtL = LtL.diagonal()
    bad = np.zeros(V, dtype=bool) if unreliable is None else unreliable
    data_w = np.where(bad, cfg.region_data_weight, 1.0)
    prior_w = np.where(bad, cfg.prior * cfg.region_prior_gain, cfg.prior)
    trees = [cKDTree(p) for p, _, _ in scans]
    if cfg.mode not in MODES:
        raise TorchfaceError(f"nonrigid.mode: expected one of {list(MODES)}, got {cfg.mode!r}")
    X0 = sources.astype(np.float64)
    if cfg.mode == "normal":
        return _register_normal(X0, triangles, scans, trees, confs, cfg, LtL, data_w, prior_w, progress)
    X = X0.copy()
    rms: list[list[float]] = [[] for _ in range(E)]
    ok = np.zeros((E, V), dtype=bool)
    eye = np.eye(3)
    reg = prior_w[None, :, None]

    def lap(Y: np.ndarray) -> np.ndarray:
        # (LtL Y)[e, v, c] = sum_u LtL[v, u] Y[e, u, c]
        flat = LtL @ Y.transpose(1, 0, 2).reshape(V, -1)
        return flat.reshape(V, E, 3).transpose(1, 0, 2)

    total = len(cfg.stiffness) * cfg.iterations
    done = 0
    for stiffness in cfg.stiffness:
        for _ in range(cfg.iterations):
            M = np.zeros((E, V, 3, 3))
            Mp = np.zeros((E, V, 3))
            P = np.zeros((E, V, 3))
            Nn = np.zeros((E, V, 3))
            W = np.zeros((E, V))
            for e, ((pts, nrm, _), tree) in enumerate(zip(scans, trees)):
                idx, ok[e] = _pairs(
                    tree, nrm, X[e], _normals(X[e], triangles), cfg.max_distance_m, cfg.max_normal_deg
                )
                n = nrm[idx]
                W[e] = np.where(ok[e], data_w * confs[e][idx], 0.0)
                # data block per vertex: M_v = w_v (n n^T + eps I), rhs_v = M_v p_v
                M[e] = W[e][:, None, None] * (n[:, :, None] * n[:, None, :] + cfg.point_to_point * eye)
                P[e], Nn[e] = pts[idx], n
                Mp[e] = np.einsum("vab,vb->va", M[e], pts[idx])
            b = Mp + stiffness * lap(X0) + reg * X0

            def apply(Y: np.ndarray, M: np.ndarray = M, s: float = stiffness) -> np.ndarray:
                return np.einsum("evab,evb->eva", M, Y) + s * lap(Y) + reg * Y

            blocks = M + (stiffness * diag_LtL + prior_w)[None, :, None, None] * eye
            inv = np.linalg.inv(blocks)

            def precondition(r: np.ndarray, inv: np.ndarray = inv) -> np.ndarray:
                return np.einsum("evab,evb->eva", inv, r)

            X, its, rel = block_cg(apply, b, X, precondition, cfg.cg_rtol, cfg.cg_max_iter)
            r = ((X - P) * Nn).sum(-1)
            for e in range(E):
                rms[e].append(float(np.sqrt((W[e] * r[e] ** 2).sum() / max(W[e].sum(), 1e-12))))
            log.debug("non-rigid stiffness %g: CG %d iterations, relative residual %.1e", stiffness, its, rel)
            done += 1
            if progress is not None:
                progress(done, total)
    return [NonrigidResult(X[e], rms[e], float(ok[e].mean()), total) for e in range(E)]


def _register_normal(
    X0: np.ndarray,
    triangles: np.ndarray,
    scans: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray | None]],
    trees: list[cKDTree],
    confs: list[np.ndarray],
    cfg: NonrigidConfig,
    LtL: sp.csr_matrix,
    data_w: np.ndarray,
    prior_w: np.ndarray,
    progress: Callable[[int, int], None] | None,
) -> list[NonrigidResult]:
    """``register_batch`` with X = X0 + d n0 (d: (E, V) offsets along the source normals n0).

    Energy in d: sum_v w_v [(a_v d_v - b_v)^2 + eps (d_v - c_v)^2] + stiffness |L d|^2 + prior |d|^2
    with a = n_p . n0_v, b = n_p . (p - x0_v), c = n0_v . (p - x0_v) (the point-to-point part
    projected on the normal). A scalar SPD system per scan, all scans in one CG run (Jacobi).
    """
    E, V, _ = X0.shape
    N0 = np.stack([_normals(x, triangles) for x in X0])
    d = np.zeros((E, V))
    rms: list[list[float]] = [[] for _ in range(E)]
    ok = np.zeros((E, V), dtype=bool)
    diag_LtL = LtL.diagonal()
    total = len(cfg.stiffness) * cfg.iterations
    done = 0
    for stiffness in cfg.stiffness:
        for _ in range(cfg.iterations):
            X = X0 + d[..., None] * N0
            Wd = np.zeros((E, V))
            rhs = np.zeros((E, V))
            P = np.zeros((E, V, 3))
            Nn = np.zeros((E, V, 3))
            W = np.zeros((E, V))
            for e, ((pts, nrm, _), tree) in enumerate(zip(scans, trees)):
                idx, ok[e] = _pairs(
                    tree, nrm, X[e], _normals(X[e], triangles), cfg.max_distance_m, cfg.max_normal_deg
                )
                n, p = nrm[idx], pts[idx]
                W[e] = np.where(ok[e], data_w * confs[e][idx], 0.0)
                a = (n * N0[e]).sum(-1)
                b = (n * (p - X0[e])).sum(-1)
                c = (N0[e] * (p - X0[e])).sum(-1)
                Wd[e] = W[e] * (a * a + cfg.point_to_point)
                rhs[e] = W[e] * (a * b + cfg.point_to_point * c)
                P[e], Nn[e] = p, n
            diag = Wd + prior_w[None]

            def apply(Y: np.ndarray, diag: np.ndarray = diag, s: float = stiffness) -> np.ndarray:
                # (L^T L Y)[e, v] = sum_u LtL[v, u] Y[e, u]
                return diag * Y + s * (LtL @ Y.T).T

            pre = 1.0 / (diag + stiffness * diag_LtL[None])

            def jacobi(r: np.ndarray, pre: np.ndarray = pre) -> np.ndarray:
                return r * pre

            d, its, rel = block_cg(apply, rhs, d, jacobi, cfg.cg_rtol, cfg.cg_max_iter)
            X = X0 + d[..., None] * N0
            r = ((X - P) * Nn).sum(-1)
            for e in range(E):
                rms[e].append(float(np.sqrt((W[e] * r[e] ** 2).sum() / max(W[e].sum(), 1e-12))))
            log.debug("non-rigid (normal) stiffness %g: CG %d iterations, residual %.1e", stiffness, its, rel)
            done += 1
            if progress is not None:
                progress(done, total)
    X = X0 + d[..., None] * N0
    return [NonrigidResult(X[e], rms[e], float(ok[e].mean()), total) for e in range(E)]


def register(
    source: np.ndarray,
    triangles: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    confidence: np.ndarray | None = None,
    cfg: NonrigidConfig | None = None,
    *,
    unreliable: np.ndarray | None = None,
    laplacian: sp.csr_matrix | None = None,
    what: str = "scan",
) -> NonrigidResult:
    """Non-rigid ICP of one mesh ``source`` (V, 3) onto one scan (``register_batch`` with E = 1)."""
    return register_batch(
        source[None],
        triangles,
        [(points, normals, confidence)],
        cfg,
        unreliable=unreliable,
        laplacian=laplacian,
        labels=[what],
    )[0]


def register_direct(
    source: np.ndarray,
    triangles: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    confidence: np.ndarray | None = None,
    cfg: NonrigidConfig | None = None,
    *,
    unreliable: np.ndarray | None = None,
) -> np.ndarray:
    """Reference for tests: the same iterations with each (3V, 3V) system assembled as a scipy
    sparse matrix and solved directly (SuperLU). Slow; small meshes only. -> (V, 3)"""
    cfg = cfg or NonrigidConfig()
    V = source.shape[0]
    conf = np.ones(len(points)) if confidence is None else confidence
    LtL3 = sp.kron(
        sp.csr_matrix(uniform_laplacian(triangles, V).T @ uniform_laplacian(triangles, V)), sp.identity(3)
    )
    bad = np.zeros(V, dtype=bool) if unreliable is None else unreliable
    data_w = np.where(bad, cfg.region_data_weight, 1.0)
    P3 = sp.diags(np.repeat(np.where(bad, cfg.prior * cfg.region_prior_gain, cfg.prior), 3))
    tree = cKDTree(points)
    x0 = source.reshape(-1)
    X = source.copy()
    rows = np.repeat(np.arange(V) * 3, 9) + np.tile(np.repeat(np.arange(3), 3), V)
    cols = np.repeat(np.arange(V) * 3, 9) + np.tile(np.tile(np.arange(3), 3), V)
    for stiffness in cfg.stiffness:
        for _ in range(cfg.iterations):
            idx, ok = _pairs(tree, normals, X, _normals(X, triangles), cfg.max_distance_m, cfg.max_normal_deg)
            n = normals[idx]
            w = np.where(ok, data_w * conf[idx], 0.0)
            M = w[:, None, None] * (n[:, :, None] * n[:, None, :] + cfg.point_to_point * np.eye(3))
            D = sp.csr_matrix((M.reshape(-1), (rows, cols)), shape=(3 * V, 3 * V))
            rhs = np.einsum("vab,vb->va", M, points[idx]).reshape(-1) + stiffness * (LtL3 @ x0) + P3 @ x0
            X = splu(sp.csc_matrix(D + stiffness * LtL3 + P3)).solve(rhs).reshape(V, 3)
    return X


def unreliable_mask(regions: dict[str, Any], V: int) -> np.ndarray:
    """(V,) bool: union of the rig's mouth and eye regions (those it has)."""
    out = np.zeros(V, dtype=bool)
    for name in UNRELIABLE_REGIONS:
        if name in regions:
            out |= np.asarray(regions[name].cpu().numpy() if hasattr(regions[name], "cpu") else regions[name])
    return out
