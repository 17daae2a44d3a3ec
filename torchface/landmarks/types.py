"""What the landmark parts exchange: one frame's landmarks and their places on a rig.

Pixel coordinates are full-image colour pixels with pixel centres at integers, as
``torchface.geometry.projective`` (u right, v down); the colour image is registered to the depth
(one K for both).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from torchface.errors import ShapeError

LANDMARK_COUNT = 478
"""MediaPipe Face Landmarker's topology: 468 face-mesh points, then 5 + 5 iris points."""


@dataclass(frozen=True)
class Landmarks:
    """One face's landmarks in one colour frame.

    points: (L, 2) float64 pixels, L = ``LANDMARK_COUNT``
    confidence: (L,) float64 in [0, 1], per point (the model gives a face score, not one per
        point: 1 where nothing says otherwise)
    presence: the model's face score in [0, 1]
    """

    points: np.ndarray
    confidence: np.ndarray
    presence: float

    def __post_init__(self) -> None:
        if self.points.shape != (LANDMARK_COUNT, 2):
            raise ShapeError(f"Landmarks.points: expected ({LANDMARK_COUNT}, 2), got {self.points.shape}")
        if self.confidence.shape != (LANDMARK_COUNT,):
            raise ShapeError(
                f"Landmarks.confidence: expected ({LANDMARK_COUNT},), got {self.confidence.shape}"
            )


@dataclass(frozen=True)
class LandmarkEmbedding:
    """Where K of the landmarks sit on one rig's surface: landmark ``ids[k]`` is the point
    ``sum_j weights[k, j] * X[vertices[k, j]]`` of the rig's (posed, blended) vertices X.

    ids: (K,) int64 into the ``LANDMARK_COUNT`` landmarks
    vertices: (K, 3) int64 rig vertex indices (a triangle)
    weights: (K, 3) float64 barycentric, rows summing to 1
    groups: name -> (n,) int64 positions into the K (e.g. ``eye_left``: the subject's left lids)
    """

    ids: np.ndarray
    vertices: np.ndarray
    weights: np.ndarray
    groups: dict[str, np.ndarray] = field(default_factory=dict)

    def points(self, X: np.ndarray) -> np.ndarray:
        """X: (..., V, 3) rig vertices -> (..., K, 3) the landmarks' surface points."""
        # p[..., k, c] = sum_j weights[k, j] * X[..., vertices[k, j], c]
        return np.einsum("kj,...kjc->...kc", self.weights, X[..., self.vertices, :])
