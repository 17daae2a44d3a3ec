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
    "weighted_nms",
]

DETECTOR_SIZE = 128
MIN_SCORE = 0.5
NMS_IOU = 0.3
STRIDES = (8, 16, 16, 16)
ANCHORS_PER_LAYER = 2  # aspect ratio 1, plus the interpolated scale of aspect ratio 1
SCORE_CLIP = 100.0
KEYPOINTS = 6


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
    kps = raw[:, 4:].reshape(len(raw), -1, 2) + a[:, None, :]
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


class FaceDetector:
    """BlazeFace short range on a whole colour image (letterboxed to 128 x 128, values in [-1, 1])."""

    def __init__(self, model: TfliteModel, min_score: float = MIN_SCORE) -> None:
        if model.input_shape != (1, DETECTOR_SIZE, DETECTOR_SIZE, 3):
            raise ValueError(f"{model.name}: input {model.input_shape}, expected a 128 x 128 RGB detector")
        self.model = model
        self.min_score = min_score
        self.anchors = ssd_anchors()

    def __call__(self, rgb: np.ndarray, max_faces: int | None = 1) -> list[FaceDetection]:
        """The faces in ``rgb`` (H, W, 3) uint8, best first (at most ``max_faces``)."""
        H, W = rgb.shape[:2]
        roi = letterbox_roi(W, H)
        x = warp(rgb, roi, DETECTOR_SIZE) / np.float32(127.5) - np.float32(1.0)
        out = self.model(x[None])
        raw, logits = out["regressors"][0], out["classificators"][0, :, 0].astype(np.float64)
        scores = 1 / (1 + np.exp(-np.clip(logits, -SCORE_CLIP, SCORE_CLIP)))
        keep = scores >= self.min_score
        if not keep.any():
            return []
        boxes, kps = decode_boxes(raw[keep], self.anchors[keep])
        A = tensor_to_image(roi, DETECTOR_SIZE)
        faces = []
        for box, kp, score in weighted_nms(boxes, kps, scores[keep], max_faces=max_faces):
            corners = apply_affine(A, box.reshape(2, 2)).reshape(4)
            faces.append(FaceDetection(corners, apply_affine(A, kp), score))
        return faces
