"""Rigid transforms, named by the frames they map (``cam_from_head``: head frame -> camera frame).

A rigid transform is a rotation matrix ``R`` (..., 3, 3) and a translation ``t`` (..., 3), so that
``x_cam = R @ x_head + t``. Solvers update rotations as axis-angle vectors (..., 3) (direction =
axis, norm = angle in radians). Quaternions follow kornia's order (w, x, y, z); the TUM file
format's (qx, qy, qz, qw) is converted where those files are read and written.
"""

from __future__ import annotations

from dataclasses import dataclass

import kornia.geometry.conversions as kconv
import numpy as np
import torch
from torch import Tensor

from torchface.errors import check_trailing


@dataclass(frozen=True)
class Rigid:
    """A batch of rigid transforms ``dst_from_src``: rotation (..., 3, 3), translation (..., 3)."""

    rotation: Tensor
    translation: Tensor

    @classmethod
    def identity(cls, *batch: int, dtype: torch.dtype = torch.float32) -> Rigid:
        R = torch.eye(3, dtype=dtype).expand(*batch, 3, 3).clone()
        return cls(R, torch.zeros(*batch, 3, dtype=dtype))

    @classmethod
    def from_axis_angle(cls, axis_angle: Tensor, translation: Tensor) -> Rigid:
        return cls(axis_angle_to_matrix(axis_angle), translation)

    @classmethod
    def from_matrix(cls, T: Tensor) -> Rigid:
        """From homogeneous (..., 4, 4)."""
        check_trailing("T", T, (4, 4))
        return cls(T[..., :3, :3], T[..., :3, 3])

    def matrix(self) -> Tensor:
        """Homogeneous (..., 4, 4)."""
        T = self.rotation.new_zeros(*self.rotation.shape[:-2], 4, 4)
        T[..., :3, :3] = self.rotation
        T[..., :3, 3] = self.translation
        T[..., 3, 3] = 1.0
        return T

    def apply(self, points: Tensor) -> Tensor:
        """points: (..., N, 3) in the source frame -> (..., N, 3) in the destination frame."""
        # x_dst[..., n, i] = sum_j R[..., i, j] x_src[..., n, j] + t[..., i]
        return points @ self.rotation.transpose(-1, -2) + self.translation.unsqueeze(-2)

    def rotate(self, vectors: Tensor) -> Tensor:
        """Directions (..., N, 3): rotation only."""
        return vectors @ self.rotation.transpose(-1, -2)

    def inverse(self) -> Rigid:
        Rt = self.rotation.transpose(-1, -2)
        return Rigid(Rt, -(Rt @ self.translation.unsqueeze(-1)).squeeze(-1))

    def compose(self, other: Rigid) -> Rigid:
        """``self ∘ other``: a_from_b.compose(b_from_c) = a_from_c."""
        R = self.rotation @ other.rotation
        t = (self.rotation @ other.translation.unsqueeze(-1)).squeeze(-1) + self.translation
        return Rigid(R, t)

    def axis_angle(self) -> Tensor:
        return matrix_to_axis_angle(self.rotation)

    def quaternion_wxyz(self) -> Tensor:
        return kconv.rotation_matrix_to_quaternion(self.rotation.contiguous())

    def __getitem__(self, idx: int | slice | Tensor) -> Rigid:
        return Rigid(self.rotation[idx], self.translation[idx])


def axis_angle_to_matrix(axis_angle: Tensor) -> Tensor:
    """Rodrigues' formula, smooth at zero. axis_angle: (..., 3) -> (..., 3, 3)."""
    check_trailing("axis_angle", axis_angle, (3,))
    theta2 = (axis_angle * axis_angle).sum(-1, keepdim=True).unsqueeze(-1)
    theta = theta2.clamp_min(1e-30).sqrt()
    small = theta2 < 1e-8
    # sin(t)/t and (1-cos t)/t^2 by their Taylor series near 0, where the closed forms lose digits
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2.clamp_min(1e-30))
    x, y, z = axis_angle.unbind(-1)
    zero = torch.zeros_like(x)
    Kx = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), dim=-1).reshape(*x.shape, 3, 3)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    return eye + a * Kx + b * (Kx @ Kx)


def rodrigues(axis_angle: np.ndarray) -> np.ndarray:
    """``axis_angle_to_matrix`` in numpy float64, (..., 3) -> (..., 3, 3): for the few rotations
    of a solver's pose update per iteration, where torch's per-operation cost is far above the
    arithmetic (no autograd: use ``axis_angle_to_matrix`` where gradients flow)."""
    w = np.asarray(axis_angle, dtype=np.float64)
    theta2 = (w * w).sum(-1)[..., None, None]
    small = theta2 < 1e-8
    theta = np.sqrt(np.maximum(theta2, 1e-30))
    # sin(t)/t and (1-cos t)/t^2 by their Taylor series near 0, where the closed forms lose digits
    a = np.where(small, 1 - theta2 / 6, np.sin(theta) / theta)
    b = np.where(small, 0.5 - theta2 / 24, (1 - np.cos(theta)) / np.maximum(theta2, 1e-30))
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    zero = np.zeros_like(x)
    K = np.stack((zero, -z, y, z, zero, -x, -y, x, zero), axis=-1).reshape(*x.shape, 3, 3)
    return np.eye(3) + a * K + b * (K @ K)


def matrix_to_axis_angle(R: Tensor) -> Tensor:
    """Inverse of ``axis_angle_to_matrix`` (angles in [0, pi]). R: (..., 3, 3) -> (..., 3)."""
    check_trailing("R", R, (3, 3))
    q = kconv.rotation_matrix_to_quaternion(R.contiguous())
    return kconv.quaternion_to_axis_angle(q)


def quaternion_wxyz_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) in (w, x, y, z) order -> (..., 3, 3)."""
    check_trailing("q", q, (4,))
    return kconv.quaternion_to_rotation_matrix(q / q.norm(dim=-1, keepdim=True))


def look_at_head(distance_m: float, dtype: torch.dtype = torch.float32) -> Rigid:
    """``cam_from_head`` of a head facing the camera at ``distance_m`` on the optical axis.

    The head frame (y up, face toward +z) maps to OpenCV axes (y down, z forward) by a half turn
    about x: head +y -> camera -y, head +z (the face's direction) -> camera -z (toward the camera).
    """
    R = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], dtype=dtype)
    return Rigid(R, torch.tensor([0.0, 0.0, distance_m], dtype=dtype))
