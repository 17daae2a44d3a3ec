"""A procedural face appearance for rigs without an albedo, so that a learned landmark model reads
synthetic renders as faces (``SynthConfig(appearance=...)``).

A rig such as the ICT face skin renders as one uniform colour with holes where the eyes and the
mouth open; a landmark model (MediaPipe's) needs lips, brows, lash lines, dark irises and a dark
mouth to place its points. ``procedural_look(rig, appearance)`` builds, from what the rig knows:

- a per-vertex albedo of the skin, painted on the rig's neutral from its Multi-PIE 68 landmarks
  (``mp68_00`` ... ``mp68_67``, as ``torchface.io.ict`` names them): lips inside the outer lip
  contour (48-59), brows along 17-21 / 22-26 (thicker at the inner end), dark lash lines on the
  upper lid margins (36-39, 42-45) and fainter ones on the lower, a lid crease, nostrils, cheek
  blush and a low-frequency variation of the skin tone. The colours ride on the vertices, so
  they follow every expression (a closing lid carries its lash line down);
- eyeballs where the skin has an eye opening: a sphere per eye fitted to the opening's boundary
  loop and recessed behind it (white sclera, coloured iris, black pupil, a darker limbal ring),
  turned by the take's ``eyeLook*`` weights (``gaze_directions``). A closed lid covers it, so an
  open and a closed eye render differently;
- a dark mouth interior where the skin has a mouth opening: an ellipsoid behind the inner lips.

The eyeballs and the mouth interior are rigid in the head frame. They are drawn in colour, and
in depth only when asked (``render(solid=True)``, ``SynthConfig(solid_look=True)``): the tracked
rig does not have them, so by default the depth stays the bare rig's (holes at the eyes and the
mouth, as before) and figures stay comparable with earlier benchmarks. In depth they change
little (bench/landmarks_track.py's ``ict-solid`` set: eyeBlink correlation 0.90 vs 0.88 on the
exact ICT rig's three rom segments, 0.51 / 0.69 vs 0.49 / 0.61 on the wink take).

``person_appearance(seed)`` draws a synthetic person's colours: skin tone from light to dark, lip
and brow colours that go with it, iris colour, the amount of tone variation.

Frames and units: the rig's model frame (x subject-left, y up, z out of the face), metres.
Colours are albedos in [0, 1] RGB; ``FaceLook`` holds them as uint8 per vertex.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig

if TYPE_CHECKING:
    from torchface.render.offscreen import Renderer

__all__ = [
    "Appearance",
    "AppearanceError",
    "FaceLook",
    "gaze_directions",
    "LookRender",
    "person_appearance",
    "procedural_look",
]

RGB = tuple[float, float, float]

# Multi-PIE 68 (0-based; sides are the subject's own, as in torchface.io.ict)
_BROW_RIGHT: tuple[int, ...] = (17, 18, 19, 20, 21)  # outer -> inner
_BROW_LEFT = (26, 25, 24, 23, 22)  # outer -> inner
_UPPER_LID_RIGHT: tuple[int, ...] = (36, 37, 38, 39)
_LOWER_LID_RIGHT: tuple[int, ...] = (39, 40, 41, 36)
_UPPER_LID_LEFT = (42, 43, 44, 45)
_LOWER_LID_LEFT = (45, 46, 47, 42)
_EYE_RIGHT = (36, 37, 38, 39, 40, 41)
_EYE_LEFT = (42, 43, 44, 45, 46, 47)
_LIP_OUTER = tuple(range(48, 60))
_LIP_INNER = tuple(range(60, 68))
_REQUIRED = tuple(range(17, 68))

EYEBALL_RADIUS_M = 0.012
EYEBALL_RECESS_M = 0.0008  # behind the opening's rim: a closing lid passes in front of it
PUPIL_RAD = 0.12  # angular radius on the eyeball (0.12 rad x 12 mm = 1.4 mm)
IRIS_RAD = 0.50  # 6 mm
GAZE_YAW_DEG = 35.0  # eyeLookOut / eyeLookIn = 1
GAZE_PITCH_DEG = 25.0  # eyeLookUp / eyeLookDown = 1


class AppearanceError(TorchfaceError):
    """A rig lacks what the procedural appearance needs, or a colour is out of range."""


@dataclass(frozen=True)
class Appearance:
    """One person's colours (RGB albedo in [0, 1]) and how much the skin tone varies."""

    skin: RGB = (0.72, 0.52, 0.42)
    lips: RGB = (0.55, 0.25, 0.25)
    brows: RGB = (0.18, 0.12, 0.09)
    lashes: RGB = (0.06, 0.04, 0.04)
    iris: RGB = (0.30, 0.19, 0.10)
    sclera: RGB = (0.86, 0.84, 0.80)
    mouth: RGB = (0.16, 0.05, 0.05)
    blush: float = 0.25  # how far the cheeks go towards red
    variation: float = 0.06  # relative amplitude of the low-frequency tone variation
    seed: int = 0  # of the tone variation's pattern

    def __post_init__(self) -> None:
        for name in ("skin", "lips", "brows", "lashes", "iris", "sclera", "mouth"):
            c = getattr(self, name)
            if len(c) != 3 or not all(0.0 <= float(x) <= 1.0 for x in c):
                raise AppearanceError(f"appearance.{name}: expected 3 values in [0, 1], got {c!r}")
        for name in ("blush", "variation"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise AppearanceError(
                    f"appearance.{name}: expected a value in [0, 1], got {getattr(self, name)}"
                )


def person_appearance(seed: int) -> Appearance:
    """A synthetic person's colours, drawn from ``seed``: skin from light to dark, lips a darker,
    redder version of the skin, brows dark brown to black (sometimes fair), iris brown, hazel,
    green or blue. ``seed=0`` is the default ``Appearance()``."""
    if seed == 0:
        return Appearance()
    rng = np.random.default_rng(seed)
    # skin along a light -> dark line of albedos (roughly the spread of measured skin reflectances)
    light, dark = np.array([0.80, 0.62, 0.52]), np.array([0.36, 0.22, 0.15])
    tone = rng.uniform(0.0, 1.0)
    skin = (1 - tone) * light + tone * dark
    skin = skin * rng.uniform(0.95, 1.05, 3)
    lips = skin * np.array([0.80, 0.50, 0.52]) * rng.uniform(0.85, 1.05)
    brow = np.array([0.16, 0.11, 0.08]) * rng.uniform(0.5, 1.3)
    if tone < 0.3 and rng.uniform() < 0.3:  # fair brows on light skin
        brow = np.array([0.45, 0.34, 0.22])
    # brows are darker than the skin around them, or a landmark model cannot see them
    brow = np.minimum(brow, 0.6 * skin)
    irises = np.array([[0.28, 0.17, 0.08], [0.36, 0.28, 0.14], [0.22, 0.32, 0.20], [0.25, 0.36, 0.50]])
    iris = irises[rng.choice(4, p=[0.5, 0.2, 0.1, 0.2])] * rng.uniform(0.8, 1.1)
    return Appearance(
        skin=_rgb(skin),
        lips=_rgb(lips),
        brows=_rgb(brow),
        iris=_rgb(iris),
        blush=float(rng.uniform(0.1, 0.35)),
        variation=float(rng.uniform(0.03, 0.09)),
        seed=int(seed),
    )


def _rgb(c: np.ndarray) -> RGB:
    a = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class FaceLook:
    """What ``procedural_look`` built for one rig: the skin's per-vertex albedo and the rigid parts
    drawn with it.

    colors: (V, 3) uint8 albedo of the rig's vertices (sRGB, as a texture holds it)
    regions: name -> (V,) float weight in [0, 1] of each painted region (``lips``, ``brows``,
        ``lashes``), for checks and figures
    eye_centres: (E, 3) eyeball centres, head frame (E = 0 when the skin has no eye openings);
        eye_sides: the side of each ("left" / "right", the subject's)
    extra_vertices: (X, 3) eyeballs then mouth interior, head frame; extra_triangles: (G, 3)
        into them; extra_colors: (X, 3) uint8 (the eyeballs' with the gaze straight ahead)
    eyeball_vertices: (E,) number of vertices per eyeball (they come first in ``extra_*``)
    """

    appearance: Appearance
    colors: np.ndarray
    regions: dict[str, np.ndarray]
    eye_centres: np.ndarray
    eye_sides: tuple[str, ...]
    extra_vertices: np.ndarray
    extra_triangles: np.ndarray
    extra_colors: np.ndarray
    eyeball_vertices: int = 0
    _sphere: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)), repr=False)

    def extra_colors_for(self, gaze: np.ndarray | None) -> np.ndarray:
        """(X, 3) uint8 colours of the rigid parts with each eyeball looking along ``gaze``
        (E, 3) unit vectors in the head frame (None: straight ahead, +z)."""
        if gaze is None or not len(self.eye_centres):
            return self.extra_colors
        gaze = np.asarray(gaze, dtype=np.float64)
        if gaze.shape != self.eye_centres.shape:
            raise AppearanceError(f"gaze: expected shape {self.eye_centres.shape}, got {gaze.shape}")
        out = self.extra_colors.copy()
        n = self.eyeball_vertices
        for e in range(len(self.eye_centres)):
            out[e * n : (e + 1) * n] = _eyeball_colors(self._sphere, gaze[e], self.appearance)
        return out

    def mesh(
        self, rig: Rig, vertices: Tensor | np.ndarray, gaze: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The skin posed as ``vertices`` (V, 3) plus the rigid parts, in the head frame:
        (vertices (V + X, 3), triangles (F + G, 3), sRGB colours (V + X, 3) uint8)."""
        v = np.asarray(torch.as_tensor(vertices).detach().cpu().double())
        if v.shape != (rig.num_vertices, 3):
            raise AppearanceError(f"vertices: expected shape ({rig.num_vertices}, 3), got {v.shape}")
        V = rig.num_vertices
        verts = np.concatenate([v, self.extra_vertices])
        tris = np.concatenate([rig.triangles.numpy(), self.extra_triangles + V])
        cols = np.concatenate([self.colors, self.extra_colors_for(gaze)])
        return verts, tris, cols

    def linear_colors(self, colors: np.ndarray) -> np.ndarray:
        """sRGB uint8 albedo -> the linear uint8 that pyrender's shader takes for vertex colours
        (it linearises a texture's texels but not vertex colours, and gamma-encodes its output)."""
        c = np.asarray(colors, dtype=np.float64) / 255.0
        lin = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
        return np.clip(np.rint(lin * 255.0), 0, 255).astype(np.uint8)

    def render(
        self,
        renderer: Renderer,
        rig: Rig,
        weights: Tensor,
        cam_from_head: Rigid,
        gaze: np.ndarray | None = None,
        identity_coeffs: Tensor | None = None,
        solid: bool = True,
    ) -> LookRender:
        """Render the rig at ``weights`` (m,) and pose ``cam_from_head`` with this look.

        solid: the eyeballs and the mouth interior are in the depth map too (a Kinect sees
            them); False: the depth is the skin's alone (holes at the eyes and the mouth, as a
            render of the bare rig), the colour still shows them
        """
        w = torch.as_tensor(weights, dtype=rig.neutral.dtype)
        skin = rig.evaluate(w, identity_coeffs)
        verts, tris, cols = self.mesh(rig, skin, gaze)
        R = cam_from_head.rotation.double().numpy()
        t = cam_from_head.translation.double().numpy()
        verts_cam = verts @ R.T + t
        colors = self.linear_colors(cols)
        out = renderer.render_mesh(verts_cam, tris, vertex_colors=colors, color=(1.0, 1.0, 1.0))
        assert out.color is not None
        if solid or not len(self.extra_vertices):
            return LookRender(out.color, out.depth, out.depth)
        bare = renderer.render_mesh(verts_cam[: rig.num_vertices], rig.triangles, depth_only=True)
        return LookRender(out.color, bare.depth, out.depth)


@dataclass(frozen=True)
class LookRender:
    """color: (H, W, 3) uint8; depth: (H, W) float32 metres, 0 = nothing (the skin's alone
    unless the render was solid); color_depth: the depth of what the colour shows (0 where the
    colour is background)."""

    color: np.ndarray
    depth: np.ndarray
    color_depth: np.ndarray


# ----------------------------------------------------------------------------------- gaze
def gaze_directions(arkit: np.ndarray | Tensor, sides: tuple[str, ...] = ("right", "left")) -> np.ndarray:
    """(..., E, 3) unit gaze vectors in the head frame from ARKit-52 weights (..., 52): an eye
    turns by ``GAZE_YAW_DEG`` towards its own side at ``eyeLookOut`` = 1 (towards the nose at
    ``eyeLookIn``) and by ``GAZE_PITCH_DEG`` up / down at ``eyeLookUp`` / ``eyeLookDown``."""
    from torchface.models.names import ARKIT52

    a = np.asarray(torch.as_tensor(arkit).detach().cpu().double())
    if a.shape[-1] != len(ARKIT52):
        raise AppearanceError(f"arkit: expected (..., {len(ARKIT52)}) weights, got {a.shape}")
    col = {n: i for i, n in enumerate(ARKIT52)}
    if not sides:
        return np.zeros((*a.shape[:-1], 0, 3))
    out = []
    for side in sides:
        s = "Left" if side == "left" else "Right"
        outward = 1.0 if side == "left" else -1.0  # the subject's left is +x
        yaw = (
            np.radians(GAZE_YAW_DEG)
            * (a[..., col[f"eyeLookOut{s}"]] - a[..., col[f"eyeLookIn{s}"]])
            * outward
        )
        pitch = np.radians(GAZE_PITCH_DEG) * (a[..., col[f"eyeLookUp{s}"]] - a[..., col[f"eyeLookDown{s}"]])
        out.append(np.stack([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)], -1))
    return np.stack(out, -2)


# ----------------------------------------------------------------------------------- look
def procedural_look(rig: Rig, appearance: Appearance | None = None) -> FaceLook:
    """The per-vertex albedo, eyeballs and mouth interior of ``rig`` (module docstring).

    Needs the rig's Multi-PIE landmarks ``mp68_17`` ... ``mp68_67`` (brows, eyes, lips) and a
    face looking along +z; raises ``AppearanceError`` naming what is missing otherwise.
    """
    app = appearance or Appearance()
    missing = [f"mp68_{i:02d}" for i in _REQUIRED if f"mp68_{i:02d}" not in rig.landmarks]
    if missing:
        raise AppearanceError(
            f"rig {rig.meta.get('name', '?')!r}: the procedural appearance needs the Multi-PIE 68 "
            f"landmarks; missing {missing[:4]}{' ...' if len(missing) > 4 else ''}"
        )
    v = rig.neutral.detach().cpu().double().numpy()
    tris = rig.triangles.cpu().numpy()
    lm = {i: v[rig.landmarks[f"mp68_{i:02d}"]] for i in _REQUIRED}
    n = rig.normals(rig.neutral.detach().cpu().double()).numpy()
    albedo, regions = _albedo(v, n, lm, app)
    colors = np.clip(np.rint(albedo * 255.0), 0, 255).astype(np.uint8)

    boundary = _boundary_vertices(tris, len(v))
    sphere, sphere_tris = _uv_sphere(24, 36)
    parts_v, parts_t, parts_c = [], [], []
    centres, sides = [], []
    offset = 0
    eye_colors = _eyeball_colors(sphere, np.array([0.0, 0.0, 1.0]), app)
    for side, ids in (("right", _EYE_RIGHT), ("left", _EYE_LEFT)):
        ring = _opening_ring(v, boundary, np.array([lm[i] for i in ids]))
        if ring is None:
            continue
        c = _fit_sphere_centre(ring, EYEBALL_RADIUS_M)
        c[2] -= EYEBALL_RECESS_M
        centres.append(c)
        sides.append(side)
        # wide enough to reach the corners (the outer one sits deeper than the sphere's fit):
        # an ellipsoid, stretched along x only
        reach = np.abs(ring[:, 0] - c[0]).max() + 0.0015
        r = EYEBALL_RADIUS_M
        parts_v.append(c + sphere * np.array([max(r, reach), r, r]))
        parts_t.append(sphere_tris + offset)
        parts_c.append(eye_colors)
        offset += len(sphere)
    inner = np.array([lm[i] for i in _LIP_INNER])
    ring = _opening_ring(v, boundary, inner)
    if ring is not None:
        mv, mt = _mouth_interior(ring, sphere, sphere_tris)
        parts_v.append(mv)
        parts_t.append(mt + offset)
        parts_c.append(np.tile(np.rint(np.array(app.mouth) * 255).astype(np.uint8), (len(mv), 1)))
    if parts_v:
        ev, et, ec = np.concatenate(parts_v), np.concatenate(parts_t), np.concatenate(parts_c)
    else:
        ev, et, ec = np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3), np.uint8)
    return FaceLook(
        appearance=app,
        colors=colors,
        regions=regions,
        eye_centres=np.array(centres).reshape(-1, 3),
        eye_sides=tuple(sides),
        extra_vertices=ev,
        extra_triangles=et.astype(np.int64),
        extra_colors=ec,
        eyeball_vertices=len(sphere) if centres else 0,
        _sphere=sphere,
    )


def _albedo(
    v: np.ndarray, n: np.ndarray, lm: dict[int, np.ndarray], app: Appearance
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(V, 3) albedo in [0, 1] and the painted regions' weights, from the neutral ``v`` (V, 3),
    its normals ``n`` and the Multi-PIE landmarks ``lm`` (index -> point)."""
    xy = v[:, :2]
    # only the front of the face is painted: the back of the head projects onto the same x, y
    eye_z = min(lm[i][2] for i in _EYE_RIGHT + _EYE_LEFT)
    front = (v[:, 2] > eye_z - 0.02) & (n[:, 2] > -0.2)

    skin = np.tile(np.array(app.skin), (len(v), 1))
    rng = np.random.default_rng(app.seed)
    # low-frequency tone variation: a few plane waves of 2-8 cm wavelength over the surface
    tone = np.zeros(len(v))
    for _ in range(8):
        k = rng.standard_normal(3)
        k *= 2 * np.pi / rng.uniform(0.02, 0.08) / np.linalg.norm(k)
        tone += np.cos(v @ k + rng.uniform(0, 2 * np.pi))
    tone *= app.variation / np.sqrt(4.0)
    skin *= (1.0 + tone)[:, None]
    # cheek blush: below the outer eye, beside the mouth
    for eye, corner in ((41, 48), (46, 54)):
        c = 0.5 * (lm[eye] + lm[corner])
        c[0] += np.sign(c[0]) * 0.008
        w = app.blush * np.exp(-0.5 * np.sum((v - c) ** 2, 1) / 0.015**2) * front
        skin = skin * (1 - w[:, None]) + w[:, None] * skin * np.array([1.05, 0.72, 0.72])
    # nostrils: dark under the nose, beside the septum (between 31-33 and 33-35, slightly up)
    for a, b in ((31, 33), (33, 35)):
        c = 0.5 * (lm[a] + lm[b]) + np.array([0.0, 0.002, -0.002])
        w = np.exp(-0.5 * np.sum((v - c) ** 2, 1) / 0.0025**2) * front * (n[:, 1] < 0.3)
        skin *= (1 - 0.6 * w)[:, None]
    # lid crease and a soft shadow of the socket above each upper lid
    for ids in (_UPPER_LID_RIGHT, _UPPER_LID_LEFT):
        d, above, _ = _polyline_distance(xy, np.array([lm[i][:2] for i in ids]))
        crease = np.exp(-0.5 * ((d - 0.006) / 0.0015) ** 2) * above * front
        skin *= (1 - 0.18 * crease)[:, None]

    color = skin
    # brows: a band along the landmarks (which run along the brow's upper middle), thick at the
    # inner end, thin at the tail
    brows = np.zeros(len(v))
    for ids in (_BROW_RIGHT, _BROW_LEFT):
        line = np.array([lm[i][:2] for i in ids]) - np.array([0.0, 0.0015])
        d, _, t = _polyline_distance(xy, line)  # t: 0 at the outer end, 1 at the inner
        half = 0.0018 + 0.0022 * t
        brows = np.maximum(brows, _soft_inside(half - d, 0.0006) * front)
    hair = 1.0 + 0.25 * np.sin(v[:, 0] * 2 * np.pi / 0.0012 + v[:, 1] * 2 * np.pi / 0.004)
    color = _mix(color, np.array(app.brows)[None, :] * hair[:, None], brows)
    # lips: inside the outer lip contour, softly at the border
    sd = _signed_distance_polygon(xy, np.array([lm[i][:2] for i in _LIP_OUTER]))
    mouth_z = min(lm[i][2] for i in _LIP_OUTER)
    lips = _soft_inside(sd, 0.0006) * front * (v[:, 2] > mouth_z - 0.015)
    color = _mix(color, np.array(app.lips), lips)
    # lash lines: dark and thick on the upper lid margin (the lashes' roots), faint on the lower
    lashes = np.zeros(len(v))
    for upper, lower in ((_UPPER_LID_RIGHT, _LOWER_LID_RIGHT), (_UPPER_LID_LEFT, _LOWER_LID_LEFT)):
        d, above, _ = _polyline_distance(xy, np.array([lm[i][:2] for i in upper]))
        lashes = np.maximum(lashes, _soft_inside(0.0016 - d, 0.0005) * np.where(above, 1.0, 0.6) * front)
        d, _, _ = _polyline_distance(xy, np.array([lm[i][:2] for i in lower]))
        lashes = np.maximum(lashes, 0.45 * _soft_inside(0.0008 - d, 0.0004) * front)
    color = _mix(color, np.array(app.lashes), lashes)
    regions = {"lips": lips, "brows": brows, "lashes": lashes}
    return np.clip(color, 0.0, 1.0), regions


def _mix(color: np.ndarray, other: np.ndarray, w: np.ndarray) -> np.ndarray:
    w = np.clip(w, 0.0, 1.0)[:, None]
    return color * (1 - w) + other * w


def _soft_inside(sd: np.ndarray, soft: float) -> np.ndarray:
    """1 well inside (signed distance ``sd`` > 0), 0 well outside, a logistic step ``soft`` wide."""
    return 1.0 / (1.0 + np.exp(-np.clip(sd / soft, -50, 50)))


def _polyline_distance(p: np.ndarray, line: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance of 2-D points ``p`` (N, 2) to a polyline (K, 2); whether each point lies above
    (+y of) its closest segment; and the closest point's arc-length position in [0, 1]."""
    a, b = line[:-1], line[1:]
    ab = b - a
    seg_len = np.linalg.norm(ab, axis=1)
    # s[i, k]: the projection of point i on segment k, clamped to the segment
    s = np.clip(np.einsum("ikc,kc->ik", p[:, None, :] - a[None], ab) / np.maximum(seg_len**2, 1e-12), 0, 1)
    q = a[None] + s[..., None] * ab[None]
    d = np.linalg.norm(p[:, None, :] - q, axis=2)
    k = d.argmin(1)
    rows = np.arange(len(p))
    above = p[:, 1] > q[rows, k, 1]
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    t = (cum[k] + s[rows, k] * seg_len[k]) / max(cum[-1], 1e-12)
    return d[rows, k], above, t


def _signed_distance_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance of 2-D points (N, 2) to a closed polygon (K, 2): > 0 inside."""
    closed = np.concatenate([poly, poly[:1]])
    d, _, _ = _polyline_distance(p, closed)
    # even-odd rule: a ray towards +x crosses the boundary an odd number of times from inside
    x, y = p[:, 0:1], p[:, 1:2]
    a, b = closed[None, :-1], closed[None, 1:]
    straddle = (a[..., 1] > y) != (b[..., 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[..., 0] + (y - a[..., 1]) * (b[..., 0] - a[..., 0]) / (b[..., 1] - a[..., 1])
    inside = (straddle & (xc > x)).sum(1) % 2 == 1
    return np.where(inside, d, -d)


# --------------------------------------------------------------------------- rigid parts
def _boundary_vertices(tris: np.ndarray, V: int) -> np.ndarray:
    """(V,) bool: the vertex lies on an edge that only one triangle uses (a hole's rim)."""
    e = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), 1)
    key = e[:, 0].astype(np.int64) * V + e[:, 1]
    uniq, count = np.unique(key, return_counts=True)
    rim = uniq[count == 1]
    out = np.zeros(V, bool)
    out[rim // V] = True
    out[rim % V] = True
    return out


def _opening_ring(v: np.ndarray, boundary: np.ndarray, contour: np.ndarray) -> np.ndarray | None:
    """The rim vertices (R, 3) of the hole that ``contour`` (K, 3) landmarks surround, or None if
    the skin is closed there (no rim within the contour's reach)."""
    c = contour.mean(0)
    reach = 0.75 * np.linalg.norm(contour[:, :2] - c[:2], axis=1).max() + 0.003
    near = boundary & (np.linalg.norm(v[:, :2] - c[:2], axis=1) < reach) & (np.abs(v[:, 2] - c[2]) < 0.02)
    return v[near] if near.sum() >= 6 else None


def _fit_sphere_centre(points: np.ndarray, radius: float) -> np.ndarray:
    """The centre of the sphere of ``radius`` through ``points`` (R, 3) in least squares, behind
    them (-z): Gauss-Newton on the residuals |p - c| - r from the centroid pushed back by r."""
    c = points.mean(0) - np.array([0.0, 0.0, radius])
    for _ in range(30):
        d = points - c
        dist = np.linalg.norm(d, axis=1)
        r = dist - radius
        J = -d / dist[:, None]  # d|p - c| / dc
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        c = c + step
        if np.linalg.norm(step) < 1e-9:
            break
    if c[2] > points[:, 2].mean():  # the other solution, in front of the rim: mirror it back
        c[2] = 2 * points[:, 2].mean() - c[2]
    return c


def _mouth_interior(ring: np.ndarray, sphere: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A dark ellipsoid filling the mouth behind the inner lip rim ``ring`` (R, 3): as wide as the
    rim and a little wider, tall enough for a fully open jaw, its front 6 mm behind the rim."""
    c = ring.mean(0)
    half_w = 0.5 * np.ptp(ring[:, 0]) + 0.006  # past the corners: a wide smile stretches them
    radii = np.array([half_w, 0.025, 0.012])
    centre = np.array([c[0], c[1] - 0.008, ring[:, 2].min() - 0.006 - radii[2]])
    return centre + sphere * radii, tris


def _uv_sphere(n_theta: int, n_phi: int) -> tuple[np.ndarray, np.ndarray]:
    """A unit sphere: vertices (P, 3) with the poles on ±z, triangles counter-clockwise seen from
    outside. Rings of constant polar angle from the +z pole (where the pupil goes)."""
    theta = np.linspace(0, np.pi, n_theta + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, n_phi, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), ct * np.ones_like(phi)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0.0, 0.0, 1.0]], ring, [[0.0, 0.0, -1.0]]])
    top, bottom = 0, len(verts) - 1
    idx = 1 + np.arange(len(theta) * n_phi).reshape(len(theta), n_phi)
    nxt = np.roll(idx, -1, axis=1)
    faces = [np.stack([np.full(n_phi, top), idx[0], nxt[0]], 1)]
    for i in range(len(theta) - 1):
        faces.append(np.stack([idx[i], idx[i + 1], nxt[i + 1]], 1))
        faces.append(np.stack([idx[i], nxt[i + 1], nxt[i]], 1))
    faces.append(np.stack([np.full(n_phi, bottom), nxt[-1], idx[-1]], 1))
    f = np.concatenate(faces)
    # orient outwards: the face normal must point along the face's centre
    a, b, c = verts[f[:, 0]], verts[f[:, 1]], verts[f[:, 2]]
    inward = np.einsum("ic,ic->i", np.cross(b - a, c - a), a + b + c) < 0
    f[inward] = f[inward][:, [0, 2, 1]]
    return verts, f


def _eyeball_colors(sphere: np.ndarray, gaze: np.ndarray, app: Appearance) -> np.ndarray:
    """(P, 3) uint8 colours of a unit-sphere eyeball looking along ``gaze`` (3,)."""
    g = np.asarray(gaze, dtype=np.float64)
    g = g / max(float(np.linalg.norm(g)), 1e-12)
    ang = np.arccos(np.clip(sphere @ g, -1.0, 1.0))  # clamp: arccos is undefined past ±1
    sclera = np.array(app.sclera)
    iris = np.array(app.iris) * (0.75 + 0.25 * (ang / IRIS_RAD))[:, None]
    col = np.where((ang < IRIS_RAD)[:, None], iris, sclera)
    col = np.where(((ang > 0.85 * IRIS_RAD) & (ang < IRIS_RAD))[:, None], 0.55 * np.array(app.iris), col)
    col = np.where((ang < PUPIL_RAD)[:, None], np.array([0.03, 0.03, 0.03]), col)
    return np.clip(np.rint(col * 255), 0, 255).astype(np.uint8)
