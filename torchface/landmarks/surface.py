"""Exact queries on a triangle mesh: rays against it, points onto it (numpy, float64).

``raycast``: the first triangle each ray from the camera centre meets (Möller–Trumbore on the
triangles whose projected bounding box holds the ray's pixel). ``closest_points``: the closest
point of a mesh to each query point, as triangle + barycentric (Ericson's region test, on the
triangles that a bounding-sphere bound cannot rule out). Both are references in their own
right: the tests check them against trimesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from torchface.errors import ShapeError, check_shape


@dataclass(frozen=True)
class SurfacePoints:
    """Points on a mesh: ``triangle`` (N,) int64 (-1 = none), ``bary`` (N, 3) float64 (rows sum
    to 1), ``point`` (N, 3) float64 (NaN where none), ``distance`` (N,) float64 (ray: the depth
    along the ray; closest: the distance from the query point)."""

    triangle: np.ndarray
    bary: np.ndarray
    point: np.ndarray
    distance: np.ndarray


def raycast(
    pixels: np.ndarray, K: np.ndarray, vertices_cam: np.ndarray, triangles: np.ndarray
) -> SurfacePoints:
    """The first surface point along each pixel's ray from the camera centre (either face side).

    pixels: (N, 2) image coordinates (u right, v down, pixel centres at integers)
    K: (3, 3) intrinsics
    vertices_cam: (V, 3) mesh in the camera frame (OpenCV axes, z forward)
    triangles: (F, 3) int
    returns: ``SurfacePoints``; ``distance`` is the depth z of the hit; misses have triangle -1
    """
    check_shape("pixels", pixels, (None, 2))
    check_shape("vertices_cam", vertices_cam, (None, 3))
    check_shape("triangles", triangles, (None, 3))
    V = np.asarray(vertices_cam, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    px = np.asarray(pixels, dtype=np.float64)
    N = len(px)
    Kinv = np.linalg.inv(np.asarray(K, dtype=np.float64))
    dirs = np.c_[px, np.ones(N)] @ Kinv.T  # (N, 3) with z = 1: t along the ray is the depth
    tri = V[F]  # (F, 3, 3)
    # the projected bounding box of every triangle in front of the camera: a ray can only meet
    # triangles whose box holds its pixel (exact for triangles wholly in front, z > 0)
    front = np.asarray((tri[..., 2] > 1e-9).all(axis=1))
    uv = tri[..., :2] / np.where(front[:, None, None], tri[..., 2:3], 1.0)
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    # pixels -> normalised coordinates (x/z, y/z), where the boxes are
    ray_xy = dirs[:, :2]
    e1 = tri[:, 1] - tri[:, 0]
    e2 = tri[:, 2] - tri[:, 0]
    out_t = np.full(N, np.nan)
    out_f = np.full(N, -1, dtype=np.int64)
    out_b = np.zeros((N, 3))
    eps = 1e-12
    for n in range(N):
        x, y = ray_xy[n]
        cand = np.flatnonzero(front & (lo[:, 0] <= x) & (hi[:, 0] >= x) & (lo[:, 1] <= y) & (hi[:, 1] >= y))
        if not len(cand):
            continue
        d = dirs[n]
        a, b = e1[cand], e2[cand]
        p = np.cross(d, b)  # (c, 3)
        det = np.einsum("ij,ij->i", a, p)
        ok = np.abs(det) > eps
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        s = -tri[cand, 0]  # ray origin (0) minus the triangle's first corner
        u = np.einsum("ij,ij->i", s, p) * inv
        q = np.cross(s, a)
        v = (q @ d) * inv
        t = np.einsum("ij,ij->i", b, q) * inv
        hit = ok & (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9) & (t > 0)
        if not hit.any():
            continue
        k = np.flatnonzero(hit)[np.argmin(t[hit])]
        out_t[n] = t[k]
        out_f[n] = cand[k]
        uu, vv = np.clip(u[k], 0, 1), np.clip(v[k], 0, 1)
        out_b[n] = (1.0 - uu - vv, uu, vv)
    out_b = _renormalise(out_b, out_f)
    point = np.where((out_f >= 0)[:, None], dirs * out_t[:, None], np.nan)
    return SurfacePoints(out_f, out_b, point, out_t)


def _renormalise(bary: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Clamped barycentrics made to sum to 1 again (rows of misses: (1, 0, 0))."""
    b = np.clip(bary, 0.0, 1.0)
    s = b.sum(axis=1, keepdims=True)
    b = np.where(s > 0, b / np.where(s > 0, s, 1.0), np.array([1.0, 0.0, 0.0]))
    b[tri < 0] = (1.0, 0.0, 0.0)
    return b


def closest_points(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> SurfacePoints:
    """The closest point of the mesh to each query point (exact).

    points: (N, 3); vertices: (V, 3); triangles: (F, 3) int, F >= 1
    returns: ``SurfacePoints``; ``distance`` is the Euclidean distance to the surface
    """
    check_shape("points", points, (None, 3))
    check_shape("vertices", vertices, (None, 3))
    check_shape("triangles", triangles, (None, 3))
    if not len(triangles):
        raise ShapeError("closest_points: the mesh has no triangles")
    P = np.asarray(points, dtype=np.float64)
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(triangles, dtype=np.int64)
    tri = V[F]
    centre = tri.mean(axis=1)
    radius = np.linalg.norm(tri - centre[:, None], axis=2).max(axis=1)
    # an upper bound on each point's distance: to the nearest vertex that some triangle uses
    used = np.unique(F)
    ub, _ = cKDTree(V[used]).query(P)
    N = len(P)
    out_f = np.full(N, -1, dtype=np.int64)
    out_b = np.zeros((N, 3))
    out_p = np.zeros((N, 3))
    out_d = np.full(N, np.inf)
    for n in range(N):
        # a triangle's points lie within its bounding sphere: |p - c| - r bounds its distance below
        cand = np.flatnonzero(np.linalg.norm(centre - P[n], axis=1) - radius <= ub[n] + 1e-12)
        q, b = _closest_on_triangles(P[n], tri[cand])
        d = np.linalg.norm(q - P[n], axis=1)
        k = int(np.argmin(d))
        out_f[n], out_b[n], out_p[n], out_d[n] = cand[k], b[k], q[k], d[k]
    return SurfacePoints(out_f, _renormalise(out_b, out_f), out_p, out_d)


def _closest_on_triangles(p: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest point to ``p`` (3,) on each triangle (T, 3, 3) -> points (T, 3), bary (T, 3).

    Ericson, Real-Time Collision Detection 5.1.5: which Voronoi region of the triangle (a
    vertex, an edge or the face) holds p decides the closest point; degenerate triangles fall
    to an edge or vertex case.
    """
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    T = len(tri)
    bary = np.zeros((T, 3))
    done = np.zeros(T, dtype=bool)

    def take(mask: np.ndarray, w: np.ndarray) -> None:
        m = mask & ~done
        bary[m] = w[m]
        done[m] = True

    one = np.ones(T)
    zero = np.zeros(T)
    safe = lambda x: np.where(np.abs(x) > 1e-30, x, 1e-30)
    take((d1 <= 0) & (d2 <= 0), np.c_[one, zero, zero])  # vertex a
    take((d3 >= 0) & (d4 <= d3), np.c_[zero, one, zero])  # vertex b
    v_ab = d1 / safe(d1 - d3)
    take((vc <= 0) & (d1 >= 0) & (d3 <= 0), np.c_[1 - v_ab, v_ab, zero])  # edge ab
    take((d6 >= 0) & (d5 <= d6), np.c_[zero, zero, one])  # vertex c
    w_ac = d2 / safe(d2 - d6)
    take((vb <= 0) & (d2 >= 0) & (d6 <= 0), np.c_[1 - w_ac, zero, w_ac])  # edge ac
    w_bc = (d4 - d3) / safe((d4 - d3) + (d5 - d6))
    take((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), np.c_[zero, 1 - w_bc, w_bc])  # edge bc
    denom = safe(va + vb + vc)
    v, w = vb / denom, vc / denom
    take(np.ones(T, dtype=bool), np.c_[1 - v - w, v, w])  # inside the face
    q = np.einsum("tj,tjc->tc", bary, tri)
    return q, bary
