"""Example-based facial rigging (Li, Weise, Pauly, SIGGRAPH 2010): the user's blendshapes from
reconstructed example expressions, alternating with re-estimating the examples' weights.

Unknowns: the user's deltas D_j = B_j - B_0 (m, V, 3) with B_0 the user's reconstructed neutral.
For examples i with weights alpha_i (E, m) and reconstructed meshes S_i (targets T_i = S_i - B_0):

    E(D) = sum_i |sum_j alpha_ij D_j - T_i|^2
         + beta  sum_j |L D_j - L A_j|^2      transferred template deformation (Laplacian form)
         + gamma sum_j |D_j - A_j|^2          a weak anchor to the template's deltas

where A_j are the template's deltas (in the frame of the user's scans) and L the uniform graph
Laplacian (V, V). This is the *per-vertex Laplacian-coordinate* version of the paper's
deformation-gradient regulariser: the paper transfers each template shape's per-triangle
deformation gradients onto the user's neutral; here the template shape's Laplacian coordinates
are transferred unchanged (the user's local frames are taken to be the template's, which holds
for identity changes of millimetres to a centimetre). The anchor ``gamma`` fixes the Laplacian's
null space (translations) of shapes no example shows.

The normal equations are ``(G kron I_V + I_m kron (beta L^T L + gamma I)) vec(D) = rhs`` with
``G = alpha^T alpha`` (m, m). Diagonalising ``G = Q diag(lambda) Q^T`` decouples them into m
sparse (V, V) systems ``(lambda_k + gamma) I + beta L^T L``, one per eigenvalue (equal eigenvalues
share one factorisation; with fewer examples than shapes most are 0), each solved for the three
coordinates at once. Systems whose shift ``lambda_k + gamma`` is large against ``beta`` are well
conditioned and go together through one conjugate-gradient run; the others are factorised
(SuperLU). ``solve_blendshapes_dense`` builds the full (m V, m V) system as a reference.

Weight re-estimation (the paper's second step): for fixed D, each example's weights minimise
``|sum_j alpha_j D_j - T_i|^2 + mu |alpha - alpha_i^0|^2`` over [0, 1]^m (alpha^0: the start,
i.e. the protocol's generic weights), all examples as one batch of the box-constrained
Gauss-Newton in ``torchface.solvers``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import splu

from torchface.config import ranged
from torchface.errors import ShapeError
from torchface.solvers import QuadraticTerm, solve_box
from train.calibrate.nonrigid import block_cg

log = logging.getLogger(__name__)


@dataclass
class EBFRConfig:
    """Settings of the blendshape reconstruction (``configs/rig.yaml``, section ``ebfr``)."""

    beta: float = ranged(1.0, 0, 1e6)  # weight of the transferred-Laplacian regulariser
    gamma: float = ranged(1.0e-3, 0, 1e6)  # weight of the anchor to the template deltas
    mu: float = ranged(1.0e-5, 0, 1e6)  # m^2: weight of |alpha - alpha^0|^2 in the weight re-estimation
    alternations: int = ranged(4, 1, 100)  # solve D, re-estimate alpha, ... (1 = no re-estimation)
    reestimate_neutral: bool = False  # also re-estimate the neutral example's weights
    # eigenvalues of alpha^T alpha below this (relative) are the null space
    eig_tol: float = ranged(1e-9, 0, 1, lo_open=True, hi_open=True)
    # shifts lambda + gamma above this * beta are solved by plain CG
    cg_min_shift: float = ranged(0.05, 0, 1e6)


@dataclass(frozen=True)
class EBFRResult:
    """deltas: (m, V, 3) user deltas; weights: (E, m) final example weights; residual_m: RMS vertex
    distance of the examples' reconstruction per alternation (first: with the start weights)."""

    deltas: np.ndarray
    weights: np.ndarray
    residual_m: list[float]
    weight_change: list[float] = field(default_factory=list)


def _check(alpha: np.ndarray, targets: np.ndarray, template_deltas: np.ndarray) -> tuple[int, int, int]:
    if alpha.ndim != 2 or targets.ndim != 3 or targets.shape[2] != 3 or template_deltas.ndim != 3:
        raise ShapeError(
            f"EBFR: expected alpha (E, m), targets (E, V, 3), template deltas (m, V, 3); got "
            f"{alpha.shape}, {targets.shape}, {template_deltas.shape}"
        )
    E, m = alpha.shape
    V = targets.shape[1]
    if targets.shape[0] != E or template_deltas.shape != (m, V, 3):
        raise ShapeError(
            f"EBFR: alpha {alpha.shape}, targets {targets.shape}, "
            f"template deltas {template_deltas.shape} disagree"
        )
    return E, m, V


def _rhs(
    alpha: np.ndarray, targets: np.ndarray, A: np.ndarray, LtL: sp.csr_matrix, beta: float, gamma: float
) -> np.ndarray:
    """(m, V, 3): sum_i alpha_ij T_i + beta L^T L A_j + gamma A_j."""
    m, V, _ = A.shape
    # data[j, v, c] = sum_i alpha[i, j] targets[i, v, c]
    data = np.einsum("ij,ivc->jvc", alpha, targets)
    reg = (LtL @ A.transpose(1, 0, 2).reshape(V, m * 3)).reshape(V, m, 3).transpose(1, 0, 2)
    return data + beta * reg + gamma * A


def solve_blendshapes(
    alpha: np.ndarray,
    targets: np.ndarray,
    template_deltas: np.ndarray,
    laplacian: sp.csr_matrix,
    beta: float,
    gamma: float,
    eig_tol: float = 1e-9,
    cg_min_shift: float = 0.05,
    cg_rtol: float = 1e-9,
    factor: Any | None = None,
) -> np.ndarray:
    """The user deltas minimising E(D) (module docstring) by the decoupled sparse solves.

    alpha: (E, m); targets: (E, V, 3) = S_i - B_0; template_deltas: (m, V, 3); laplacian: (V, V)
    factor: ``null_space_factor(laplacian, beta, gamma)``, reused across calls (alternations)
    returns: (m, V, 3)
    """
    E, m, V = _check(alpha, targets, template_deltas)
    if gamma <= 0 and beta <= 0:
        raise ShapeError("EBFR: beta or gamma must be > 0 (otherwise unobserved shapes are undetermined)")
    L = sp.csr_matrix(laplacian)
    LtL = sp.csr_matrix(L.T @ L)
    rhs = _rhs(alpha, targets, template_deltas, LtL, beta, gamma)
    lam, Q = np.linalg.eigh(alpha.T @ alpha)  # G = Q diag(lam) Q^T
    lam = np.clip(lam, 0.0, None)
    # rotate into G's eigenbasis: rhs'[k] = sum_j Q[j, k] rhs[j]
    rot = np.einsum("jk,jvc->kvc", Q, rhs)
    out = np.empty_like(rot)
    BL = sp.csc_matrix(beta * LtL)
    shift = lam + gamma
    # well-conditioned systems (shift large against beta |L^T L| <= 16 beta): batched CG, one
    # sparse-dense product per step for all of them; the rest (near-null examples' space)
    # factorised, equal shifts sharing one factorisation
    iterative = shift >= cg_min_shift * max(beta, 1e-300)
    if iterative.any():
        cols = np.flatnonzero(iterative)
        b = rot[cols].transpose(1, 0, 2)  # (V, n, 3)
        c = shift[cols][None, :, None]
        diag = (beta * LtL.diagonal())[:, None, None] + c

        def apply(Y: np.ndarray) -> np.ndarray:
            return (BL @ Y.reshape(V, -1)).reshape(Y.shape) + c * Y

        x0 = b / c
        Y, its, rel = block_cg(apply, b, x0, lambda r: r / diag, rtol=cg_rtol, max_iter=2000)
        log.debug("EBFR: %d systems by CG, %d iterations, relative residual %.1e", len(cols), its, rel)
        out[cols] = Y.transpose(1, 0, 2)
    rest = np.flatnonzero(~iterative)
    if len(rest):
        # one factorisation F0 of beta L^T L + gamma I: exact for the null space of G (lambda = 0),
        # and the preconditioner of CG for the other small shifts (condition <= (lambda + gamma) / gamma)
        lu = factor if factor is not None else null_space_factor(laplacian, beta, gamma)
        null = rest[lam[rest] <= eig_tol * max(1.0, float(lam.max()))]
        small = rest[lam[rest] > eig_tol * max(1.0, float(lam.max()))]
        if len(null):
            b = rot[null].transpose(1, 0, 2).reshape(V, -1)
            out[null] = lu.solve(b).reshape(V, len(null), 3).transpose(1, 0, 2)
        if len(small):
            b = rot[small].transpose(1, 0, 2)
            c = shift[small][None, :, None]

            def apply_small(Y: np.ndarray) -> np.ndarray:
                return (BL @ Y.reshape(V, -1)).reshape(Y.shape) + c * Y

            def factor(r: np.ndarray) -> np.ndarray:
                return lu.solve(r.reshape(V, -1)).reshape(r.shape)

            Y, its, rel = block_cg(apply_small, b, factor(b), factor, rtol=cg_rtol, max_iter=2000)
            log.debug("EBFR: %d small-shift systems, %d CG iterations, residual %.1e", len(small), its, rel)
            out[small] = Y.transpose(1, 0, 2)
    # back from the eigenbasis: D[j] = sum_k Q[j, k] out[k]
    return np.einsum("jk,kvc->jvc", Q, out)


def null_space_factor(laplacian: sp.csr_matrix, beta: float, gamma: float) -> Any:
    """SuperLU factorisation of ``beta L^T L + gamma I`` (V, V), shared by every solve of one mesh."""
    L = sp.csr_matrix(laplacian)
    V = L.shape[0]
    return splu(sp.csc_matrix(beta * (L.T @ L) + gamma * sp.identity(V)))


def solve_blendshapes_dense(
    alpha: np.ndarray,
    targets: np.ndarray,
    template_deltas: np.ndarray,
    laplacian: sp.csr_matrix | np.ndarray,
    beta: float,
    gamma: float,
) -> np.ndarray:
    """Reference: the same minimiser from the full dense (m V, m V) normal equations (tiny meshes)."""
    E, m, V = _check(alpha, targets, template_deltas)
    L = sp.csr_matrix(laplacian).toarray()
    # unknown index (j, v); per coordinate c the same matrix
    H = np.kron(alpha.T @ alpha, np.eye(V)) + np.kron(np.eye(m), beta * L.T @ L + gamma * np.eye(V))
    out = np.empty((m, V, 3))
    for c in range(3):
        rhs = (
            np.einsum("ij,iv->jv", alpha, targets[..., c])
            + beta * (template_deltas[..., c] @ (L.T @ L).T)
            + gamma * template_deltas[..., c]
        )
        out[..., c] = np.linalg.solve(H, rhs.reshape(-1)).reshape(m, V)
    return out


def reestimate_weights(
    deltas: np.ndarray,
    targets: np.ndarray,
    alpha0: np.ndarray,
    mu: float,
    start: np.ndarray | None = None,
    vertex_weight: np.ndarray | None = None,
    max_iter: int = 50,
) -> np.ndarray:
    """Per example, argmin over [0, 1]^m of ``|sum_j a_j D_j - T_i|^2_W + mu |a - alpha0_i|^2``.

    deltas: (m, V, 3); targets: (E, V, 3); alpha0: (E, m) prior centres; start: (E, m) warm start
    vertex_weight: (V,) per-vertex weights W (None: 1)
    returns: (E, m)
    """
    m, V, _ = deltas.shape
    E = targets.shape[0]
    if targets.shape[1:] != (V, 3) or alpha0.shape != (E, m):
        raise ShapeError(
            f"weights: deltas {deltas.shape}, targets {targets.shape}, alpha0 {alpha0.shape} disagree"
        )
    w = np.ones(V) if vertex_weight is None else np.asarray(vertex_weight, dtype=np.float64)
    Dw = deltas * np.sqrt(w)[None, :, None]
    Df = Dw.reshape(m, -1)
    Tf = (targets * np.sqrt(w)[None, :, None]).reshape(E, -1)
    # E(a) = 1/2 a^T H a + g^T a + c: H = 2 (D D^T + mu I), g = -2 (D T_i + mu alpha0_i)
    H = 2.0 * (Df @ Df.T + mu * np.eye(m))
    g = -2.0 * (Tf @ Df.T + mu * alpha0)
    term = QuadraticTerm(torch.from_numpy(H), torch.from_numpy(g))
    x0 = torch.from_numpy(np.clip(alpha0 if start is None else start, 0.0, 1.0).astype(np.float64))
    return solve_box(term, x0, 0.0, 1.0, max_iter=max_iter).x.numpy()


def example_residual(deltas: np.ndarray, alpha: np.ndarray, targets: np.ndarray) -> float:
    """RMS vertex distance (metres) between sum_j alpha_ij D_j and T_i over all examples/vertices."""
    # rec[i, v, c] = sum_j alpha[i, j] deltas[j, v, c]
    rec = np.einsum("ij,jvc->ivc", alpha, deltas)
    return float(np.sqrt(((rec - targets) ** 2).sum(-1).mean()))


def ebfr(
    alpha0: np.ndarray,
    targets: np.ndarray,
    template_deltas: np.ndarray,
    laplacian: sp.csr_matrix,
    cfg: EBFRConfig | None = None,
    *,
    fixed_rows: np.ndarray | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> EBFRResult:
    """Alternate ``solve_blendshapes`` and ``reestimate_weights`` (module docstring).

    alpha0: (E, m) start weights (the prior centres of the re-estimation)
    fixed_rows: (E,) bool, examples whose weights are never re-estimated (e.g. the neutral)
    """
    cfg = cfg or EBFRConfig()
    E, m, V = _check(alpha0, targets, template_deltas)
    alpha = np.clip(alpha0, 0.0, 1.0).astype(np.float64)
    fixed = np.zeros(E, dtype=bool) if fixed_rows is None else np.asarray(fixed_rows, dtype=bool)
    residual: list[float] = []
    change: list[float] = []
    D = template_deltas
    n = max(1, cfg.alternations)
    lu = null_space_factor(laplacian, cfg.beta, cfg.gamma)
    for a in range(n):
        D = solve_blendshapes(
            alpha,
            targets,
            template_deltas,
            laplacian,
            cfg.beta,
            cfg.gamma,
            cfg.eig_tol,
            cfg.cg_min_shift,
            factor=lu,
        )
        residual.append(example_residual(D, alpha, targets))
        if a + 1 < n:
            new = reestimate_weights(D, targets, alpha0, cfg.mu, start=alpha)
            new[fixed] = alpha[fixed]
            change.append(float(np.abs(new - alpha).max()))
            alpha = new
        if progress is not None:
            progress(a + 1, n)
    log.info("EBFR: %d alternations, example residual %s mm", n, [round(r * 1e3, 3) for r in residual])
    return EBFRResult(D, alpha, residual, change)
