"""QA overlays: the normals-and-depth pass lands where the camera model says, the composite and
the residual map say what they claim, the panels draw their values."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._faces import head_pose, make_face_rig, small_intrinsics
from torchface.render.offscreen import import_pyrender

try:
    import_pyrender()
    import cv2
except ImportError as e:
    pytest.skip(f"overlays need the 'render' and 'detect' extras: {e}", allow_module_level=True)

from torchface.render import overlay as ov  # noqa: E402


def rasterise(
    vertices_cam: np.ndarray, triangles: np.ndarray, K: np.ndarray, hw: tuple[int, int]
) -> np.ndarray:
    """Independent silhouette: project with the pinhole model and mark the pixel centres (integer
    coordinates, OpenCV's convention) inside each camera-facing triangle by barycentric signs.

    Vectorised over triangles: each tests the pixel centres of its bounding box, up to 8x8;
    larger triangles are done one by one."""
    uv = vertices_cam[:, :2] / vertices_cam[:, 2:3] * np.diag(K)[:2] + K[:2, 2]
    H, W = hw
    p = uv[triangles]  # (F, 3 corners, 2)
    e = p[:, [1, 2, 0]] - p  # edge vectors corner k -> k+1
    area = e[:, 0, 0] * (p[:, 2, 1] - p[:, 0, 1]) - e[:, 0, 1] * (p[:, 2, 0] - p[:, 0, 0])
    # counter-clockwise seen from outside -> negative area in y-down pixels when it faces us
    p, e = p[area < 0], e[area < 0]
    lo = np.floor(p.min(1)).astype(int)
    hi = np.ceil(p.max(1)).astype(int)
    mask = np.zeros(hw, bool)

    def mark(xs: np.ndarray, ys: np.ndarray, pk: np.ndarray, ek: np.ndarray) -> None:
        # xs, ys: (F', n) pixel centres; pk, ek: (F', 3, 2) corners and edges
        inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
        for k in range(3):  # on the inner side of edge k (<= 0 for this orientation)
            cross = ek[:, k, 0:1] * (ys - pk[:, k, 1:2]) - ek[:, k, 1:2] * (xs - pk[:, k, 0:1])
            inside &= cross <= 0
        mask[ys[inside], xs[inside]] = True

    S = 8
    small = ((hi - lo) < S).all(1)
    dy, dx = (g.reshape(1, -1) for g in np.mgrid[0:S, 0:S])
    mark(lo[small, 0:1] + dx, lo[small, 1:2] + dy, p[small], e[small])
    for j in np.flatnonzero(~small):
        ys, xs = np.mgrid[lo[j, 1] : hi[j, 1] + 1, lo[j, 0] : hi[j, 0] + 1]
        mark(xs.reshape(1, -1), ys.reshape(1, -1), p[j : j + 1], e[j : j + 1])
    return mask


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def posed_vertices(jaw: float, pose) -> np.ndarray:
    rig = make_face_rig()
    # v[i, c] = neutral[i, c] + jaw * deltas[0, i, c], then cam_from_head
    v = rig.neutral.double().numpy() + jaw * rig.deltas[0].double().numpy()
    R, t = pose.rotation.numpy(), pose.translation.numpy()
    return v @ R.T + t


@pytest.fixture(scope="module")
def renderer():
    with ov.ModelRenderer(small_intrinsics()) as r:
        yield r


@pytest.mark.parametrize(
    "jaw, yaw, pitch, t",
    [
        (0.0, 0.0, 0.0, (0.0, 0.0, 0.7)),
        (1.0, 30.0, -10.0, (0.03, -0.02, 0.6)),
        (0.5, -45.0, 15.0, (-0.02, 0.01, 0.9)),
    ],
)
def test_silhouette_matches_an_independent_rasterisation(renderer, jaw, yaw, pitch, t) -> None:
    K = small_intrinsics()
    verts = posed_vertices(jaw, head_pose(yaw, pitch, 0.0, t))
    view = renderer.render_view(verts.astype(np.float32), make_face_rig().triangles)
    truth = rasterise(verts, make_face_rig().triangles.numpy(), K.K().double().numpy(), (K.height, K.width))
    assert truth.sum() > 1500  # the face covers a real part of the image
    assert iou(ov.silhouette(view.depth), truth) >= 0.99  # measured: 1.0 (pixel for pixel)
    assert np.array_equal(view.mask, view.depth > 0)


def test_normals_pass_gives_the_surface_normal(renderer) -> None:
    # a tilted plane 0.6 m away: every drawn pixel carries its normal, depth is the plane's z
    n = np.array([0.3, -0.2, -1.0])
    n /= np.linalg.norm(n)
    u = np.cross(n, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    c = np.array([0.0, 0.0, 0.6])
    corners = np.array([c + 0.1 * (sx * u + sy * w) for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    if np.dot(np.cross(corners[1] - corners[0], corners[2] - corners[0]), n) < 0:
        tris = tris[:, ::-1].copy()  # wind them counter-clockwise about n
    view = renderer.render_view(corners.astype(np.float32), torch.tensor(tris))
    assert view.mask.sum() > 1000
    decoded = view.normals[view.mask]
    assert np.abs(decoded - n).max() < 0.02
    K = small_intrinsics()
    rows, cols = np.nonzero(view.mask)
    rays = np.stack(((cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones_like(rows, dtype=float)), 1)
    z = np.dot(c, n) / (rays @ n)  # ray-plane intersection, depth = z of the hit
    np.testing.assert_allclose(view.depth[rows, cols], z, atol=1e-3)


def test_composite_blends_only_the_model_pixels(renderer) -> None:
    verts = posed_vertices(0.0, head_pose(10.0, 0.0, 0.0, (0.0, 0.0, 0.7)))
    view = renderer.render_view(verts.astype(np.float32), make_face_rig().triangles)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, view.mask.shape + (3,), dtype=np.uint8)
    out = ov.composite(image, view, alpha=0.4)
    assert np.array_equal(out[~view.mask], image[~view.mask])
    (rows, cols), rgb = ov.shade(view)
    expected = 0.6 * image[rows, cols] + 0.4 * rgb
    assert np.abs(out[rows, cols] - expected).max() <= 1.0
    assert np.array_equal(ov.composite(image, view, alpha=0.0), image)
    with pytest.raises(ov.OverlayError, match="alpha"):
        ov.composite(image, view, alpha=1.5)


def test_wireframe_stays_on_the_model(renderer) -> None:
    rig = make_face_rig()
    K = small_intrinsics()
    verts = posed_vertices(0.0, head_pose(20.0, 0.0, 0.0, (0.0, 0.0, 0.7)))
    view = renderer.render_view(verts.astype(np.float32), rig.triangles)
    img = np.zeros(view.mask.shape + (3,), np.uint8)
    ov.draw_wireframe(img, verts, rig.triangles.numpy(), K.K().double().numpy(), view.depth)
    drawn = img.any(-1)
    near = cv2.dilate(view.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert drawn.sum() > 0.3 * view.mask.sum()
    assert not (drawn & ~near).any()


def test_depth_residual_map_and_stats() -> None:
    model = np.zeros((40, 60), np.float32)
    model[10:30, 10:50] = 0.7
    data = model + 0.005  # data 5 mm behind the model
    data[10:30, 10:20] = 0.7 - 0.005  # 5 mm in front on the left
    data[10:12, :] = 0.0  # holes in the data
    data[28:30, 10:50] = np.nan
    r = ov.depth_residual(data, model)
    mask = ov.silhouette(model)
    assert np.isnan(r[~mask]).all() and np.isnan(r[10:12]).all() and np.isnan(r[28:30]).all()
    np.testing.assert_allclose(r[15, 30], 5.0, atol=1e-3)
    np.testing.assert_allclose(r[15, 12], -5.0, atol=1e-3)
    stats = ov.residual_stats(r, mask)
    assert stats.median_abs_mm == pytest.approx(5.0, abs=1e-3)
    assert stats.coverage == pytest.approx(16 / 20)
    img = ov.residual_image(r, mask, range_mm=10.0)
    assert tuple(img[0, 0]) == ov.GREY_OUTSIDE and tuple(img[10, 30]) == ov.GREY_INVALID
    red, blue = img[15, 30].astype(int), img[15, 12].astype(int)
    assert red[0] > red[2] + 40 and blue[2] > blue[0] + 40  # positive red, negative blue
    assert np.array_equal(
        ov.residual_image(np.where(mask, 0.0, np.nan), mask)[15, 30], ov.diverging_lut()[128]
    )


def test_crop_box_holds_the_mask_at_the_aspect() -> None:
    mask = np.zeros((240, 320), bool)
    mask[100:160, 150:190] = True
    x0, y0, x1, y1 = ov.crop_box(mask, aspect=320 / 192)
    assert x0 <= 150 and y0 <= 100 and x1 >= 190 and y1 >= 160
    assert (x1 - x0) / (y1 - y0) == pytest.approx(320 / 192, rel=0.03)
    assert ov.crop_box(np.zeros((240, 320), bool), 1.0) == (0, 0, 320, 240)


def test_weight_bars_are_as_long_as_the_values() -> None:
    names = ["jawOpen", "eyeBlinkLeft", "mouthSmileRight"]
    bars = ov.WeightBars((320, 120), names)
    values = np.array([1.0, 0.25, 0.5])
    panel = bars.draw(values)
    colours = [ov.BAR_RGB, ov.BAR_LEFT_RGB, ov.BAR_RIGHT_RGB]  # by side: none, left, right
    rows = [(ya + yb) // 2 for ya, yb in bars._rows]
    lengths = np.array([np.all(panel[y] == c, axis=-1).sum() for y, c in zip(rows, colours)])
    np.testing.assert_allclose(lengths / lengths[0], values, atol=0.02)
    empty = bars.draw(None)
    assert not any(np.all(empty[y] == c, axis=-1).any() for y, c in zip(rows, colours))


def test_curves_break_where_there_is_no_pose() -> None:
    panel = ov.CurvesPanel((200, 80), ["jawOpen"], window_s=1.0)
    t = np.arange(30) / 30
    v = np.full(30, 0.5)
    v[10:20] = np.nan
    img = panel.draw(t, [v], now=float(t[-1]))
    x = 6 + (t - (t[-1] - 1.0)) * (200 - 12)
    y = int(round(80 - 6 - 0.5 * (80 - 6 - 18)))
    # anti-aliased: a lit pixel is close to the curve's colour, the background is near black
    near = np.abs(img.astype(int) - np.array(ov.series_styles(["jawOpen"])[0].colour)).max(-1) < 90
    lit = [near[y - 1 : y + 2, int(round(xi))].any() for xi in x]
    lit_a = np.array(lit)
    assert lit_a[2:9].all() and lit_a[21:].all()
    assert not lit_a[11:19].any()


def test_outline_is_the_silhouette_boundary() -> None:
    mask = np.zeros((60, 80), bool)
    cv2.circle(mask.view(np.uint8), (40, 30), 18, 1, -1)
    img = np.zeros((60, 80, 3), np.uint8)
    ov.draw_outline(img, mask, color=(255, 0, 0))
    drawn = img[..., 0] == 255

    def boundary(kernel: np.ndarray) -> np.ndarray:
        return mask & ~cv2.erode(mask.astype(np.uint8), kernel.astype(np.uint8)).astype(bool)

    # every pixel with a 4-neighbour outside is drawn; nothing away from the boundary is
    assert not (boundary(np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]])) & ~drawn).any()
    assert not (drawn & ~boundary(np.ones((3, 3)))).any()


# Machado, Oliveira and Fernandes (2009), severity 1.0, on linear RGB: what a person with each
# kind of dichromacy sees (an independent model of colour vision, not the palette's own claim)
_DICHROMACY = {
    "protanopia": [[0.152286, 1.052583, -0.204868], [0.114503, 0.786281, 0.099216],
                   [-0.003882, -0.048116, 1.051998]],
    "deuteranopia": [[0.367322, 0.860646, -0.227968], [0.280085, 0.672501, 0.047413],
                     [-0.011820, 0.042940, 0.968881]],
    "tritanopia": [[1.255528, -0.076749, -0.178779], [-0.078411, 0.930809, 0.147602],
                   [0.004733, 0.691367, 0.303900]],
    "normal": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
}  # fmt: skip


def _seen(rgb: tuple[int, int, int], vision: str) -> np.ndarray:
    c = np.asarray(rgb, np.float64) / 255
    lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    sim = np.clip(np.asarray(_DICHROMACY[vision]) @ lin, 0, 1)
    return np.where(sim <= 0.0031308, sim * 12.92, 1.055 * sim ** (1 / 2.4) - 0.055) * 255


@pytest.mark.parametrize("vision", sorted(_DICHROMACY))
def test_left_right_partners_look_different_to_every_kind_of_colour_vision(vision: str) -> None:
    names = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "mouthSmileRight", "browInnerUp",
             "cheekSquint_L", "cheekSquint_R", "noseSneerLeft", "noseSneerRight"]  # fmt: skip
    styles = dict(zip(names, ov.series_styles(names)))
    for left in (n for n in names if ov.side_of(n)[0] == "left"):
        right = left.replace("Left", "Right").replace("_L", "_R")
        a, b = styles[left], styles[right]
        assert not a.dashed and b.dashed
        assert np.linalg.norm(_seen(a.colour, vision) - _seen(b.colour, vision)) > 70, (left, right)
    # and every curve stands out from the panel's dark background
    for name, st in styles.items():
        assert _seen(st.colour, vision).max() > 120, name
    bars = [ov.BAR_LEFT_RGB, ov.BAR_RIGHT_RGB]
    assert np.linalg.norm(_seen(bars[0], vision) - _seen(bars[1], vision)) > 70


def test_a_right_side_curve_is_dashed() -> None:
    names = ["eyeBlinkLeft", "eyeBlinkRight"]
    panel = ov.CurvesPanel((400, 80), names, window_s=1.0)
    t = np.arange(31) / 30
    img = panel.draw(t, [np.full(31, 0.8), np.full(31, 0.2)], now=1.0)
    left, top, right, bottom = panel._box
    y_left, y_right = int(round(bottom - 0.8 * (bottom - top))), int(round(bottom - 0.2 * (bottom - top)))
    styles = ov.series_styles(names)

    def lit(y: int, colour: tuple[int, int, int]) -> np.ndarray:
        near = np.abs(img[y - 1 : y + 2, left + 2 : right - 2].astype(int) - np.array(colour)).max(-1) < 90
        return near.any(0)

    assert lit(y_left, styles[0].colour).mean() > 0.95  # solid
    assert 0.3 < lit(y_right, styles[1].colour).mean() < 0.8  # dashes and gaps


def test_legend_draws_a_key_per_entry() -> None:
    img = np.full((200, 320, 3), 200, np.uint8)
    entries = [("tracked model", ov.TINT_RGB, "fill"), ("outline", ov.OUTLINE_RGB, "line")]
    x0, y0, x1, y1 = ov.draw_legend(img, entries)
    for _, colour, _ in entries:
        assert np.all(img[y0:y1, x0:x1] == colour, axis=-1).sum() >= 10
    outside = np.ones(img.shape[:2], bool)
    outside[y0:y1, x0:x1] = False
    assert (img[outside] == 200).all() and (img[y0:y1, x0:x1].mean() < 120)  # a dark box, nothing else


def test_wireframe_draws_each_visible_triangles_outline(renderer) -> None:
    # reference: every camera-facing triangle whose corners are on the rendered surface, its
    # closed outline drawn on its own (each shared edge twice); Wireframe draws each edge once,
    # walked into paths, from the model's window only
    rig = make_face_rig()
    K = small_intrinsics()
    Kmat = K.K().double().numpy()
    tri = rig.triangles.numpy()
    wire = ov.Wireframe(tri)
    for yaw, jaw in ((20.0, 0.0), (-35.0, 1.0)):
        verts = posed_vertices(jaw, head_pose(yaw, 5.0, 0.0, (0.01, 0.0, 0.3)))  # near: edges apart
        view = renderer.render_view(verts.astype(np.float32), rig.triangles)
        uv = verts @ Kmat.T
        uv = uv[:, :2] / uv[:, 2:]
        px = np.rint(uv).astype(int)
        d = view.depth[px[:, 1].clip(0, K.height - 1), px[:, 0].clip(0, K.width - 1)]
        visible = (d > 0) & (verts[:, 2] <= d + 0.004)
        a, b, c = uv[tri[:, 0]], uv[tri[:, 1]], uv[tri[:, 2]]
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        keep = visible[tri].all(1) & (area < 0)
        lines = np.zeros((K.height, K.width), np.uint8)
        for t in tri[keep]:
            cv2.polylines(lines, [np.rint(uv[t] * 4).astype(np.int32)], True, 255, 1, cv2.LINE_8, shift=2)
        rng = np.random.default_rng(1)
        img = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
        expected = img.copy()
        on = lines > 0
        expected[on] = np.clip(0.65 * img[on].astype(np.float32) + 0.35 * 255.0 + 0.5, 0, 255).astype(
            np.uint8
        )
        assert 0.2 * view.mask.sum() < on.sum() < 0.8 * view.mask.sum()
        wire.draw(img, verts, Kmat, view.box_depth, box=view.box)
        assert np.array_equal(img, expected)
        whole = rng.integers(0, 256, img.shape, dtype=np.uint8)
        expected_whole = whole.copy()
        expected_whole[on] = np.clip(0.65 * whole[on].astype(np.float32) + 0.35 * 255.0 + 0.5, 0, 255)
        ov.draw_wireframe(whole, verts, tri, Kmat, view.depth)  # the whole depth map, no box
        assert np.array_equal(whole, expected_whole)


def test_edge_paths_use_every_edge_once() -> None:
    tri = make_face_rig().triangles.numpy()
    wire = ov.Wireframe(tri)
    path, edge = wire._path, wire._path_edge
    joined = edge >= 0
    assert np.array_equal(np.sort(edge[joined]), np.arange(len(wire.edges)))
    # consecutive path vertices are the two ends of the edge between them
    ends = np.sort(np.stack((path[:-1], path[1:]), 1)[joined], axis=1)
    assert np.array_equal(ends, wire.edges[edge[joined]])
    assert len(wire.edges) == len(
        np.unique(np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), 1), axis=0)
    )


def test_the_models_window_gives_what_the_whole_image_gives(renderer) -> None:
    # outline, residual panel and composite from the box arrays equal the whole-image ones
    K = small_intrinsics()
    verts = posed_vertices(0.3, head_pose(15.0, -5.0, 0.0, (0.02, 0.01, 0.65)))
    view = renderer.render_view(verts.astype(np.float32), make_face_rig().triangles)
    x0, y0, x1, y1 = view.box
    assert view.mask.shape == (K.height, K.width) and view.mask[y0:y1, x0:x1].sum() == view.mask.sum()
    assert np.array_equal(view.box_depth, view.depth[y0:y1, x0:x1])
    rng = np.random.default_rng(2)
    img = rng.integers(0, 256, (K.height, K.width, 3), dtype=np.uint8)
    a, b = img.copy(), img.copy()
    ov.draw_outline(a, view.mask)
    ov.draw_outline(b, view.box_mask, offset=(x0, y0))
    assert np.array_equal(a, b) and not np.array_equal(a, img)
    data = view.depth + rng.normal(0, 0.004, view.depth.shape).astype(np.float32)
    data[::7] = 0.0  # holes
    panel = ov.ResidualPanel((200, 180))
    whole = panel.draw(ov.depth_residual(data, view.depth), view.mask)
    boxed = panel.draw_view(ov.depth_residual(view.crop(data), view.box_depth), view)
    assert np.array_equal(whole, boxed)
    into = np.zeros((300, 400, 3), np.uint8)
    panel.draw_view(ov.depth_residual(view.crop(data), view.box_depth), view, out=into[50:230, 100:300])
    assert np.array_equal(into[50:230, 100:300], whole) and not into[:50].any()
    # the masked composite, pixel by pixel
    (rows, cols), rgb = ov.shade(view)
    out = ov.composite(img, view, alpha=0.55)
    ref = img.copy()
    ref[rows, cols] = np.clip(0.45 * img[rows, cols].astype(np.float32) + 0.55 * rgb + 0.5, 0, 255).astype(
        np.uint8
    )
    assert np.abs(out.astype(int) - ref).max() <= 1
