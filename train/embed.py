"""The landmark embedding of a rig (``torchface-train embed``, and the last step of ``train rig``).

``run(rig_spec, out=None)`` makes the embedding (``torchface.landmarks.embedding``: renders of
the neutral, the landmark detector, back-projection, fusion) and writes it beside the rig file
(``RIG.landmarks.npz``, where ``embedding_for`` looks first) or to ``out``. ``write_beside`` is
what ``train rig`` calls after writing a user rig: without the ``landmarks`` or ``render`` extra
it logs why and writes nothing (the rig works without; ``embedding_for`` makes one later).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError
from torchface.landmarks.embedding import (
    Detector,
    EmbeddingError,
    beside_path,
    detector_from_spec,
    make_embedding,
    save_embedding,
)
from torchface.models.rig import Rig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class EmbedResult:
    path: Path
    report: dict[str, Any]


def summary(made: Any) -> dict[str, Any]:
    """JSON-ready figures of a ``MadeEmbedding``: landmarks, groups, spread per group (mm)."""
    emb = made.embedding
    groups = {
        g: {"n": len(pos), "spread_mm_median": round(float(np.nanmedian(made.spread_mm[pos])), 3)}
        for g, pos in emb.groups.items()
    }
    return {
        "landmarks": len(emb.ids),
        "spread_mm_median": round(float(np.nanmedian(made.spread_mm)), 3),
        "groups": groups,
        "seconds": round(made.seconds, 2),
    }


def embed_rig(rig: Rig, out: str | Path, detect: Detector | None = None) -> EmbedResult:
    """Make ``rig``'s embedding with ``detect`` (default: the landmark runtime) and write ``out``."""
    made = make_embedding(rig, detect if detect is not None else detector_from_spec(None))
    path = save_embedding(made, out)
    log.info("wrote %s (%d landmarks in %.1f s)", path, len(made.embedding.ids), made.seconds)
    return EmbedResult(path, {"path": str(path), **summary(made)})


def run(rig_spec: str, out: str | Path | None = None, detector: str | None = None) -> EmbedResult:
    """``torchface-train embed``: the rig ``rig_spec`` (a file or ``default``) -> its embedding
    file (``out``, default beside the rig file)."""
    from torchface.models import open_rig

    rig = open_rig(rig_spec)
    if out is None:
        src = rig.meta.get("source_file")
        if str(rig_spec) == "default" or not src:
            raise EmbeddingError(f"rig {rig_spec!r} has no file to write beside: give --out")
        out = beside_path(src)
    return embed_rig(rig, out, detector_from_spec(detector))


def write_beside(rig: Rig, rig_path: str | Path, detect: Detector | None = None) -> dict[str, Any] | None:
    """After ``train rig`` wrote ``rig`` to ``rig_path``: its embedding beside it, or None (logged)
    when the landmark runtime or the renderer is missing or no face is found in the renders."""
    try:
        return embed_rig(rig, beside_path(rig_path), detect).report
    except (ImportError, TorchfaceError) as e:  # a missing extra (named), no bundle, no face
        log.warning("no landmark embedding for %s: %s", rig_path, e)
    return None
