"""Which rig a tracking result belongs to: the record ``diagnostics.json`` keeps, and the check.

A result's weights only mean something on the rig that was tracked: the same weights on another
rig of the same shape names (the default template instead of the user's calibrated rig) give
another face, silently. So the writer records the rig's identity (``rig_identity``: its name,
shape count, vertex count and a content hash) under ``diagnostics.json``'s ``rig_identity``,
and the readers that pair a result with a rig (``export``, ``qa``, ``evaluate``) call
``check_result_rig`` before using them together.

The hash is SHA-256 over the shape names, the neutral and the deltas (shapes in name order) as
little-endian float32 and the triangles as int64: it does not depend on the dtype a rig was
loaded in nor on the order its shapes are listed in, and it changes with any edit of the
geometry or the names (not with UVs, texture, regions or metadata, which do not change what the
weights mean).

A result written before the record existed has none: the check warns and goes on (it cannot
tell), rather than refusing results that worked before.

A run that adapted the rig to the person (``adapt``) also writes the adapted rig, ``rig.npz``
in the result folder (``write_adapted_rig``), and records it under ``adaptation.rig_identity``:
the check accepts either rig (the same shapes, the template's or the person's neutral).
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.models.rig import Rig

log = logging.getLogger(__name__)

RECORD_KEY = "rig_identity"
ADAPTED_RIG = "rig.npz"
"""The adapted rig's file in a result folder."""


class RigMismatchError(TorchfaceError):
    """The rig given is not the one the result was tracked with."""


def rig_hash(rig: Rig) -> str:
    """SHA-256 (hex) of the rig's names, neutral, deltas and triangles (module docstring)."""
    # shapes in name order: the same rig with its shapes listed in another order is the same rig
    order = sorted(range(rig.num_shapes), key=lambda k: rig.names[k])
    h = hashlib.sha256()
    deltas = rig.deltas[order] if order else rig.deltas
    arrays = ((rig.neutral, "<f4"), (deltas, "<f4"), (rig.triangles, "<i8"))
    # names and shapes as JSON first: no two different rigs give the same byte stream (a name
    # holding the separator, or arrays of other shapes whose bytes happen to line up)
    layout = {"names": [rig.names[k] for k in order], "shapes": [list(t.shape) for t, _ in arrays]}
    h.update(json.dumps(layout).encode("utf-8"))
    for t, dtype in arrays:
        h.update(np.ascontiguousarray(t.detach().cpu().numpy(), dtype=dtype).tobytes())
    return h.hexdigest()


def rig_identity(rig: Rig) -> dict[str, Any]:
    """The record of ``rig`` a result keeps: ``name``, ``shapes``, ``vertices``, ``sha256``."""
    return {
        "name": str(rig.meta.get("name", "")),
        "shapes": rig.num_shapes,
        "vertices": rig.num_vertices,
        "sha256": rig_hash(rig),
    }


def _describe(rec: dict[str, Any]) -> str:
    name = f"'{rec.get('name')}', " if rec.get("name") else ""
    digest = str(rec.get("sha256"))[:12]
    return f"{name}{rec.get('vertices')} vertices, {rec.get('shapes')} shapes, sha256 {digest}"


def check_result_rig(meta: dict[str, Any], rig: Rig, spec: str, result: object, hint: str = "") -> bool:
    """Refuse ``rig`` (given as ``spec``) for the result ``result`` (its folder, for messages)
    unless it is the rig recorded in the result's diagnostics ``meta``.

    Returns True when checked, False when the result has no record (an older result: logged as a
    warning). Raises ``RigMismatchError`` naming both rigs and ``hint`` (what to do instead).
    """
    rec = meta.get(RECORD_KEY)
    adapted = meta.get("adaptation")
    if isinstance(adapted, dict) and isinstance(adapted.get(RECORD_KEY), dict):
        mine = rig_identity(rig)
        if all(adapted[RECORD_KEY].get(k) == mine[k] for k in ("shapes", "vertices", "sha256")):
            return True  # the rig the run adapted to the person
    if not isinstance(rec, dict):
        log.warning(
            "%s: the result does not record its rig (written before rig records); cannot check that "
            "%s is the rig it was tracked with",
            result,
            spec,
        )
        return False
    mine = rig_identity(rig)
    differ = [k for k in ("shapes", "vertices", "sha256") if rec.get(k) != mine[k]]
    if differ:
        tracked = meta.get("rig")
        was = f" ({tracked})" if tracked else ""
        raise RigMismatchError(
            f"rig {spec}: not the rig {result} was tracked with{was}: that rig has {_describe(rec)}; "
            f"this one {_describe(mine)} ({', '.join(differ)} differ)" + (f"; {hint}" if hint else "")
        )
    return True


def write_adapted_rig(tracker: Any, out: Path) -> dict[str, Any] | None:
    """Write ``tracker``'s adapted rig as ``out/rig.npz`` (atomically; the input rig's file
    format, vertex order and shape names) and return diagnostics.json's ``adaptation`` entry:
    the file, its record, how many identity updates were applied (the others were held: no
    evidence yet that the face is not the rig's), and every update (the identity's, and the
    learnt texture's: the rig then carries that texture). None when the tracker did not adapt."""
    from torchface.models.rig import save_rig

    stage = tracker.adaptation_stage
    if not stage.active:
        return None
    stage.close()  # a running update finishes first: its rig is the take's last
    rig = stage.rig()
    assert rig is not None  # an active stage has one
    path = save_rig(rig.to(dtype=torch.float32), Path(out) / ADAPTED_RIG)
    ups = stage.updates
    applied = sum(u["applied"] for u in ups)
    if ups and not applied:  # say why rig.npz is the input rig: users expect it to change
        log.info(
            "adaptation: %d updates, none applied: the depth never showed the face differs from the rig "
            "(evidence at most %.1f, %.1f needed); rig.npz is the rig as it was",
            len(ups), max(u["evidence"] for u in ups), ups[-1]["evidence_needed"],
        )  # fmt: skip
    else:
        log.info("adaptation: %d of %d updates applied", applied, len(ups))
    return {
        "rig": path.name,
        RECORD_KEY: rig_identity(rig),
        "applied": applied,
        "updates": ups,
        "albedo_updates": stage.albedo_updates,
        "errors": list(stage.errors),
        "dropped_offers": stage.dropped_offers,
    }
