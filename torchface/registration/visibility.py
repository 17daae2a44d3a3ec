"""Which model vertices the camera sees in a frame: the texture term's gate.

A vertex is seen when it faces the camera, no other part of the model hides it (an eyeball under
its lid is closer to its lid than the depth gate, so the depth alone cannot tell: a z-buffer of
the vertices decides), and it lies in the image. It is *on the surface* when, besides, the
measured depth agrees with it within the correspondence gate; with free space, a vertex the
depth sees through (measured depth behind it, or none) counts as seen too: the camera would
see it were the model right, so its intensity still constrains the model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.geometry.projective import depth_at
from torchface.registration.images import FrameImages
from torchface.registration.view import View

MIN_FACING_COS = 0.2
"""A vertex whose normal is within ~78 degrees of the ray counts as facing the camera: grazing
vertices sample a blur of the face and its background."""

ZBUFFER_TOL_M = 1.5e-3
"""Depth a vertex may lie behind the nearest vertex in front of it and still count as seen (the
surface's own thickness between subsampled vertices)."""

ZBUFFER_SLOPE_PX = 1.5
"""...plus this many pixels of the vertex's own slope, so that a steep surface does not hide
itself."""


@dataclass(frozen=True)
class Visibility:
    """(B, N) bool: ``seen`` (free space counts), ``on_surface`` (the depth agrees)."""

    seen: Tensor
    on_surface: Tensor

    def gate(self, free_space: bool) -> Tensor:
        return self.seen if free_space else self.on_surface


def visibility(view: View, images: FrameImages, max_distance_m: float) -> Visibility:
    """Both visibility tests of the view's vertices against the frame's depth."""
    X = view.X
    cos = -(X * view.n_cam).sum(-1) / X.norm(dim=-1)
    z_meas, inside = depth_at(images.depth, view.u, view.v)
    front = (cos > MIN_FACING_COS) & inside
    shown = front & ~behind_the_model(view, front, cos, images.K)
    z = X[..., 2]
    measured = z_meas > 0
    seen = shown & ~(measured & (z_meas < z - max_distance_m))
    return Visibility(seen, shown & measured & ((z_meas - z).abs() < max_distance_m))


def behind_the_model(view: View, front: Tensor, cos: Tensor, K: Tensor) -> Tensor:
    """(B, N) vertices more than the tolerance behind the nearest ``front`` vertex within a pixel
    of theirs (each vertex covers its 3 x 3 pixels: the subsample leaves gaps between them).

    A z-buffer of the vertices' own pixels (one scatter), then its 3 x 3 minimum (a min-pool):
    the nearest vertex whose 3 x 3 block covers a pixel is the nearest within a pixel of it."""
    u = view.u.round().long()
    v = view.v.round().long()
    if not bool(front.any()):
        return torch.zeros_like(front)
    big = torch.iinfo(torch.long).max
    u0 = int(torch.where(front, u, big).min()) - 1
    v0 = int(torch.where(front, v, big).min()) - 1
    Wc = int(torch.where(front, u, -big).max()) + 2 - u0
    Hc = int(torch.where(front, v, -big).max()) + 2 - v0
    z = view.X[..., 2]
    cell = (v - v0).clamp(0, Hc - 1) * Wc + (u - u0).clamp(0, Wc - 1)
    B = z.shape[0]
    zbuf = z.new_full((B, Hc * Wc), math.inf)
    zbuf.scatter_reduce_(1, cell, torch.where(front, z, math.inf), "amin")
    near = _min3x3(zbuf.view(B, Hc, Wc)).view(B, -1)
    c = cos.clamp(MIN_FACING_COS, 1.0)
    tol = ZBUFFER_TOL_M + ZBUFFER_SLOPE_PX * z / K[:, 0, 0, None] * (1 - c * c).sqrt() / c
    return z > torch.gather(near, 1, cell) + tol


def _min3x3(img: Tensor) -> Tensor:
    """(B, H, W) -> the minimum over each pixel's 3 x 3 neighbourhood (beyond the border: +inf),
    as two separable passes of shifted minima (exact; a pooling primitive costs several times
    more on these small, per-frame-shaped images)."""
    rows = img.clone()
    rows[:, :, 1:] = torch.minimum(rows[:, :, 1:], img[:, :, :-1])
    rows[:, :, :-1] = torch.minimum(rows[:, :, :-1], img[:, :, 1:])
    out = rows.clone()
    out[:, 1:] = torch.minimum(out[:, 1:], rows[:, :-1])
    out[:, :-1] = torch.minimum(out[:, :-1], rows[:, 1:])
    return out
