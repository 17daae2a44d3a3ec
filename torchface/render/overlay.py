"""QA overlays: a tracked mesh over the colour image, depth residual maps, weight panels, text.

Everything here works on numpy images ``(H, W, 3)`` uint8 RGB and is cheap enough to run per
frame of a video (OpenCV draws, numpy composites). Geometry follows the project's conventions:
OpenCV camera frame (x right, y down, z forward), metres, pixel centres at integer coordinates.

The model is rendered once per frame by ``ModelRenderer``: one OpenGL pass at the image's size
(``offscreen.SurfaceRenderer``) giving per-pixel camera-frame normals and metric depth together;
``shade`` lights those normals here, so no lit pass is needed. Work per frame stays inside the
model's box (``ModelView.box`` and its ``box_*`` arrays: a face covers a few percent of a VGA
image); the panels draw into the caller's frame (``out=``), not into copies.

OpenCV is the ``detect`` extra; ``MissingExtraError`` names it when absent.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from types import ModuleType

import numpy as np
import torch
from torch import Tensor

from torchface.errors import MissingExtraError, ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.mesh import vertex_normals
from torchface.render.offscreen import SurfaceRenderer

TINT_RGB = (110, 200, 255)  # a light blue no skin has: the overlay reads against the face
OUTLINE_RGB = (255, 220, 60)  # yellow: stands out on skin, on the blue tint and on a dark room
WIREFRAME_RGB = (255, 255, 255)
GREY_INVALID = (128, 128, 128)  # model drawn, no valid data depth
GREY_OUTSIDE = (45, 45, 50)  # no model
# lights in the camera frame, pointing from the surface toward the light: a key light at the
# camera and a softer fill from above (y is down, so "above" is -y)
_LIGHTS = ((np.array([0.0, 0.0, -1.0]), 0.65), (np.array([0.0, -0.57, -0.82]), 0.3))
_AMBIENT = 0.22
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


class OverlayError(TorchfaceError):
    """A bad overlay setting (opacity, range)."""


def import_cv2() -> ModuleType:
    try:
        import cv2
    except ImportError as e:
        raise MissingExtraError("cv2", "detect", "QA overlays") from e
    return cv2


# -- the model, rendered once per frame ---------------------------------------------------------


def silhouette(depth: np.ndarray) -> np.ndarray:
    """depth: (H, W) metres of a render, 0 = background -> (H, W) bool, where the model is."""
    return np.asarray(depth) > 0


@dataclass(frozen=True)
class ModelView:
    """One render of the model, kept as its window: box (x0, y0, x1, y1), exclusive ends, of an
    image of ``size`` (W, H) pixels, outside which there is no model; box_normals (h, w, 3)
    float32 unit camera-frame normals (0 where no model), box_depth (h, w) float32 metres (0 = no
    model) and box_mask (h, w) bool = ``silhouette(box_depth)`` of that window. Work per frame
    stays in the window (a face covers a few percent of a VGA image); ``normals``, ``depth`` and
    ``mask`` are the whole image's, built on first use."""

    box: tuple[int, int, int, int]
    size: tuple[int, int]
    box_normals: np.ndarray
    box_depth: np.ndarray
    box_mask: np.ndarray

    def crop(self, a: np.ndarray) -> np.ndarray:
        """The box's part of an (H, W, ...) array, a view."""
        x0, y0, x1, y1 = self.box
        return a[y0:y1, x0:x1]

    def _whole(self, part: np.ndarray) -> np.ndarray:
        W, H = self.size
        a = np.zeros((H, W, *part.shape[2:]), part.dtype)
        self.crop(a)[...] = part
        return a

    @cached_property
    def normals(self) -> np.ndarray:
        """(H, W, 3) float32, 0 where no model."""
        return self._whole(self.box_normals)

    @cached_property
    def depth(self) -> np.ndarray:
        """(H, W) float32 metres, 0 = no model."""
        return self._whole(self.box_depth)

    @cached_property
    def mask(self) -> np.ndarray:
        """(H, W) bool, where the model is."""
        return self._whole(self.box_mask)


class ModelRenderer(SurfaceRenderer):
    """The model's normals and depth in one offscreen pass (``SurfaceRenderer``), as a ``ModelView``."""

    def render_view(self, vertices_cam: Tensor | np.ndarray, triangles: Tensor | np.ndarray) -> ModelView:
        """vertices_cam: (V, 3) OpenCV camera frame, metres; triangles: (F, 3) counter-clockwise
        seen from outside (back faces are culled)."""
        v = torch.as_tensor(vertices_cam, dtype=torch.float32)
        f = torch.as_tensor(triangles, dtype=torch.long)
        if v.ndim != 2 or v.shape[-1] != 3:
            raise ShapeError(f"vertices_cam: expected (V, 3), got {tuple(v.shape)}")
        out = self.render(v.numpy(), vertex_normals(v, f).numpy(), f.numpy())
        size = (self.intrinsics.width, self.intrinsics.height)
        return ModelView(out.box, size, out.normals, out.depth, silhouette(out.depth))


def _shading(normals: np.ndarray) -> np.ndarray:
    """(..., 3) unit normals -> (...) Lambert shading of ``_LIGHTS`` plus ``_AMBIENT``, at most 1."""
    s = np.full(normals.shape[:-1], _AMBIENT, np.float32)
    for direction, strength in _LIGHTS:
        d = (direction / np.linalg.norm(direction)).astype(np.float32)
        s += strength * np.maximum(normals @ d, 0.0)
    return np.minimum(s, 1.0)


def shade(
    view: ModelView, tint: tuple[int, int, int] = TINT_RGB
) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
    """Lambert shading of the model's pixels: ((N,) rows, (N,) cols) of the mask, (N, 3) float32 RGB."""
    rows, cols = np.nonzero(view.box_mask)
    rgb = _shading(view.box_normals[rows, cols])[:, None] * np.asarray(tint, np.float32)[None]
    return (rows + view.box[1], cols + view.box[0]), rgb


def composite(
    image: np.ndarray,
    view: ModelView,
    alpha: float = 0.55,
    tint: tuple[int, int, int] = TINT_RGB,
    out: np.ndarray | None = None,
) -> np.ndarray:
    """The shaded model over ``image`` (H, W, 3) uint8 with opacity ``alpha``, into ``out`` (a
    new image if None; ``image`` itself to draw in place)."""
    if image.shape[:2] != view.size[::-1]:
        raise ShapeError(f"image: expected {view.size[::-1]} pixels like the render, got {image.shape[:2]}")
    if not 0.0 <= alpha <= 1.0:
        raise OverlayError(f"alpha: expected in [0, 1], got {alpha}")
    if out is None:
        out = image.copy()
    elif out is not image:
        out[:] = image
    region = view.crop(out)
    # the whole window at once (a few dense passes over ~20k pixels beat gathering the mask's
    # pixels), then written back where the model is; per pixel the same float32 arithmetic
    rgb = _shading(view.box_normals)[..., None] * np.asarray(tint, np.float32)
    rgb *= alpha
    top = region.astype(np.float32)
    top *= 1.0 - alpha
    top += rgb
    top += 0.5
    np.clip(top, 0, 255, out=top)
    np.copyto(region, top.astype(np.uint8), where=view.box_mask[..., None])
    return out


def draw_outline(
    image: np.ndarray,
    mask: np.ndarray,
    color: tuple[int, int, int] = OUTLINE_RGB,
    offset: tuple[int, int] = (0, 0),
) -> np.ndarray:
    """Draw the outline of ``mask`` (H, W) bool, the model's silhouette, on ``image`` in place:
    the crispest check of alignment against the face's edges in the image.

    offset: (x, y) of ``mask``'s first pixel in ``image`` (``ModelView.box_mask`` at its box)."""
    cv2 = import_cv2()
    contours, _ = cv2.findContours(
        mask.astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE, offset=tuple(int(o) for o in offset)
    )
    cv2.drawContours(image, contours, -1, color, 1, cv2.LINE_8)
    return image


class Wireframe:
    """Draws the visible edges of one triangle set (``draw_wireframe``), its edge list built once.

    triangles: (F, 3). Each edge is drawn once, however many visible triangles share it (OpenCV
    draws a segment's pixels the same in either direction, so the pixels are those of drawing
    every triangle's outline, at half the segments).
    """

    def __init__(self, triangles: np.ndarray | Tensor) -> None:
        f = np.asarray(triangles, np.int64)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ShapeError(f"triangles: expected (F, 3), got {f.shape}")
        self.triangles = f
        self._corners = tuple(np.ascontiguousarray(f[:, k]) for k in range(3))
        corners = np.stack((f, np.roll(f, -1, axis=1)), -1).reshape(-1, 2)  # (3F, 2): a->b, b->c, c->a
        edges, ids = np.unique(np.sort(corners, axis=1), axis=0, return_inverse=True)
        self.edges = edges  # (E, 2)
        self.edge_of = ids.reshape(-1, 3)  # (F, 3): each triangle's edges
        # the edges chained into long paths, walked once here: a frame's visible edges are then
        # drawn as the runs of those paths, far fewer polylines than edges (OpenCV's cost per
        # polyline is its own, on top of its segments')
        self._path, self._path_edge = _edge_paths(edges, int(f.max(initial=-1)) + 1)
        self._joined = self._path_edge >= 0

    def draw(
        self,
        image: np.ndarray,
        vertices_cam: np.ndarray,
        K: np.ndarray,
        depth: np.ndarray,
        color: tuple[int, int, int] = WIREFRAME_RGB,
        tolerance_m: float = 0.004,
        alpha: float = 0.35,
        box: tuple[int, int, int, int] | None = None,
    ) -> np.ndarray:
        """As ``draw_wireframe``; box: (x0, y0, x1, y1) of ``image`` that ``depth`` covers
        (``ModelView.box`` with ``box_depth``: no model outside it), None = all of it."""
        cv2 = import_cv2()
        H, W = image.shape[:2]
        x0, y0, x1, y1 = (0, 0, W, H) if box is None else box
        if depth.shape != (y1 - y0, x1 - x0):
            raise ShapeError(f"depth: expected {(y1 - y0, x1 - x0)} for the box {box}, got {depth.shape}")
        v = np.asarray(vertices_cam, np.float64)
        z = v[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (v @ np.asarray(K, np.float64).T)[:, :2] / z[:, None]
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
        px = np.rint(np.where(inside[:, None], uv, 0)).astype(np.int64)
        # the depth at each vertex's pixel; none outside the box
        cx, cy = px[:, 0] - x0, px[:, 1] - y0
        inside &= (cx >= 0) & (cx < x1 - x0) & (cy >= 0) & (cy < y1 - y0)
        d = np.where(inside, depth[np.where(inside, cy, 0), np.where(inside, cx, 0)], 0.0)
        visible = inside & (d > 0) & (z <= d + tolerance_m)
        f0, f1, f2 = self._corners
        a, b, c = uv[f0], uv[f1], uv[f2]
        # image y is down: a counter-clockwise (seen from outside) triangle facing the camera has a
        # negative signed area in pixel coordinates
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        keep = visible[f0] & visible[f1] & visible[f2] & (area < 0)
        if not keep.any():
            return image
        used = np.zeros(len(self.edges), bool)
        used[self.edge_of[keep]] = True
        # runs of visible edges along the paths: (start, end) positions of their first and
        # last vertices in the path
        on = np.zeros(len(self._path_edge), np.int8)
        on[self._joined] = used[self._path_edge[self._joined]]
        step = np.diff(np.concatenate(([0], on, [0])))
        starts, ends = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
        # 2 fractional bits; only visible vertices' are drawn (others may be at infinity)
        points = np.rint(np.where(visible[:, None], uv, 0.0) * 4).astype(np.int32)[self._path]
        # drawn in a window around the visible vertices (a whole-pixel shift draws the same
        # pixels): their pixels have model depth, so they lie in the box
        lo = np.array([max(x0 - 2, 0), max(y0 - 2, 0)], np.int32)
        hi = np.array([min(x1 + 2, W), min(y1 + 2, H)], np.int32)
        lines = np.zeros((int(hi[1] - lo[1]), int(hi[0] - lo[0])), np.uint8)
        points -= lo << 2
        runs = [points[a : b + 1] for a, b in zip(starts.tolist(), ends.tolist())]
        cv2.polylines(lines, runs, False, 255, 1, cv2.LINE_8, shift=2)
        rows, cols = np.nonzero(lines)
        rows, cols = rows + lo[1], cols + lo[0]
        base = image[rows, cols].astype(np.float32)
        blend = (1.0 - alpha) * base + alpha * np.asarray(color, np.float32)
        image[rows, cols] = np.clip(blend + 0.5, 0, 255).astype(np.uint8)
        return image


def _edge_paths(edges: np.ndarray, n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Edges (E, 2) walked into paths that use each edge once: the paths' vertices end to end
    (L,) and, between consecutive ones, the edge joining them (L - 1,), -1 where a path ends."""
    E = len(edges)
    ends = np.concatenate((edges[:, 0], edges[:, 1]))
    by_vertex = np.argsort(ends, kind="stable")  # corner k is edge k % E
    first = np.searchsorted(ends[by_vertex], np.arange(n_vertices + 1))
    incident = (by_vertex % E).tolist()
    nxt = first[:-1].tolist()  # per vertex, the next incident edge to look at
    stop = first[1:].tolist()
    a_end, b_end = edges[:, 0].tolist(), edges[:, 1].tolist()
    used = [False] * E
    degree = np.bincount(ends, minlength=n_vertices)
    # start at odd vertices first: a walk from one ends at another, so paths stay few
    starts = np.concatenate((np.flatnonzero(degree % 2), np.flatnonzero(degree % 2 == 0))).tolist()
    path: list[int] = []
    path_edge: list[int] = []
    for s in starts:
        while True:
            v = s
            walk_v, walk_e = [v], []
            while True:
                k = nxt[v]
                while k < stop[v] and used[incident[k]]:
                    k += 1
                nxt[v] = k
                if k == stop[v]:
                    break
                e = incident[k]
                used[e] = True
                v = b_end[e] if a_end[e] == v else a_end[e]
                walk_v.append(v)
                walk_e.append(e)
            if not walk_e:
                break
            if path:
                path_edge.append(-1)
            path.extend(walk_v)
            path_edge.extend(walk_e)
    return np.asarray(path, np.intp), np.asarray(path_edge, np.intp)


def draw_wireframe(
    image: np.ndarray,
    vertices_cam: np.ndarray,
    triangles: np.ndarray,
    K: np.ndarray,
    depth: np.ndarray,
    color: tuple[int, int, int] = WIREFRAME_RGB,
    tolerance_m: float = 0.004,
    alpha: float = 0.35,
) -> np.ndarray:
    """Draw the visible triangles' edges on ``image`` in place (and return it), blended with
    opacity ``alpha`` (a dense mesh at VGA has edges 1-2 pixels apart: opaque lines hide it).

    vertices_cam: (V, 3) camera frame, metres; triangles: (F, 3); K: (3, 3); depth: (H, W) the
    model's rendered depth. A triangle is drawn when it faces the camera and its three vertices
    are no deeper than the rendered surface at their pixels (+ ``tolerance_m``). Per frame of
    one mesh, ``Wireframe(triangles).draw`` builds the edge list once.
    """
    return Wireframe(triangles).draw(image, vertices_cam, K, depth, color, tolerance_m, alpha)


# -- depth residual -----------------------------------------------------------------------------


def diverging_lut(n: int = 256) -> np.ndarray:
    """(n, 3) uint8: blue (negative) through white (0) to red (positive)."""
    t = np.linspace(-1.0, 1.0, n)[:, None]
    blue, white, red = np.array([40, 90, 200.0]), np.array([245, 245, 245.0]), np.array([200, 40, 40.0])
    lut = np.where(t < 0, white + (blue - white) * -t, white + (red - white) * t)
    return np.rint(lut).astype(np.uint8)


_LUT = diverging_lut()
_LUT_GREYS = np.concatenate((_LUT, np.array([GREY_INVALID, GREY_OUTSIDE], np.uint8)))


@dataclass(frozen=True)
class ResidualStats:
    """Of data minus model depth where both exist: median |r|, RMS of |r| < 30 mm (edge pixels
    that see the background excluded), and the share of model pixels with valid data."""

    median_abs_mm: float
    rms_mm: float
    coverage: float


def depth_residual(
    data_depth: np.ndarray, model_depth: np.ndarray, box: tuple[int, int, int, int] | None = None
) -> np.ndarray:
    """(H, W) float32 millimetres, data minus model where both are valid, NaN elsewhere.

    box: (x0, y0, x1, y1) outside which the model has no depth (``ModelView.box``): only its
    pixels are computed.
    """
    d = np.asarray(data_depth, np.float32)
    m = np.asarray(model_depth, np.float32)
    if d.shape != m.shape:
        raise ShapeError(f"data_depth: expected {m.shape} like the model depth, got {d.shape}")
    if box is None:
        box = (0, 0, m.shape[1], m.shape[0])
    out = np.full(m.shape, np.nan, np.float32)
    x0, y0, x1, y1 = box
    d, m = d[y0:y1, x0:x1], m[y0:y1, x0:x1]
    with np.errstate(invalid="ignore"):  # NaN data compares false: not valid
        ok = (m > 0) & (d > 0) & np.isfinite(d)
    out[y0:y1, x0:x1] = np.where(ok, (d - m) * 1000.0, np.nan)
    return out


def residual_stats(residual_mm: np.ndarray, model_mask: np.ndarray) -> ResidualStats:
    r = residual_mm[model_mask]
    n_model = int(model_mask.sum())
    r = r[np.isfinite(r)]
    if len(r) == 0:
        return ResidualStats(float("nan"), float("nan"), 0.0)
    a = np.abs(r)
    core = a[a < 30.0]
    rms = float(np.sqrt(np.mean(core**2))) if len(core) else float("nan")
    return ResidualStats(float(np.median(a)), rms, len(r) / max(n_model, 1))


def residual_image(residual_mm: np.ndarray, model_mask: np.ndarray, range_mm: float = 10.0) -> np.ndarray:
    """Colour map (H, W, 3) uint8 of ``residual_mm``: diverging over ±``range_mm`` (clipped),
    ``GREY_INVALID`` where the model has no data, ``GREY_OUTSIDE`` where there is no model."""
    # one gather from the map extended by the two greys: no masked writes per colour
    return _LUT_GREYS[_residual_index(residual_mm, model_mask, range_mm)]


def _residual_index(residual_mm: np.ndarray, model_mask: np.ndarray, range_mm: float) -> np.ndarray:
    """``residual_image``'s rows of ``_LUT_GREYS``, (H, W) intp."""
    if not range_mm > 0:
        raise OverlayError(f"range_mm: expected > 0, got {range_mm}")
    ok = np.isfinite(residual_mm)
    n = len(_LUT)
    idx = np.clip((np.where(ok, residual_mm, 0.0) / range_mm + 1.0) * 0.5 * (n - 1) + 0.5, 0, n - 1)
    grey = np.where(model_mask, n, n + 1)
    return np.where(ok, idx.astype(np.intp), grey)


def crop_box(
    mask: np.ndarray,
    aspect: float,
    margin: float = 0.15,
    offset: tuple[int, int] = (0, 0),
    size: tuple[int, int] | None = None,
) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) around ``mask``'s pixels, ``margin`` of its size added on each side,
    widened to ``aspect`` (w / h) and kept inside the image; the whole image if ``mask`` is empty.

    offset, size: ``mask`` is the part at (x, y) = offset of an image of ``size`` (W, H) pixels
    (``ModelView.box_mask``); by default the whole image."""
    W, H = (mask.shape[1], mask.shape[0]) if size is None else size
    rows = np.flatnonzero(mask.any(1))
    cols = np.flatnonzero(mask.any(0))
    if len(rows) == 0:
        return 0, 0, W, H
    y0, y1 = rows[0] + offset[1], rows[-1] + 1 + offset[1]
    x0, x1 = cols[0] + offset[0], cols[-1] + 1 + offset[0]
    h = (y1 - y0) * (1 + 2 * margin)
    w = (x1 - x0) * (1 + 2 * margin)
    h, w = max(h, w / aspect, 8.0), max(w, h * aspect, 8.0)
    h, w = min(h, H), min(w, W)
    cy, cx = (y0 + y1) / 2, (x0 + x1) / 2
    ya = int(np.clip(round(cy - h / 2), 0, H - round(h)))
    xa = int(np.clip(round(cx - w / 2), 0, W - round(w)))
    return xa, ya, xa + int(round(w)), ya + int(round(h))


class ResidualPanel:
    """The depth residual (data - model) zoomed on the model, a title and a colour bar.

    size: (w, h) of the panel; range_mm: the colour map spans ±this.
    """

    TITLE_H = 18
    LEGEND_H = 30

    def __init__(self, size: tuple[int, int], range_mm: float = 10.0) -> None:
        cv2 = import_cv2()
        if not range_mm > 0:
            raise OverlayError(f"range_mm: expected > 0, got {range_mm}")
        self.size, self.range_mm = size, range_mm
        w, h = size
        self.image_h = h - self.TITLE_H - self.LEGEND_H
        if self.image_h < 16:
            raise OverlayError(f"residual panel: {w}x{h} pixels leave no room for the map")
        self._base = np.full((h, w, 3), 20, np.uint8)
        scale = _font_scale(w)
        put_text(self._base, "depth residual, data - model", (6, 13), scale)
        y0, x0, x1, bar_h = h - self.LEGEND_H + 4, 8, w - 8, 8
        ramp = _LUT[np.linspace(0, len(_LUT) - 1, max(x1 - x0, 1)).astype(np.int64)]
        self._base[y0 : y0 + bar_h, x0:x1] = ramp[None]
        # which way is which: data - model < 0 where the sensor saw the surface nearer than the model
        ticks = ((0.0, f"-{range_mm:g} mm nearer"), (0.5, "0"), (1.0, f"farther +{range_mm:g} mm"))
        for frac, text in ticks:
            (tw, _), _ = cv2.getTextSize(text, _FONT, scale, 1)
            x = int(np.clip(x0 + frac * (x1 - x0) - tw * frac, 0, w - tw))
            put_text(self._base, text, (x, h - 4), scale)

    def draw(
        self,
        residual_mm: np.ndarray | None,
        model_mask: np.ndarray | None,
        note: str = "",
        out: np.ndarray | None = None,
    ) -> np.ndarray:
        """residual_mm, model_mask: (H, W) from ``depth_residual`` and the model's silhouette;
        None: no model this frame (``note`` says why). Drawn into ``out`` ((h, w, 3) uint8 of
        the panel's size, e.g. a frame's part) or a new image."""
        if residual_mm is None or model_mask is None:
            return self._draw(None, note, out)
        return self._draw((residual_mm, model_mask, (0, 0), model_mask.shape[::-1]), note, out)

    def draw_view(
        self, residual_mm: np.ndarray, view: ModelView, out: np.ndarray | None = None
    ) -> np.ndarray:
        """As ``draw`` from the model's window: residual_mm (h, w) of ``view.box`` (the
        ``depth_residual`` of the data's part there and ``view.box_depth``)."""
        return self._draw((residual_mm, view.box_mask, view.box[:2], view.size), "", out)

    def _draw(
        self,
        part: tuple[np.ndarray, np.ndarray, tuple[int, int], tuple[int, int]] | None,
        note: str,
        out: np.ndarray | None,
    ) -> np.ndarray:
        cv2 = import_cv2()
        w, h = self.size
        if out is None:
            out = np.empty((h, w, 3), np.uint8)
        elif out.shape != (h, w, 3) or out.dtype != np.uint8:
            raise ShapeError(f"out: expected ({h}, {w}, 3) uint8, got {out.shape} {out.dtype}")
        out[:] = self._base
        area = out[self.TITLE_H : self.TITLE_H + self.image_h]
        if part is None:
            area[:] = GREY_OUTSIDE
        else:
            residual, mask, (ox, oy), size = part
            x0, y0, x1, y1 = crop_box(mask, w / self.image_h, offset=(ox, oy), size=size)
            # the crop in the part's coordinates; outside the part there is no model
            bh, bw = mask.shape
            ax0, ay0 = max(x0 - ox, 0), max(y0 - oy, 0)
            ax1, ay1 = min(x1 - ox, bw), min(y1 - oy, bh)
            # the crop's rows of the colour map, GREY_OUTSIDE's where the part does not reach
            index = np.full((y1 - y0, x1 - x0), len(_LUT) + 1, np.intp)
            if ax1 > ax0 and ay1 > ay0:
                sub = _residual_index(residual[ay0:ay1, ax0:ax1], mask[ay0:ay1, ax0:ax1], self.range_mm)
                index[ay0 + oy - y0 : ay1 + oy - y0, ax0 + ox - x0 : ax1 + ox - x0] = sub
            cv2.resize(_LUT_GREYS[index], (w, self.image_h), dst=area, interpolation=cv2.INTER_NEAREST)
        if note:
            put_text(area, note, (8, self.image_h // 2), _font_scale(w))
        return out


# -- weights ------------------------------------------------------------------------------------

# Colours of shapes, from Okabe and Ito's colour-blind-safe palette (as RGB; readable on the
# panels' dark grey). The two shapes of a left/right pair must never look alike: the subject's
# left side is always a cool colour and the right a warm one (sky blue / orange, bluish green /
# vermillion, ...), the pair of hues that stays apart for red-green colour blindness too, and a
# right-side curve is dashed as well, so a pair reads apart even in grey. Shapes of no side
# (jawOpen, browInnerUp) take white, yellow, purple.
LEFT_RGB = ((86, 180, 233), (0, 158, 115), (150, 205, 250), (70, 200, 170))
RIGHT_RGB = ((230, 159, 0), (213, 94, 0), (240, 190, 100), (230, 130, 90))
CENTRE_RGB = ((235, 235, 235), (240, 228, 66), (204, 121, 167), (160, 160, 160))
# weight bars: coloured by side only (left / right / neither), the same hues as the first pair
BAR_LEFT_RGB, BAR_RIGHT_RGB, BAR_RGB = LEFT_RGB[0], RIGHT_RGB[0], (190, 190, 195)


def side_of(name: str) -> tuple[str, str]:
    """The face side a shape name belongs to and the name without it: ``("left"|"right"|"", base)``.

    Knows ARKit's ``eyeBlinkLeft`` and the ``_L``/``_R`` suffixes of ICT-FaceKit and most rigs.

    >>> side_of("eyeBlinkLeft"), side_of("mouthSmile_R"), side_of("jawOpen")
    (('left', 'eyeBlink'), ('right', 'mouthSmile'), ('', 'jawOpen'))
    """
    for side, suffixes in (("left", ("Left", "_L", "_l", ".L")), ("right", ("Right", "_R", "_r", ".R"))):
        for suffix in suffixes:
            if name.endswith(suffix) and len(name) > len(suffix):
                return side, name[: -len(suffix)]
    return "", name


@dataclass(frozen=True)
class SeriesStyle:
    """How one named series is drawn: its RGB colour and whether its line is dashed."""

    colour: tuple[int, int, int]
    dashed: bool


def series_styles(names: Sequence[str]) -> list[SeriesStyle]:
    """A style per name: left/right partners share a slot of ``LEFT_RGB``/``RIGHT_RGB`` (cool vs
    warm; the right one dashed), shapes of no side take ``CENTRE_RGB`` in turn."""
    slots: dict[str, int] = {}
    centre = 0
    out = []
    for name in names:
        side, base = side_of(name)
        if side:
            k = slots.setdefault(base, len(slots))
            palette = LEFT_RGB if side == "left" else RIGHT_RGB
            out.append(SeriesStyle(palette[k % len(palette)], side == "right"))
        else:
            out.append(SeriesStyle(CENTRE_RGB[centre % len(CENTRE_RGB)], False))
            centre += 1
    return out


def bar_colour(name: str) -> tuple[int, int, int]:
    """The weight bar's colour of a shape: by its side (``BAR_LEFT_RGB``, ``BAR_RIGHT_RGB``, ``BAR_RGB``)."""
    return {"left": BAR_LEFT_RGB, "right": BAR_RIGHT_RGB}.get(side_of(name)[0], BAR_RGB)


def draw_legend(
    image: np.ndarray,
    entries: Sequence[tuple[str, tuple[int, int, int], str]],
    origin: tuple[int, int] = (6, 6),
) -> tuple[int, int, int, int]:
    """A key in a dark box at ``origin`` (top left), one line per ``(text, colour, mark)``, in place.

    mark: ``"fill"`` a filled swatch, ``"line"`` a short line, ``"dash"`` a dashed one. Returns
    the box it covers, ``(x0, y0, x1, y1)`` (exclusive ends).
    """
    cv2 = import_cv2()
    H, W = image.shape[:2]
    scale = _font_scale(W) * 0.9
    (tw, th), _ = cv2.getTextSize("Ag", _FONT, scale, 1)
    line_h, swatch = th + 7, 16
    width = 12 + swatch + max((cv2.getTextSize(t, _FONT, scale, 1)[0][0] for t, _, _ in entries), default=0)
    x0, y0 = origin
    x1, y1 = min(x0 + width + 6, W - 1), min(y0 + line_h * len(entries) + 6, H - 1)
    box = image[y0:y1, x0:x1]
    box[:] = (box.astype(np.float32) * 0.35 + 8).astype(np.uint8)  # darken: legible on any image
    for k, (text, colour, mark) in enumerate(entries):
        yb = y0 + 4 + (k + 1) * line_h - 4  # text baseline
        ym = yb - th // 2
        xa, xb = x0 + 5, x0 + 5 + swatch
        if mark == "fill":
            cv2.rectangle(image, (xa, ym - th // 2), (xb, ym + th // 2), colour, -1)
        elif mark == "dash":
            for xs in range(xa, xb, 6):
                cv2.line(image, (xs, ym), (min(xs + 3, xb), ym), colour, 2, cv2.LINE_AA)
        else:
            cv2.line(image, (xa, ym), (xb, ym), colour, 2, cv2.LINE_AA)
        put_text(image, text, (xb + 5, yb), scale, (235, 235, 235))
    return x0, y0, x1, y1


class WeightBars:
    """Horizontal bars, one per shape, values in [0, 1]; labels drawn once.

    size: (w, h) of the panel; names: the shapes, top to bottom
    """

    def __init__(self, size: tuple[int, int], names: Sequence[str], title: str = "weights") -> None:
        cv2 = import_cv2()
        w, h = size
        self.size, self.names = size, list(names)
        self._base = np.full((h, w, 3), 20, np.uint8)
        scale = _font_scale(w)
        self._colours = [bar_colour(x) for x in self.names]
        key = [
            (word, c) for word, c in (("left", BAR_LEFT_RGB), ("right", BAR_RIGHT_RGB)) if c in self._colours
        ]
        key_w = sum(cv2.getTextSize(word, _FONT, scale, 1)[0][0] + 8 for word, _ in key)
        put_text(self._base, title, (6, 13), fit_scale(title, w - 16 - key_w, scale))
        x = w - key_w - 2
        for word, c in key:  # which colour is which side, at the right end of the title
            put_text(self._base, word, (x, 13), scale, c)
            x += cv2.getTextSize(word, _FONT, scale, 1)[0][0] + 8
        n = max(len(self.names), 1)
        top = 18
        self._row = max((h - top - 2) / n, 1.0)
        self._labels = self._row >= 9
        self._scale = min(scale, self._row / 26)
        label_w = 4
        if self._labels and self.names:
            label_w += max(cv2.getTextSize(x, _FONT, self._scale, 1)[0][0] for x in self.names) + 6
        self._x0 = min(label_w, w // 2)
        self._x1 = w - (36 if self._labels else 4)
        self._rows = [(int(top + i * self._row) + 1, int(top + (i + 1) * self._row) - 2) for i in range(n)]
        for name, (ya, yb) in zip(self.names, self._rows):
            if self._labels:
                put_text(self._base, name, (4, yb - max(int(self._row * 0.15), 1)), self._scale)
            cv2.rectangle(self._base, (self._x0, ya), (self._x1, yb), (55, 55, 60), -1)

    def draw(self, values: np.ndarray | None, out: np.ndarray | None = None) -> np.ndarray:
        """values: (n,) in the names' order, or None (no pose: empty bars); drawn into ``out``
        (the panel's shape, e.g. a frame's part) or a new image."""
        cv2 = import_cv2()
        panel = _panel_out(self._base, out)
        if values is None:
            return panel
        for k, (ya, yb) in enumerate(self._rows[: len(self.names)]):
            if not np.isfinite(values[k]):
                continue
            val = float(np.clip(values[k], 0.0, 1.0))
            x = int(self._x0 + val * (self._x1 - self._x0))
            cv2.rectangle(panel, (self._x0, ya), (x, yb), self._colours[k], -1)
            if self._labels:
                org = (self._x1 + 3, yb - max(int(self._row * 0.15), 1))
                cv2.putText(panel, f"{val:.2f}", org, _FONT, self._scale, (235, 235, 235), 1, cv2.LINE_AA)
        return panel


class CurvesPanel:
    """Curves of a few series over the last ``window_s`` seconds; grid and legend drawn once.

    size: (w, h) of the panel; names: the series; their colours and dashes are ``series_styles``
    (a left/right pair cool and warm, the right one dashed), keyed by a line sample before each name
    """

    def __init__(self, size: tuple[int, int], names: Sequence[str], window_s: float = 2.0) -> None:
        cv2 = import_cv2()
        if not window_s > 0:
            raise OverlayError(f"window_s: expected > 0, got {window_s}")
        w, h = size
        self.size, self.names, self.window_s = size, list(names), window_s
        self._base = np.full((h, w, 3), 20, np.uint8)
        self._box = (6, 18, w - 6, h - 6)  # left, top, right, bottom
        left, top, right, bottom = self._box
        for level in (0.0, 0.5, 1.0):
            y = int(bottom - level * (bottom - top))
            cv2.line(self._base, (left, y), (right, y), (50, 50, 55), 1)
        self.styles = series_styles(self.names)
        title = f"last {window_s:g} s"
        sample = 18  # a line sample before each name: solid or dashed as its curve
        scale = fit_scale(
            "  ".join([title, *self.names]) + " " * 4 * len(self.names), w - 12 - sample * len(self.names),
            _font_scale(w),
        )  # fmt: skip
        put_text(self._base, title, (6, 13), scale)
        x = 12 + cv2.getTextSize(title, _FONT, scale, 1)[0][0]
        for name, style in zip(self.names, self.styles):
            _polyline(self._base, np.array([[x, 9], [x + sample - 4, 9]], np.float64), style, shift=0)
            x += sample
            put_text(self._base, name, (x, 13), scale, style.colour)
            x += cv2.getTextSize(name, _FONT, scale, 1)[0][0] + 12

    def draw(
        self, times: np.ndarray, series: Sequence[np.ndarray], now: float, out: np.ndarray | None = None
    ) -> np.ndarray:
        """times: (N,) seconds; series: per name (N,) values in [0, 1], NaN = no pose (the line
        breaks); the panel shows ``[now - window_s, now]``, drawn into ``out`` (the panel's
        shape) or a new image."""
        panel = _panel_out(self._base, out)
        left, top, right, bottom = self._box
        sel = (times >= now - self.window_s) & (times <= now + 1e-9)
        x = left + (times[sel] - (now - self.window_s)) / self.window_s * (right - left)
        for k, values in enumerate(series):
            y = bottom - np.clip(values[sel], 0, 1) * (bottom - top)
            good = np.isfinite(y)
            # one polyline per run of frames with a pose
            edges = np.flatnonzero(np.diff(np.concatenate(([0], good.astype(np.int8), [0]))))
            for a, b in zip(edges[::2], edges[1::2]):
                _polyline(panel, np.stack((x[a:b], y[a:b]), 1), self.styles[k])
        return panel


def _polyline(
    image: np.ndarray, points: np.ndarray, style: SeriesStyle, shift: int = 2, dash: float = 6.0
) -> None:
    """points: (N, 2) pixel coordinates; solid, or dashes of ``dash`` pixels and gaps as long, in place."""
    cv2 = import_cv2()
    if len(points) < 2:
        return
    pieces = points[None]  # (pieces, samples, 2)
    if style.dashed:  # dashes measured along the line, so they keep their length at any frame rate
        s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))))
        starts = np.arange(0.0, s[-1], 2 * dash)
        ends = np.minimum(starts + dash, s[-1])
        # three samples per dash (its ends and middle: a dash may turn a corner), all at once
        u = starts[:, None] + (ends - starts)[:, None] * np.array([0.0, 0.5, 1.0])
        u[:, 2] = ends
        pieces = np.stack([np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])], -1)
    scaled = np.rint(pieces * (1 << shift)).astype(np.int32)  # (pieces, samples, 2): one call
    cv2.polylines(image, scaled, False, style.colour, 2, cv2.LINE_AA, shift=shift)


def _panel_out(base: np.ndarray, out: np.ndarray | None) -> np.ndarray:
    """``base`` copied into ``out`` (its shape, uint8; a frame's part) or into a new image."""
    if out is None:
        return base.copy()
    if out.shape != base.shape or out.dtype != np.uint8:
        raise ShapeError(f"out: expected {base.shape} uint8, got {out.shape} {out.dtype}")
    out[:] = base
    return out


# -- text ---------------------------------------------------------------------------------------


def _font_scale(width: int) -> float:
    return float(np.clip(width / 800.0, 0.32, 0.5))


def put_text(
    image: np.ndarray,
    text: str,
    origin: tuple[int, int],
    scale: float = 0.45,
    color: tuple[int, int, int] = (235, 235, 235),
    thickness: int = 1,
) -> np.ndarray:
    """Anti-aliased text with a dark outline (legible on any background), in place."""
    cv2 = import_cv2()
    cv2.putText(image, text, origin, _FONT, scale, (0, 0, 0), thickness + 2, cv2.LINE_AA)
    cv2.putText(image, text, origin, _FONT, scale, color, thickness, cv2.LINE_AA)
    return image


def fit_scale(text: str, width: int, scale: float, floor: float = 0.3) -> float:
    """The largest font scale <= ``scale`` (down to ``floor``) at which ``text`` fits ``width``."""
    cv2 = import_cv2()
    w = cv2.getTextSize(text, _FONT, scale, 1)[0][0]
    return float(max(floor, min(scale, scale * width / max(w, 1))))


def status_line(
    width: int,
    text: str,
    height: int = 24,
    color: tuple[int, int, int] = (235, 235, 235),
    out: np.ndarray | None = None,
) -> np.ndarray:
    """A strip (height, width, 3) with ``text`` on a dark background (shrunk to fit if it can),
    drawn into ``out`` (that shape, uint8) or a new image."""
    if out is None:
        strip = np.empty((height, width, 3), np.uint8)
    elif out.shape != (height, width, 3) or out.dtype != np.uint8:
        raise ShapeError(f"out: expected ({height}, {width}, 3) uint8, got {out.shape} {out.dtype}")
    else:
        strip = out
    strip[:] = 12
    scale = fit_scale(text, width - 12, _font_scale(width) * 0.95)
    return put_text(strip, text, (6, height - 8), scale, color)


def lost_mark(image: np.ndarray, reason: str, label: str = "LOST") -> np.ndarray:
    """A red border, a large ``label`` and the reason over ``image`` (in place)."""
    cv2 = import_cv2()
    H, W = image.shape[:2]
    t = max(W // 120, 3)
    cv2.rectangle(image, (t // 2, t // 2), (W - 1 - t // 2, H - 1 - t // 2), (230, 40, 40), t)
    scale = W / 320.0
    (tw, th), _ = cv2.getTextSize(label, _FONT, scale, max(int(scale * 2), 2))
    put_text(image, label, ((W - tw) // 2, int(H * 0.18) + th), scale, (255, 60, 60), max(int(scale * 2), 2))
    if reason:
        reason = reason[:90]
        s = fit_scale(reason, W - 8, _font_scale(W) * 1.1)
        (rw, _), _ = cv2.getTextSize(reason, _FONT, s, 1)
        put_text(image, reason, (max((W - rw) // 2, 4), int(H * 0.18) + th + 24), s, (255, 200, 200))
    return image


def check_image(name: str, image: np.ndarray, intrinsics: Intrinsics | None = None) -> None:
    """Raise ``ShapeError`` unless ``image`` is (H, W, 3) uint8 (of the intrinsics' size)."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ShapeError(f"{name}: expected (H, W, 3) uint8, got {image.shape} {image.dtype}")
    if intrinsics is not None and image.shape[:2] != (intrinsics.height, intrinsics.width):
        raise ShapeError(
            f"{name}: expected {intrinsics.height}x{intrinsics.width} pixels, "
            f"got {image.shape[0]}x{image.shape[1]}"
        )
