"""Identity modes that keep the head frame: each mode's rigid motion of the rigid region removed.

A template's identity mode ``I_j`` (V, 3) may move the skull as a whole (a longer head shifts the
forehead forward). A rig adapted along it would put the person's head frame somewhere else than
the template's, and head poses from adapted and calibrated rigs would not be comparable. So
each mode loses the infinitesimal rigid motion that best explains it on the rigid region:

    (w_j, t_j) = argmin sum_{v in rigid} |I_jv - (w x N_v + t)|^2,
    I'_jv = I_jv - (w_j x N_v + t_j)   for every vertex v.

The adapted neutral ``N + sum_j y_j I'_j`` then has no first-order rigid motion of its rigid
region for any y (a scale, which no rigid motion undoes, stays).

``align_head_frame`` does the same for a rig made another way (a calibrated user rig): it moves
the rig so that its rigid region lies on the template's.
"""

from __future__ import annotations

from dataclasses import replace

import torch
from torch import Tensor

from torchface.errors import RigError
from torchface.models.rig import Rig


def rigid_fields(points: Tensor) -> Tensor:
    """The six infinitesimal rigid motions at points (N, 3): (6, N, 3), rotations about the
    x, y, z axes (``w x p``) then translations."""
    zero = torch.zeros_like(points[:, 0])
    x, y, z = points.unbind(-1)
    one = torch.ones_like(x)
    rot = torch.stack(
        (
            torch.stack((zero, -z, y), -1),  # e_x x p
            torch.stack((z, zero, -x), -1),  # e_y x p
            torch.stack((-y, x, zero), -1),  # e_z x p
        )
    )
    trans = torch.stack(
        (
            torch.stack((one, zero, zero), -1),
            torch.stack((zero, one, zero), -1),
            torch.stack((zero, zero, one), -1),
        )
    )
    return torch.cat((rot, trans))


def head_frame_basis(rig: Rig) -> Tensor:
    """The rig's identity modes with their rigid-region rigid motion removed (module docstring):
    (k, V, 3) in the rig's dtype. A rig without a ``rigid`` region uses all its vertices."""
    if rig.identity is None:
        raise RigError("the rig has no identity basis: nothing to adapt the neutral along")
    return without_rigid_motion(rig, rig.identity)


def without_rigid_motion(rig: Rig, modes: Tensor) -> Tensor:
    """Displacement modes (k, V, 3) of the rig's neutral less the infinitesimal rigid motion that
    best explains each on the rig's ``rigid`` region (all vertices without one), in the rig's dtype."""
    rigid = rig.regions.get("rigid")
    mask = (
        rigid if rigid is not None and bool(rigid.any()) else torch.ones(rig.num_vertices, dtype=torch.bool)
    )
    N = rig.neutral.double()
    c = N[mask].mean(0)  # about the rigid region's centroid: a well-conditioned system
    G = rigid_fields(N - c)  # (6, V, 3)
    Gr = G[:, mask].reshape(6, -1)  # (6, 3R)
    modes = modes.double()
    # coefficients a[j] = argmin |I_j - a . G| on the rigid region (normal equations, 6 x 6)
    a = torch.linalg.solve(Gr @ Gr.T, Gr @ modes[:, mask].reshape(modes.shape[0], -1).T).T  # (k, 6)
    # I'[j, v, c] = I[j, v, c] - sum_s a[j, s] G[s, v, c]
    return (modes - torch.einsum("js,svc->jvc", a, G)).to(rig.neutral.dtype)


def align_head_frame(rig: Rig, template: Rig) -> tuple[Rig, Tensor, Tensor]:
    """``rig`` (the template's topology: a calibrated user rig) moved rigidly so that its rigid
    region lies on the template's in the least-squares sense (Kabsch), and the rotation (3, 3)
    and translation (3,) applied (``x' = R x + t``): a head pose of the moved rig and of the
    template then mean the same head frame. Deltas and identity modes are rotated with it."""
    if rig.num_vertices != template.num_vertices:
        n, nt = rig.num_vertices, template.num_vertices
        raise RigError(f"align_head_frame: {n} vertices, the template {nt}: not one mesh")
    rigid = template.regions.get("rigid")
    mask = (
        rigid if rigid is not None and bool(rigid.any()) else torch.ones(rig.num_vertices, dtype=torch.bool)
    )
    A, B = rig.neutral.double()[mask], template.neutral.double()[mask]
    ca, cb = A.mean(0), B.mean(0)
    U, _, Vt = torch.linalg.svd((A - ca).T @ (B - cb))
    d = torch.sign(torch.det(Vt.T @ U.T))  # a proper rotation, never a reflection
    R = Vt.T @ torch.diag(torch.stack((d.new_ones(()), d.new_ones(()), d))) @ U.T
    t = cb - R @ ca
    dt = rig.neutral.dtype
    Rf = R.to(dt)
    moved = replace(
        rig,
        neutral=(rig.neutral.double() @ R.T + t).to(dt),
        deltas=rig.deltas @ Rf.T,
        identity=None if rig.identity is None else rig.identity @ Rf.T,
    )
    return moved, R, t
