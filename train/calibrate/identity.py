"""Identity fit: the template's morphable model (identity basis) and a rigid refinement, fitted to
the user's fused neutral scan.

Unknowns: identity coefficients c (k,) (unit-variance modes) and a rigid ``scan_from_model``
(R, t). Model vertex v is ``x_v = R (neutral_v + sum_k c_k identity_kv) + t``. Each Gauss-Newton
iteration pairs every vertex with its closest scan point p (k-d tree; pairs farther than
``max_distance_m`` or with normals more than ``max_normal_deg`` apart are rejected) and
minimises

    sum_v w_v c_p (n_p . (x_v - p))^2 / sigma^2  +  reg |c|^2  +  |t|^2 / sigma_t^2

linearised in (dc, w, dt) (w a small rotation vector, ``R <- exp(w) R``). ``reg = 1`` is the
MAP estimate under the modes' N(0, 1) prior when sigma is the scan's noise. Vertices in the
mouth and eye regions get ``region_weight`` (depth is unreliable there). The rigid part absorbs
a small misalignment between the capture's frame and the template's.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from torchface.config import ranged
from torchface.errors import RigError, TorchfaceError
from torchface.models.rig import Rig
from train.calibrate.nonrigid import _normals, _pairs, _rodrigues, unreliable_mask

log = logging.getLogger(__name__)


@dataclass
class IdentityConfig:
    """Settings of the identity fit (``configs/rig.yaml``, section ``identity``)."""

    iterations: int = ranged(30, 1, 1000)
    sigma_m: float = ranged(0.002, 0, 1, lo_open=True)  # scan noise the data term is scaled by
    reg: float = ranged(1.0, 0, 1e6)  # weight of |c|^2 (1 = the N(0, 1) prior of the modes)
    rigid: bool = True  # refine scan_from_model
    # Gaussian prior on its translation (0 = none): the scale
    # mode and a translation along the view axis are nearly confounded on a frontal scan
    translation_sigma_m: float = ranged(0.003, 0, 1)
    # first iteration; shrinks to max_distance_final_m
    max_distance_m: float = ranged(0.02, 0, 1, lo_open=True)
    max_distance_final_m: float = ranged(0.004, 0, 1, lo_open=True)
    max_normal_deg: float = ranged(60.0, 0, 180, lo_open=True)
    region_weight: float = ranged(0.2, 0, 100)


@dataclass(frozen=True)
class IdentityResult:
    """coeffs: (k,); scan_from_model: (4, 4); vertices: (V, 3) fitted neutral in the scan frame;
    rms_m: point-to-plane RMS per iteration; inlier_ratio: accepted pairs / vertices at the end."""

    coeffs: np.ndarray
    scan_from_model: np.ndarray
    vertices: np.ndarray
    rms_m: list[float]
    inlier_ratio: float


def fit_identity(
    template: Rig,
    points: np.ndarray,
    normals: np.ndarray,
    confidence: np.ndarray | None = None,
    cfg: IdentityConfig | None = None,
) -> IdentityResult:
    """Fit ``template.identity`` (and a rigid refinement) to a neutral scan.

    points, normals: (N, 3) scan in (about) the template's model frame, metres
    confidence: (N,) per-point weights (None: 1)
    """
    cfg = cfg or IdentityConfig()
    if template.identity is None:
        raise RigError("identity fit: the template rig has no identity basis")
    if points.ndim != 2 or points.shape[1] != 3 or normals.shape != points.shape:
        raise TorchfaceError(
            f"neutral scan: points/normals must be (N, 3), got {points.shape}, {normals.shape}"
        )
    if len(points) < 50:
        raise TorchfaceError(f"neutral scan: only {len(points)} points, too few for an identity fit")
    neutral = template.neutral.detach().cpu().double().numpy()
    basis = template.identity.detach().cpu().double().numpy()  # (k, V, 3)
    tri = template.triangles.cpu().numpy()
    k, V = basis.shape[:2]
    conf = np.ones(len(points)) if confidence is None else np.asarray(confidence, dtype=np.float64)
    vw = np.where(unreliable_mask(template.regions, V), cfg.region_weight, 1.0)
    tree = cKDTree(points)
    c = np.zeros(k)
    R, t = np.eye(3), np.zeros(3)
    rms: list[float] = []
    ok = np.zeros(V, dtype=bool)
    for it in range(cfg.iterations):
        frac = it / max(cfg.iterations - 1, 1)
        max_d = math.exp(
            (1 - frac) * math.log(cfg.max_distance_m) + frac * math.log(cfg.max_distance_final_m)
        )
        Y = neutral + np.einsum("k,kvc->vc", c, basis)  # model-frame vertices
        X = Y @ R.T + t
        idx, ok = _pairs(tree, normals, X, _normals(X, tri), max_d, cfg.max_normal_deg)
        if ok.sum() < 3 * (k + 6):
            raise TorchfaceError(
                f"neutral scan: only {int(ok.sum())} vertices find a scan point within {max_d * 1e3:.1f} mm; "
                "is the scan in the template's frame?"
            )
        sel = np.flatnonzero(ok)
        n, p, x = normals[idx[sel]], points[idx[sel]], X[sel]
        w = vw[sel] * conf[idx[sel]] / cfg.sigma_m**2
        r = ((x - p) * n).sum(-1)
        rms.append(float(np.sqrt((w * r**2).sum() / w.sum())))
        # dr/dc_k = n . (R identity_kv); dr/dw = x x n (about the origin of the scan frame); dr/dt = n
        Jc = np.einsum("vc,kvc->vk", n, basis[:, sel] @ R.T)
        cols = [Jc]
        if cfg.rigid:
            cols += [np.cross(x, n), n]
        J = np.concatenate(cols, axis=1)
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        H[:k, :k] += cfg.reg * np.eye(k)
        g[:k] += cfg.reg * c
        if cfg.rigid:
            H[k:, k:] += 1e-6 * np.trace(H[k:, k:]) / 6 * np.eye(6)
            if cfg.translation_sigma_m > 0:
                # |t + dt|^2 / sigma_t^2 (t' = dR t + dt ~ t + dt)
                H[k + 3 :, k + 3 :] += np.eye(3) / cfg.translation_sigma_m**2
                g[k + 3 :] += t / cfg.translation_sigma_m**2
        step = -np.linalg.solve(H, g)
        c = c + step[:k]
        if cfg.rigid:
            dR = _rodrigues(step[k : k + 3])
            R, t = dR @ R, dR @ t + step[k + 3 :]
        if np.abs(step).max() < 1e-7:
            break
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    Y = neutral + np.einsum("k,kvc->vc", c, basis)
    log.info(
        "identity fit: %d coefficients, rms %.3f mm, %.0f%% vertices paired",
        k,
        rms[-1] * 1e3,
        100 * float(ok.mean()),
    )
    return IdentityResult(c, T, Y @ R.T + t, rms, float(ok.mean()))
