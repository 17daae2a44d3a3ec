"""The landmarker's numerical pieces against independent references: SSD anchors and box decoding
against per-anchor loops written from MediaPipe's description, weighted NMS on hand-made cases,
the ROI's affine against OpenCV's rotated-rectangle corners and its own inverse, the numpy warp
against ``cv2.warpAffine``. No model needed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torchface.landmarks.detector import decode_boxes, ssd_anchors, tiles, weighted_nms
from torchface.landmarks.roi import (
    Roi,
    apply_affine,
    invert_affine,
    letterbox_roi,
    roi_from_eyes,
    roi_from_points,
    tensor_to_image,
    warp,
    warp_numpy,
)


def naive_anchors() -> list[tuple[float, float]]:
    # MediaPipe's SSD anchor options for BlazeFace short range, one layer at a time: layers of
    # equal stride are emitted together per cell, each layer adding 2 anchors (aspect ratio 1
    # and the interpolated scale); fixed anchor size, offset 0.5
    strides, size = [8, 16, 16, 16], 128
    out = []
    layer = 0
    while layer < len(strides):
        run = 0  # the consecutive layers of this stride
        while layer + run < len(strides) and strides[layer + run] == strides[layer]:
            run += 1
        n = int(math.ceil(size / strides[layer]))
        for y in range(n):
            for x in range(n):
                for _ in range(2 * run):
                    out.append(((x + 0.5) / n, (y + 0.5) / n))
        layer += run
    return out


def test_anchors_match_the_per_cell_loop() -> None:
    got = ssd_anchors()
    want = np.array(naive_anchors())
    assert got.shape == (896, 2)
    np.testing.assert_array_equal(got, want)


def test_decoding_matches_the_per_anchor_formula() -> None:
    rng = np.random.default_rng(0)
    anchors = ssd_anchors()
    raw = rng.normal(0, 20, (896, 16))
    boxes, kps = decode_boxes(raw, anchors)
    for i in rng.choice(896, 25, replace=False):
        ax, ay = anchors[i]
        # MediaPipe: centre = raw / scale * anchor size + anchor centre, in [0, 1]; times 128 px
        cx, cy = (raw[i, 0] / 128 + ax) * 128, (raw[i, 1] / 128 + ay) * 128
        w, h = raw[i, 2], raw[i, 3]
        np.testing.assert_allclose(boxes[i], [cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], atol=1e-9)
        for k in range(6):
            kx = (raw[i, 4 + 2 * k] / 128 + ax) * 128
            ky = (raw[i, 5 + 2 * k] / 128 + ay) * 128
            np.testing.assert_allclose(kps[i, k], [kx, ky], atol=1e-9)


def test_weighted_nms_merges_overlaps_and_keeps_the_rest() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60], [0, 0, 10, 30]], float)
    kps = np.arange(4 * 6 * 2, dtype=float).reshape(4, 6, 2)
    scores = np.array([0.9, 0.6, 0.8, 0.7])
    out = weighted_nms(boxes, kps, scores, iou_threshold=0.3)
    # box 0 takes box 1 (IoU 90 / 110) and box 3 (IoU 100 / 300 = 0.33 > 0.3) with it; box 2 is alone
    assert [s for _, _, s in out] == [0.9, 0.8]
    w = scores[[0, 1, 3]]
    np.testing.assert_allclose(out[0][0], (boxes[[0, 1, 3]] * w[:, None]).sum(0) / w.sum())
    np.testing.assert_allclose(out[0][1], (kps[[0, 1, 3]] * w[:, None, None]).sum(0) / w.sum())
    np.testing.assert_allclose(out[1][0], boxes[2])
    # with a stricter threshold box 3 stays on its own
    out = weighted_nms(boxes, kps, scores, iou_threshold=0.5)
    assert [s for _, _, s in out] == [0.9, 0.8, 0.7]
    np.testing.assert_allclose(out[2][0], boxes[3])
    w = scores[[0, 1]]
    np.testing.assert_allclose(out[0][0], (boxes[[0, 1]] * w[:, None]).sum(0) / w.sum())
    assert len(weighted_nms(boxes, kps, scores, max_faces=1)) == 1


def test_roi_affine_maps_tensor_corners_to_the_rotated_rectangle() -> None:
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(1)
    for _ in range(20):
        roi = Roi(*rng.uniform(-50, 700, 2), *rng.uniform(20, 400, 2), rng.uniform(-3.1, 3.1))
        S = int(rng.choice([128, 192, 256]))
        A = tensor_to_image(roi, S)
        # OpenCV's rotated rectangle (angle in degrees, the same sense as ours) gives its corners
        # bottom-left, top-left, top-right, bottom-right: the tensor's (0, S), (0, 0), (S, 0), (S, S)
        box = cv2.boxPoints(((roi.cx, roi.cy), (roi.w, roi.h), math.degrees(roi.rotation)))
        want = cv2.getAffineTransform(box[1:4].astype(np.float32), np.float32([[0, 0], [S, 0], [S, S]]))
        np.testing.assert_allclose(invert_affine(A), want, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(apply_affine(A, np.array([[0.0, S], [S, S]])), box[[0, 3]], atol=1e-3)
        pts = rng.uniform(-S, 2 * S, (10, 2))
        np.testing.assert_allclose(apply_affine(invert_affine(A), apply_affine(A, pts)), pts, atol=1e-9)


def test_roi_rotation_levels_the_eyes() -> None:
    # eyes on a line going down to the right at 30 degrees: the ROI turns by +30 degrees, and the
    # tensor's horizontal axis runs along the eye line (the model sees the eyes level)
    a = np.array([100.0, 100.0])
    b = a + 40 * np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    roi = roi_from_eyes(np.array([80.0, 70.0, 160.0, 170.0]), a, b)
    assert roi.rotation == pytest.approx(math.pi / 6)
    assert (roi.cx, roi.cy, roi.w, roi.h) == pytest.approx((120, 120, 150, 150))  # long side x 1.5
    A = tensor_to_image(roi, 256)
    ta, tb = apply_affine(invert_affine(A), np.stack([a, b]))
    assert ta[1] == pytest.approx(tb[1]) and ta[0] < tb[0]
    # tracking: the bounding box of the points, the line 33 -> 263
    pts = np.random.default_rng(2).uniform(0, 100, (478, 2))
    pts[33], pts[263] = [10, 50], [90, 50]
    r = roi_from_points(pts)
    assert r.rotation == pytest.approx(0) and r.w == pytest.approx(1.5 * np.ptp(pts, axis=0).max())


def test_letterbox_pads_the_short_side() -> None:
    roi = letterbox_roi(640, 480)
    A = tensor_to_image(roi, 128)
    # the tensor's corners are the padded square: 80 px above and below the image
    corners = apply_affine(A, np.array([[0.0, 0.0], [128.0, 128.0]]))
    np.testing.assert_allclose(corners, [[0, -80], [640, 560]])


def test_numpy_warp_matches_opencv() -> None:
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (5, 5), 2)  # smooth, so interpolation rounding stays small
    rois = [Roi(80, 60, 50, 50, 0.3), Roi(10, 5, 90, 70, -2.0), Roi(80, 60, 160, 160, 0.0),
            Roi(-400, -400, 30, 30, 1.0), Roi(155, 115, 40, 40, 0.7)]  # fmt: skip
    for roi in rois:
        a = warp_numpy(img, roi, 64)
        b = warp(img, roi, 64, use_cv2=True)
        assert a.dtype == b.dtype == np.float32 and a.shape == b.shape == (64, 64, 3)
        # OpenCV interpolates with 1/32-pixel weights: a level or two apart, nothing more
        assert np.abs(a - b).max() <= 3, roi
        assert np.abs(a - b).mean() < 0.5, roi
    assert not warp_numpy(img, rois[3], 64).any()  # all outside: zeros


@pytest.mark.parametrize(
    ("width", "height", "zoom"), [(640, 480, 2.0), (640, 480, 3.0), (1280, 720, 2.0), (100, 300, 2.0)]
)
def test_tiles_hold_every_small_square_whole(width: int, height: int, zoom: float) -> None:
    rois = tiles(width, height, zoom)
    side = max(width, height) / zoom
    assert all(r.w == r.h == pytest.approx(side) and r.rotation == 0 for r in rois)
    # any square of half a tile's side inside the image lies whole inside some tile
    rng = np.random.default_rng(4)
    half = side / 2
    for _ in range(300):
        x0 = rng.uniform(0, max(width - half, 0))
        y0 = rng.uniform(0, max(height - half, 0))
        x1, y1 = min(x0 + half, width), min(y0 + half, height)
        assert any(
            r.cx - side / 2 - 1e-9 <= x0
            and x1 <= r.cx + side / 2 + 1e-9
            and r.cy - side / 2 - 1e-9 <= y0
            and y1 <= r.cy + side / 2 + 1e-9
            for r in rois
        ), (x0, y0)
