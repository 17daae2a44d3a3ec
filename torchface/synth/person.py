"""A person around a rendered face, and the artefacts of real Kinect v1 depth, for detection tests.

Renders of a rig show a face mask in front of a flat wall. A real depth frame of a seated person
(DESIGN.md, "Real Kinect v1 frames differ from renders") shows much more: the rest of the head
(hair, ears), the neck, shoulders and torso below it, a chair behind, and the sensor's
artefacts: holes on hair and dark eyes, flying pixels at depth edges, noise correlated over its
~9 px correlation window. ``dress`` adds these to a face render so that a detector meets them:

- geometry, ray-cast from simple shapes and drawn only where the face render is empty (the rig
  stays the only surface inside its silhouette, so the pose truth stays exact): the skull, an
  ellipsoid in the head frame fitted to the rig's bounding box (it turns with the head); the
  neck, an upright elliptic cylinder, and the torso, an ellipsoid, in the camera frame below the
  head (the body does not turn with the head); a chair back (a plane) and the wall behind;
- ``KinectNoise`` on the composite (range, shadows, grazing holes, axial and lateral noise);
- then the real-frame artefacts the noise model leaves out: hair holes (most of the skull's
  upper half, in blobs), eye holes (blobs over the rig's eye regions), flying pixels (a mix of
  the fore- and background depth on both sides of a depth edge) and a spatially correlated
  axial error (Gaussian-filtered white noise over ``correlation_px``).

``occlude`` puts a hand-sized box between the camera and the face (depth and colour).

Conventions: depth (H, W) float32 metres, 0 = no measurement; colour (H, W, 3) uint8 RGB; poses
``cam_from_head`` (the rig's model frame, y up, face toward +z, to the OpenCV camera frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.synth.noise import KinectNoise, axial_sigma


@dataclass(frozen=True)
class PersonConfig:
    """The person and the artefacts (lengths in metres, the camera frame's y pointing down).

    skull_axes_m: semi-axes (x, y, z) of the skull ellipsoid (at least the rig's half width)
    neck_radii_m: (x, z) radii of the neck cylinder; neck_top_m, neck_bottom_m: its extent below
        the skull centre
    torso_axes_m: semi-axes of the torso ellipsoid; torso_drop_m: its centre below the skull
        centre; torso_back_m: its centre behind the skull centre
    chair_half_width_m, chair_behind_m, chair_top_m: a chair back behind the torso (None: none);
        its top this far below the skull centre
    wall_m: the wall's depth (None: ``wall_behind_m`` behind the skull centre); wall_behind_m
    hair_holes: fraction of the hair (the skull above ``hair_from``, a fraction of its y axis
        above its centre) that reads as holes
    eye_holes: fraction of the rig's eye regions that reads as holes
    flying: probability that a pixel beside a depth edge (> ``edge_m``) reads a mix of both sides
    correlated_scale: std of the correlated error, as a multiple of the axial σ
    correlation_px: its correlation length (Gaussian σ), in pixels at 640 columns
    """

    skull_axes_m: tuple[float, float, float] = (0.08, 0.12, 0.105)
    neck_radii_m: tuple[float, float] = (0.055, 0.05)
    neck_top_m: float = 0.04
    neck_bottom_m: float = 0.26
    torso_axes_m: tuple[float, float, float] = (0.21, 0.30, 0.12)
    torso_drop_m: float = 0.47
    torso_back_m: float = 0.05
    chair_half_width_m: float | None = 0.26
    chair_behind_m: float = 0.2
    chair_top_m: float = 0.02
    wall_m: float | None = None
    wall_behind_m: float = 1.0
    hair_from: float = 0.35
    hair_holes: float = 0.7
    eye_holes: float = 0.6
    flying: float = 0.5
    edge_m: float = 0.04
    correlated_scale: float = 0.6
    correlation_px: float = 3.0

    def __post_init__(self) -> None:
        for name in ("hair_holes", "eye_holes", "flying"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise TorchfaceError(f"{name}: expected a fraction in [0, 1], got {v!r}")
        if not self.neck_top_m < self.neck_bottom_m:
            raise TorchfaceError(
                "neck_top_m, neck_bottom_m: expected top < bottom, "
                f"got {self.neck_top_m}, {self.neck_bottom_m}"
            )
        if min(*self.skull_axes_m, *self.neck_radii_m, *self.torso_axes_m) <= 0:
            raise TorchfaceError("skull_axes_m, neck_radii_m, torso_axes_m: expected positive lengths")


@dataclass(frozen=True)
class Dressed:
    """A dressed frame: depth (H, W) float32 (0 = hole), colour (H, W, 3) uint8 and the masks of
    what each pixel shows before the artefacts: ``face`` (the rig), ``skull``, ``body`` (neck and
    torso); ``head_centre`` (3,) the skull centre in the camera frame."""

    depth: np.ndarray
    color: np.ndarray
    face: np.ndarray
    skull: np.ndarray
    body: np.ndarray
    head_centre: np.ndarray


def _rays(K: Intrinsics) -> np.ndarray:
    """(H, W, 3) camera rays with z = 1 through the pixel centres (integers)."""
    v, u = np.mgrid[0 : K.height, 0 : K.width].astype(np.float64)
    return np.stack(((u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u)), axis=-1)


def _ellipsoid_t(o: np.ndarray, d: np.ndarray, axes: np.ndarray) -> np.ndarray:
    """Nearest positive ray parameter of rays o + t d (o (3,), d (..., 3)) into the ellipsoid
    |x / axes| = 1 at the origin; inf on a miss."""
    a = ((d / axes) ** 2).sum(-1)
    b = 2 * ((o / axes) * (d / axes)).sum(-1)
    c = float(((o / axes) ** 2).sum() - 1)
    disc = b * b - 4 * a * c
    t = np.full(disc.shape, np.inf)
    hit = disc >= 0
    t[hit] = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    t[t <= 0] = np.inf
    return t


def _smooth_field(rng: np.random.Generator, shape: tuple[int, int], sigma_px: float) -> np.ndarray:
    """Gaussian-filtered white noise with unit std."""
    from scipy import ndimage

    f = ndimage.gaussian_filter(rng.standard_normal(shape), sigma_px, mode="wrap")
    return f / max(float(f.std()), 1e-12)


def _blobs(rng: np.random.Generator, mask: np.ndarray, fraction: float, sigma_px: float) -> np.ndarray:
    """About ``fraction`` of ``mask`` as blobs (a smooth field's top quantile inside the mask)."""
    if fraction <= 0 or not mask.any():
        return np.zeros_like(mask)
    f = _smooth_field(rng, mask.shape, sigma_px)
    return mask & (f >= np.quantile(f[mask], 1.0 - fraction))


def dress(
    rig: Rig,
    cam_from_head: Rigid,
    face_depth: np.ndarray,
    face_color: np.ndarray | None,
    intrinsics: Intrinsics,
    rng: np.random.Generator,
    config: PersonConfig | None = None,
    noise: KinectNoise | None = None,
) -> Dressed:
    """The face render of ``rig`` at ``cam_from_head`` with a person, a chair, a wall and the
    artefacts of a real frame around it (module docstring).

    face_depth: (H, W) metres of the rig alone, 0 or NaN where it is absent; face_color: (H, W, 3)
    uint8 or None (a grey image); noise: the sensor model (None: ``KinectNoise`` scaled to the
    image width; pass ``KinectNoise(axial=False, ...)`` etc. to change it)
    """
    c = config or PersonConfig()
    K = intrinsics
    face_depth = np.nan_to_num(np.asarray(face_depth, dtype=np.float64), nan=0.0)
    if face_depth.shape != (K.height, K.width):
        raise ShapeError(f"face_depth: expected ({K.height}, {K.width}), got {face_depth.shape}")
    if face_color is not None and face_color.shape != (K.height, K.width, 3):
        raise ShapeError(f"face_color: expected ({K.height}, {K.width}, 3), got {face_color.shape}")
    R = cam_from_head.rotation.detach().double().cpu().numpy()
    t = cam_from_head.translation.detach().double().cpu().numpy()
    v = rig.neutral.detach().double().cpu().numpy()
    lo, hi = v.min(0), v.max(0)
    # the skull: centred between the rig's sides, a little above its middle, its front behind
    # the nose tip by about a head's depth minus the skull's z axis
    ax = np.array(c.skull_axes_m, dtype=np.float64)
    ax[0] = max(ax[0], 0.5 * (hi[0] - lo[0]) + 0.005)
    centre_m = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]) + 0.01, hi[2] - 0.12])
    centre = R @ centre_m + t
    rays = _rays(K)
    face = face_depth > 0

    # each shape's depth (z of the hit; rays have z = 1, so the ray parameter is the depth)
    d_model = rays @ R  # ray directions in the head frame: R^T d per pixel
    z_skull = _ellipsoid_t(R.T @ (-centre), d_model, ax)
    rn = np.array(c.neck_radii_m)
    # the neck: an upright elliptic cylinder about the vertical line through the skull centre
    # (x, z = centre + back offset): (x / rx)^2 + (z / rz)^2 = 1 in the plane of each row
    o = -(centre + np.array([0.0, 0.0, 0.01]))
    a = (rays[..., 0] / rn[0]) ** 2 + (rays[..., 2] / rn[1]) ** 2
    b = 2 * (o[0] * rays[..., 0] / rn[0] ** 2 + o[2] * rays[..., 2] / rn[1] ** 2)
    cc = (o[0] / rn[0]) ** 2 + (o[2] / rn[1]) ** 2 - 1
    disc = b * b - 4 * a * cc
    z_neck = np.full(a.shape, np.inf)
    hit = disc >= 0
    z_neck[hit] = (-b[hit] - np.sqrt(disc[hit])) / (2 * a[hit])
    y_at = z_neck * rays[..., 1] - centre[1]
    z_neck[~((y_at > c.neck_top_m) & (y_at < c.neck_bottom_m))] = np.inf
    torso_c = centre + np.array([0.0, c.torso_drop_m, c.torso_back_m])
    z_torso = _ellipsoid_t(-torso_c, rays, np.array(c.torso_axes_m))
    z_chair = np.full(a.shape, np.inf)
    if c.chair_half_width_m is not None:
        zc = torso_c[2] + c.chair_behind_m
        x_at, y_at = rays[..., 0] * zc, rays[..., 1] * zc
        on = (np.abs(x_at - centre[0]) < c.chair_half_width_m) & (y_at > centre[1] + c.chair_top_m)
        z_chair[on] = zc
    wall = c.wall_m if c.wall_m is not None else float(centre[2] + c.wall_behind_m)
    stack = np.stack((z_skull, z_neck, z_torso, z_chair, np.full(a.shape, wall)))
    which = np.argmin(stack, axis=0)
    z_bg = np.take_along_axis(stack, which[None], 0)[0]
    depth = np.where(face, face_depth, z_bg)
    skull = ~face & (which == 0)
    body = ~face & ((which == 1) | (which == 2))

    color = np.empty((K.height, K.width, 3), np.uint8)
    color[:] = (150, 150, 140)
    color[~face & (which == 3)] = (90, 60, 40)
    color[body] = (60, 80, 120)
    color[skull] = (50, 35, 25)
    if face_color is not None:
        color[face] = face_color[face]
    else:
        color[face] = (170, 140, 120)

    if noise is None:
        noise = KinectNoise(lateral_px=0.8 * K.width / 640)
    out = noise.apply(depth.astype(np.float32), K.K(torch.float64).numpy(), rng).astype(np.float64)

    px = K.width / 640.0  # artefact sizes are given at VGA
    # hair: the skull above hair_from of its y axis (in the head frame, before the noise moved it)
    hair = np.zeros_like(skull)
    pts = rays[skull] * z_skull[skull][:, None]
    hair[skull] = ((pts - centre) @ R)[:, 1] / ax[1] > c.hair_from
    holes = _blobs(rng, hair, c.hair_holes, 4.0 * px)
    eye = np.zeros_like(face)
    for name in ("eye_left", "eye_right"):
        m = rig.regions.get(name)
        if m is None or not bool(m.any()):
            continue
        p = v[m.detach().cpu().numpy()] @ R.T + t
        u = np.rint(p[:, 0] / p[:, 2] * K.fx + K.cx).astype(int)
        w = np.rint(p[:, 1] / p[:, 2] * K.fy + K.cy).astype(int)
        inside = (u >= 0) & (u < K.width) & (w >= 0) & (w < K.height)
        eye[w[inside], u[inside]] = True
    if eye.any():
        from scipy import ndimage

        eye = ndimage.binary_dilation(eye, iterations=max(1, round(2 * px))) & face
        holes |= _blobs(rng, eye, c.eye_holes, 2.0 * px)
    out[holes] = 0.0

    # flying pixels: beside an edge, a random mix of the two sides' depths
    if c.flying > 0:
        z = out
        fly = np.zeros_like(face)
        mixed = z.copy()
        for axis in (0, 1):
            for shift in (1, -1):
                nb = np.roll(z, shift, axis=axis)
                edge = (z > 0) & (nb > 0) & (np.abs(nb - z) > c.edge_m)
                pick = edge & ~fly & (rng.random(z.shape) < c.flying / 2)
                mix = rng.random(z.shape)
                mixed[pick] = (z + mix * (nb - z))[pick]
                fly |= pick
        out = mixed
    if c.correlated_scale > 0:
        valid = out > 0
        f = _smooth_field(rng, out.shape, c.correlation_px * px)
        out[valid] += c.correlated_scale * axial_sigma(out[valid]) * f[valid]
    return Dressed(out.astype(np.float32), color, face, skull, body, centre)


def occlude(
    depth: np.ndarray,
    color: np.ndarray,
    intrinsics: Intrinsics,
    centre: np.ndarray,
    size_m: tuple[float, float] = (0.1, 0.18),
    in_front_m: float = 0.25,
) -> tuple[np.ndarray, np.ndarray]:
    """Copies of ``depth`` and ``color`` with a flat box (a hand, a cup) of ``size_m`` (width,
    height) ``in_front_m`` in front of the camera-frame point ``centre`` (3,)."""
    K = intrinsics
    z = float(centre[2]) - in_front_m
    if z <= 0:
        raise TorchfaceError(f"occlude: the box would be behind the camera (z = {z:.3f} m)")
    u0 = K.fx * float(centre[0]) / float(centre[2]) + K.cx
    v0 = K.fy * float(centre[1]) / float(centre[2]) + K.cy
    hw, hh = 0.5 * size_m[0] * K.fx / z, 0.5 * size_m[1] * K.fy / z
    x0, x1 = max(0, int(u0 - hw)), min(K.width, int(u0 + hw) + 1)
    y0, y1 = max(0, int(v0 - hh)), min(K.height, int(v0 + hh) + 1)
    d, col = depth.copy(), color.copy()
    d[y0:y1, x0:x1] = z
    col[y0:y1, x0:x1] = (200, 160, 140)
    return d, col
