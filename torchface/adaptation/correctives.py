"""Smooth per-vertex corrections of the neutral: what the identity basis cannot say of a face.

A template's identity modes span the faces it was built from; a real person is not quite among
them. The correction is a displacement field on the face, smooth, in the span of the face's
lowest manifold harmonics: the eigenvectors ``phi_j`` of the cotangent Laplacian (``L phi =
lambda M phi``, M the lumped vertex areas), free at the mesh's own borders and pinned to zero
where the face region meets the rest of the head, so the correction fades out there. Each
harmonic moves each axis: 3 x ``count`` modes of the neutral, ``phi_j(v) e_c``.

The prior is the Laplacian regularisation of Bouaziz et al. 2013 written in that basis, where it
is diagonal: a mode's std falls with its frequency, ``sigma_j = amplitude / (1 + lambda_j /
lambda_1)``, so the fit bends the face smoothly first and only the data it has earns detail.
Harmonics are scaled to unit RMS over the face, so ``amplitude`` is a displacement in metres;
each mode is then scaled by its std, so that its coefficient is N(0, 1) like an identity mode's
and both share one fit (``identity.fit_identity``).

The corrections carry to the expressions as the identity does: the rig's deltas are added to the
corrected neutral unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged
from torchface.errors import RigError
from torchface.models.rig import Rig


@dataclass(frozen=True)
class CorrectiveOptions:
    """count: harmonics of the correction (each moves three axes; 0: the identity basis alone);
    amplitude_m: the prior std of the smoothest harmonic's displacement. The rig's ``face``
    region is corrected (all of it when it has none)."""

    count: int = ranged(0, 0, 2000)
    amplitude_m: float = ranged(0.002, 0.0, 1.0, lo_open=True)


def cotangent_laplacian(vertices: np.ndarray, triangles: np.ndarray) -> tuple[object, np.ndarray]:
    """The cotangent Laplacian (V, V) scipy sparse, positive semi-definite (``x^T L x`` = the
    Dirichlet energy), and the lumped vertex areas (V,) (a third of each adjacent triangle)."""
    import scipy.sparse as sp

    V = len(vertices)
    P = vertices[triangles]  # (F, 3, 3)
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, o = (k + 1) % 3, (k + 2) % 3, k  # the edge (i, j) opposite corner o
        u, w = P[:, i] - P[:, o], P[:, j] - P[:, o]
        cross = np.linalg.norm(np.cross(u, w), axis=1)
        cot = (u * w).sum(1) / np.maximum(cross, 1e-20)
        rows += [triangles[:, i], triangles[:, j]]
        cols += [triangles[:, j], triangles[:, i]]
        vals += [0.5 * cot, 0.5 * cot]
    W = sp.coo_matrix(
        (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(V, V)
    ).tocsr()
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    area = np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1) / 2
    mass = np.bincount(triangles.ravel(), np.repeat(area / 3, 3), minlength=V)
    return L, mass


def face_harmonics(rig: Rig, count: int, region: str = "face") -> tuple[Tensor, Tensor]:
    """The ``count`` lowest harmonics of the rig's ``region`` (module docstring): (V, count)
    float64, unit mass-weighted RMS over the region and zero elsewhere, and their eigenvalues
    (count,) ascending. A rig without the region uses every vertex."""
    from scipy.sparse.linalg import eigsh

    V = rig.num_vertices
    inside = rig.regions.get(region)
    inside_np = np.ones(V, bool) if inside is None or not bool(inside.any()) else inside.numpy().astype(bool)
    tri = rig.triangles.numpy().astype(np.int64)
    tri = tri[inside_np[tri].all(1)]  # the region's own triangles
    used = np.zeros(V, bool)
    used[tri.ravel()] = True
    # pinned: region vertices that share a triangle with a vertex outside the region
    touching = rig.triangles.numpy()[~inside_np[rig.triangles.numpy()].all(1)].ravel()
    pinned = np.zeros(V, bool)
    pinned[touching] = True
    free = used & ~pinned
    idx = np.flatnonzero(free)
    if len(idx) <= count + 1:
        raise RigError(
            f"face_harmonics: {len(idx)} free vertices in region {region!r}, need more than {count + 1}"
        )
    L, mass = cotangent_laplacian(rig.neutral.double().numpy(), tri)
    Lf = L[idx][:, idx]  # type: ignore[index]
    import scipy.sparse as sp

    Mf = sp.diags(mass[idx])
    # shift-invert just below 0: the smallest eigenvalues, the constant one included when nothing is pinned
    scale = float(Lf.diagonal().mean() / mass[idx].mean())
    lam, phi = eigsh(Lf.tocsc(), k=count, M=Mf.tocsc(), sigma=-1e-3 * scale, which="LM")
    order = np.argsort(lam)
    lam, phi = np.maximum(lam[order], 0.0), phi[:, order]
    # unit RMS over the region, area-weighted (eigsh gives phi^T M phi = 1)
    phi *= np.sqrt(mass[idx].sum())
    out = np.zeros((V, count))
    out[idx] = phi
    return torch.from_numpy(out), torch.from_numpy(lam)


def corrective_basis(rig: Rig, count: int, amplitude_m: float, region: str = "face") -> Tensor:
    """Modes of the neutral's correction (3 count, V, 3) in the rig's dtype, each scaled by its
    prior std (module docstring) so that its coefficient is N(0, 1) like an identity mode's;
    harmonic j moving axis c is mode 3 j + c."""
    phi, lam = face_harmonics(rig, count, region)
    positive = lam[lam > 1e-9 * max(float(lam.max()), 1.0)]
    first = float(positive[0]) if positive.numel() else 1.0
    sigma = amplitude_m / (1.0 + lam / first)
    eye = torch.eye(3, dtype=torch.float64)
    # modes[3 j + c, v, :] = sigma_j phi[v, j] e_c
    modes = torch.einsum("vj,cd->jcvd", phi * sigma, eye).reshape(3 * count, rig.num_vertices, 3)
    return modes.to(rig.neutral.dtype)
