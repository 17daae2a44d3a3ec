"""Regions of interest: the rotated squares the models see, and the crops that fill them.

A ``Roi`` is a rectangle in full-image pixels (pixel centres at integers, u right, v down):
centre, width, height, and a rotation θ in radians (positive turns the rectangle's x axis from
image-right towards image-down). A model of input size S sees the ROI as an S x S tensor; the
tensor's point (a, b) (its pixel (i, j) has a = i, b = j) is the image point

    p = c + R(θ) diag(w / S, h / S) ((a, b) - S / 2)

— the same map for cutting the crop out of the image and for putting the model's outputs (in
tensor pixels) back into the image. This is the map MediaPipe's ImageToTensor (an OpenCV
perspective warp from the ROI's corners to the tensor's corners, bilinear, zero outside) and
its landmark projection use, so our points agree with the Tasks API's ``x * width``.

How the ROIs are made follows MediaPipe's face landmarker graph (facts, not code, carried over):
from a detection, the box's centre, rotated so that the line between the two eye keypoints is
horizontal, the longer side made square and scaled by 1.5; from the previous frame's landmarks
(tracking), the axis-aligned bounding box of all 478 points, rotated so that the line from point
33 to point 263 (the outer eye corners) is horizontal, squared and scaled by 1.5 the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError

__all__ = [
    "ROI_SCALE",
    "Roi",
    "letterbox_roi",
    "roi_from_eyes",
    "roi_from_points",
    "tensor_to_image",
    "warp",
    "warp_numpy",
]

ROI_SCALE = 1.5
"""The face box grown by this to make the landmark model's crop (MediaPipe's value)."""

TRACK_EYE_IDS = (33, 263)
"""Landmarks whose line sets a tracked ROI's rotation: the image-left eye's outer corner (the
subject's right eye, for a face looking at the camera in an unmirrored image) to the other's."""


@dataclass(frozen=True)
class Roi:
    """A rotated rectangle in image pixels: centre (cx, cy), size (w, h), rotation (radians)."""

    cx: float
    cy: float
    w: float
    h: float
    rotation: float = 0.0


def _normalize_angle(a: float) -> float:
    """a wrapped into [-pi, pi)."""
    return a - 2 * math.pi * math.floor((a + math.pi) / (2 * math.pi))


def tensor_to_image(roi: Roi, size: int) -> np.ndarray:
    """(2, 3) affine: tensor pixels (a, b, 1) of a ``size`` x ``size`` input -> image pixels."""
    c, s = math.cos(roi.rotation), math.sin(roi.rotation)
    sx, sy = roi.w / size, roi.h / size
    M = np.array([[c * sx, -s * sy], [s * sx, c * sy]])
    t = np.array([roi.cx, roi.cy]) - M @ np.array([size / 2, size / 2])
    return np.hstack([M, t[:, None]])


def invert_affine(A: np.ndarray) -> np.ndarray:
    """The inverse of a (2, 3) affine map."""
    Mi = np.linalg.inv(A[:, :2])
    return np.hstack([Mi, -(Mi @ A[:, 2])[:, None]])


def apply_affine(A: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(..., 2) points through a (2, 3) affine."""
    return pts @ A[:, :2].T + A[:, 2]


def letterbox_roi(width: int, height: int) -> Roi:
    """The whole image as a square ROI (the shorter side padded equally on both sides, with
    zeros by ``warp``), as the detector sees it: aspect kept, no rotation."""
    side = float(max(width, height))
    return Roi(width / 2, height / 2, side, side, 0.0)


def roi_from_eyes(box: np.ndarray, eye_a: np.ndarray, eye_b: np.ndarray, scale: float = ROI_SCALE) -> Roi:
    """The landmark model's ROI for a face box (x0, y0, x1, y1) px: centred on the box, turned by
    the angle of the line eye_a -> eye_b (image pixels), the longer side squared, times ``scale``."""
    x0, y0, x1, y1 = (float(v) for v in box)
    rotation = _normalize_angle(math.atan2(float(eye_b[1] - eye_a[1]), float(eye_b[0] - eye_a[0])))
    side = max(x1 - x0, y1 - y0) * scale
    return Roi((x0 + x1) / 2, (y0 + y1) / 2, side, side, rotation)


def roi_from_points(points: np.ndarray, scale: float = ROI_SCALE) -> Roi:
    """The tracking ROI from one frame's (478, 2) landmarks: their bounding box, turned by the
    line from point 33 to point 263 (``TRACK_EYE_IDS``)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    a, b = TRACK_EYE_IDS
    return roi_from_eyes(np.concatenate([lo, hi]), points[a], points[b], scale)


def _cv2() -> Any:
    try:
        import cv2
    except ImportError:
        return None
    return cv2


_CV2 = _cv2()


def warp(image: np.ndarray, roi: Roi, size: int, use_cv2: bool | None = None) -> np.ndarray:
    """The ``size`` x ``size`` x C crop of ``image`` (H, W, C) uint8 that ``roi`` covers: tensor
    pixel (i, j) bilinearly sampled at ``tensor_to_image(roi) @ (i, j, 1)``, zero outside the
    image; float32 holding 8-bit values (MediaPipe warps the 8-bit image).

    With OpenCV installed (the ``landmarks`` extra has it) this is ``cv2.warpAffine``, the warp
    MediaPipe itself uses (0.2 ms for 256 x 256 here); without it ``warp_numpy``, the same up to
    OpenCV's 1/32-pixel interpolation weights (at most a few levels of 255), 10-30x slower.
    use_cv2: None = when installed; False = the numpy version (tests).
    """
    if use_cv2 is None:
        use_cv2 = _CV2 is not None
    if not use_cv2:
        return warp_numpy(image, roi, size)
    if _CV2 is None:
        raise TorchfaceError("warp(use_cv2=True): OpenCV is not installed")
    A = tensor_to_image(roi, size)
    flags = _CV2.INTER_LINEAR | _CV2.WARP_INVERSE_MAP
    out = _CV2.warpAffine(np.ascontiguousarray(image), A, (size, size), flags=flags,
                          borderMode=_CV2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
    return out.reshape(size, size, -1).astype(np.float32)


def warp_numpy(image: np.ndarray, roi: Roi, size: int) -> np.ndarray:
    """``warp`` in numpy (bilinear, float weights, the result rounded to integers)."""
    H, W, C = image.shape
    A = tensor_to_image(roi, size)
    g = np.arange(size, dtype=np.float64)
    x = (A[0, 0] * g)[None, :] + (A[0, 1] * g + A[0, 2])[:, None]  # [row j, column i]
    y = (A[1, 0] * g)[None, :] + (A[1, 1] * g + A[1, 2])[:, None]
    # only the image pixels the samples can touch, in a ring of zeros: the ring stands for
    # everything outside the image, so no per-neighbour bounds test is needed
    x0, x1 = max(math.floor(x.min()), 0), min(math.floor(x.max()) + 2, W)
    y0, y1 = max(math.floor(y.min()), 0), min(math.floor(y.max()) + 2, H)
    if x0 >= x1 or y0 >= y1:
        return np.zeros((size, size, C), np.float32)
    sw, sh = x1 - x0 + 2, y1 - y0 + 2
    sub = np.zeros((sh, sw, C), np.float32)
    sub[1:-1, 1:-1] = image[y0:y1, x0:x1]
    # padded coordinates clipped onto the ring: a sample beyond it reads ring zeros only
    x = np.clip(x - (x0 - 1), 0, sw - 1)
    y = np.clip(y - (y0 - 1), 0, sh - 1)
    xi = np.minimum(np.floor(x), sw - 2)
    yi = np.minimum(np.floor(y), sh - 2)
    fx = (x - xi).astype(np.float32)[..., None]
    fy = (y - yi).astype(np.float32)[..., None]
    flat = sub.reshape(-1, C)
    i00 = yi.astype(np.intp) * sw + xi.astype(np.intp)
    top = np.take(flat, i00, axis=0) * (1 - fx) + np.take(flat, i00 + 1, axis=0) * fx
    bottom = np.take(flat, i00 + sw, axis=0) * (1 - fx) + np.take(flat, i00 + sw + 1, axis=0) * fx
    out = top * (1 - fy) + bottom * fy
    return np.rint(out, out=out)
