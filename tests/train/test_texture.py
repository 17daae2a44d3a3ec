"""The user's texture: per-vertex colours from a scan, baked into UV space (checked against a
naive per-texel loop), and observed colours winning where UV triangles overlap."""

from __future__ import annotations

import numpy as np
import pytest

from torchface.errors import ShapeError
from train.calibrate.texture import bake_texture, vertex_colors


def _naive_bake(uvs: np.ndarray, tri: np.ndarray, colors: np.ndarray, H: int, W: int) -> np.ndarray:
    """Texel by texel: the last triangle containing the texel centre, barycentric colour."""
    out = np.full((H, W, 3), np.nan)
    px = np.stack([uvs[:, 0] * (W - 1), (1 - uvs[:, 1]) * (H - 1)], 1)
    for r in range(H):
        for c in range(W):
            for t in tri:
                a, b, d = px[t]
                T = np.array([[a[0] - d[0], b[0] - d[0]], [a[1] - d[1], b[1] - d[1]]])
                l0, l1 = np.linalg.solve(T, np.array([c - d[0], r - d[1]]))
                if min(l0, l1, 1 - l0 - l1) >= -1e-6:
                    out[r, c] = l0 * colors[t[0]] + l1 * colors[t[1]] + (1 - l0 - l1) * colors[t[2]]
    return out


def test_bake_matches_a_naive_rasteriser() -> None:
    uvs = np.array([[0.05, 0.1], [0.9, 0.2], [0.3, 0.95], [0.95, 0.9]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    colors = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    H, W = 12, 16
    got = bake_texture(uvs, tri, colors, (H, W))
    ref = _naive_bake(uvs, tri, colors, H, W)
    inside = ~np.isnan(ref[..., 0])
    assert inside.mean() > 0.4
    np.testing.assert_allclose(got[inside], np.round(ref[inside] * 255), atol=1)
    # texels outside every triangle take the nearest covered texel's colour: no black holes
    assert (got[~inside].sum(-1) > 0).all()


def test_an_observed_colour_wins_where_uv_triangles_overlap() -> None:
    """Two triangles on one UV patch (an eyeball's hidden back on its front): the one the scan
    saw keeps the texels whichever is drawn last; between two seen ones the later wins."""
    uvs = np.array([[0.1, 0.1], [0.9, 0.1], [0.5, 0.9]] * 2)
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    colors = np.array([[1.0, 1.0, 1.0]] * 3 + [[0.2, 0.1, 0.0]] * 3)
    for observed, winner in (
        (np.array([1, 1, 1, 0, 0, 0], bool), 255),  # the first is seen, the later filled
        (np.array([0, 0, 0, 1, 1, 1], bool), 51),
        (np.ones(6, bool), 51),
        (None, 51),
    ):
        tex = bake_texture(uvs, tri, colors, (16, 16), observed=observed)
        assert int(tex[8, 8, 0]) == winner
    with pytest.raises(ShapeError, match="observed"):
        bake_texture(uvs, tri, colors, (16, 16), observed=np.ones(5, bool))


def test_vertex_colors_average_the_scan_and_fill_the_unseen() -> None:
    vertices = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0]])
    tri = np.array([[0, 1, 2], [1, 3, 2]])
    points = np.array([[0.0, 0.0005, 0], [0.0, -0.0005, 0], [0.0101, 0, 0], [0.02, 0.001, 0]])
    colors = np.array([[1.0, 0, 0], [0.0, 0, 1.0], [0.0, 1.0, 0], [0.4, 0.4, 0.4]])
    conf = np.array([3.0, 1.0, 1.0, 1.0])
    out, seen = vertex_colors(vertices, points, colors, conf, tri, radius_m=0.003)
    np.testing.assert_array_equal(seen, [True, True, True, False])
    np.testing.assert_allclose(out[0], [0.75, 0.0, 0.25])  # confidence-weighted mean
    np.testing.assert_allclose(out[1], [0.0, 1.0, 0.0])
    # the unseen vertex: the mean of its seen neighbours (1 and 2)
    np.testing.assert_allclose(out[3], (out[1] + out[2]) / 2)


def test_a_triangle_between_texel_centres_is_no_error() -> None:
    """A sliver covering no texel centre (tiny UV islands) leaves its texels to the fill."""
    uvs = np.array([[0.01, 0.01], [0.012, 0.01], [0.011, 0.012], [0.2, 0.2], [0.9, 0.2], [0.5, 0.9]])
    tri = np.array([[0, 1, 2], [3, 4, 5]])
    tex = bake_texture(uvs, tri, np.full((6, 3), 0.5), (8, 8), observed=np.ones(6, bool))
    assert (tex == 128).all()
