"""The blendshape rig: the face model every stage of torchface shares.

Model frame: metres, y up, z out of the face (the direction the face looks), x towards the
subject's own left. ``Left``/``Right`` in shape and region names are the subject's own sides.

A rig holds
- ``neutral``: (V, 3) rest shape;
- ``deltas``: (m, V, 3) blendshape offsets, ``v(w) = neutral + sum_k w_k deltas_k`` with w in [0, 1];
- ``triangles``: (F, 3) long, counter-clockwise seen from outside;
- ``names``: m shape names (the rig's own; ``torchface.models.names`` maps them to ARKit 52);
- optional ``uvs`` (V, 2) in [0, 1] (origin bottom-left, as glTF/OpenGL textures flip) and
  ``texture`` (H, W, 3) uint8 albedo;
- ``regions``: name -> (V,) bool masks; at least ``mouth``, ``eye_left``, ``eye_right``, ``rigid``;
- ``landmarks``: name -> vertex index;
- optional ``identity``: (k, V, 3) identity basis (unit-variance modes) for calibration.

On disk a rig is one ``.npz`` file (no pickles) with ``format = "torchface-rig"`` and an integer
``version``; readers reject other formats and versions with an error naming the file. ``load_rig``
trusts nothing in the file: sizes are checked from the arrays' headers against the file and
``MAX_*`` before anything is read (``torchface.io.npz``), JSON fields are bounded
(``torchface.io.safe_json``), and a rig with no triangles, NaN values or a size that is not a
head's in metres (``HEAD_SIZE_M``; millimetre and centimetre rigs get the scale to apply) is
refused.
"""

from __future__ import annotations

import difflib
import json
import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchface.errors import RigError, ShapeNameError, abbrev, check_trailing
from torchface.geometry.mesh import vertex_normals
from torchface.io.atomic import atomic_path
from torchface.io.npz import NpzLimits, NpzReader, finite_or_fail
from torchface.io.safe_json import loads_bounded

RIG_FORMAT = "torchface-rig"
RIG_VERSION = 1
REQUIRED_REGIONS = ("mouth", "eye_left", "eye_right", "rigid")


def blend(weights: Tensor, neutral: Tensor, deltas: Tensor) -> Tensor:
    """Linear blendshape evaluation.

    weights: (..., m)
    neutral: (V, 3)
    deltas: (m, V, 3)
    returns: (..., V, 3)
    """
    # v[..., i, c] = neutral[i, c] + sum_k w[..., k] * deltas[k, i, c]
    flat = deltas.reshape(deltas.shape[0], neutral.numel())
    out = weights.to(neutral.dtype) @ flat
    return neutral + out.reshape(*weights.shape[:-1], *neutral.shape)


@dataclass(frozen=True)
class Rig:
    """A blendshape face rig (see the module docstring for fields and frames)."""

    neutral: Tensor
    deltas: Tensor
    triangles: Tensor
    names: tuple[str, ...]
    regions: dict[str, Tensor] = field(default_factory=dict)
    landmarks: dict[str, int] = field(default_factory=dict)
    uvs: Tensor | None = None
    texture: Tensor | None = None
    identity: Tensor | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        validate(self)

    # ------------------------------------------------------------------ sizes
    @property
    def num_vertices(self) -> int:
        return int(self.neutral.shape[0])

    @property
    def num_shapes(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        """Position of shape ``name``; ``ShapeNameError`` naming it and the closest names if absent."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ShapeNameError(_no_shape(name, self.names)) from None

    # ------------------------------------------------------------- evaluation
    def evaluate(self, weights: Tensor, identity_coeffs: Tensor | None = None) -> Tensor:
        """Vertices for blendshape weights (and optionally identity coefficients).

        weights: (..., m)
        identity_coeffs: (..., k) or None; needs ``identity``
        returns: (..., V, 3) in the model frame, metres
        """
        check_trailing("weights", weights, (self.num_shapes,))
        out = blend(weights, self.neutral, self.deltas)
        if identity_coeffs is not None:
            if self.identity is None:
                raise RigError("identity_coeffs given but the rig has no identity basis")
            check_trailing("identity_coeffs", identity_coeffs, (self.identity.shape[0],))
            out = out + blend(identity_coeffs, torch.zeros_like(self.neutral), self.identity)
        return out

    def normals(self, vertices: Tensor) -> Tensor:
        """Unit vertex normals of posed/blended vertices (..., V, 3)."""
        return vertex_normals(vertices, self.triangles)

    def zeros(self, *batch: int) -> Tensor:
        """Neutral weights (*batch, m) with the rig's dtype and device."""
        return self.neutral.new_zeros(*batch, self.num_shapes)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Rig:
        """A copy with floating-point arrays cast to ``dtype``/``device``."""

        def cast(t: Tensor) -> Tensor:
            return t.to(device=device, dtype=dtype if t.is_floating_point() else None)

        return replace(
            self,
            neutral=cast(self.neutral),
            deltas=cast(self.deltas),
            triangles=self.triangles.to(device=device),
            regions={k: v.to(device=device) for k, v in self.regions.items()},
            uvs=None if self.uvs is None else cast(self.uvs),
            texture=None if self.texture is None else self.texture.to(device=device),
            identity=None if self.identity is None else cast(self.identity),
        )

    def with_identity(self, coeffs: Tensor) -> Rig:
        """The rig with its neutral moved by identity coefficients (k,) (deltas unchanged)."""
        if self.identity is None:
            raise RigError("rig has no identity basis")
        neutral = self.neutral + torch.einsum("k,kvc->vc", coeffs.to(self.neutral), self.identity)
        return replace(self, neutral=neutral)

    # ---------------------------------------------------------------- summary
    def summary(self) -> dict[str, Any]:
        """JSON-ready description (the fields of ``torchface model info --json``)."""
        lo = self.neutral.min(dim=0).values
        hi = self.neutral.max(dim=0).values
        return {
            "name": self.meta.get("name", ""),
            "vertices": self.num_vertices,
            "triangles": int(self.triangles.shape[0]),
            "shapes": self.num_shapes,
            "names": list(self.names),
            "bbox_m": [round(float(x), 6) for x in (hi - lo)],
            "has_texture": self.texture is not None,
            "has_uvs": self.uvs is not None,
            "identity_modes": 0 if self.identity is None else int(self.identity.shape[0]),
            "regions": {k: int(v.sum()) for k, v in self.regions.items()},
            "landmarks": dict(self.landmarks),
            "meta": self.meta,
        }


def _no_shape(name: str, names: tuple[str, ...] | list[str]) -> str:
    """The message for a shape ``name`` not in ``names``: the closest names (case aside), or
    the first few names when none is close.

    >>> print(_no_shape("JawOpn", ("jawOpen", "jawLeft", "eyeBlinkLeft")))
    rig has no shape 'JawOpn'; the closest of its 3 shape names: 'jawOpen'
    >>> print(_no_shape("x", ("jawOpen",)))
    rig has no shape 'x'; its 1 shape names: 'jawOpen'
    """
    by_lower: dict[str, str] = {}
    for n in names:
        by_lower.setdefault(n.lower(), n)
    close = [by_lower[c] for c in difflib.get_close_matches(name.lower(), list(by_lower), n=3, cutoff=0.6)]
    if close:
        closest = ", ".join(repr(c) for c in close)
        return f"rig has no shape {abbrev(name)}; the closest of its {len(names)} shape names: {closest}"
    shown = ", ".join(repr(n) for n in names[:8]) + (", ..." if len(names) > 8 else "")
    return f"rig has no shape {abbrev(name)}; its {len(names)} shape names: {shown}"


def validate(rig: Rig) -> None:
    """Raise ``RigError`` naming the field if the rig's arrays are inconsistent."""

    def fail(msg: str) -> None:
        raise RigError(f"inconsistent rig{_origin(rig.meta)}: {msg}")

    if rig.neutral.ndim != 2 or rig.neutral.shape[1] != 3:
        fail(f"neutral must be (V, 3), got {tuple(rig.neutral.shape)}")
    V = rig.neutral.shape[0]
    m = len(rig.names)
    if tuple(rig.deltas.shape) != (m, V, 3):
        fail(f"deltas must be (m={m}, V={V}, 3), got {tuple(rig.deltas.shape)}")
    if len(set(rig.names)) != m:
        dup = sorted({n for n in rig.names if rig.names.count(n) > 1})
        fail(f"duplicate shape names {dup}")
    if rig.triangles.ndim != 2 or rig.triangles.shape[1] != 3:
        fail(f"triangles must be (F, 3), got {tuple(rig.triangles.shape)}")
    if rig.triangles.dtype not in (torch.int64, torch.int32):
        fail(f"triangles must be integer, got {rig.triangles.dtype}")
    if rig.triangles.numel() and (int(rig.triangles.min()) < 0 or int(rig.triangles.max()) >= V):
        lo, hi = int(rig.triangles.min()), int(rig.triangles.max())
        fail(f"triangle indices must lie in [0, {V}), got [{lo}, {hi}]")
    for name, t in (
        ("neutral", rig.neutral),
        ("deltas", rig.deltas),
        ("uvs", rig.uvs),
        ("identity", rig.identity),
    ):
        if t is not None and not bool(torch.isfinite(t).all()):
            bad = int((~torch.isfinite(t)).sum())
            fail(f"{name} has {bad} NaN or infinite values")
    if rig.uvs is not None and tuple(rig.uvs.shape) != (V, 2):
        fail(f"uvs must be (V={V}, 2), got {tuple(rig.uvs.shape)}")
    if rig.texture is not None:
        if rig.texture.ndim != 3 or rig.texture.shape[2] != 3 or rig.texture.dtype != torch.uint8:
            fail(f"texture must be (H, W, 3) uint8, got {tuple(rig.texture.shape)} {rig.texture.dtype}")
        if rig.uvs is None:
            fail("texture given without uvs")
    if rig.identity is not None and (rig.identity.ndim != 3 or tuple(rig.identity.shape[1:]) != (V, 3)):
        fail(f"identity must be (k, V={V}, 3), got {tuple(rig.identity.shape)}")
    for name, mask in rig.regions.items():
        if tuple(mask.shape) != (V,) or mask.dtype != torch.bool:
            fail(f"region {name!r} must be a (V={V},) bool mask, got {tuple(mask.shape)} {mask.dtype}")
    for name, idx in rig.landmarks.items():
        if not 0 <= int(idx) < V:
            fail(f"landmark {name!r} index {idx} outside [0, {V})")


def _origin(meta: dict[str, Any]) -> str:
    src = meta.get("source_file")
    return f" ({src})" if src else ""


# -------------------------------------------------------------------- file format
def save_rig(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """Write ``rig`` to ``path`` (.npz) atomically; returns the path."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {
        "format": np.array(RIG_FORMAT),
        "version": np.array(RIG_VERSION),
        "neutral": rig.neutral.detach().cpu().numpy(),
        "deltas": rig.deltas.detach().cpu().numpy(),
        "triangles": rig.triangles.cpu().numpy().astype(np.int64),
        "names": np.array(json.dumps(list(rig.names))),
        "landmarks": np.array(json.dumps({k: int(v) for k, v in rig.landmarks.items()})),
        "meta": np.array(json.dumps({k: v for k, v in rig.meta.items() if k != "source_file"})),
        "region_names": np.array(json.dumps(list(rig.regions))),
    }
    for name, mask in rig.regions.items():
        arrays[f"region/{name}"] = mask.cpu().numpy()
    for name in ("uvs", "texture", "identity"):
        t = getattr(rig, name)
        if t is not None:
            arrays[name] = t.detach().cpu().numpy()
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    return path


RIG_LIMITS = NpzLimits(max_array_bytes=1 << 30, max_total_bytes=3 << 30)
"""Bounds on a rig file's archive: 1 GiB per array, 3 GiB in all."""

MAX_VERTICES = 2_000_000
MAX_SHAPES = 1024
MAX_TRIANGLES = 8_000_000
MAX_TEXTURE_SIDE = 8192
MAX_IDENTITY_MODES = 1024
MAX_JSON_CHARS = 16 << 20  # names, landmarks, meta, region names

HEAD_SIZE_M = (0.001, 2.0)
"""A rig's largest bounding-box side must lie in this range (metres): a head is 0.05-0.5 m; a rig
bigger than 2 m is in other units (millimetres or centimetres), smaller than 1 mm is degenerate."""


def _units_problem(extent: float) -> str | None:
    """Why a rig whose largest bounding-box side is ``extent`` is not in metres, or None."""
    lo, hi = HEAD_SIZE_M
    if lo <= extent <= hi:
        return None
    if extent > hi:
        for unit, scale in (("millimetres", 0.001), ("centimetres", 0.01)):
            if 0.03 <= extent * scale <= 1.0:  # a face or a head with neck, once rescaled
                return (
                    f"the neutral is {extent:.4g} units across, too big for a head in metres: "
                    f"looks like {unit}: scale by {scale} (torchface rigs are in metres)"
                )
        return (
            f"the neutral is {extent:.4g} units across: a head is 0.05-0.5 m (torchface rigs are in metres)"
        )
    return f"the neutral is only {extent:.3g} m across: its vertices (nearly) coincide"


def load_rig(path: str | os.PathLike[str], dtype: torch.dtype = torch.float32) -> Rig:
    """Read a rig written by ``save_rig``; ``RigError`` naming the file on any problem.

    Sizes are checked from the arrays' headers before any data is read (``torchface.io.npz``);
    then the values: finite, triangle indices in range, at least one triangle, metres.
    """
    path = Path(path)
    with NpzReader(path, RigError, RIG_LIMITS, "rig file") as z:
        if "format" not in z:
            z.fail(f"not a torchface rig file (no 'format' array; expected {RIG_FORMAT!r})")
        fmt = z.string("format", max_chars=256)
        if fmt != RIG_FORMAT:
            z.fail(f"not a torchface rig file (format field is {fmt!r}, expected {RIG_FORMAT!r})")
        if "version" not in z:
            z.fail("rig file lacks the field 'version'")
        version = z.integer("version")
        if version != RIG_VERSION:
            z.fail(
                f"rig file version {version} is not supported (this torchface reads version {RIG_VERSION})"
            )
        for key in ("neutral", "deltas", "triangles", "names", "landmarks", "meta", "region_names"):
            if key not in z:
                z.fail(f"rig file lacks the field {key!r}")

        # shapes from the headers first: nothing large is read before they agree
        V = z.check("neutral", "iuf", shape=(None, 3)).shape[0]
        if V > MAX_VERTICES:
            z.fail(f"{V} vertices, more than the {MAX_VERTICES} allowed", "neutral")
        m = z.check("deltas", "iuf", ndim=3).shape[0]
        if m > MAX_SHAPES:
            z.fail(f"{m} shapes, more than the {MAX_SHAPES} allowed", "deltas")
        z.check("deltas", shape=(m, V, 3))
        F = z.check("triangles", "iu", shape=(None, 3)).shape[0]
        if F == 0:
            z.fail("the rig has no triangles: the tracker needs a surface", "triangles")
        if F > MAX_TRIANGLES:
            z.fail(f"{F} triangles, more than the {MAX_TRIANGLES} allowed", "triangles")
        if "uvs" in z:
            z.check("uvs", "iuf", shape=(V, 2))
        if "texture" in z:
            H, W, _ = z.check("texture", "u", shape=(None, None, 3)).shape
            if z.header("texture").dtype != np.uint8:
                z.fail(f"expected uint8 texels, got {z.header('texture').describe()}", "texture")
            if max(H, W) > MAX_TEXTURE_SIDE:
                z.fail(f"texture {W} x {H} is larger than {MAX_TEXTURE_SIDE} on a side", "texture")
        if "identity" in z:
            k = z.check("identity", "iuf", ndim=3).shape[0]
            if k > MAX_IDENTITY_MODES:
                z.fail(f"{k} identity modes, more than the {MAX_IDENTITY_MODES} allowed", "identity")
            z.check("identity", shape=(k, V, 3))

        names = _json_field(z, "names", list)
        if not all(isinstance(n, str) and n for n in names):
            z.fail("expected a JSON list of non-empty strings", "names")
        region_names = _json_field(z, "region_names", list)
        if not all(isinstance(n, str) and n for n in region_names):
            z.fail("expected a JSON list of non-empty strings", "region_names")
        landmarks_raw = _json_field(z, "landmarks", dict)
        landmarks: dict[str, int] = {}
        for k_, v_ in landmarks_raw.items():
            if isinstance(v_, bool) or not isinstance(v_, int):
                z.fail(f"landmark {k_!r} is {v_!r}, not a vertex index", "landmarks")
            landmarks[k_] = v_
        meta = _json_field(z, "meta", dict)
        regions: dict[str, Tensor] = {}
        for n in region_names:
            key = f"region/{n}"
            if key not in z:
                z.fail(f"rig file lacks the field {key!r} (listed in region_names)")
            regions[n] = torch.from_numpy(z.array(key, "b", shape=(V,)))

        def floats(name: str) -> Tensor:
            return torch.from_numpy(finite_or_fail(z, name, z.array(name))).to(dtype)

        neutral = floats("neutral")
        deltas = floats("deltas")
        triangles = torch.from_numpy(z.array("triangles").astype(np.int64, copy=False))
        uvs = floats("uvs") if "uvs" in z else None
        texture = torch.from_numpy(z.array("texture")) if "texture" in z else None
        identity = floats("identity") if "identity" in z else None

    extent = float((neutral.max(dim=0).values - neutral.min(dim=0).values).max())
    problem = _units_problem(extent)
    if problem:
        raise RigError(f"{path}: {problem}")
    meta = dict(meta)
    meta["source_file"] = str(path)
    rig = Rig(
        neutral=neutral,
        deltas=deltas,
        triangles=triangles,
        names=tuple(names),
        regions=regions,
        landmarks=landmarks,
        uvs=uvs,
        texture=texture,
        identity=identity,
        meta=meta,
    )
    for name, t in (("deltas", deltas), ("identity", identity)):
        # a shape that moves a vertex further than the head is wide is in other units than the
        # neutral (or damaged); tracking with it gives nonsense, not an error
        reach = float(t.abs().max()) if t is not None and t.numel() else 0.0
        if reach > extent:
            raise RigError(
                f"{path}: member {name!r} moves a vertex by {reach:.4g}, more than the neutral's "
                f"{extent:.4g} m extent: not in the neutral's units (metres)"
            )
    return rig


def _json_field(z: NpzReader, name: str, kind: type) -> Any:
    if z.header(name).dtype.kind != "U" or z.header(name).shape != ():
        z.fail(f"expected a JSON string, got {z.header(name).describe()}", name)
    value = loads_bounded(z.string(name), f"{z.path}: member {name!r}", RigError, max_bytes=MAX_JSON_CHARS)
    if not isinstance(value, kind):
        want = "a JSON list" if kind is list else "a JSON object"
        z.fail(f"expected {want}, got {type(value).__name__}", name)
    return value
