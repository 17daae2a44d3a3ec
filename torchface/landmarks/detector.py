"""The bundle's face detector (BlazeFace short range, 128 x 128): anchors, box decoding and
weighted non-maximum suppression, as MediaPipe's face detection graph configures them.

The model's 896 outputs are one per SSD anchor: 16 numbers (box centre offset x, y, box width,
height, then six keypoints x, y) in input pixels relative to the anchor's centre, and a logit.
Anchors: strides 8, 16, 16, 16 on a 128 x 128 input, two anchors per layer and cell (so 2 per
cell of the 16 x 16 grid, 6 per cell of the 8 x 8 grid), centred in their cells, of fixed size
1 (the offsets are plain input pixels / 128). A box is kept when its sigmoid score is >= 0.5;
overlapping boxes (IoU > 0.3) are merged into their score-weighted mean (box corners and
keypoints), with the best box's score.

Keypoints (MediaPipe's order): 0 and 1 the eyes, 2 the nose tip, 3 the mouth centre, 4 and 5
the ear tragions. For a face looking at the camera in an unmirrored image keypoint 0 is on the
image's left (the subject's right eye), keypoint 1 on the image's right.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from torchface.landmarks.roi import Roi, apply_affine, letterbox_roi, roi_from_eyes, tensor_to_image, warp
from torchface.landmarks.runtime import TfliteModel

__all__ = [
    "DETECTOR_SIZE",
    "FaceDetection",
    "FaceDetector",
    "decode_boxes",
    "ssd_anchors",
    "tiles",
    "weighted_nms",
]

DETECTOR_SIZE = 128
MIN_SCORE = 0.5
NMS_IOU = 0.3
STRIDES = (8, 16, 16, 16)
ANCHORS_PER_LAYER = 2  # aspect ratio 1, plus the interpolated scale of aspect ratio 1
SCORE_CLIP = 100.0
KEYPOINTS = 6
ZOOMS = (2.0,)
"""Tile zooms tried, in turn, when the whole image shows no face (``tiles``)."""


@dataclass(frozen=True)
class FaceDetection:
    """One face the detector found, in full-image pixels.

    box: (4,) x0, y0, x1, y1 (axis-aligned)
    keypoints: (6, 2) eyes (image-left first), nose tip, mouth centre, ear tragions
    score: in [0, 1]
    """

    box: np.ndarray
    keypoints: np.ndarray
    score: float

    def roi(self) -> Roi:
        """The landmark model's ROI for this face (eyes level, box squared, x 1.5)."""
        return roi_from_eyes(self.box, self.keypoints[0], self.keypoints[1])


def ssd_anchors(size: int = DETECTOR_SIZE, strides: tuple[int, ...] = STRIDES,
                per_layer: int = ANCHORS_PER_LAYER) -> np.ndarray:  # fmt: skip
    """(N, 2) anchor centres in [0, 1] of the input, in the model's output order: consecutive
    layers of one stride share a grid; per grid, row by row, cell by cell, that grid's anchors."""
    out = []
    i = 0
    while i < len(strides):
        j = i
        while j < len(strides) and strides[j] == strides[i]:
            j += 1
        cells = math.ceil(size / strides[i])
        c = (np.arange(cells) + 0.5) / cells
        xx, yy = np.meshgrid(c, c)  # row-major: y outer, x inner
        grid = np.stack([xx.ravel(), yy.ravel()], axis=1)
        out.append(np.repeat(grid, (j - i) * per_layer, axis=0))
        i = j
    return np.concatenate(out)


def decode_boxes(
    raw: np.ndarray, anchors: np.ndarray, size: int = DETECTOR_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """raw (N, 4 + 2K) model outputs -> boxes (N, 4) x0, y0, x1, y1 and keypoints (N, K, 2), in
    input pixels (0..size)."""
    a = anchors * size
    centre = raw[:, 0:2] + a
    half = raw[:, 2:4] / 2
    boxes = np.concatenate([centre - half, centre + half], axis=1)
    kps = raw[:, 4:].reshape(len(raw), (raw.shape[1] - 4) // 2, 2) + a[:, None, :]
    return boxes, kps


def iou(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one (4,) box with (N, 4) boxes (x0, y0, x1, y1); 0 where the union is empty."""
    w = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0, None)
    h = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0, None)
    inter = w * h
    area = lambda b: np.clip(b[..., 2] - b[..., 0], 0, None) * np.clip(b[..., 3] - b[..., 1], 0, None)
    union = area(box) + area(boxes) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def weighted_nms(boxes: np.ndarray, kps: np.ndarray, scores: np.ndarray, iou_threshold: float = NMS_IOU,
                 max_faces: int | None = None) -> list[tuple[np.ndarray, np.ndarray, float]]:  # fmt: skip
    """Merge overlapping detections: repeatedly take the best remaining one and every remaining
    detection overlapping it by IoU > ``iou_threshold`` (itself included), output their
    score-weighted mean box and keypoints with the best one's score, and drop them all."""
    order = np.argsort(-scores, kind="stable")
    out: list[tuple[np.ndarray, np.ndarray, float]] = []
    while order.size and (max_faces is None or len(out) < max_faces):
        best = order[0]
        near = iou(boxes[best], boxes[order]) > iou_threshold
        near[0] = True  # the best box belongs to its own group even when degenerate
        group = order[near]
        w = scores[group][:, None]
        total = w.sum()
        box = (boxes[group] * w).sum(0) / total
        kp = (kps[group] * w[:, :, None]).sum(0) / total
        out.append((box, kp, float(scores[best])))
        order = order[~near]
    return out


def tiles(width: int, height: int, zoom: float) -> list[Roi]:
    """Square ROIs of side max(width, height) / zoom covering the image, neighbours overlapping
    by half a tile (so a face smaller than half a tile is whole in one of them), row by row."""
    side = max(width, height) / zoom

    def centres(n: int) -> list[float]:
        if n <= side:
            return [n / 2]
        k = math.ceil((n - side) / (side / 2)) + 1
        return [float(c) for c in np.linspace(side / 2, n - side / 2, k)]

    return [Roi(cx, cy, side, side) for cy in centres(height) for cx in centres(width)]


class FaceDetector:
    """BlazeFace short range on a colour image: the whole image letterboxed to 128 x 128 (values
    in [-1, 1]), as MediaPipe runs it; and, when that finds no face, on zoomed tiles.

    The zoom is ours, not MediaPipe's: on a 640 x 480 frame the whole-image pass misses faces
    narrower than about 60 px (the face of a person 1 m or more from a Kinect v1; the Tasks API
    misses them too), since they are under 12 input pixels; tiles of half the image (``zooms``
    2: 6 tiles, 1 ms each) bring a 45 px face to 18. Where the whole image finds a face the
    result is MediaPipe's.
    """

    def __init__(
        self, model: TfliteModel, min_score: float = MIN_SCORE, zooms: tuple[float, ...] = ZOOMS
    ) -> None:
        if model.input_shape != (1, DETECTOR_SIZE, DETECTOR_SIZE, 3):
            raise ValueError(f"{model.name}: input {model.input_shape}, expected a 128 x 128 RGB detector")
        self.model = model
        self.min_score = min_score
        self.zooms = tuple(zooms)
        self.anchors = ssd_anchors()

    def candidates(self, rgb: np.ndarray, roi: Roi) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The detector on the square ``roi`` of ``rgb`` (zero outside the image): boxes (N, 4)
        and keypoints (N, 6, 2) in image pixels, and scores (N,), of the anchors scoring at
        least ``min_score``, before non-maximum suppression."""
        x = warp(rgb, roi, DETECTOR_SIZE) / np.float32(127.5) - np.float32(1.0)
        out = self.model(x[None])
        raw, logits = out["regressors"][0], out["classificators"][0, :, 0].astype(np.float64)
        scores = 1 / (1 + np.exp(-np.clip(logits, -SCORE_CLIP, SCORE_CLIP)))
        keep = scores >= self.min_score
        boxes, kps = decode_boxes(raw[keep], self.anchors[keep])
        # the map to the image is a uniform scale and a shift: IoUs and weighted means are the
        # same before and after it, so suppression can run on image pixels, across tiles
        A = tensor_to_image(roi, DETECTOR_SIZE)
        return apply_affine(A, boxes.reshape(-1, 2)).reshape(-1, 4), apply_affine(A, kps), scores[keep]

    def __call__(self, rgb: np.ndarray, max_faces: int | None = 1, region: Roi | None = None,
                 zooms: tuple[float, ...] | None = None) -> list[FaceDetection]:  # fmt: skip
        """The faces in ``rgb`` (H, W, 3) uint8, best first (at most ``max_faces``).

        region: look only there (a square ROI in image pixels, e.g. around a head found in the
            depth), no tiles; None: the whole image, then each of ``zooms`` (default
            ``self.zooms``) in turn until one finds a face.
        """
        H, W = rgb.shape[:2]
        if region is not None:
            passes = [[Roi(region.cx, region.cy, max(region.w, region.h), max(region.w, region.h))]]
        else:
            passes = [[letterbox_roi(W, H)]] + [
                tiles(W, H, z) for z in (self.zooms if zooms is None else zooms)
            ]
        for rois in passes:
            found = [self.candidates(rgb, r) for r in rois]
            boxes = np.concatenate([f[0] for f in found])
            if len(boxes):
                kps = np.concatenate([f[1] for f in found])
                scores = np.concatenate([f[2] for f in found])
                merged = weighted_nms(boxes, kps, scores, max_faces=max_faces)
                return [FaceDetection(box, kp, score) for box, kp, score in merged]
        return []
