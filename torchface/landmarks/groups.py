"""Named groups of MediaPipe Face Landmarker's 478 landmarks (its published topology).

Indices are MediaPipe's (0-467 the face mesh, 468-472 the right iris, 473-477 the left iris,
centre first). Sides are the subject's own, as ARKit's: ``eye_left`` is the subject's left eye,
which a camera facing the subject sees on the image's right. MediaPipe's own "LEFT_EYE" lists
(263, 362, ...) name the same eye; ``tests/torchface/landmarks/test_embedding.py`` checks it on
the ICT kit (its left-eye landmarks land at model x > 0, the subject's left).

Lid contours run from the outer corner to the inner one; the corners themselves are in
``eye_corners`` only, so a lid group is the points that move when the lid closes. The lips'
corners (61/291 outer, 78/308 inner) are in the lip contours and in ``mouth_corners``.
"""

from __future__ import annotations

import numpy as np

from torchface.landmarks.types import LANDMARK_COUNT

EYE_CORNERS = {"right_outer": 33, "right_inner": 133, "left_outer": 263, "left_inner": 362}

_GROUPS: dict[str, tuple[int, ...]] = {
    # lids between the corners, outer to inner (the corners: EYE_CORNERS)
    "eyelid_upper_right": (246, 161, 160, 159, 158, 157, 173),
    "eyelid_lower_right": (7, 163, 144, 145, 153, 154, 155),
    "eyelid_upper_left": (466, 388, 387, 386, 385, 384, 398),
    "eyelid_lower_left": (249, 390, 373, 374, 380, 381, 382),
    "eye_corners": (33, 133, 263, 362),
    "iris_right": (468, 469, 470, 471, 472),
    "iris_left": (473, 474, 475, 476, 477),
    # lips: the outer contour (upper, then lower, corner to corner), then the inner one
    "lips_outer": (61, 185, 40, 39, 37, 0, 267, 269, 270, 409, 291, 375, 321, 405, 314, 17, 84, 181, 91, 146),
    "lips_inner": (78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 324, 318, 402, 317, 14, 87, 178, 88, 95),
    "mouth_corners": (61, 291, 78, 308),
    # brows: the upper edge (outer to inner), then the lower edge
    "brow_right": (70, 63, 105, 66, 107, 46, 53, 52, 65, 55),
    "brow_left": (300, 293, 334, 296, 336, 276, 283, 282, 295, 285),
    "nose_tip": (1, 4),
    "nose_alae": (64, 294, 98, 327),
    "nose_bridge": (168, 6, 197, 195, 5),
    # the face oval: silhouette points that slide over the surface as the head turns
    "contour": (
        10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377,
        152, 148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109,
    ),
}  # fmt: skip

GROUP_NAMES = tuple(_GROUPS)

PAIRED = {
    "eyelid_upper_left": "eyelid_upper_right",
    "eyelid_lower_left": "eyelid_lower_right",
    "iris_left": "iris_right",
    "brow_left": "brow_right",
}
"""Subject-left group -> its subject-right counterpart (same length, mirror order)."""


def group_ids(name: str) -> np.ndarray:
    """(n,) int64 landmark ids of group ``name`` (one of ``GROUP_NAMES``)."""
    if name not in _GROUPS:
        raise KeyError(f"no landmark group {name!r}; the groups: {', '.join(GROUP_NAMES)}")
    return np.asarray(_GROUPS[name], dtype=np.int64)


def all_groups() -> dict[str, np.ndarray]:
    """Every group: name -> (n,) int64 landmark ids."""
    return {name: group_ids(name) for name in GROUP_NAMES}


def groups_for(ids: np.ndarray) -> dict[str, np.ndarray]:
    """Groups as positions into ``ids`` (the landmarks an embedding holds): name -> (n,) int64.

    A group keeps the members ``ids`` holds, in the group's order; a group none of whose
    landmarks is held is left out.
    """
    where = np.full(LANDMARK_COUNT, -1, dtype=np.int64)
    where[np.asarray(ids, dtype=np.int64)] = np.arange(len(ids))
    out: dict[str, np.ndarray] = {}
    for name, members in all_groups().items():
        pos = where[members]
        pos = pos[pos >= 0]
        if len(pos):
            out[name] = pos
    return out
