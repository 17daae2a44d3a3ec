"""The user's texture: colours of the fused neutral scan, carried to the rig's UV texture.

1. ``vertex_colors``: each vertex of the reconstructed neutral takes the confidence-weighted mean
   colour of the scan points within ``radius_m`` of it (k-d tree, at most ``k`` points); vertices
   with no point nearby are marked missing and filled by averaging their mesh neighbours
   (iterated), so the inside of the mouth and unseen sides get plausible colours.
2. ``bake_texture``: the per-vertex colours are rasterised into UV space (barycentric
   interpolation over each triangle, texel row = (1 - v)(H - 1), column = u (W - 1), as
   ``torchface.models.rig`` states); texels no triangle covers take the nearest covered texel.
   Where triangles overlap in UV space (both eyeballs on one island, the eyeball's hidden back
   projected onto its front) the triangle with the most observed corners wins, so a colour
   the scan saw is not painted over by one filled in from the neighbours (measured: the
   eyeball's filled back had covered the iris with skin, and the tracker then turned the
   user's gaze to find it).

The result is stored as ``Rig.texture`` (H, W, 3) uint8 with the rig's ``uvs``, the way every
rig stores its albedo; colours include the capture's lighting (that is what the tracker sees).
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from torchface.errors import ShapeError
from train.calibrate.nonrigid import uniform_laplacian

log = logging.getLogger(__name__)


def vertex_colors(
    vertices: np.ndarray,
    points: np.ndarray,
    colors: np.ndarray,
    confidence: np.ndarray | None = None,
    triangles: np.ndarray | None = None,
    radius_m: float = 0.003,
    k: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex colours from a coloured scan.

    vertices: (V, 3); points: (N, 3); colors: (N, 3) in [0, 1]; confidence: (N,) weights
    triangles: (F, 3) to fill vertices without a scan point from their neighbours (else grey)
    returns: (colors (V, 3) float in [0, 1], observed (V,) bool)
    """
    if colors.shape != points.shape:
        raise ShapeError(f"scan colours: expected {points.shape}, got {colors.shape}")
    V = len(vertices)
    conf = np.ones(len(points)) if confidence is None else np.asarray(confidence, dtype=np.float64)
    d, idx = cKDTree(points).query(vertices, k=min(k, len(points)), distance_upper_bound=radius_m)
    d, idx = d.reshape(V, -1), idx.reshape(V, -1)
    ok = np.isfinite(d)
    safe = np.where(ok, idx, 0)
    w = np.where(ok, conf[safe], 0.0)
    wsum = w.sum(1)
    out = np.full((V, 3), 0.5)
    seen = wsum > 0
    out[seen] = (w[seen, :, None] * colors[safe[seen]]).sum(1) / wsum[seen, None]
    if triangles is not None and seen.any() and not seen.all():
        L = uniform_laplacian(triangles, V)
        avg = sp.diags(L.diagonal()) - L  # the one-ring averaging part D^-1 A of L = I - D^-1 A
        known = seen.copy()
        for _ in range(200):
            fill = np.asarray(avg @ (out * known[:, None]))
            cnt = np.asarray(avg @ known.astype(np.float64))
            new = ~known & (cnt > 0)
            if not new.any():
                break
            out[new] = fill[new] / cnt[new, None]
            known |= new
    return np.clip(out, 0.0, 1.0), seen


def bake_texture(
    uvs: np.ndarray,
    triangles: np.ndarray,
    colors: np.ndarray,
    size: tuple[int, int] = (512, 512),
    observed: np.ndarray | None = None,
) -> np.ndarray:
    """Rasterise per-vertex colours (V, 3) in [0, 1] into a UV texture (H, W, 3) uint8.

    observed: (V,) bool, the vertices whose colour the scan saw (``vertex_colors``); where
    triangles overlap in UV space the one with the most observed corners wins, ties going to
    the later triangle. None: all observed (the later triangle wins)."""
    from scipy.ndimage import distance_transform_edt

    H, W = size
    if uvs.shape != (len(colors), 2):
        raise ShapeError(f"uvs: expected ({len(colors)}, 2), got {uvs.shape}")
    if observed is not None and np.shape(observed) != (len(colors),):
        raise ShapeError(f"observed: expected ({len(colors)},), got {np.shape(observed)}")
    px = np.stack([uvs[:, 0] * (W - 1), (1.0 - uvs[:, 1]) * (H - 1)], axis=1)  # (V, 2) col, row
    tex = np.zeros((H, W, 3))
    best = np.full(H * W, -1.0)  # the score of the triangle a texel holds (-1: none yet)
    tri = np.asarray(triangles, dtype=np.int64)
    seen = np.ones(len(colors)) if observed is None else np.asarray(observed, dtype=np.float64)
    score = seen[tri].mean(1)  # (F,) share of observed corners
    p = px[tri]  # (F, 3, 2)
    lo = np.floor(p.min(1)).astype(np.int64)
    hi = np.ceil(p.max(1)).astype(np.int64)
    span = (hi - lo + 1).max(1)
    for S in np.unique(np.minimum(2 ** np.ceil(np.log2(np.maximum(span, 1))).astype(np.int64), 1 << 12)):
        sel = np.flatnonzero(np.minimum(2 ** np.ceil(np.log2(np.maximum(span, 1))), 1 << 12) == S)
        for chunk in np.array_split(sel, max(1, len(sel) * int(S) ** 2 // 2_000_000 + 1)):
            if not len(chunk):
                continue
            g = np.arange(int(S))
            shape = (len(chunk), int(S), int(S))
            cx = np.broadcast_to(lo[chunk, 0][:, None, None] + g[None, None, :], shape)  # columns
            cy = np.broadcast_to(lo[chunk, 1][:, None, None] + g[None, :, None], shape)  # rows
            a, b, c = p[chunk, 0], p[chunk, 1], p[chunk, 2]
            # barycentrics of texel centres in each triangle (edge functions)
            den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
            den = np.where(np.abs(den) < 1e-12, np.nan, den)[:, None, None]
            dx, dy = cx - c[:, 0, None, None], cy - c[:, 1, None, None]
            l0 = ((b[:, 1] - c[:, 1])[:, None, None] * dx + (c[:, 0] - b[:, 0])[:, None, None] * dy) / den
            l1 = ((c[:, 1] - a[:, 1])[:, None, None] * dx + (a[:, 0] - c[:, 0])[:, None, None] * dy) / den
            l2 = 1.0 - l0 - l1
            eps = -1e-6
            inside = (l0 >= eps) & (l1 >= eps) & (l2 >= eps) & (cx >= 0) & (cx < W) & (cy >= 0) & (cy < H)
            n, yy, xx = np.nonzero(inside)
            if not len(n):
                continue
            flat = cy[n, yy, xx] * W + cx[n, yy, xx]
            # per texel the best-scored hit, the later triangle among equals (and against what
            # earlier chunks wrote)
            s_hit = score[chunk][n] + 1e-9 * chunk[n] / len(tri)
            order = np.lexsort((s_hit, flat))
            last = np.r_[flat[order][1:] != flat[order][:-1], True]
            pick = order[last]
            pick = pick[s_hit[pick] >= best[flat[pick]]]
            n, yy, xx = n[pick], yy[pick], xx[pick]
            col = colors[tri[chunk[n]]]  # (n, 3 corners, 3)
            val = (
                l0[n, yy, xx, None] * col[:, 0]
                + l1[n, yy, xx, None] * col[:, 1]
                + l2[n, yy, xx, None] * col[:, 2]
            )
            tex.reshape(-1, 3)[flat[pick]] = val
            best[flat[pick]] = s_hit[pick]
    covered = (best >= 0).reshape(H, W)
    if covered.any() and not covered.all():
        _, (iy, ix) = distance_transform_edt(~covered, return_indices=True)
        tex = tex[iy, ix]
    log.debug("baked a %dx%d texture, %.0f%% texels covered", W, H, 100 * covered.mean())
    return np.clip(np.round(tex * 255), 0, 255).astype(np.uint8)
