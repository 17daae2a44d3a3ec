"""The embedded default rig: a procedural human face made entirely by torchface's own code.

``build_default_rig()`` generates it (deterministic: fixed seeds, same arrays every call, float32,
about a second); ``default_rig()`` returns it cached in-process and on disk at
``$TORCHFACE_CACHE_DIR/default-rig-v{GENERATOR_VERSION}.npz`` (default ``~/.cache/torchface``); a
cache file that cannot be read is rebuilt.

Model frame (as ``torchface.models.rig``): metres, y up, z out of the face, x towards the subject's
own left, so ``...Left`` shapes move vertices with x > 0. The eye line is y = 0 and the head centre
is near the origin.

What it contains
- One connected skin mesh (~6k vertices, CCW seen from outside): forehead curving back, brow
  ridge, eye openings with upper and lower lids lying on the eyeballs, nose with bridge, tip and
  alae, lips with a slit mouth opening (separate upper and lower lip vertex rows, sharing the two
  corners), cheeks, chin and jaw line; about 0.22 m from chin to forehead top, 0.14 m wide.
  Two closed eyeball spheres (pupil on each eye's +z pole) and a closed tongue behind the lips.
- The 52 ARKit shapes in ``ARKIT52`` order (``torchface.models._face_shapes``), exactly
  mirror-symmetric: ``mirror_permutation`` maps each vertex to its mirror image.
- UVs (origin bottom-left: texel row = (1 - v)(H - 1)) and a 1024² procedural albedo
  (``torchface.models._face_texture``).
- Regions ``face, mouth, eye_left/right, eyeball_left/right, brow_left/right, cheek_left/right,
  nose, jaw, lower_face, tongue, rigid`` (``rigid``: skin of the upper face that no shape moves by
  more than 0.1 mm) and landmarks (``LANDMARKS``).
- An identity basis (8, V, 3): scale, face width, face length, nose, jaw width, chin depth, brow
  ridge, cheek fullness; orthogonalised, coefficient 1 = one standard deviation (mm to ~1 cm).
"""

from __future__ import annotations

import functools
import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from torchface.errors import RigError
from torchface.models.names import ARKIT52
from torchface.models.rig import Rig, load_rig, save_rig

if TYPE_CHECKING:
    from torchface.models import _face_geometry as fg

# the generator's modules (and scipy.interpolate, ~0.5 s to import) are imported only to build
# the rig: a cached rig, every run's case, loads without them

log = logging.getLogger(__name__)

GENERATOR_VERSION = 1
"""Bump whenever the generated arrays change: it names the disk cache file."""

RIG_NAME = "torchface-default"
RIGID_TOLERANCE = 1e-4  # metres: rigid vertices move less than this in every shape

LANDMARKS = (
    "nose_tip", "nose_bridge", "chin", "forehead_center",
    "mouth_corner_left", "mouth_corner_right", "upper_lip_center", "lower_lip_center",
    "eye_inner_left", "eye_outer_left", "eye_inner_right", "eye_outer_right",
    "upper_lid_left", "lower_lid_left", "upper_lid_right", "lower_lid_right",
    "brow_inner_left", "brow_outer_left", "brow_inner_right", "brow_outer_right",
    "pupil_left", "pupil_right",
)  # fmt: skip


def _regions(g: fg.FaceGeometry, deltas: np.ndarray) -> dict[str, np.ndarray]:
    from torchface.models import _face_geometry as fg

    skin = g.part == fg.SKIN
    a, y = g.face_ay[:, 0], g.face_ay[:, 1]
    ell = lambda ca, cy, ra, ry: skin & (((a - ca) / ra) ** 2 + ((y - cy) / ry) ** 2 < 1.0)
    ball_l = g.part == fg.EYEBALL_LEFT
    ball_r = g.part == fg.EYEBALL_RIGHT
    tongue = g.part == fg.TONGUE
    ex, ey = fg.EYE_CENTER
    r: dict[str, np.ndarray] = {"face": skin}
    r["eye_left"] = ell(ex, ey, 0.027, 0.021) | ball_l
    r["eye_right"] = ell(-ex, ey, 0.027, 0.021) | ball_r
    r["eyeball_left"] = ball_l
    r["eyeball_right"] = ball_r
    r["brow_left"] = ell(0.026, 0.032, 0.046, 0.028)
    r["brow_right"] = ell(-0.026, 0.032, 0.046, 0.028)
    r["nose"] = ell(0.0, -0.028, 0.026, 0.034)
    r["mouth"] = ell(0.0, -0.074, 0.045, 0.030) | tongue
    r["cheek_left"] = ell(0.045, -0.040, 0.026, 0.032)
    r["cheek_right"] = ell(-0.045, -0.040, 0.026, 0.032)
    jaw_index = ARKIT52.index("jawOpen")
    r["jaw"] = (np.linalg.norm(deltas[jaw_index], axis=1) > 0.0) & (skin | tongue)
    r["lower_face"] = (skin & (y < -0.012)) | tongue
    r["tongue"] = tongue
    moved = np.linalg.norm(deltas, axis=2).max(axis=0)
    r["rigid"] = skin & (y > -0.03) & (moved < RIGID_TOLERANCE)
    return r


def _landmarks(g: fg.FaceGeometry) -> dict[str, int]:
    from torchface.models import _face_geometry as fg

    V = g.vertices
    skin = g.part == fg.SKIN
    seam = np.flatnonzero(skin & (V[:, 0] == 0.0))
    m = g.mirror
    near_seam = lambda yy: int(seam[np.argmin(np.abs(V[seam, 1] - yy))])
    lm: dict[str, int] = {}
    lm["nose_tip"] = int(seam[np.argmax(V[seam, 2])])
    lm["nose_bridge"] = near_seam(0.002)
    lm["chin"] = near_seam(-0.112)
    lm["forehead_center"] = near_seam(0.065)
    lm["mouth_corner_left"] = int(g.lip_upper_left[-1])
    lm["upper_lip_center"] = int(g.lip_upper_left[0])
    lm["lower_lip_center"] = int(g.lip_lower_left[0])
    lm["eye_inner_left"] = int(g.eye_upper_left[0])
    lm["eye_outer_left"] = int(g.eye_upper_left[-1])
    ex = fg.EYE_CENTER[0]
    lid_a = g.face_ay[g.eye_upper_left, 0]
    lm["upper_lid_left"] = int(g.eye_upper_left[np.argmin(np.abs(lid_a - ex))])
    lm["lower_lid_left"] = int(g.eye_lower_left[np.argmin(np.abs(g.face_ay[g.eye_lower_left, 0] - ex))])
    skin_idx = np.flatnonzero(skin)
    near = lambda aa, yy: int(skin_idx[np.argmin(np.hypot(*(g.face_ay[skin_idx] - [aa, yy]).T))])
    lm["brow_inner_left"] = near(0.014, 0.0235)
    lm["brow_outer_left"] = near(0.054, 0.0245)
    lm["pupil_left"] = int(np.flatnonzero(g.part == fg.EYEBALL_LEFT)[0])
    for name in list(lm):
        if name.endswith("_left"):
            lm[name[: -len("_left")] + "_right"] = int(m[lm[name]])
    return {k: lm[k] for k in LANDMARKS}


def build_default_rig() -> Rig:
    """Generate the default rig (deterministic, float32; see the module docstring)."""
    from torchface.models import _face_geometry as fg
    from torchface.models._face_shapes import expression_deltas, identity_basis
    from torchface.models._face_texture import build_texture, uv_coordinates

    g = fg.build_geometry()
    deltas = expression_deltas(g)
    identity, identity_names = identity_basis(g)
    regions = _regions(g, deltas)
    f32 = lambda x: torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
    return Rig(
        neutral=f32(g.vertices),
        deltas=f32(deltas),
        triangles=torch.from_numpy(g.triangles.astype(np.int64)),
        names=ARKIT52,
        regions={k: torch.from_numpy(v.astype(bool)) for k, v in regions.items()},
        landmarks=_landmarks(g),
        uvs=f32(uv_coordinates(g)),
        texture=torch.from_numpy(build_texture()),
        identity=f32(identity),
        meta={
            "name": RIG_NAME,
            "generator_version": GENERATOR_VERSION,
            "identity_modes": list(identity_names),
            "units": "m",
        },
    )


def cache_path() -> Path:
    """Disk cache file of the default rig (``$TORCHFACE_CACHE_DIR`` or ``~/.cache/torchface``)."""
    root = os.environ.get("TORCHFACE_CACHE_DIR") or os.path.join(
        os.path.expanduser("~"), ".cache", "torchface"
    )
    return Path(root) / f"default-rig-v{GENERATOR_VERSION}.npz"


def _load_or_build(path: Path) -> Rig:
    if path.is_file():
        try:
            rig = load_rig(path)
            if rig.meta.get("generator_version") == GENERATOR_VERSION and rig.meta.get("name") == RIG_NAME:
                return rig
            log.warning(
                "%s: not the default rig of generator version %d; rebuilding", path, GENERATOR_VERSION
            )
        except RigError as e:
            log.warning("default rig cache unreadable, rebuilding: %s", e)
    rig = build_default_rig()
    try:
        save_rig(rig, path)
    except OSError as e:  # read-only home, full disk: the rig still works
        log.warning("could not write the default rig cache %s: %s", path, e)
    return rig


@functools.lru_cache(maxsize=4)
def _cached(path: str) -> Rig:
    return _load_or_build(Path(path))


def default_rig() -> Rig:
    """The default rig, cached in-process and on disk (see ``cache_path``)."""
    return _cached(str(cache_path()))


def mirror_permutation(rig: Rig) -> Tensor:
    """(V,) long: index of each vertex's mirror image (x negated), by nearest neighbour.

    For the default rig the mirror image is exact (distance 0); for another rig it is the
    closest vertex to the mirrored position.
    """
    from scipy.spatial import cKDTree

    v = rig.neutral.detach().cpu().double().numpy()
    _, idx = cKDTree(v).query(v * np.array([-1.0, 1.0, 1.0]))
    return torch.from_numpy(idx.astype(np.int64))


__all__ = [
    "GENERATOR_VERSION",
    "LANDMARKS",
    "build_default_rig",
    "cache_path",
    "default_rig",
    "mirror_permutation",
]
