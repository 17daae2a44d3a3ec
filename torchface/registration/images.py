"""One frame prepared for the expression fit: depth, and grey intensity with its gradient.

The texture term samples the grey image and its gradient at the model's projections, which fall
inside the face's projected box; so intensity and gradient are computed on that box (the
``roi``) only and kept as a crop with its origin: a frame's 640 x 480 x 3 planes are never
allocated. Sampling takes full-image pixel coordinates (pixel centres at integers, as
``torchface.geometry.projective``); outside the crop a sample reads the crop's border.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.errors import ShapeError

LUMA = (0.299, 0.587, 0.114)
"""ITU-R BT.601 luma: grey intensity in [0, 1] from RGB."""

# Sobel, normalised to derivatives in intensity per pixel (the kernel's weights sum to 8 in
# absolute value): d/du along a row, d/dv along a column
_SOBEL_U = ((-1.0, 0.0, 1.0), (-2.0, 0.0, 2.0), (-1.0, 0.0, 1.0))
_MIN_ROI_PX = 3  # a box thinner than the Sobel stencil: the whole image instead


@dataclass(frozen=True)
class FrameImages:
    """One batch of frames prepared for the data terms.

    depth: (B, H, W) metres, 0 or NaN = hole (as given: every reader, the projective kernel
        among them, cleans the pixels it gathers, so the frame's map is not copied)
    planes: (B, 3, h, w) grey intensity in [0, 1], d grey / du, d grey / dv on the crop
    origin: (u0, v0) full-image pixel of the crop's top-left pixel
    K: (B, 3, 3)
    """

    depth: Tensor
    planes: Tensor
    origin: tuple[int, int]
    K: Tensor

    @classmethod
    def prepare(
        cls,
        depth: Tensor,
        color: Tensor | np.ndarray,
        K: Tensor,
        dtype: torch.dtype = torch.float32,
        roi: tuple[int, int, int, int] | None = None,
    ) -> FrameImages:
        """depth (B, H, W) or (H, W) metres; color (B, H, W, 3) or (H, W, 3) uint8 RGB (a tensor,
        or an array of which only the crop is copied); K (3, 3) or (B, 3, 3).

        roi: (u0, v0, u1, v1) pixel box where the texture term will sample (the face's
        projected box with a margin, ``face_box``), clipped to the image; None: the whole image.
        """
        if depth.ndim == 2:
            depth, color = depth.unsqueeze(0), color[None]
        if depth.ndim != 3 or color.shape[:3] != depth.shape or color.shape[-1] != 3:
            raise ShapeError(
                f"depth (B, H, W) and color (B, H, W, 3): got {tuple(depth.shape)} and {tuple(color.shape)}"
            )
        B, H, W = depth.shape
        depth = depth.to(dtype)
        u0, v0, u1, v1 = (0, 0, W, H) if roi is None else roi
        u0, v0, u1, v1 = max(0, u0), max(0, v0), min(W, u1), min(H, v1)
        if u1 - u0 < _MIN_ROI_PX or v1 - v0 < _MIN_ROI_PX:
            u0, v0, u1, v1 = 0, 0, W, H
        crop = color[:, v0:v1, u0:u1]
        if isinstance(crop, np.ndarray):
            crop = torch.from_numpy(np.ascontiguousarray(crop) if crop.flags.writeable else crop.copy())
        grey = (crop.to(dtype) @ torch.tensor(LUMA, dtype=dtype)) / 255.0
        Kb = K.to(dtype).expand(B, 3, 3) if K.ndim == 2 else K.to(dtype)
        return cls(depth, grey_planes(grey), (u0, v0), Kb)

    def sample(self, u: Tensor, v: Tensor) -> Tensor:
        """Bilinear samples of (grey, d/du, d/dv) at full-image pixel coordinates u, v (B, N):
        (B, 3, N) (the crop's border beyond it)."""
        return sample_bilinear(self.planes, u - self.origin[0], v - self.origin[1])

    def full(self) -> Tensor:
        """(B, 3, H, W) the planes placed in a full-size image (zero outside the crop): for
        inspection and tests, never on the tracking path."""
        B, H, W = self.depth.shape
        out = self.planes.new_zeros(B, 3, H, W)
        h, w = self.planes.shape[-2:]
        u0, v0 = self.origin
        out[:, :, v0 : v0 + h, u0 : u0 + w] = self.planes
        return out

    @classmethod
    def stack(cls, items: list[FrameImages]) -> FrameImages:
        """Several prepared batches as one: their crops placed in the union of their boxes
        (zero where a frame's own crop does not reach)."""
        if not items:
            raise ShapeError("FrameImages.stack: no images to stack")
        boxes = [
            (i.origin[0], i.origin[1], i.origin[0] + i.planes.shape[-1], i.origin[1] + i.planes.shape[-2])
            for i in items
        ]
        u0, v0 = min(b[0] for b in boxes), min(b[1] for b in boxes)
        u1, v1 = max(b[2] for b in boxes), max(b[3] for b in boxes)
        planes = []
        for i, (a0, b0, a1, b1) in zip(items, boxes):
            p = i.planes.new_zeros(i.planes.shape[0], 3, v1 - v0, u1 - u0)
            p[:, :, b0 - v0 : b1 - v0, a0 - u0 : a1 - u0] = i.planes
            planes.append(p)
        return cls(
            torch.cat([i.depth for i in items]), torch.cat(planes), (u0, v0), torch.cat([i.K for i in items])
        )

    def repeat(self, times: int) -> FrameImages:
        """Each sample ``times`` times in a row (the starts of a multi-start fit)."""

        def rep(t: Tensor) -> Tensor:
            return t.repeat_interleave(times, dim=0)

        return FrameImages(rep(self.depth), rep(self.planes), self.origin, rep(self.K))


def grey_planes(grey: Tensor) -> Tensor:
    """(B, h, w) intensity -> (B, 3, h, w): intensity and its normalised Sobel derivatives with a
    replicated border (kornia's ``spatial_gradient(mode="sobel", normalized=True)``)."""
    if grey.device.type == "cpu" and grey.dtype in _CV_DEPTHS:
        # OpenCV's separable Sobel: several times faster than a convolution on a face-sized crop
        # whose shape changes every frame (a convolution primitive is made per shape)
        import cv2

        depth = _CV_DEPTHS[grey.dtype]
        out = grey.new_empty(grey.shape[0], 3, *grey.shape[1:])
        out[:, 0] = grey
        for i, g in enumerate(grey.numpy()):
            for c, (du, dv) in ((1, (1, 0)), (2, (0, 1))):
                d = cv2.Sobel(g, depth, du, dv, ksize=3, scale=1 / 8, borderType=cv2.BORDER_REPLICATE)
                out[i, c] = torch.from_numpy(d)
        return out
    su = grey.new_tensor(_SOBEL_U) / 8.0
    kernel = torch.stack((su, su.mT)).unsqueeze(1)  # (2, 1, 3, 3): d/du, d/dv
    g = F.conv2d(F.pad(grey.unsqueeze(1), (1, 1, 1, 1), mode="replicate"), kernel)
    return torch.cat((grey.unsqueeze(1), g), dim=1)


_CV_DEPTHS = {torch.float32: 5, torch.float64: 6}  # cv2.CV_32F, cv2.CV_64F (without importing cv2)


def sample_bilinear(img: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear samples of img (B, C, H, W) at pixel coordinates u, v (B, N) (pixel centres at
    integers; the border beyond the image): (B, C, N)."""
    H, W = img.shape[-2:]
    # align_corners: -1 and 1 are the centres of the first and last pixels
    grid = torch.stack((u * (2.0 / max(W - 1, 1)) - 1, v * (2.0 / max(H - 1, 1)) - 1), dim=-1).unsqueeze(1)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]
