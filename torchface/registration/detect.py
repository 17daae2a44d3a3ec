"""Finding the face in a frame and a coarse head pose for ICP to refine.

Detectors, tried in the order ``DetectOptions.method`` says by ``detect_face`` (a ``FaceDetection``,
a pixel box, or None):

- "haar": OpenCV's frontal-face Haar cascade on the colour image (``opencv-python-headless<5``
  ships the cascades in ``cv2.data.haarcascades``; install ``torchface[detect]``);
- "depth": the head in the depth map alone (``depth_heads``), for frames without usable colour (a
  dark room, an IR-only sensor): the map cut into surfaces at depth edges, the head at the top of a
  surface (a head's width, a round top, narrowing to a neck above the shoulders or ending), its
  front (the surface about its nearest point: the nose, brows, chin) kept for the coarse pose;
- "blob": the nearest head-sized blob of the depth map (``depth_blob``), the depth detector before
  "depth", kept for comparison (it takes a head on shoulders, or a stray near pixel, for no face);
- "auto": "haar", then "depth".

``coarse_pose`` turns a detection into a ``cam_from_head`` pose: the head facing the camera
(``look_at_head``'s rotation) turned by a given yaw, placed with the model's front on the
detection's front when it has one (depth, landmarks), else so that the centroid of the rig's
camera-facing vertices that project into the box meets the centroid of the depth points inside it
(two rounds). The tracker starts ICP from several yaws (``start_yaws_deg``) and keeps the best.

Conventions: images (H, W, 3) uint8 RGB and depth (H, W) float metres (0/NaN invalid), as in
``torchface.sensors.frame``; boxes are (x0, y0, x1, y1) pixel columns/rows, x1 and y1 exclusive.
"""

from __future__ import annotations

import functools
import logging
import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged, ranged_items
from torchface.errors import MissingExtraError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
from torchface.landmarks.types import Landmarks

log = logging.getLogger(__name__)

DetectMethod = Literal["auto", "landmarks", "haar", "depth", "blob"]
DETECT_METHODS: tuple[str, ...] = ("auto", "landmarks", "haar", "depth", "blob")


@dataclass(frozen=True)
class DetectOptions:
    """method: "auto" (the landmark model when installed, then Haar, then the head in depth),
        "landmarks" (MediaPipe's face detector and landmarks: ``torchface[landmarks]``), "haar",
        "depth" (the head in depth:
        ``depth_heads``) or "blob" (the nearest head-sized depth blob: the depth detector before
        ``depth_heads``, kept for comparison)
    haar_scale_factor, haar_min_neighbors, min_face_px: ``detectMultiScale`` parameters
    min_depth_m, max_depth_m: depth range searched for a head
    slab_m: depth extent of the nearest blob ("blob"; a head is ~20 cm deep, its visible front less)
    head_min_m, head_max_m: accepted head (or blob) width, metres
    edge_m: a depth step that separates two surfaces up to 1 m ("depth"; grows with depth beyond)
    start_yaws_deg: the head's yaw at the starts of the ICP after a detection (each start is
        registered and the best kept: a head turned 45 degrees is out of reach from one frontal
        start)
    """

    method: DetectMethod = "auto"
    haar_scale_factor: float = ranged(1.1, 1, 4, lo_open=True)
    haar_min_neighbors: int = ranged(4, 0, 100)
    min_face_px: int = ranged(24, 8, 4096)
    min_depth_m: float = ranged(0.3, 0, 20, lo_open=True)
    max_depth_m: float = ranged(2.5, 0, 20, lo_open=True)
    slab_m: float = ranged(0.15, 0, 5, lo_open=True)
    head_min_m: float = ranged(0.08, 0, 2, lo_open=True)
    head_max_m: float = ranged(0.35, 0, 2, lo_open=True)
    edge_m: float = ranged(0.05, 0, 1, lo_open=True)
    start_yaws_deg: tuple[float, ...] = ranged_items(
        lambda: (0.0, -25.0, 25.0, -50.0, 50.0), -90, 90, max_items=16
    )

    def __post_init__(self) -> None:
        if self.method not in DETECT_METHODS:
            raise TorchfaceError(f"method: expected one of {list(DETECT_METHODS)}, got {self.method!r}")
        if not self.haar_scale_factor > 1.0:
            raise TorchfaceError(f"haar_scale_factor: expected > 1, got {self.haar_scale_factor!r}")
        if not (isinstance(self.haar_min_neighbors, int) and self.haar_min_neighbors >= 0):
            raise TorchfaceError(f"haar_min_neighbors: expected an int >= 0, got {self.haar_min_neighbors!r}")
        if not (isinstance(self.min_face_px, int) and self.min_face_px >= 8):
            raise TorchfaceError(f"min_face_px: expected an int >= 8, got {self.min_face_px!r}")
        if not 0 < self.min_depth_m < self.max_depth_m:
            raise TorchfaceError(
                "min_depth_m, max_depth_m: expected 0 < min < max, "
                f"got {self.min_depth_m}, {self.max_depth_m}"
            )
        if not self.slab_m > 0:
            raise TorchfaceError(f"slab_m: expected > 0, got {self.slab_m!r}")
        if not 0 < self.head_min_m < self.head_max_m:
            raise TorchfaceError(
                f"head_min_m, head_max_m: expected 0 < min < max, got {self.head_min_m}, {self.head_max_m}"
            )
        if not self.edge_m > 0:
            raise TorchfaceError(f"edge_m: expected > 0, got {self.edge_m!r}")
        yaws = self.start_yaws_deg
        if not (1 <= len(yaws) <= 16 and all(isinstance(y, float | int) and abs(y) <= 90 for y in yaws)):
            raise TorchfaceError(f"start_yaws_deg: expected 1 to 16 angles in [-90, 90], got {list(yaws)!r}")


@dataclass(frozen=True)
class FaceDetection:
    """box: (x0, y0, x1, y1) pixels; method: what found it ("auto" tries several); depth_m:
    median depth in the box's central half; nearest: (u, v, z) the head's nearest point (its
    nose tip when it faces the camera) when the detector knows it ("depth", "landmarks"), else
    None: the centroid of the surface within ``_FRONT_M`` of the nearest point, in fact (the
    nearest point alone is ill-defined on a turned face); landmarks: the face's landmarks."""

    box: tuple[int, int, int, int]
    method: Literal["landmarks", "haar", "depth", "blob"]
    depth_m: float
    nearest: tuple[float, float, float] | None = None
    landmarks: Landmarks | None = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {"box": list(self.box), "method": self.method, "depth_m": round(self.depth_m, 4)}
        if self.nearest is not None:
            d["nearest"] = [round(self.nearest[0], 2), round(self.nearest[1], 2), round(self.nearest[2], 4)]
        return d


# ----------------------------------------------------------------------------------- Haar
@functools.lru_cache(maxsize=1)
def _cascade() -> Any:
    try:
        import cv2
    except ImportError as e:
        raise MissingExtraError("cv2", "detect", "face detection with OpenCV's Haar cascade") from e
    path = cv2.data.haarcascades + "haarcascade_frontalface_default.xml"  # type: ignore[attr-defined]
    c = cv2.CascadeClassifier(path)
    if c.empty():
        raise MissingExtraError("cv2 (with cv2.data.haarcascades, opencv<5)", "detect", f"loading {path}")
    return c


def warm_up() -> None:
    """Import OpenCV and load the Haar cascade now, and open the landmark model when it is
    installed, not at the first detection (0.3-1 s; the tracking commands do it beside their
    set-up). Raises ``MissingExtraError`` without OpenCV."""
    landmarks_available()
    _cascade()


def haar_faces(color: np.ndarray, options: DetectOptions | None = None) -> list[tuple[int, int, int, int]]:
    """Frontal-face boxes (x0, y0, x1, y1) in a (H, W, 3) uint8 RGB image, largest first."""
    import cv2

    o = options or DetectOptions()
    c = _cascade()
    gray = cv2.cvtColor(np.ascontiguousarray(color), cv2.COLOR_RGB2GRAY)
    found = c.detectMultiScale(
        gray, scaleFactor=o.haar_scale_factor, minNeighbors=o.haar_min_neighbors, minSize=(o.min_face_px,) * 2
    )
    boxes = [(int(x), int(y), int(x + w), int(y + h)) for x, y, w, h in np.reshape(found, (-1, 4))]
    return sorted(boxes, key=lambda b: -(b[2] - b[0]) * (b[3] - b[1]))


# ------------------------------------------------------------------------------ landmarks
@functools.lru_cache(maxsize=1)
def _landmarker() -> Any:
    """The landmark model for detection (its own instance: a ``Landmarker`` serves one thread,
    and a ``LandmarkSource`` ahead of the tracker has its own). Raises ``LandmarkRuntimeMissing``
    (an ImportError naming the extra) or ``BundleError`` (a TorchfaceError) when it cannot open."""
    from torchface.landmarks import open_landmarker

    return open_landmarker()


@functools.lru_cache(maxsize=1)
def landmarks_available() -> bool:
    """Whether the landmark runtime and its bundle open here (asked once per process; "auto"
    uses the landmark model only then, and says once why not)."""
    try:
        _landmarker()
    except (ImportError, TorchfaceError) as e:
        log.info("face detection without the landmark model: %s", e)
        return False
    return True


def landmark_box(landmarks: Landmarks, width: int, height: int) -> tuple[int, int, int, int] | None:
    """The box (x0, y0, x1, y1) of a face's landmarks inside the image (brow to chin, cheek to
    cheek, as a Haar box), or None when fewer than half of them are in it."""
    inside = landmarks.confidence > 0
    if int(inside.sum()) < len(inside) // 2:
        return None
    p = landmarks.points[inside]
    x0, y0 = np.floor(p.min(0)).astype(int)
    x1, y1 = np.ceil(p.max(0)).astype(int) + 1
    box = (max(0, int(x0)), max(0, int(y0)), min(width, int(x1)), min(height, int(y1)))
    return box if box[2] > box[0] and box[3] > box[1] else None


def _landmark_face(
    color: np.ndarray, z: np.ndarray, intrinsics: Intrinsics, landmarks: Landmarks | None, o: DetectOptions
) -> FaceDetection | None:
    """The face from landmarks (given, or found now by the landmark model), if its box has depth."""
    if landmarks is None:
        if o.method == "auto" and not landmarks_available():
            return None
        landmarks = _landmarker().detect(np.ascontiguousarray(color))
        if landmarks is None:
            return None
    box = landmark_box(landmarks, z.shape[1], z.shape[0])
    if box is None:
        return None
    d = _box_depth(z, box, o)
    if not math.isfinite(d):
        return None
    return FaceDetection(box, "landmarks", d, _front_in_box(z, box, d, o, intrinsics), landmarks)


def _front_in_box(
    z: np.ndarray, box: tuple[int, int, int, int], depth_m: float, o: DetectOptions, intrinsics: Intrinsics
) -> tuple[float, float, float] | None:
    """(u, v, z) of the front of the surface in a face box within ``_HEAD_DEPTH_M`` of its median
    depth (``_front`` of block medians, as ``depth_heads``: a flying pixel or a speckle is not
    the nose tip)."""
    x0, y0, x1, y1 = box
    s = max(1, int(round(z.shape[1] / _HEAD_COLUMNS)))
    crop = z[y0:y1, x0:x1]
    crop = np.where((crop > 0) & (np.abs(crop - depth_m) < _HEAD_DEPTH_M), crop, 0.0)
    if crop.shape[0] < s or crop.shape[1] < s:
        return None
    zs, _ = _block_median(crop, s)
    return _front(np.where(zs > 0, zs, np.inf), x0 / s, y0 / s, s, intrinsics)


def _front(
    zb: np.ndarray, bx0: float, by0: float, s: int, intrinsics: Intrinsics
) -> tuple[float, float, float] | None:
    """(u, v, z) of the centroid of a head's front: its surface within ``_FRONT_M`` of its
    nearest point, from block medians ``zb`` (inf: not the head) of s x s pixel blocks whose
    first is block (bx0, by0). The nearest point alone is ill-defined on a turned face (the
    nose tip, a brow and the chin lie at about the same depth: seen 4.5 cm apart); the front
    band's centroid is not, and ``coarse_pose`` puts the model's own front band's centroid on it.
    """
    K = intrinsics
    zmin = float(zb.min()) if zb.size else math.inf
    if not math.isfinite(zmin):
        return None
    i, j = np.nonzero(zb < zmin + _FRONT_M)
    zz = zb[i, j].astype(np.float64)
    u = (bx0 + j + 0.5) * s - 0.5  # the blocks' centre pixels
    v = (by0 + i + 0.5) * s - 0.5
    c = np.array([((u - K.cx) / K.fx * zz).mean(), ((v - K.cy) / K.fy * zz).mean(), zz.mean()])
    return (float(c[0] / c[2] * K.fx + K.cx), float(c[1] / c[2] * K.fy + K.cy), float(c[2]))


# ------------------------------------------------------------------------------ depth blob
def depth_blob(
    depth: np.ndarray, intrinsics: Intrinsics, options: DetectOptions | None = None
) -> tuple[int, int, int, int] | None:
    """Box of the nearest head-sized blob of a depth map, or None.

    The blob: connected pixels within ``slab_m`` behind the nearest valid depth (tried from
    the nearest surface backwards, so a hand or a pillar in front does not hide the head),
    ``head_min_m`` to ``head_max_m`` wide. A tall blob (head on shoulders) keeps its top
    1.3 widths.
    """
    from scipy import ndimage

    o = options or DetectOptions()
    z = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    step = 2 if z.shape[1] > 400 else 1  # label a half-size map at VGA: plenty for a box
    zs = z[::step, ::step]
    valid = (zs > o.min_depth_m) & (zs < o.max_depth_m)
    if int(valid.sum()) < 50:
        return None
    vals = np.sort(zs[valid])
    fx = intrinsics.fx / step
    tried = 0
    start = 0
    while start < vals.size and tried < 4:
        z0 = float(vals[start])
        labels, n = ndimage.label(valid & (zs < z0 + o.slab_m))
        if n == 0:
            return None
        # the component that holds the nearest pixel at this level
        near = np.flatnonzero((zs.reshape(-1) == z0) & valid.reshape(-1))
        lab = labels.reshape(-1)[near[0]] if near.size else 0
        sl = ndimage.find_objects((labels == lab).astype(np.int32))[0] if lab else None
        if sl is not None:
            rows, cols = sl
            zmed = float(np.median(zs[sl][labels[sl] == lab]))
            width_m = (cols.stop - cols.start) / fx * zmed
            if o.head_min_m <= width_m <= o.head_max_m:
                h = rows.stop - rows.start
                w = cols.stop - cols.start
                h = min(h, int(math.ceil(1.3 * w)))
                return (cols.start * step, rows.start * step, cols.stop * step, (rows.start + h) * step)
        # too small or too big: try the next surface behind this one
        tried += 1
        start = int(np.searchsorted(vals, z0 + o.slab_m))
    return None


# ------------------------------------------------------------------------------ depth head
_HEAD_COLUMNS = 160  # the head detector's working width: a head at 1.5 m is ~15 columns wide
_MIN_ROW_WIDTH_M = 0.05  # a component's top is its first row this wide (stray hair pixels aside)
_NECK_FROM_M = 0.13  # the neck is looked for this far below the head's top ...
_HEAD_MAX_HEIGHT_M = 0.34  # ... down to here (a head is 0.2-0.25 m tall, hair included)
_HEAD_MIN_HEIGHT_M = 0.11  # a visible face (forehead to chin) is taller than this
_NECK_NARROWING = 0.85  # the neck is at most this fraction of the head's widest row
_ROUND_TOP = 0.8  # the mean width of a head's top 15 % is at most this fraction of its widest
_HEAD_RELIEF_M = 0.04  # a head's sides lie this far behind its nearest point, or more
_FRONT_M = 0.015  # a head's front: its surface this close to its nearest point
_HEAD_DEPTH_M = 0.2  # surfaces of one head lie within this depth of its nearest point


def _block_median(z: np.ndarray, s: int) -> tuple[np.ndarray, np.ndarray]:
    """(H // s, W // s) median of the valid (> 0) depths of each s x s block (0 where fewer than
    a quarter are valid), and the spread of each block's middle 70 % of depths (an edge block:
    two surfaces, or flying pixels between them)."""
    h, w = z.shape[0] // s, z.shape[1] // s
    blocks = z[: h * s, : w * s].reshape(h, s, w, s).transpose(0, 2, 1, 3).reshape(h, w, s * s)
    blocks = np.where(blocks > 0, blocks, np.inf)
    blocks.sort(axis=-1)
    n = np.isfinite(blocks).sum(-1)
    at = np.maximum(n - 1, 0)[..., None]
    med = np.take_along_axis(blocks, at // 2, -1)[..., 0]
    lo = np.take_along_axis(blocks, (at * 15) // 100, -1)[..., 0]
    hi = np.take_along_axis(blocks, (at * 85 + 99) // 100, -1)[..., 0]
    ok = n >= max(1, (s * s) // 4)
    with np.errstate(invalid="ignore"):  # inf - inf in empty blocks, masked below
        spread = hi - lo
    return np.where(ok, med, 0.0).astype(np.float32), np.where(ok, spread, 0.0).astype(np.float32)


def _edge_m(z: np.ndarray, edge_m: float) -> np.ndarray:
    """The depth step that separates surfaces at depth z: ``edge_m`` up to 1 m, then growing with
    z (the sensor's noise grows with z squared, from 2 mm at 1 m to 1 cm at 2.5 m: still far
    below this)."""
    return edge_m * np.maximum(1.0, z)


def _segments(z: np.ndarray, spread: np.ndarray, edge_m: float) -> tuple[np.ndarray, int]:
    """Labels (4-connected) of the surfaces of a depth map, cut at depth edges.

    A block that holds an edge (its depths spread by more than half the step) is dropped; a
    link between neighbours whose depths differ by more than the step is cut by dropping the
    farther pixel: the foreground keeps its outline, and a flying pixel between a head and the
    wall joins one side or is dropped instead of bridging them.
    """
    from scipy import ndimage

    valid = z > 0
    drop = spread > 0.5 * _edge_m(z, edge_m)
    for axis in (0, 1):
        a = z[:-1, :] if axis == 0 else z[:, :-1]
        b = z[1:, :] if axis == 0 else z[:, 1:]
        both = (a > 0) & (b > 0)
        cut = both & (np.abs(a - b) > _edge_m(np.minimum(a, b), edge_m))
        far_a = cut & (a > b)
        far_b = cut & (b > a)
        if axis == 0:
            drop[:-1, :] |= far_a
            drop[1:, :] |= far_b
        else:
            drop[:, :-1] |= far_a
            drop[:, 1:] |= far_b
    labels, n = ndimage.label(valid & ~drop)
    return labels, int(n)


@dataclass(frozen=True)
class HeadCandidate:
    """A head found in depth: box (x0, y0, x1, y1) full-image pixels, the head's front (u, v)
    pixels and its depth (``_front``: the centroid of its surface within ``_FRONT_M`` of its
    nearest point), the head's width and height in metres."""

    box: tuple[int, int, int, int]
    nearest: tuple[float, float]
    nearest_m: float
    width_m: float
    height_m: float


def _head_of(
    mask: np.ndarray, z: np.ndarray, fx: float, fy: float, o: DetectOptions, cut_below: bool
) -> tuple[int, int, int, int, float, float] | None:
    """The head at the top of one surface (``mask`` and depths ``z`` of its bounding box), as
    (row0, row1, col0, col1, width_m, height_m) in the box, or None when its top is no head.

    Down from the first row of the surface that is ``_MIN_ROW_WIDTH_M`` wide, the head ends
    where the surface ends, or at the narrowest row (the neck) between ``_NECK_FROM_M`` and
    ``_HEAD_MAX_HEIGHT_M`` below the top when the surface goes on (shoulders, a torso; or the
    image ends below it: ``cut_below``, a close head whose shoulders are out of view). Widths
    are each row's extent at its median depth, after a closing that bridges the holes of eyes
    and hair. The head must have a head's size and shape: ``head_min_m`` to ``head_max_m``
    wide, ``_HEAD_MIN_HEIGHT_M`` tall or more, a round top (``_ROUND_TOP``), an oval's fill and
    a round surface (``_HEAD_RELIEF_M``).
    """
    from scipy import ndimage

    zc = float(np.median(z[mask]))
    r = max(1, int(round(0.02 * fx / zc)))
    m = ndimage.binary_closing(np.pad(mask, r), iterations=r)[r:-r, r:-r] | mask
    rows = np.flatnonzero(m.any(1))
    if rows.size == 0:
        return None
    H, W = m.shape
    left = np.argmax(m, axis=1)
    right = W - 1 - np.argmax(m[:, ::-1], axis=1)
    zr = np.where(mask, z, np.nan)
    with warnings.catch_warnings():  # rows of the closing's fill alone have no depth: NaN, replaced
        warnings.simplefilter("ignore", RuntimeWarning)
        row_z = np.nanmedian(zr, axis=1)
    row_z = np.where(np.isfinite(row_z), row_z, zc)
    has = m.any(1)
    width = np.where(has, (right - left + 1) * row_z / fx, 0.0)
    wide = np.flatnonzero(width >= _MIN_ROW_WIDTH_M)
    if wide.size == 0:
        return None
    top = int(wide[0])
    height = np.cumsum(np.where(np.arange(H) >= top, row_z / fy, 0.0))  # metres down to each row's end
    last = int(rows[-1])
    within = np.flatnonzero((np.arange(H) >= top) & (height <= _HEAD_MAX_HEIGHT_M) & has)
    if within.size == 0:
        return None
    end = int(within[-1])
    if end >= last and not cut_below:  # the surface ends within a head's height: a lone head (or face)
        bottom = last
    else:
        search = np.flatnonzero((np.arange(H) >= top) & (height >= _NECK_FROM_M) & (np.arange(H) <= end))
        if search.size == 0:
            return None
        bottom = int(search[np.argmin(width[search])])
        if not width[bottom] <= _NECK_NARROWING * float(width[top : bottom + 1].max()):
            return None  # no neck: a pillar, a door frame, a torso seen from close
    head_w = float(width[top : bottom + 1].max())
    head_h = float(height[bottom])
    if not (o.head_min_m <= head_w <= o.head_max_m and head_h >= _HEAD_MIN_HEIGHT_M):
        return None
    if not 0.7 <= head_h / head_w <= 2.6:
        return None
    # a head's top is round: its top 15 % is narrower than its widest row (a chair back's,
    # a box's or a door's top is as wide as the rest)
    cap = np.flatnonzero((np.arange(H) >= top) & (height <= 0.15 * head_h) & has)
    if cap.size and not float(width[cap].mean()) <= _ROUND_TOP * head_w:
        return None
    c0 = int(left[top : bottom + 1][has[top : bottom + 1]].min())
    c1 = int(right[top : bottom + 1][has[top : bottom + 1]].max()) + 1
    fill = float(m[top : bottom + 1, c0:c1].mean())
    if fill < 0.5:  # a head's outline is an oval (0.79 of its box): not a frame or an L
        return None
    zh = z[top : bottom + 1, c0:c1][mask[top : bottom + 1, c0:c1]]
    if zh.size == 0 or not float(np.quantile(zh, 0.9) - zh.min()) >= _HEAD_RELIEF_M:
        return None  # flat: a chair back, a box, a door; a head curves away from its nose
    return top, bottom + 1, c0, c1, head_w, head_h


def depth_heads(
    depth: np.ndarray, intrinsics: Intrinsics, options: DetectOptions | None = None
) -> list[HeadCandidate]:
    """Heads in a depth map, nearest first.

    The map is reduced to about ``_HEAD_COLUMNS`` columns (block medians: speckle and flying
    pixels fall out), cut into surfaces at depth edges (``edge_m``), and the top of each surface
    of at least a head's area is tested for a head: ``head_min_m`` to ``head_max_m`` wide, a face's
    height or more, ending where the surface ends or at a neck above the shoulders (``_head_of``).
    Each head's front (``_front``: the centroid of its surface within ``_FRONT_M`` of its nearest
    point, on the reduced map) is kept for the coarse pose.

    depth: (H, W) metres, 0 or NaN where missing
    """
    from scipy import ndimage

    o = options or DetectOptions()
    z = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    if z.ndim != 2 or z.shape != (intrinsics.height, intrinsics.width):
        raise TorchfaceError(
            f"depth: expected ({intrinsics.height}, {intrinsics.width}) as the intrinsics say, got {z.shape}"
        )
    s = max(1, int(round(z.shape[1] / _HEAD_COLUMNS)))
    zs, spread = _block_median(np.where((z > o.min_depth_m) & (z < o.max_depth_m), z, 0.0), s)
    fx, fy = intrinsics.fx / s, intrinsics.fy / s
    labels, n = _segments(zs, spread, o.edge_m)
    if n == 0:
        return []
    sizes = np.bincount(labels.reshape(-1), minlength=n + 1)
    sums = np.bincount(labels.reshape(-1), weights=zs.reshape(-1).astype(np.float64), minlength=n + 1)
    found: list[HeadCandidate] = []
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None or sizes[lab] == 0:
            continue
        zmean = sums[lab] / sizes[lab]
        area_m2 = sizes[lab] * (zmean / fx) * (zmean / fy)
        if area_m2 < 0.4 * o.head_min_m * _HEAD_MIN_HEIGHT_M:
            continue
        mask = labels[sl] == lab
        head = _head_of(mask, zs[sl], fx, fy, o, sl[0].stop == zs.shape[0])
        if head is None:
            continue
        r0, r1, c0, c1, w_m, h_m = head
        y0, x0 = sl[0].start + r0, sl[1].start + c0
        zh = np.where(mask[r0:r1, c0:c1], zs[sl][r0:r1, c0:c1], np.inf)
        front = _front(zh, x0, y0, s, intrinsics)
        if front is None:
            continue
        # one block of margin: the blocks on the head's outline were dropped as edge blocks
        x0f, y0f = max(0, (x0 - 1) * s), max(0, (y0 - 1) * s)
        x1f = min(z.shape[1], (sl[1].start + c1 + 1) * s)
        y1f = min(z.shape[0], (sl[0].start + r1 + 1) * s)
        box = (x0f, y0f, x1f, y1f)
        found.append(HeadCandidate(box, front[:2], front[2], w_m, h_m))
    found.sort(key=lambda c: c.nearest_m)
    return _merge(found)


def _merge(heads: list[HeadCandidate]) -> list[HeadCandidate]:
    """One candidate per head: a candidate whose box overlaps a nearer one's, with either's
    nearest point inside the other's box and less than a head's depth behind it (the face cut
    from the rest of the head at its outline), is the same head; the union of the boxes keeps
    the nearer one's point."""
    out: list[HeadCandidate] = []
    for h in heads:
        for k, g in enumerate(out):
            a, b = g.box, h.box
            u, v = h.nearest
            overlap = not (b[2] <= a[0] or a[2] <= b[0] or b[3] <= a[1] or a[3] <= b[1])
            inside = a[0] <= u < a[2] and a[1] <= v < a[3]
            gu, gv = g.nearest
            holds = b[0] <= gu < b[2] and b[1] <= gv < b[3]
            if overlap and (inside or holds) and h.nearest_m - g.nearest_m < _HEAD_DEPTH_M:
                box = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                out[k] = HeadCandidate(box, g.nearest, g.nearest_m, max(g.width_m, h.width_m), g.height_m)
                break
        else:
            out.append(h)
    return out


def _box_depth(depth: np.ndarray, box: tuple[int, int, int, int], options: DetectOptions) -> float:
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    core = depth[y0 + h // 4 : y1 - h // 4, x0 + w // 4 : x1 - w // 4]
    core = core[np.isfinite(core) & (core > options.min_depth_m) & (core < options.max_depth_m)]
    return float(np.median(core)) if core.size else math.nan


def detect_face(
    color: np.ndarray | None,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    options: DetectOptions | None = None,
    landmarks: Landmarks | None = None,
) -> FaceDetection | None:
    """The face of a frame (the landmark model, the Haar cascade, then the head in depth, per
    ``options.method``) or None.

    landmarks: the frame's landmarks when a landmarker already ran on it (``Frame.landmarks``):
        used as they are instead of running the landmark model again

    A face box from colour without valid depth in its central half is discarded (a face on a
    poster or out of range), so the next detector still gets its chance. "landmarks" raises the
    landmark runtime's error (naming ``torchface[landmarks]``) when it cannot open; "auto" then
    goes on without it.
    """
    o = options or DetectOptions()
    z = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    if o.method in ("auto", "landmarks") and (color is not None or landmarks is not None):
        found = _landmark_face(color, z, intrinsics, landmarks, o)  # type: ignore[arg-type]
        if found is not None or o.method == "landmarks":
            return found
    if o.method in ("auto", "haar") and color is not None:
        for box in haar_faces(color, o):
            d = _box_depth(z, box, o)
            if math.isfinite(d):
                return FaceDetection(box, "haar", d)
    if o.method in ("auto", "depth"):
        for head in depth_heads(z, intrinsics, o):
            d = _box_depth(z, head.box, o)
            if math.isfinite(d):
                return FaceDetection(head.box, "depth", d, (*head.nearest, head.nearest_m))
    if o.method == "blob":
        blob = depth_blob(z, intrinsics, o)
        if blob is not None:
            d = _box_depth(z, blob, o)
            if math.isfinite(d):
                return FaceDetection(blob, "blob", d)
    return None


# ------------------------------------------------------------------------------ coarse pose
def coarse_pose(
    detection: FaceDetection,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    points: Tensor,
    normals: Tensor,
    rounds: int = 2,
    yaw_deg: float = 0.0,
) -> Rigid:
    """``cam_from_head`` of a head facing the camera, turned ``yaw_deg`` about its own vertical
    axis, whose visible surface sits in the detection's box.

    With the detection's ``nearest`` point (the head's front, ``_front``: from depth and from
    landmarks), the model's front in this rotation (the centroid of its points within
    ``_FRONT_M`` of its least camera depth) is put on it: the box of a depth head holds hair and
    ears the rig does not model, so its centroid would pull the face back. Otherwise (a Haar
    box) the centroid of the rig's camera-facing vertices that project into the box
    is moved onto the centroid of the depth points inside it (``rounds`` times).

    points, normals: (V, 3) model frame (y up, face toward +z); returns float64 (3, 3), (3,)
    """
    K = intrinsics
    base = look_at_head(1.0, dtype=torch.float64)
    yaw = torch.tensor([0.0, math.radians(yaw_deg), 0.0], dtype=torch.float64)
    Rt = base.rotation @ axis_angle_to_matrix(yaw)
    R = Rt.numpy()
    p = points.detach().double().cpu().numpy() @ R.T
    if detection.nearest is not None:
        un, vn, zn = detection.nearest
        ray = np.array([(un - K.cx) / K.fx, (vn - K.cy) / K.fy, 1.0])
        front = p[p[:, 2] < p[:, 2].min() + _FRONT_M].mean(0)  # the model's front band (``_front``)
        return Rigid(Rt, torch.from_numpy(ray * zn - front))
    z = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    x0, y0, x1, y1 = detection.box
    x0, y0 = max(x0, 0), max(y0, 0)
    x1, y1 = min(x1, K.width), min(y1, K.height)
    zb = z[y0:y1, x0:x1]
    vv, uu = np.mgrid[y0:y1, x0:x1]
    keep = (zb > 0) & (np.abs(zb - detection.depth_m) < 0.12)
    if not keep.any():
        raise TorchfaceError(f"coarse_pose: no depth inside the detected box {detection.box}")
    zk = zb[keep]
    data = np.stack(((uu[keep] - K.cx) / K.fx * zk, (vv[keep] - K.cy) / K.fy * zk, zk), axis=1)
    c_data = data.mean(0)

    n = normals.detach().double().cpu().numpy() @ R.T
    # start: the box centre's ray at the box depth, the model's front-most point on it
    cu, cv = (x0 + x1) / 2, (y0 + y1) / 2
    front = p[np.argmin(p[:, 2])]
    t = np.array([(cu - K.cx) / K.fx, (cv - K.cy) / K.fy, 1.0]) * detection.depth_m - front
    facing = n[:, 2] < -0.3
    K64 = K.K(torch.float64)
    for _ in range(rounds):
        x = p + t
        proj = project(torch.from_numpy(x)[None], K64)
        u, v = proj.u[0].numpy(), proj.v[0].numpy()
        inbox = facing & (u >= x0) & (u < x1) & (v >= y0) & (v < y1)
        if int(inbox.sum()) < 10:
            break
        t = t + (c_data - x[inbox].mean(0))
    return Rigid(Rt, torch.from_numpy(t))


# MediaPipe face-mesh indices of points a rig may name (``Rig.landmarks``): the subject's right
# eye is the image-left one of a frontal face (``torchface.landmarks.landmarker``)
LANDMARK_POINTS: dict[str, int] = {
    "nose_tip": 1,
    "eye_outer_right": 33,
    "eye_inner_right": 133,
    "eye_outer_left": 263,
    "eye_inner_left": 362,
    "mouth_corner_right": 61,
    "mouth_corner_left": 291,
    "chin": 152,
}


def landmark_pose(
    landmarks: Landmarks, depth: np.ndarray, intrinsics: Intrinsics, named: dict[str, np.ndarray]
) -> Rigid | None:
    """``cam_from_head`` that puts the rig's named points (``named``: name -> (3,) model frame,
    names of ``LANDMARK_POINTS``) on the landmarks' points in depth, by least squares (Kabsch);
    None with fewer than 4 such points that have depth, or when they are (nearly) on a line.

    Each landmark's depth is the median of the valid depths within 3 pixels of it (eyes and the
    nose tip often sit on holes or edges); a point whose depth lies more than 5 cm from the
    points' median is left out (a landmark over the background).
    """
    K = intrinsics
    z = np.nan_to_num(np.asarray(depth, dtype=np.float64), nan=0.0)
    model, data = [], []
    for name, idx in LANDMARK_POINTS.items():
        if name not in named or not landmarks.confidence[idx] > 0:
            continue
        u, v = landmarks.points[idx]
        ui, vi = int(round(u)), int(round(v))
        win = z[max(0, vi - 3) : vi + 4, max(0, ui - 3) : ui + 4]
        win = win[win > 0]
        if win.size == 0:
            continue
        zz = float(np.median(win))
        data.append(((u - K.cx) / K.fx * zz, (v - K.cy) / K.fy * zz, zz))
        model.append(np.asarray(named[name], dtype=np.float64))
    if len(data) < 4:
        return None
    X, Y = np.asarray(model), np.asarray(data)
    keep = np.abs(Y[:, 2] - np.median(Y[:, 2])) < 0.05
    if int(keep.sum()) < 4:
        return None
    X, Y = X[keep], Y[keep]
    cx, cy = X.mean(0), Y.mean(0)
    H = (X - cx).T @ (Y - cy)
    U, S, Vt = np.linalg.svd(H)
    if S[1] < 1e-3 * max(S[0], 1e-12):
        return None  # collinear: no rotation about their line
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])  # no reflection
    R = Vt.T @ D @ U.T
    return Rigid(torch.from_numpy(R), torch.from_numpy(cy - R @ cx))
