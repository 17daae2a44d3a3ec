"""The projective kernel: pinhole projection and the depth-map stencil lookup, stated once.

Every stage that pairs model points with depth pixels by projection (rigid ICP, the expression
fit's association, visibility, the face box) calls these functions, so that they agree on one
convention:

- Camera frame: OpenCV axes (x right, y down, z forward), metres. Pixel (u, v) with pixel
  centres at integers (the top-left pixel's centre is (0, 0)); ``K`` = [[fx, 0, cx], [0, fy, cy],
  [0, 0, 1]] (see ``torchface.geometry.camera``).
- ``project`` divides by z clamped at ``MIN_DEPTH_M``: a point at or behind the camera gets a
  finite (meaningless) pixel, and the caller rejects it by its z.
- A point takes the *nearest* pixel (u, v rounded; halves round to even, as ``torch.round``).
- Depth maps (B, H, W) in metres along z; 0 or NaN is a hole.
- ``lookup`` gathers the centre pixel and its four neighbours ``s = stencil_px`` pixels away
  (left, right, up, down) in one gather. A pixel is valid when the whole stencil lies inside the
  image, all five depths are positive, and no neighbour differs from the centre by
  ``edge_rel * z_centre`` or more (a depth edge; the threshold grows with depth as the sensor's
  noise and steps do).
- The data normal is ``-(dP/du x dP/dv)`` of the back-projected surface ``P(u, v) = z(u, v)
  ((u - cx) / fx, (v - cy) / fy, 1)`` by the product rule, with dz/du and dz/dv from central
  differences over 2 s pixels and the ray's derivative exact, scaled by ``fx fy / z`` (which
  leaves the direction unchanged):
  ``n ~ (a, b, -(z + x a + y b))`` with ``a = fx dz/du``, ``b = fy dz/dv``, ``x, y`` the
  normalised ray; it faces the camera (n_z < 0).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.errors import ShapeError, TorchfaceError

MIN_DEPTH_M = 1e-3
"""Depth (metres) at which ``project`` clamps z before dividing: nothing closer is a surface the
sensor measures (a Kinect sees nothing nearer than ~0.4 m), and it keeps 1/z finite."""

_NORM_EPS = 1e-12  # normalising a zero vector (a flat stencil never gives one; a hole may)


@dataclass(frozen=True)
class Projection:
    """Pinhole projections of B x N points.

    u, v: (B, N) subpixel pixel coordinates (pixel centres at integers)
    iz: (B, N) 1 / max(z, MIN_DEPTH_M)
    """

    u: Tensor
    v: Tensor
    iz: Tensor


@dataclass(frozen=True)
class DepthLookup:
    """What a depth map holds at the pixels B x N points project to (``lookup``).

    points: (B, N, 3) camera frame, the pixel centre back-projected at its measured depth
    normals: (B, N, 3) unit data normals facing the camera (central differences over the stencil)
    valid: (B, N) bool, inside the image with the stencil margin, no hole in the stencil, no edge
    pixel: (B, N) long, flat index ``v * W + u`` of the centre pixel (clamped into the margin
        where not ``inside``)
    inside: (B, N) bool, the stencil lies inside the image (whatever the depths): ``valid``
        without the depth tests

    Where ``valid`` is false, ``points`` and ``normals`` are finite but meaningless.
    """

    points: Tensor
    normals: Tensor
    valid: Tensor
    pixel: Tensor
    inside: Tensor


def _intrinsics(K: Tensor, B: int, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """(fx, fy) and (cx, cy) as (B, 2, 1) columns ((1, 2, 1) for a shared K)."""
    if K.ndim == 2 and K.shape == (3, 3):
        K = K.unsqueeze(0)
    if K.ndim != 3 or K.shape[1:] != (3, 3) or K.shape[0] not in (1, B):
        raise ShapeError(f"K: expected ({B}, 3, 3) or (3, 3), got {tuple(K.shape)}")
    if K.dtype != dtype:
        K = K.to(dtype)
    return K.diagonal(dim1=1, dim2=2)[:, :2, None], K[:, :2, 2:]


def _check_uv(u: Tensor, v: Tensor, B: int | None = None) -> None:
    if u.ndim != 2 or u.shape != v.shape or (B is not None and u.shape[0] != B):
        want = f"({B if B is not None else 'B'}, N)"
        raise ShapeError(f"u, v: expected {want} each, got {tuple(u.shape)} and {tuple(v.shape)}")


def _check_depth(depth: Tensor) -> None:
    if depth.ndim != 3:
        raise ShapeError(f"depth: expected (B, H, W), got {tuple(depth.shape)}")


# The hot paths below work on (B, 2, N) and (B, 3, N) blocks, u and v (or x, y, z) as rows:
# one op covers both coordinates and every op is elementwise over contiguous rows (reductions
# over a trailing dim of size 3 are slow for small N on CPU). At tracker sizes (B = 1, N of a
# few thousand) the cost is the number of ops, not their size; some library ops are far slower
# than their spelled-out forms there (``linalg.vector_norm`` over dim 1: 150 us vs 5 us).


def project(X: Tensor, K: Tensor) -> Projection:
    """Pixel coordinates and inverse depth of camera-frame points.

    X: (B, N, 3) camera frame, metres (any strides: ``Y.transpose(1, 2)`` of a (B, 3, N) block
        is the fast layout)
    K: (B, 3, 3) or (3, 3) intrinsics
    returns: ``Projection(u, v, iz)``, each (B, N), in X's dtype

    >>> p = project(torch.tensor([[[0.1, -0.05, 0.5]]]), torch.tensor(
    ...     [[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]]))
    >>> round(float(p.u[0, 0]), 3), round(float(p.v[0, 0]), 3), round(float(p.iz[0, 0]), 3)
    (424.5, 187.0, 2.0)
    """
    if X.ndim != 3 or X.shape[-1] != 3:
        raise ShapeError(f"X: expected (B, N, 3), got {tuple(X.shape)}")
    f, c = _intrinsics(K, X.shape[0], X.dtype)
    xy, z = X.transpose(1, 2).split((2, 1), dim=1)  # (B, 2, N), (B, 1, N)
    iz = torch.reciprocal(z.clamp_min(MIN_DEPTH_M))
    u, v = (f * xy * iz + c).unbind(1)  # u = fx x / z + cx, v = fy y / z + cy
    return Projection(u, v, iz.squeeze(1))


def lookup(
    depth: Tensor, K: Tensor, u: Tensor, v: Tensor, *, stencil_px: int = 1, edge_rel: float
) -> DepthLookup:
    """The depth pixel nearest to each (u, v): its back-projected point, data normal and validity.

    depth: (B, H, W) metres along z, 0 or NaN = hole (any float dtype; results are in u's dtype)
    K: (B, 3, 3) or (3, 3) intrinsics of the depth map
    u, v: (B, N) subpixel pixel coordinates (``project``)
    stencil_px: neighbour offset s of the edge test and the normals (central differences over
        2 s pixels); the stencil needs s pixels of margin inside the image
    edge_rel: a neighbour differing from the centre by ``edge_rel * z_centre`` or more rejects
        the pixel as a depth edge
    returns: ``DepthLookup(points, normals, valid, pixel, inside)``; ``points`` and ``normals``
        are (B, N, 3) views of (B, 3, N) blocks (``.transpose(1, 2)`` gives the block back)
    """
    _check_depth(depth)
    B, H, W = depth.shape
    _check_uv(u, v, B)
    s = stencil_px
    if not (isinstance(s, int) and s >= 1):
        raise TorchfaceError(f"stencil_px: expected an int >= 1, got {s!r}")
    if not edge_rel > 0:
        raise TorchfaceError(f"edge_rel: expected > 0, got {edge_rel!r}")
    dtype = u.dtype
    f, c = _intrinsics(K, B, dtype)
    tiny = min(H, W) <= 2 * s  # no pixel has the whole stencil inside: nothing is valid
    # integer pixel maths in floating point is exact below 2^24 (float32's mantissa)
    idx_dtype = dtype if dtype == torch.float64 or H * W + (s + 1) * W < 2**24 else torch.float64
    lo, hi, coef, offsets = _stencil_constants(s, H, W, tiny, dtype, idx_dtype, u.device)
    r = torch.round(torch.stack((u, v), dim=1))  # (B, 2, N) nearest pixel
    # clamped into the stencil margin; a NaN coordinate (from a NaN point) would become a wild
    # index and NaN results: it goes to the margin's first pixel, and is not ``inside`` (NaN
    # compares false)
    rc = torch.nan_to_num(r.clamp(lo, hi), nan=0.0 if tiny else float(s))
    inside = (rc == r).all(dim=1)
    if tiny:
        inside = torch.zeros_like(inside)
    # the flat indices of all five stencil pixels, (B, 5, N), in one product:
    # idx[b, k, n] = u + W v + offset_k, offsets (0, -s, s, -s W, s W) = centre, left, right, up, down
    rci = rc if idx_dtype == dtype else rc.to(idx_dtype)
    idx = torch.baddbmm(offsets, coef.expand(B, 5, 2), rci).long()
    zz = torch.gather(depth.reshape(B, H * W), 1, idx.view(B, -1)).view(B, 5, -1)
    zz = torch.nan_to_num(zz if zz.dtype == dtype else zz.to(dtype), nan=0.0)
    zc, zn = zz.split((1, 4), dim=1)  # (B, 1, N) centre, (B, 4, N) left, right, up, down
    ok = (zn - zc).abs().amax(dim=1, keepdim=True) < edge_rel * zc
    # with edge_rel <= 1 a hole among the neighbours differs from a positive centre by
    # z_c >= edge_rel z_c: the edge test rejects it already, only the centre needs checking
    ok &= zc > 0 if edge_rel <= 1 else zz.amin(dim=1, keepdim=True) > 0
    valid = inside & ok.squeeze(1)
    xy = (rc - c) / f  # (B, 2, N) normalised ray of the pixel centre
    points = torch.cat((xy * zc, zc), dim=1)
    ab = (zn[:, 1::2] - zn[:, 0::2]) * (f / (2 * s))  # (right - left, down - up): fx dz/du, fy dz/dv
    n = torch.cat((ab, -(zc + (xy * ab).sum(dim=1, keepdim=True))), dim=1)
    # sqrt of the sum of squares: vector_norm over a middle dim is ~30x slower at this size
    normals = n / (n * n).sum(dim=1, keepdim=True).sqrt().clamp_min(_NORM_EPS)
    return DepthLookup(points.transpose(1, 2), normals.transpose(1, 2), valid, idx[:, 0], inside)


@functools.lru_cache(maxsize=64)
def _stencil_constants(
    s: int, H: int, W: int, tiny: bool, dtype: torch.dtype, idx_dtype: torch.dtype, device: torch.device
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Clamp bounds (2, 1) of (u, v), the index coefficients (1, 5, 2) = (1, W) and offsets
    (1, 5, 1) of the stencil; on an image too small for the stencil, any pixel and no offsets
    (never modified: the cache shares them)."""
    if tiny:
        lo = torch.zeros(2, 1, dtype=dtype, device=device)
        hi = torch.tensor(((W - 1,), (H - 1,)), dtype=dtype, device=device)
        offsets = (0, 0, 0, 0, 0)
    else:
        lo = torch.full((2, 1), float(s), dtype=dtype, device=device)
        hi = torch.tensor(((W - 1 - s,), (H - 1 - s,)), dtype=dtype, device=device)
        offsets = (0, -s, s, -s * W, s * W)
    rows = torch.tensor([[1, W, o] for o in offsets], dtype=idx_dtype, device=device).unsqueeze(0)
    return lo, hi, rows[:, :, :2], rows[:, :, 2:]


def depth_at(depth: Tensor, u: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """Measured depth at the pixel nearest to each (u, v), without a stencil (visibility).

    depth: (B, H, W) metres, 0 or NaN = hole; u, v: (B, N) subpixel pixel coordinates
    returns: z (B, N) in depth's dtype, 0 where outside the image or a hole (NaN becomes 0);
        inside (B, N) bool, the nearest pixel lies in the image
    """
    _check_depth(depth)
    B, H, W = depth.shape
    _check_uv(u, v, B)
    ur, vr = torch.round(u), torch.round(v)
    uc, vc = ur.clamp(0, W - 1), vr.clamp(0, H - 1)
    inside = (uc == ur) & (vc == vr)
    flat = torch.nan_to_num(vc * W + uc, nan=0.0).long()
    z = torch.gather(depth.reshape(B, H * W), 1, flat)
    z = torch.where(inside, torch.nan_to_num(z, nan=0.0), z.new_zeros(()))
    return z, inside


def bounding_box(
    u: Tensor, v: Tensor, mask: Tensor | None = None, margin_px: int = 0
) -> tuple[int, int, int, int]:
    """The integer pixel box holding every (masked) projection, grown by ``margin_px``.

    u, v: (..., N) subpixel pixel coordinates (the box is over all of them, the batch included)
    mask: same shape, bool: only these count (None: all)
    returns: (u0, v0, u1, v1) with u0 = floor(min u) - margin and u1 = floor(max u) + 1 + margin
        (exclusive: ``image[v0:v1, u0:u1]`` holds the pixels the points fall in); not clipped
        to the image
    """
    if u.shape != v.shape or (mask is not None and mask.shape != u.shape):
        got = f"{tuple(u.shape)}, {tuple(v.shape)}" + (f", {tuple(mask.shape)}" if mask is not None else "")
        raise ShapeError(f"u, v, mask: expected one shape, got {got}")
    if mask is not None:
        u, v = u[mask], v[mask]
    if u.numel() == 0:
        raise TorchfaceError("bounding_box: no point to bound (empty input or an all-false mask)")
    # one reduction: (min u, min v, -max u, -max v) as the min of a (4, N) stack
    lo = torch.stack((u.reshape(-1), v.reshape(-1), -u.reshape(-1), -v.reshape(-1))).amin(1)
    u0, v0, nu1, nv1 = torch.floor(torch.stack((lo[0], lo[1], -lo[2], -lo[3]))).tolist()
    if not all(abs(t) < 2**62 for t in (u0, v0, nu1, nv1)):  # NaN fails too
        raise TorchfaceError(f"bounding_box: non-finite or huge projections ({u0}, {v0}, {nu1}, {nv1})")
    return (int(u0) - margin_px, int(v0) - margin_px, int(nu1) + 1 + margin_px, int(nv1) + 1 + margin_px)
