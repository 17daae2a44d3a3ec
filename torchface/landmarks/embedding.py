"""Where MediaPipe's 478 landmarks sit on a rig's surface: made once per rig, stored, looked up.

Making one (``make_embedding``): the rig's neutral is rendered in a few views (frontal and small
yaw/pitch turns about the face's centre, at a Kinect-like distance with Kinect v1 intrinsics;
with the rig's texture, else the synthetic takes' procedural look where the rig names its
Multi-PIE landmarks, else plain skin with white eyeballs: ``drawn_mesh``), the landmark
detector runs on each render, and each detected point's pixel ray is cast exactly onto the
rendered mesh (``surface.raycast``), which gives its point on the neutral in the model frame
(a ray through an opening of the skin, between closed lips or into the eye, takes the opening's
nearest edge: ``nearest_edge_points``). The views are fused per landmark: the
per-coordinate median of its points, then the closest point of the landmark's surface (the face
skin; the eyeballs for the irises) as a triangle and barycentric weights. ``spread_mm``: the
median distance of the views' points from the fused point. Landmarks further than
``UNSTABLE_MM`` from their views' points go in the group ``unstable``; the face oval
(``contour``) is flagged by topology, as its points are silhouette points that slide over the
surface as the head turns. A landmark term leaves both groups out.

Why rendering and back-projection: the renders measure where *this* detector puts each landmark
on *this* surface (lid and lip contours land on the rig's own lid and lip edges, wherever its
artist drew them), and the spread across views says which landmarks are stable. The alternative,
MediaPipe's canonical face (``torchface.landmarks.canonical``) carried onto the rig by a
similarity and snapped to its skin, predicts the detector in held-out views worse, even with the
similarity fitted to the measured points (``bench/embedding.py``, median px over all landmarks:
1.0 against 3.0 on the default rig, 1.0 against 1.9 on ICT; eyelids 0.5-0.8 against 2.1-3.1 on
the default rig); fusing 7 views rather than the frontal one alone gains less (1.03 against 1.07
px overall on the default rig, 0.99 against 1.05 on ICT), mostly on the nose, the irises and the
silhouette. On ICT (no texture) the procedural look rather than plain skin halves the views'
spread on the lids (0.5 against 1 mm) and puts the lip corners on the kit's own.

Storage (``save_embedding``/``load_embedding``): one ``.npz`` (no pickles) with ``format =
"torchface-landmark-embedding"`` and ``version``; besides the embedding it holds the fused
points on the neutral (``neutral_points``), which is how a loader tells that the file belongs
to the rig it is given. Lookup (``embedding_for``), first found wins:
1. beside the rig file: ``RIG.landmarks.npz`` for ``RIG.npz`` (``torchface-train rig`` writes it);
2. the project's own, for the rigs the project knows (the default rig, the ICT kit's face and
   whole-head imports): in ``torchface/landmarks/data/`` (made by
   ``scripts/make_landmark_embeddings.py``);
3. the cache: ``$TORCHFACE_CACHE_DIR/landmark-embeddings/<content hash>.npz``
   (default ``~/.cache/torchface``), keyed by the neutral, the triangles and the texture;
4. made now (needs the ``render`` and ``landmarks`` extras), then written to the cache.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import rodrigues
from torchface.io.atomic import atomic_path
from torchface.io.npz import NpzLimits, NpzReader
from torchface.landmarks.groups import groups_for
from torchface.landmarks.surface import closest_points, raycast
from torchface.landmarks.types import LANDMARK_COUNT, LandmarkEmbedding, Landmarks
from torchface.models.rig import Rig

log = logging.getLogger(__name__)

EMBEDDING_FORMAT = "torchface-landmark-embedding"
EMBEDDING_VERSION = 1
MAKER_VERSION = 2
"""Bump when ``make_embedding``'s result changes for the same rig: it keys the cache."""

UNSTABLE_MM = 3.0
"""A landmark whose views' points lie further than this (median, mm) from the fused point goes in
``unstable``."""
FINGERPRINT_TOLERANCE_M = 1e-4
"""A stored embedding belongs to a rig when its points on that rig's neutral lie within this of
the stored ``neutral_points`` (0.1 mm: float32 rounding passes, another rig or identity fails)."""
WEIGHT_TOLERANCE = 1e-6
IRIS_IDS = np.arange(468, LANDMARK_COUNT)

Detector = Callable[[np.ndarray], "Landmarks | None"]
"""A landmark detector: a colour image (H, W, 3) uint8 RGB -> one face's landmarks or None."""

DATA_DIR = Path(__file__).resolve().parent / "data"


def shipped_path(rig: Rig) -> Path | None:
    """The project's own embedding file for the rigs it knows, or None: the default rig, and the
    ICT kit's face and whole-head imports (``rig.meta`` name and part)."""
    name = str(rig.meta.get("name", ""))
    if name == "torchface-default":
        return DATA_DIR / "torchface-default.npz"
    if name == "ict-facekit" and rig.meta.get("part") in ("face", "whole_head"):
        return DATA_DIR / f"ict-facekit-{rig.meta['part']}.npz"
    return None


class EmbeddingError(TorchfaceError):
    """A landmark embedding cannot be made, or its file is bad or belongs to another rig."""


@dataclass(frozen=True)
class View:
    """A camera view of the rig's face: the head turned by ``yaw_deg`` about its vertical axis
    (positive: towards the subject's left) then ``pitch_deg`` about its left axis (positive:
    chin down), at ``distance_m`` from the camera."""

    yaw_deg: float
    pitch_deg: float = 0.0
    distance_m: float = 0.6


DEFAULT_VIEWS = (
    View(0.0, 0.0),
    View(-12.0, 0.0),
    View(12.0, 0.0),
    View(-24.0, 0.0),
    View(24.0, 0.0),
    View(0.0, -10.0),
    View(0.0, 10.0),
)
"""Frontal, two turns each way and a nod each way: wide enough that silhouette points move,
small enough that MediaPipe sees every inner-face landmark in every view."""


@dataclass(frozen=True)
class MadeEmbedding:
    """What ``make_embedding`` measured beside the embedding.

    neutral_points: (K, 3) the fused points on the rig's neutral (model frame, metres)
    spread_mm: (K,) median distance of the views' points from the fused point
    views_used: (K,) how many views placed the landmark on the surface
    view_points: (n_views, L, 3) each view's back-projected points (NaN: not detected/no hit)
    seconds: time to make (render + detect + back-project + fuse)
    """

    embedding: LandmarkEmbedding
    neutral_points: np.ndarray
    spread_mm: np.ndarray
    views_used: np.ndarray
    view_points: np.ndarray
    views: tuple[View, ...]
    seconds: float
    meta: dict[str, Any] = field(default_factory=dict)


# --------------------------------------------------------------------------- camera
def face_centre(rig: Rig) -> np.ndarray:
    """(3,) the centre the views turn about: the middle of the face region's bounding box
    (of the whole neutral when the rig has no ``face`` region)."""
    V = rig.neutral.detach().cpu().double().numpy()
    mask = rig.regions.get("face")
    pts = V[mask.cpu().numpy()] if mask is not None and bool(mask.any()) else V
    return 0.5 * (pts.min(axis=0) + pts.max(axis=0))


def view_pose(view: View, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_head`` (R (3, 3), t (3,)) of ``view``: the face centre on the optical axis.

    Model frame y up, z out of the face; camera OpenCV (y down, z forward): a half turn about x
    faces the model to the camera (as ``geometry.transforms.look_at_head``).
    """
    flip = np.diag([1.0, -1.0, -1.0])
    yaw = rodrigues(np.array([0.0, math.radians(view.yaw_deg), 0.0]))
    pitch = rodrigues(np.array([math.radians(view.pitch_deg), 0.0, 0.0]))
    R = flip @ pitch @ yaw
    t = np.array([0.0, 0.0, view.distance_m]) - R @ centre
    return R, t


# ---------------------------------------------------------------------- appearance
SKIN = (200, 154, 128)
SCLERA = (235, 232, 226)
IRIS = (70, 50, 35)
PUPIL = (10, 10, 10)
HIDDEN_PARTS = ("lacrimal_fluid", "eye_blend", "eye_occlusion", "eyelashes")
"""Region name prefixes of see-through parts (ICT's whole head) left out of the renders: drawn
opaque, its lash cards read as a dark band under each eye and its tear films hide the eyes."""


def vertex_colours(rig: Rig) -> np.ndarray:
    """(V, 3) uint8 for a rig without a texture: skin; on eyeballs a white sclera with a dark
    iris and pupil around the ball's forward pole (model +z). For rigs that name neither a
    texture nor their Multi-PIE landmarks (``drawn_mesh`` prefers both).

    Brows stay skin-coloured: rigs mark them by broad regions (ICT: skin within 1 cm of its brow
    landmarks), and a dark blob that size pulls MediaPipe's brow points to its middle; the brow
    ridge's shading is what it reads on an untextured face.
    """
    V = rig.neutral.detach().cpu().double().numpy()
    col = np.tile(np.array(SKIN, dtype=np.uint8), (len(V), 1))
    for side in ("left", "right"):
        mask = rig.regions.get(f"eyeball_{side}")
        if mask is None or not bool(mask.any()):
            continue
        idx = np.flatnonzero(mask.cpu().numpy())
        ball = V[idx]
        c = ball.mean(axis=0)
        r = float(np.linalg.norm(ball - c, axis=1).max())
        # angle from the forward axis through the ball's centre
        d = ball - c
        ang = np.degrees(np.arccos(np.clip(d[:, 2] / np.maximum(np.linalg.norm(d, axis=1), 1e-12), -1, 1)))
        col[idx] = SCLERA
        col[idx[ang < 32.0]] = IRIS  # an iris ~12 mm across on a 12 mm-radius ball
        col[idx[ang < 13.0]] = PUPIL
        log.debug("eyeball %s: radius %.1f mm", side, r * 1e3)
    return col


def render_triangles(rig: Rig) -> np.ndarray:
    """(F', 3) the triangles drawn: all but those of see-through parts (``HIDDEN_PARTS``)."""
    F = rig.triangles.cpu().numpy().astype(np.int64)
    hidden = np.zeros(rig.num_vertices, dtype=bool)
    for name, mask in rig.regions.items():
        if name.startswith(HIDDEN_PARTS):
            hidden |= mask.cpu().numpy()
    return F[~hidden[F].any(axis=1)]


def landmark_surfaces(rig: Rig) -> tuple[np.ndarray, np.ndarray | None]:
    """Triangles the face-mesh landmarks (0-467) and the irises (468-477) may sit on.

    The face mesh: the ``face`` region's triangles (all triangles when there is none). The irises:
    the eyeballs' (``eyeball_left/right``); None when the rig has no eyeballs (then the irises
    are not embedded: through a face mask's eye holes there is nothing to sit on).
    """
    F = rig.triangles.cpu().numpy().astype(np.int64)

    def inside(mask: np.ndarray) -> np.ndarray:
        return F[mask[F].all(axis=1)]

    face = rig.regions.get("face")
    skin = inside(face.cpu().numpy()) if face is not None and bool(face.any()) else F
    balls = np.zeros(rig.num_vertices, dtype=bool)
    for side in ("left", "right"):
        m = rig.regions.get(f"eyeball_{side}")
        if m is not None:
            balls |= m.cpu().numpy()
    iris = inside(balls) if balls.any() else None
    return skin, (iris if iris is not None and len(iris) else None)


@dataclass(frozen=True)
class DrawnMesh:
    """What the renders draw, in the model frame: the rig's vertices first (indices < V mean the
    rig's), then any parts the appearance adds (eyeballs, a mouth interior).

    vertices: (N, 3); triangles: (G, 3); colours: (N, 3) uint8 linear vertex colours, or None
    when the rig's own texture is drawn; appearance: "texture", "procedural" or "plain"
    """

    vertices: np.ndarray
    triangles: np.ndarray
    colours: np.ndarray | None
    appearance: str


def drawn_mesh(rig: Rig) -> DrawnMesh:
    """The rig's neutral as the renders draw it: with its texture when it has one; else the
    synthetic takes' procedural look (``torchface.synth.appearance``: lips, brows, lash lines,
    eyeballs and a mouth interior in the skin's openings) where the rig names its Multi-PIE 68
    landmarks, so that the detector reads the same face in the renders as in those takes; else
    the plain ``vertex_colours``. See-through parts (``HIDDEN_PARTS``) are left out."""
    V = rig.neutral.detach().cpu().double().numpy()
    F = render_triangles(rig)
    if rig.texture is not None and rig.uvs is not None:
        return DrawnMesh(V, F, None, "texture")
    from torchface.synth.appearance import AppearanceError, procedural_look

    try:
        look = procedural_look(rig)
    except AppearanceError as e:
        log.debug("plain appearance: %s", e)
        return DrawnMesh(V, F, vertex_colours(rig), "plain")
    balls = np.zeros(len(V), dtype=bool)
    for side in ("left", "right"):
        m = rig.regions.get(f"eyeball_{side}")
        if m is not None:
            balls |= m.cpu().numpy()
    if balls.any():
        # the rig has eyes of its own (ICT's whole head: eyeballs, mouth socket, teeth): the
        # look's added parts would sit in front of them; its skin colours, the rig's own eyes
        cols = look.linear_colors(look.colors)
        cols[balls] = look.linear_colors(vertex_colours(rig)[balls])
        return DrawnMesh(V, F, cols, "procedural")
    verts = np.concatenate([V, look.extra_vertices])
    tris = np.concatenate([F, look.extra_triangles + len(V)])
    cols = look.linear_colors(np.concatenate([look.colors, look.extra_colors]))
    return DrawnMesh(verts, tris.astype(np.int64), cols, "procedural")


def render_views(
    rig: Rig, views: Sequence[View], intrinsics: Intrinsics | None = None, mesh: DrawnMesh | None = None
) -> list[np.ndarray]:
    """The rig's neutral seen in each view: (H, W, 3) uint8 RGB images (needs ``render``)."""
    from torchface.render.offscreen import Renderer

    K = intrinsics or Intrinsics.kinect_v1()
    mesh = mesh or drawn_mesh(rig)
    centre = face_centre(rig)
    textured = mesh.colours is None
    images = []
    with Renderer(K, background=(40, 40, 40)) as r:
        for view in views:
            R, t = view_pose(view, centre)
            cam = mesh.vertices @ R.T + t
            out = r.render_mesh(
                cam.astype(np.float32),
                mesh.triangles,
                uvs=rig.uvs if textured else None,
                texture=rig.texture if textured else None,
                vertex_colors=mesh.colours,
                color=(1.0, 1.0, 1.0),
            )
            if out.color is None:  # pyrender gives colour unless asked for depth only
                raise EmbeddingError("render_views: the renderer returned no colour image")
            images.append(out.color)
    return images


# ---------------------------------------------------------------------------- making
def back_project(
    pixels: np.ndarray,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    vertices: np.ndarray,
    triangles: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Model-frame surface points under ``pixels`` (N, 2): points (N, 3) (NaN where a ray meets
    nothing) and the hit triangles (N,) (positions into ``triangles``; -1 = none).

    The mesh (model-frame ``vertices`` (V, 3), ``triangles`` (F, 3)) is seen at ``cam_from_head``
    = (R, t); a hit's barycentric point on the model-frame triangle is the same surface point.
    """
    cam = vertices @ R.T + t
    hit = raycast(pixels, K, cam, triangles)
    out = np.full((len(pixels), 3), np.nan)
    ok = hit.triangle >= 0
    out[ok] = np.einsum("nj,njc->nc", hit.bary[ok], vertices[triangles[hit.triangle[ok]]])
    return out, hit.triangle


FRONT_LAYER_M = 0.02
"""Skin vertices within this depth of the nearest candidate count as the visible front layer."""
EDGE_RADIUS_PX = 4.0


def nearest_edge_points(
    pixels: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray, vertices: np.ndarray, skin: np.ndarray
) -> np.ndarray:
    """For pixels whose ray passes through an opening of the skin (between closed lips, into the
    eye's fissure): the skin vertex that projects nearest to the pixel (within ``EDGE_RADIUS_PX``,
    of the front layer) -> (N, 3) model-frame points, NaN where none is near.

    A contour landmark of a closed mouth or of a lid lies on the opening's edge; the ray through
    the gap meets the mouth's or the eye's inside, millimetres to centimetres behind it.
    """
    idx = np.unique(skin)
    cam = vertices[idx] @ R.T + t
    uv = cam[:, :2] / cam[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    out = np.full((len(pixels), 3), np.nan)
    for n, p in enumerate(pixels):
        d = np.linalg.norm(uv - p, axis=1)
        near = np.flatnonzero(d <= EDGE_RADIUS_PX)
        if not len(near):
            continue
        front = near[cam[near, 2] <= cam[near, 2].min() + FRONT_LAYER_M]
        out[n] = vertices[idx[front[np.argmin(d[front])]]]
    return out


def view_points_for(
    lm: Landmarks,
    K: np.ndarray,
    R: np.ndarray,
    t: np.ndarray,
    vertices: np.ndarray,
    drawn: np.ndarray,
    skin: np.ndarray,
    iris: np.ndarray | None,
) -> np.ndarray:
    """One view's (L, 3) model-frame points of the detected landmarks ``lm`` (NaN: none).

    Face-mesh landmarks whose ray meets the skin keep that point; those whose ray meets another
    part (an eyeball, the mouth's inside) or nothing take the nearest skin edge
    (``nearest_edge_points``). Irises keep a hit on an eyeball only (a lid in front: none).
    Points of confidence 0 (the runtime's mark for a point outside the image) are none.
    """
    pts, hit = back_project(lm.points, K, R, t, vertices, drawn)
    key = lambda F: {tuple(sorted(f)) for f in F.tolist()}
    skin_set = key(skin)
    iris_set = key(iris) if iris is not None else set()
    hit_key = [tuple(sorted(drawn[h].tolist())) if h >= 0 else None for h in hit]
    on_skin = np.array([k is not None and k in skin_set for k in hit_key])
    on_ball = np.array([k is not None and k in iris_set for k in hit_key])
    is_iris = np.arange(LANDMARK_COUNT) >= IRIS_IDS[0]
    out = np.full_like(pts, np.nan)
    out[on_skin & ~is_iris] = pts[on_skin & ~is_iris]
    out[on_ball & is_iris] = pts[on_ball & is_iris]
    redo = np.flatnonzero(~on_skin & ~is_iris)
    if len(redo):
        out[redo] = nearest_edge_points(lm.points[redo], K, R, t, vertices, skin)
    # a point the detector has no pixels for (outside the image: confidence 0) is its guess
    out[lm.confidence <= 0.0] = np.nan
    return out


def fuse(view_points: np.ndarray, min_views: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per landmark, the views' points (n_views, L, 3) -> fused (L, 3), spread (L,) metres,
    views used (L,); fused is NaN where fewer than ``min_views`` views have a point.

    Fused: the per-coordinate median; spread: the median distance of the views' points from it.
    Both robust to a view or two whose ray grazes past the landmark's surface (the nose tip in a
    turned view lands on the cheek behind it, centimetres away).
    """
    ok = np.isfinite(view_points).all(axis=2)  # (n, L)
    used = ok.sum(axis=0)
    fused = np.full(view_points.shape[1:], np.nan)
    spread = np.full(view_points.shape[1], np.nan)
    for i in np.flatnonzero(used >= min_views):
        p = view_points[ok[:, i], i]
        fused[i] = np.median(p, axis=0)
        spread[i] = float(np.median(np.linalg.norm(p - fused[i], axis=1)))
    return fused, spread, used


def make_embedding(
    rig: Rig,
    detect: Detector,
    views: Sequence[View] | None = None,
    *,
    intrinsics: Intrinsics | None = None,
    images: Sequence[np.ndarray] | None = None,
    min_views: int = 2,
) -> MadeEmbedding:
    """Measure where ``detect``'s landmarks sit on ``rig``'s neutral (module docstring).

    detect: rgb (H, W, 3) uint8 -> ``Landmarks`` or None (MediaPipe's ``Landmarker.detect``)
    views: the views to render and fuse (at least ``min_views``; default ``DEFAULT_VIEWS``)
    images: the views' images when already rendered (tests inject them; default: render)
    returns: ``MadeEmbedding``; ``EmbeddingError`` when fewer than ``min_views`` views find a face
    """
    t0 = time.perf_counter()
    views = tuple(DEFAULT_VIEWS if views is None else views)
    K = intrinsics or Intrinsics.kinect_v1()
    Km = K.K(torch.float64).numpy()
    drawn = drawn_mesh(rig)
    if images is None:
        images = render_views(rig, views, K, drawn)
    if len(images) != len(views):
        raise EmbeddingError(f"make_embedding: {len(images)} images for {len(views)} views")
    V = rig.neutral.detach().cpu().double().numpy()
    skin, iris = landmark_surfaces(rig)
    centre = face_centre(rig)
    name = rig.meta.get("name", "rig")
    view_points = np.full((len(views), LANDMARK_COUNT, 3), np.nan)
    found = 0
    for i, (view, img) in enumerate(zip(views, images)):
        lm = detect(np.ascontiguousarray(img))
        if lm is None:
            log.warning("%s: no face found in view yaw %+.0f pitch %+.0f", name, view.yaw_deg, view.pitch_deg)
            continue
        found += 1
        R, t = view_pose(view, centre)
        view_points[i] = view_points_for(lm, Km, R, t, drawn.vertices, drawn.triangles, skin, iris)
    if found < min_views:
        raise EmbeddingError(
            f"{name}: the landmark detector found a face in {found} of {len(views)} renders "
            f"(need {min_views}); does the rig render as a face (texture, model frame y up, +z out)?"
        )
    fused, spread, used = fuse(view_points, min_views)
    ids_all = np.arange(LANDMARK_COUNT)
    keep = np.isfinite(fused).all(axis=1)
    if iris is None:
        keep &= ids_all < IRIS_IDS[0]
    ids = ids_all[keep]
    tri = np.zeros((len(ids), 3), dtype=np.int64)
    bary = np.zeros((len(ids), 3))
    for surface, sel in ((skin, ids < IRIS_IDS[0]), (iris, ids >= IRIS_IDS[0])):
        if surface is None or not sel.any():
            continue
        snap = closest_points(fused[ids[sel]], V, surface)
        tri[sel] = surface[snap.triangle]
        bary[sel] = snap.bary
    emb0 = LandmarkEmbedding(ids=ids, vertices=tri, weights=bary)
    points = emb0.points(V)
    spread_k = spread[ids]
    groups = groups_for(ids)
    unstable = np.flatnonzero(spread_k * 1e3 > UNSTABLE_MM)
    if len(unstable):
        groups["unstable"] = unstable.astype(np.int64)
    emb = LandmarkEmbedding(ids=ids, vertices=tri, weights=bary, groups=groups)
    seconds = time.perf_counter() - t0
    log.info(
        "%s: landmark embedding of %d landmarks from %d of %d views in %.1f s (%d unstable > %.0f mm)",
        name, len(ids), found, len(views), seconds, len(unstable), UNSTABLE_MM,
    )  # fmt: skip
    meta = {
        "rig_name": name,
        "rig_hash": rig_hash(rig),
        "maker_version": MAKER_VERSION,
        "views": [[v.yaw_deg, v.pitch_deg, v.distance_m] for v in views],
        "views_with_face": found,
        "intrinsics": [K.width, K.height, K.fx, K.fy, K.cx, K.cy],
        "appearance": drawn.appearance,
        "seconds": round(seconds, 3),
    }
    return MadeEmbedding(emb, points, spread_k * 1e3, used[ids], view_points, views, seconds, meta)


# --------------------------------------------------------------------------- storage
def rig_hash(rig: Rig) -> str:
    """Content hash of what an embedding depends on: the neutral (float32), the triangles and
    the texture, and the maker's version."""
    h = hashlib.sha256(f"embedding-maker-{MAKER_VERSION}".encode())
    h.update(np.ascontiguousarray(rig.neutral.detach().cpu().numpy(), dtype=np.float32).tobytes())
    h.update(np.ascontiguousarray(rig.triangles.cpu().numpy(), dtype=np.int64).tobytes())
    if rig.texture is not None:
        h.update(np.ascontiguousarray(rig.texture.cpu().numpy()).tobytes())
    return h.hexdigest()[:32]


def save_embedding(made: MadeEmbedding, path: str | os.PathLike[str]) -> Path:
    """Write ``made`` to ``path`` (.npz) atomically; returns the path."""
    path = Path(path)
    emb = made.embedding
    arrays: dict[str, np.ndarray] = {
        "format": np.array(EMBEDDING_FORMAT),
        "version": np.array(EMBEDDING_VERSION),
        "ids": emb.ids.astype(np.int64),
        "vertices": emb.vertices.astype(np.int64),
        "weights": emb.weights.astype(np.float64),
        "neutral_points": np.asarray(made.neutral_points, dtype=np.float64),
        "spread_mm": np.asarray(made.spread_mm, dtype=np.float64),
        "group_names": np.array(json.dumps(list(emb.groups))),
        "meta": np.array(json.dumps(made.meta)),
    }
    for g, pos in emb.groups.items():
        arrays[f"group/{g}"] = np.asarray(pos, dtype=np.int64)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    return path


_LIMITS = NpzLimits(max_array_bytes=16 << 20, max_total_bytes=64 << 20)


def load_embedding(path: str | os.PathLike[str], rig: Rig | None = None) -> MadeEmbedding:
    """Read a file ``save_embedding`` wrote; ``EmbeddingError`` naming the file and field.

    With ``rig``: also that it is this rig's (vertex indices in range, its points on the rig's
    neutral where the file says they are).
    """
    path = Path(path)
    with NpzReader(path, EmbeddingError, _LIMITS, "landmark embedding file") as z:
        for key in ("format", "version", "ids", "vertices", "weights", "neutral_points", "group_names"):
            if key not in z:
                z.fail(f"landmark embedding file lacks the field {key!r}")
        fmt = z.string("format", max_chars=256)
        if fmt != EMBEDDING_FORMAT:
            z.fail(f"not a landmark embedding (format {fmt!r}, expected {EMBEDDING_FORMAT!r})", "format")
        version = z.integer("version")
        if version != EMBEDDING_VERSION:
            z.fail(
                f"version {version} is not supported (this torchface reads {EMBEDDING_VERSION})", "version"
            )
        K = z.check("ids", "iu", ndim=1).shape[0]
        if K == 0 or K > LANDMARK_COUNT:
            z.fail(f"{K} landmarks; expected 1 to {LANDMARK_COUNT}", "ids")
        ids = z.array("ids").astype(np.int64)
        if ids.min() < 0 or ids.max() >= LANDMARK_COUNT or len(np.unique(ids)) != K:
            z.fail(f"landmark ids must be distinct, in [0, {LANDMARK_COUNT})", "ids")
        vertices = z.array("vertices", "iu", shape=(K, 3)).astype(np.int64)
        if vertices.min() < 0:
            z.fail(f"negative vertex index {int(vertices.min())}", "vertices")
        weights = z.array("weights", "f", shape=(K, 3)).astype(np.float64)
        if not np.isfinite(weights).all() or (weights < -WEIGHT_TOLERANCE).any():
            z.fail("barycentric weights must be finite and non-negative", "weights")
        row = np.abs(weights.sum(axis=1) - 1.0)
        if (row > WEIGHT_TOLERANCE).any():
            k = int(np.argmax(row))
            z.fail(f"barycentric weights of row {k} sum to {weights[k].sum():.6g}, not 1", "weights")
        neutral_points = z.array("neutral_points", "f", shape=(K, 3)).astype(np.float64)
        spread = (
            z.array("spread_mm", "f", shape=(K,)).astype(np.float64)
            if "spread_mm" in z
            else np.full(K, np.nan)
        )
        names = z.json("group_names")
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            z.fail("expected a JSON list of group names", "group_names")
        groups: dict[str, np.ndarray] = {}
        for g in names:
            key = f"group/{g}"
            if key not in z:
                z.fail(f"group {g!r} is listed but its field {key!r} is missing", "group_names")
            pos = z.array(key, "iu", ndim=1).astype(np.int64)
            if len(pos) and (pos.min() < 0 or pos.max() >= K):
                z.fail(f"positions must lie in [0, {K})", key)
            groups[g] = pos
        meta = z.json("meta") if "meta" in z else {}
        if not isinstance(meta, dict):
            z.fail("expected a JSON object", "meta")
    emb = LandmarkEmbedding(ids=ids, vertices=vertices, weights=weights, groups=groups)
    made = MadeEmbedding(
        emb, neutral_points, spread, np.zeros(K, np.int64), np.zeros((0, LANDMARK_COUNT, 3)), (), 0.0, meta
    )
    if rig is not None:
        check_for_rig(made, rig, path)
    return made


def check_for_rig(made: MadeEmbedding, rig: Rig, source: str | os.PathLike[str] = "embedding") -> None:
    """``EmbeddingError`` naming ``source`` unless ``made`` is an embedding of ``rig``."""
    emb = made.embedding
    Vn = rig.num_vertices
    if int(emb.vertices.max()) >= Vn:
        raise EmbeddingError(
            f"{source}: field 'vertices': index {int(emb.vertices.max())} outside the rig's "
            f"{Vn} vertices ({rig.meta.get('name', 'rig')}): made for another rig"
        )
    pts = emb.points(rig.neutral.detach().cpu().double().numpy())
    err = np.linalg.norm(pts - made.neutral_points, axis=1)
    if float(err.max()) > FINGERPRINT_TOLERANCE_M:
        k = int(np.argmax(err))
        raise EmbeddingError(
            f"{source}: field 'neutral_points': landmark {int(emb.ids[k])} lies {err[k] * 1e3:.2f} mm "
            f"from where the file says on this rig's neutral ({rig.meta.get('name', 'rig')}): "
            "made for another rig (or another identity)"
        )


def beside_path(rig_path: str | os.PathLike[str]) -> Path:
    """``RIG.landmarks.npz`` for the rig file ``RIG.npz``."""
    p = Path(rig_path)
    return p.with_name(p.stem + ".landmarks.npz")


def cache_dir() -> Path:
    root = os.environ.get("TORCHFACE_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "torchface"
    )
    return Path(root) / "landmark-embeddings"


def find_embedding(rig: Rig) -> tuple[MadeEmbedding, Path] | None:
    """The stored embedding of ``rig`` (beside its file, shipped, cached) or None.

    A file that is there but bad or another rig's raises, except in the cache (a stale cache
    entry is logged and skipped: it is made again).
    """
    src = rig.meta.get("source_file")
    if src:
        p = beside_path(src)
        if p.is_file():
            return load_embedding(p, rig), p
    p_shipped = shipped_path(rig)
    if p_shipped is not None and p_shipped.is_file():
        p = p_shipped
        try:
            return load_embedding(p, rig), p
        except EmbeddingError as e:  # a user rig named like a project rig (another identity)
            log.info("not the project's embedding: %s", e)
    p = cache_dir() / f"{rig_hash(rig)}.npz"
    if p.is_file():
        try:
            return load_embedding(p, rig), p
        except EmbeddingError as e:
            log.warning("landmark embedding cache entry unusable, making it again: %s", e)
    return None


def embedding_for(rig: Rig, detect: Detector | None = None, *, make: bool = True) -> LandmarkEmbedding:
    """The landmark embedding of ``rig``: stored (beside the rig, shipped, cached) or made now.

    detect: the detector to make one with (default: the landmark runtime's, ``open_landmarker``)
    make: False: only a stored one (``EmbeddingError`` when there is none), never the seconds of
        renders and detections that making takes (a live tracker's first frame)
    """
    found = find_embedding(rig)
    if found is not None:
        return found[0].embedding
    if not make:
        raise EmbeddingError(
            f"{rig.meta.get('source_file') or rig.meta.get('name', 'rig')}: no stored landmark embedding "
            "(make one with 'torchface-train embed --rig RIG')"
        )
    if detect is None:
        detect = default_detector()
    made = make_embedding(rig, detect)
    p = cache_dir() / f"{rig_hash(rig)}.npz"
    try:
        save_embedding(made, p)
    except OSError as e:  # read-only home: the embedding still works this run
        log.warning("could not write the landmark embedding cache %s: %s", p, e)
    return made.embedding


def restricted_to(made: MadeEmbedding, num_vertices: int) -> MadeEmbedding:
    """The rows of ``made`` whose triangles use vertices below ``num_vertices`` only (groups
    renumbered): the embedding of a rig that is a prefix of ``made``'s (ICT's face part of the
    whole head, whose skin vertices come first)."""
    keep = np.asarray((made.embedding.vertices < num_vertices).all(axis=1))
    where = np.cumsum(keep) - 1
    e = made.embedding
    groups = {g: where[pos[keep[pos]]] for g, pos in e.groups.items() if keep[pos].any()}
    emb = LandmarkEmbedding(e.ids[keep], e.vertices[keep], e.weights[keep], groups)
    view_points = made.view_points
    return MadeEmbedding(
        emb,
        made.neutral_points[keep],
        made.spread_mm[keep],
        made.views_used[keep],
        view_points,
        made.views,
        made.seconds,
        {**made.meta, "restricted_to_vertices": int(num_vertices)},
    )


def detector_from_spec(spec: str | None) -> Detector:
    """A detector from ``MODULE:FACTORY`` (``FACTORY()`` returns the callable; for tools that
    make embeddings with another detector), or the runtime's (``default_detector``) for None."""
    if not spec:
        return default_detector()
    import importlib

    module, _, attr = spec.partition(":")
    if not module or not attr:
        raise EmbeddingError(f"detector {spec!r}: expected MODULE:FACTORY")
    try:
        factory = getattr(importlib.import_module(module), attr)
    except (ImportError, AttributeError) as e:
        raise EmbeddingError(f"detector {spec!r}: {e}") from e
    det = factory()
    if not callable(det):
        raise EmbeddingError(f"detector {spec!r}: {attr}() returned {type(det).__name__}, not a callable")
    return det  # type: ignore[no-any-return]


def default_detector() -> Detector:
    """The landmark runtime's full-frame detector; ``EmbeddingError`` saying what to install."""
    from torchface.landmarks.landmarker import open_landmarker

    return open_landmarker().detect
