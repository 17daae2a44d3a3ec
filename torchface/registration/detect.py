"""Finding the face in a frame and a coarse head pose for ICP to refine.

Two detectors: OpenCV's frontal-face Haar cascade on the colour image (``opencv-python-headless<5``
ships the cascades in ``cv2.data.haarcascades``; install ``torchface[detect]``), and a depth
fallback: the nearest head-sized blob of the depth map. ``detect_face`` tries them in the order
``DetectOptions.method`` says and returns a ``FaceDetection`` (a pixel box) or None.

``coarse_pose`` turns a box into a ``cam_from_head`` pose: the head facing the camera
(``look_at_head``'s rotation), placed so that the centroid of the rig's camera-facing vertices
that project into the box meets the centroid of the depth points inside it (two rounds).

Conventions: images (H, W, 3) uint8 RGB and depth (H, W) float metres (0/NaN invalid), as in
``torchface.sensors.frame``; boxes are (x0, y0, x1, y1) pixel columns/rows, x1 and y1 exclusive.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged
from torchface.errors import MissingExtraError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid, look_at_head

DetectMethod = Literal["auto", "haar", "depth"]
DETECT_METHODS: tuple[str, ...] = ("auto", "haar", "depth")


@dataclass(frozen=True)
class DetectOptions:
    """method: "auto" (Haar, then the depth blob), "haar" or "depth"
    haar_scale_factor, haar_min_neighbors, min_face_px: ``detectMultiScale`` parameters
    min_depth_m, max_depth_m: depth range searched for a head
    slab_m: depth extent of the nearest blob (a head is ~20 cm deep; its visible front less)
    head_min_m, head_max_m: accepted blob width, metres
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


@dataclass(frozen=True)
class FaceDetection:
    """box: (x0, y0, x1, y1) pixels; method: "haar" or "depth"; depth_m: median depth in the box."""

    box: tuple[int, int, int, int]
    method: Literal["haar", "depth"]  # what found it (DetectOptions.method "auto" tries both)
    depth_m: float

    def as_dict(self) -> dict[str, Any]:
        return {"box": list(self.box), "method": self.method, "depth_m": round(self.depth_m, 4)}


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
    """Import OpenCV and load the Haar cascade now, not at the first detection (0.3-1 s; the
    tracking commands do it beside their set-up). Raises ``MissingExtraError`` without OpenCV."""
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


def _box_depth(depth: np.ndarray, box: tuple[int, int, int, int], options: DetectOptions) -> float:
    x0, y0, x1, y1 = box
    w, h = x1 - x0, y1 - y0
    core = depth[y0 + h // 4 : y1 - h // 4, x0 + w // 4 : x1 - w // 4]
    core = core[np.isfinite(core) & (core > options.min_depth_m) & (core < options.max_depth_m)]
    return float(np.median(core)) if core.size else math.nan


def detect_face(
    color: np.ndarray | None, depth: np.ndarray, intrinsics: Intrinsics, options: DetectOptions | None = None
) -> FaceDetection | None:
    """The face of a frame (Haar cascade, then the depth blob, per ``options.method``) or None.

    A Haar box without valid depth in its central half is discarded (a face on a poster or
    out of range), so the depth fallback still gets its chance.
    """
    o = options or DetectOptions()
    z = np.nan_to_num(np.asarray(depth, dtype=np.float32), nan=0.0)
    if o.method in ("auto", "haar") and color is not None:
        for box in haar_faces(color, o):
            d = _box_depth(z, box, o)
            if math.isfinite(d):
                return FaceDetection(box, "haar", d)
    if o.method in ("auto", "depth"):
        blob = depth_blob(z, intrinsics, o)
        if blob is not None:
            d = _box_depth(z, blob, o)
            if math.isfinite(d):
                return FaceDetection(blob, "depth", d)
    return None


# ------------------------------------------------------------------------------ coarse pose
def coarse_pose(
    detection: FaceDetection,
    depth: np.ndarray,
    intrinsics: Intrinsics,
    points: Tensor,
    normals: Tensor,
    rounds: int = 2,
) -> Rigid:
    """``cam_from_head`` of a frontal head whose visible surface sits in the detection's box.

    points, normals: (V, 3) model frame (y up, face toward +z); returns float64 (3, 3), (3,)
    """
    K = intrinsics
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

    base = look_at_head(1.0, dtype=torch.float64)
    R = base.rotation.numpy()
    p = points.detach().double().cpu().numpy() @ R.T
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
    return Rigid(base.rotation, torch.from_numpy(t))
