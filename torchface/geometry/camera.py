"""Pinhole cameras, projection and depth-map geometry.

Conventions, stated once for the whole project:
- Camera frame: OpenCV axes, x right, y down, z forward (into the scene); metres.
- Pixel (u, v): u along image columns, v along rows; the centre of the top-left pixel is (0, 0).
- Intrinsics ``K`` (3, 3) = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] per stream.
- Depth maps: (..., H, W) metres along the optical axis (z, not ray length); 0 or NaN = invalid.
- Point maps: (..., H, W, 3) in the camera frame; invalid pixels are NaN.
- Kinect v1 registered depth+colour default: 640x480, fx = fy = 525, cx = 319.5, cy = 239.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import kornia.geometry.camera as kcam
import torch
from torch import Tensor

from torchface.errors import ShapeError, check_trailing
from torchface.geometry.projective import project as _project


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one image stream (pixels)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def kinect_v1(cls) -> Intrinsics:
        """Kinect v1 registered depth+colour at VGA (the common calibration-free default)."""
        return cls(640, 480, 525.0, 525.0, 319.5, 239.5)

    def K(self, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None) -> Tensor:
        """The (3, 3) intrinsic matrix."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device
        )

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the image resized by ``factor`` (pixel centres stay consistent)."""
        return Intrinsics(
            round(self.width * factor),
            round(self.height * factor),
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
        )

    def as_dict(self) -> dict[str, float | int]:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
        }

    @classmethod
    def from_dict(cls, d: dict[str, float | int]) -> Intrinsics:
        try:
            return cls(
                int(d["width"]),
                int(d["height"]),
                float(d["fx"]),
                float(d["fy"]),
                float(d["cx"]),
                float(d["cy"]),
            )
        except KeyError as e:
            raise ShapeError(f"intrinsics lack the field {e.args[0]!r} (have {sorted(d)})") from None


def project(points: Tensor, K: Tensor) -> Tensor:
    """Pixel coordinates of camera-frame points (``torchface.geometry.projective.project``, with
    any leading dims and the pixels stacked).

    points: (..., N, 3) camera frame, metres, z > 0 (z is clamped at ``MIN_DEPTH_M``)
    K: (3, 3) or (..., 3, 3) broadcastable to the batch
    returns: (..., N, 2) pixels (u, v)
    """
    check_trailing("points", points, (3,))
    if points.ndim < 2:
        raise ShapeError(f"points: expected shape (..., N, 3), got {tuple(points.shape)}")
    lead, N = points.shape[:-2], points.shape[-2]
    K = K.to(points)
    Kb = K if K.ndim == 2 else K.expand(*lead, 3, 3).reshape(-1, 3, 3)
    p = _project(points.reshape(-1, N, 3), Kb)
    return torch.stack((p.u, p.v), dim=-1).reshape(*lead, N, 2)


def unproject(pixels: Tensor, depth: Tensor, K: Tensor) -> Tensor:
    """Camera-frame points of pixels at given depths (inverse of ``project``).

    pixels: (..., N, 2); depth: (..., N) metres along z; K: (3, 3) or (..., 3, 3)
    returns: (..., N, 3)
    """
    check_trailing("pixels", pixels, (2,))
    Kb = K.to(pixels).expand(*pixels.shape[:-2], 3, 3) if K.ndim == 2 else K.to(pixels)
    return kcam.unproject_points(pixels, depth.unsqueeze(-1), Kb.unsqueeze(-3), normalize=False)


def depth_to_points(depth: Tensor, K: Tensor) -> Tensor:
    """Point map of a depth map; invalid depth (0, NaN, negative) gives NaN points.

    depth: (..., H, W) metres; K: (3, 3)
    returns: (..., H, W, 3) camera frame
    """
    H, W = depth.shape[-2:]
    K = K.to(depth)
    v, u = torch.meshgrid(
        torch.arange(H, dtype=depth.dtype, device=depth.device),
        torch.arange(W, dtype=depth.dtype, device=depth.device),
        indexing="ij",
    )
    z = torch.where(depth > 0, depth, torch.full_like(depth, float("nan")))
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return torch.stack((x, y, z), dim=-1)


def point_normals(points: Tensor) -> Tensor:
    """Unit normals of a point map by central differences, facing the camera.

    points: (..., H, W, 3) with NaN for invalid pixels
    returns: (..., H, W, 3); NaN where a neighbour is invalid and on the border
    (a cross product of central differences: ~6x faster than kornia's depth_to_normals at VGA)
    """
    if points.shape[-1] != 3 or points.ndim < 3:
        raise ShapeError(f"points: expected (..., H, W, 3), got {tuple(points.shape)}")
    nan = float("nan")
    du = torch.full_like(points, nan)
    dv = torch.full_like(points, nan)
    du[..., :, 1:-1, :] = points[..., :, 2:, :] - points[..., :, :-2, :]
    dv[..., 1:-1, :, :] = points[..., 2:, :, :] - points[..., :-2, :, :]
    n = torch.linalg.cross(du, dv, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True)
    # du x dv points away from the camera for OpenCV axes (x right, y down): flip to face it
    return -n
