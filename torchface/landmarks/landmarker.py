"""MediaPipe Face Landmarker's 478 points on a colour image, run by LiteRT with our own pre- and
post-processing (the bundle's TFLite models; ``torchface.landmarks.roi`` says how the crops are
made and why the points agree with the mediapipe Tasks API's).

``open_landmarker(path=None, threads=1)`` -> ``Landmarker``:

- ``detect(rgb)``: the face detector on the whole image (and, when that finds none, on zoomed
  tiles: faces of 38-60 px that MediaPipe's whole-image pass misses, ``detector.FaceDetector``),
  then the landmark model in the ROI of the best face; None when there is no face or the
  landmark model's face score is < 0.5.
- ``track(rgb)``: the same, but when the previous call found a face, the ROI comes from that
  face's landmarks (MediaPipe's tracking mode) and the detector is not run; when the landmark
  model's face score in that ROI drops below 0.5 the detector runs on the same frame (MediaPipe
  itself would return no face for this frame and detect on the next). No smoothing over frames
  (the Tasks API's video mode smooths; a tracker that filters wants the raw measurement).
- ``reset()``: forget the previous face (the next ``track`` detects).
- ``last_detection``: the detector's own result of the last call that ran it (box, keypoints,
  score), for the face detection helper; ``faces(rgb)`` runs the detector alone.

Points are full-image pixels, pixel centres at integers (``Landmarks``). Per-point confidence:
the model gives one face score and nothing per point; a point the model puts outside the image
has no pixels behind it (it is the model's extrapolation of the face), so it gets confidence 0,
every other point 1.

Index convention (MediaPipe's face mesh): for a face looking at the camera in an unmirrored
image, points 33 (outer corner) and 133 (inner corner) are the eye on the image's left, which is
the subject's RIGHT eye, and 263 / 362 the subject's LEFT eye (image right); the iris points
468-472 (468 the centre) are in the subject's right eye, 473-477 (473 the centre) in the left.

A ``Landmarker`` is not thread-safe: one caller at a time (``LandmarkSource`` gives it a thread
of its own).
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

from torchface.errors import ShapeError, TorchfaceError
from torchface.landmarks.bundle import DETECTOR_MEMBER, LANDMARKS_MEMBER, find_bundle, read_members
from torchface.landmarks.detector import FaceDetection, FaceDetector
from torchface.landmarks.roi import Roi, apply_affine, roi_from_points, tensor_to_image, warp
from torchface.landmarks.runtime import TfliteModel
from torchface.landmarks.types import LANDMARK_COUNT, Landmarks

log = logging.getLogger(__name__)

__all__ = [
    "LANDMARK_SIZE",
    "MIN_PRESENCE",
    "SUBJECT_LEFT_EYE",
    "SUBJECT_LEFT_IRIS",
    "SUBJECT_RIGHT_EYE",
    "SUBJECT_RIGHT_IRIS",
    "Landmarker",
    "RoiLandmarks",
    "open_landmarker",
]

LANDMARK_SIZE = 256
MIN_PRESENCE = 0.5
"""The landmark model's face score below which there is no face (MediaPipe's default
min_face_presence_confidence and min_tracking_confidence)."""

SUBJECT_RIGHT_EYE = (33, 133)  # outer, inner corner: the image-left eye of a frontal face
SUBJECT_LEFT_EYE = (263, 362)
SUBJECT_RIGHT_IRIS = tuple(range(468, 473))  # centre first
SUBJECT_LEFT_IRIS = tuple(range(473, 478))

_POINTS_OUT = "Identity"  # (1, 1, 1, 1434): x, y, z per point in input pixels
_SCORE_OUT = "Identity_1"  # (1, 1, 1, 1): the face score's logit


@dataclass(frozen=True)
class RoiLandmarks:
    """The landmark model's answer in one ROI: points (478, 3) (x, y image pixels; z the model's
    relative depth scaled like x, in pixels, smaller = nearer the camera) and the face score."""

    roi: Roi
    points: np.ndarray
    score: float


def _check_rgb(rgb: np.ndarray) -> None:
    if not isinstance(rgb, np.ndarray) or rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        shape = getattr(rgb, "shape", None)
        dtype = getattr(rgb, "dtype", type(rgb).__name__)
        raise ShapeError(f"landmarker input: expected an (H, W, 3) uint8 RGB image, got {shape} {dtype}")
    if rgb.shape[0] < 2 or rgb.shape[1] < 2:
        raise ShapeError(f"landmarker input: image of {rgb.shape[1]} x {rgb.shape[0]} pixels is too small")


class Landmarker:
    """The face detector and the landmark model of one bundle (module docstring)."""

    def __init__(
        self, detector: FaceDetector, landmarks: TfliteModel, min_presence: float = MIN_PRESENCE
    ) -> None:
        if landmarks.input_shape != (1, LANDMARK_SIZE, LANDMARK_SIZE, 3):
            raise TorchfaceError(f"{landmarks.name}: input {landmarks.input_shape}, expected 256 x 256 RGB")
        if landmarks.output_shapes.get(_POINTS_OUT) != (1, 1, 1, 3 * LANDMARK_COUNT):
            raise TorchfaceError(f"{landmarks.name}: no ({3 * LANDMARK_COUNT},) landmark output")
        self.detector = detector
        self.model = landmarks
        self.min_presence = min_presence
        self.last_detection: FaceDetection | None = None
        self._previous: np.ndarray | None = None  # the last found face's (478, 2) points

    # -- the two stages
    def faces(self, rgb: np.ndarray, max_faces: int | None = 1, region: Roi | None = None,
              zooms: tuple[float, ...] | None = None) -> list[FaceDetection]:  # fmt: skip
        """The detector alone: faces in ``rgb``, best first (``FaceDetector.__call__``: the
        whole image then zoomed tiles, or only ``region``)."""
        _check_rgb(rgb)
        return self.detector(rgb, max_faces, region=region, zooms=zooms)

    def in_roi(self, rgb: np.ndarray, roi: Roi) -> RoiLandmarks:
        """The landmark model on the crop ``roi`` of ``rgb``, points mapped back to the image."""
        x = warp(rgb, roi, LANDMARK_SIZE) / np.float32(255.0)
        out = self.model(x[None])
        p = out[_POINTS_OUT].reshape(LANDMARK_COUNT, 3).astype(np.float64)
        logit = float(out[_SCORE_OUT].reshape(-1)[0])
        score = 1.0 / (1.0 + np.exp(-np.clip(logit, -100.0, 100.0)))
        xy = apply_affine(tensor_to_image(roi, LANDMARK_SIZE), p[:, :2])
        z = p[:, 2:] * (roi.w / LANDMARK_SIZE)
        return RoiLandmarks(roi, np.hstack([xy, z]), float(score))

    # -- what the tracker calls
    def detect(self, rgb: np.ndarray) -> Landmarks | None:
        """Full frame: the detector, then the landmarks of its best face (None: no face)."""
        _check_rgb(rgb)
        found = self.detector(rgb, max_faces=1)
        self.last_detection = found[0] if found else None
        if not found:
            return None
        got = self.in_roi(rgb, found[0].roi())
        return self._result(rgb, got)

    def track(self, rgb: np.ndarray) -> Landmarks | None:
        """Follow the face of the previous call (ROI from its landmarks); detect when there was
        none or the face score in that ROI dropped below ``min_presence``."""
        _check_rgb(rgb)
        if self._previous is not None:
            got = self.in_roi(rgb, roi_from_points(self._previous))
            out = self._result(rgb, got)
            if out is not None:
                self._previous = out.points
                return out
            log.debug("landmarks: face score %.2f in the tracked ROI; detecting again", got.score)
        out = self.detect(rgb)
        self._previous = None if out is None else out.points
        return out

    def reset(self) -> None:
        """Forget the tracked face: the next ``track`` runs the detector."""
        self._previous = None
        self.last_detection = None

    def _result(self, rgb: np.ndarray, got: RoiLandmarks) -> Landmarks | None:
        if got.score < self.min_presence:
            return None
        H, W = rgb.shape[:2]
        xy = got.points[:, :2].copy()
        inside = (xy[:, 0] >= -0.5) & (xy[:, 0] <= W - 0.5) & (xy[:, 1] >= -0.5) & (xy[:, 1] <= H - 0.5)
        return Landmarks(points=xy, confidence=inside.astype(np.float64), presence=got.score)


def open_landmarker(
    path: str | os.PathLike[str] | None = None, threads: int = 1, check_sha: bool = True
) -> Landmarker:
    """A ``Landmarker`` from the bundle at ``path`` (None: ``bundle.find_bundle``'s search).

    threads: LiteRT's CPU threads per model (1: one core, beside the tracker)
    check_sha: verify the bundle's sha256 (off only for a bundle you made yourself)

    Raises ``LandmarkRuntimeMissing`` without ``ai-edge-litert`` and ``BundleError`` for a
    missing, wrong or unreadable bundle (both TorchfaceErrors naming what to do).
    """
    from torchface.landmarks.runtime import load_interpreter_class

    load_interpreter_class()  # the missing runtime first: no point finding a bundle it cannot run
    bundle = find_bundle(path, check_sha=check_sha)
    members = read_members(bundle, (DETECTOR_MEMBER, LANDMARKS_MEMBER))
    detector = FaceDetector(TfliteModel(members[DETECTOR_MEMBER], f"{bundle}:{DETECTOR_MEMBER}", threads))
    model = TfliteModel(members[LANDMARKS_MEMBER], f"{bundle}:{LANDMARKS_MEMBER}", threads)
    log.debug("landmarker: %s on %d thread(s)", bundle, threads)
    return Landmarker(detector, model)
