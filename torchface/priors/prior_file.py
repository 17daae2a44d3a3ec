"""The prior file: a versioned ``.npz`` of a fitted window MPPCA (no pickles).

Arrays: ``format`` = "torchface-prior", ``version`` (int), ``names`` (m,) the shape names the
prior was fitted for (a rig's, in its order), ``n`` (frames of history), ``fps`` (frame rate of
the windows), ``K``, ``q``, ``pi`` (K,), ``mu`` (K, D), ``W`` (K, D, q), ``sigma2`` (K,) float64,
``window_order`` = "oldest_first", ``report`` (a JSON string: the training summary).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path
from torchface.io.npz import NpzLimits, NpzReader, finite_or_fail
from torchface.priors.mppca import MPPCAParams
from torchface.priors.runtime import WindowPrior

FORMAT = "torchface-prior"
VERSION = 1
WINDOW_ORDER = "oldest_first"


class PriorFileError(TorchfaceError):
    """A prior file cannot be read or does not fit the rig; the message names file and why."""


@dataclass
class Prior:
    """A fitted animation prior: MPPCA over windows of n+1 frames of the shapes ``names``.

    params: the MPPCA (float64), D = (n + 1) * len(names); fps: frame rate of the windows;
    summary: what training reported (JSON-serialisable)
    """

    params: MPPCAParams
    n: int
    names: tuple[str, ...]
    fps: float
    summary: dict[str, Any] = field(default_factory=dict)

    def window_prior(self, dtype: torch.dtype = torch.float64) -> WindowPrior:
        """The runtime object the tracker calls."""
        return WindowPrior(self.params, self.n, self.names, self.fps, dtype=dtype)


def save_prior(path: str | os.PathLike[str], prior: Prior) -> Path:
    """Write ``prior`` to ``path`` (.npz) atomically."""
    p = prior.params.to(torch.float64)
    arrays = {
        "format": np.array(FORMAT),
        "version": np.array(VERSION, dtype=np.int64),
        "names": np.array(list(prior.names), dtype=str),
        "n": np.array(prior.n, dtype=np.int64),
        "fps": np.array(prior.fps, dtype=np.float64),
        "K": np.array(p.K, dtype=np.int64),
        "q": np.array(p.q, dtype=np.int64),
        "window_order": np.array(WINDOW_ORDER),
        "pi": p.pi.numpy(),
        "mu": p.mu.numpy(),
        "W": p.W.numpy(),
        "sigma2": p.sigma2.numpy(),
        "report": np.array(json.dumps(prior.summary, default=str)),
    }
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez(f, **arrays)  # type: ignore[arg-type]
    return Path(path)


def name_differences(prior_names: Sequence[str], rig_names: Sequence[str]) -> str | None:
    """A description of how two name lists differ, or None when they are equal."""
    if tuple(prior_names) == tuple(rig_names):
        return None
    a, b = list(prior_names), list(rig_names)
    parts = []
    missing = [x for x in a if x not in b]
    extra = [x for x in b if x not in a]
    if missing:
        parts.append(f"names missing in the rig: {missing}")
    if extra:
        parts.append(f"names extra in the rig: {extra}")
    if not missing and not extra:
        moved = [(x, i, b.index(x)) for i, x in enumerate(a) if b.index(x) != i]
        shown = ", ".join(f"{x} (prior {i}, rig {j})" for x, i, j in moved[:8])
        more = f" and {len(moved) - 8} more" if len(moved) > 8 else ""
        parts.append(f"same names in a different order: {shown}{more}")
    return "; ".join(parts)


PRIOR_LIMITS = NpzLimits(max_array_bytes=1 << 30, max_total_bytes=2 << 30)
"""Bounds on a prior file's archive: 1 GiB per array, 2 GiB in all."""

MAX_COMPONENTS = 4096
MAX_DIMS = 1 << 20  # D = (n + 1) m
MAX_SHAPES = 1024
PI_SUM_TOLERANCE = 1e-6


def load_prior(path: str | os.PathLike[str], rig_names: Sequence[str] | None = None) -> Prior:
    """Read a prior file; with ``rig_names``, refuse it unless its names equal them (in order).

    Everything is checked before use (``PriorFileError`` naming the file and the array): the
    archive and the arrays' headers (``torchface.io.npz``), the header integers against the
    arrays' shapes, then the values: finite, sigma2 > 0, pi >= 0 summing to 1, fps > 0.
    """
    file = str(path)
    with NpzReader(path, PriorFileError, PRIOR_LIMITS, "prior file") as z:
        if "format" not in z:
            z.fail(f"not a torchface prior (no 'format' array; expected {FORMAT!r})")
        fmt = z.string("format", max_chars=256)
        if fmt != FORMAT:
            z.fail(f"not a torchface prior (format: {fmt}; expected {FORMAT!r})")
        if "version" not in z:
            z.fail("lacks the array 'version'")
        version = z.integer("version")
        if version != VERSION:
            z.fail(f"prior format version {version} is not supported (expected {VERSION})")
        need = ("names", "n", "fps", "K", "q", "pi", "mu", "W", "sigma2")
        lacking = [k for k in need if k not in z]
        if lacking:
            z.fail(f"lacks the arrays {lacking}")
        order = z.string("window_order", max_chars=256) if "window_order" in z else WINDOW_ORDER
        if order != WINDOW_ORDER:
            z.fail(f"window order {order!r} is not supported (expected {WINDOW_ORDER!r})")
        m = z.check("names", "U", ndim=1).shape[0]
        if not 1 <= m <= MAX_SHAPES:
            z.fail(f"{m} names; expected 1 to {MAX_SHAPES}", "names")
        names = z.strings("names")
        if not all(names) or len(set(names)) != len(names):
            dup = sorted({x for x in names if names.count(x) > 1})
            z.fail(f"names must be distinct and non-empty (repeated: {dup})", "names")
        n = z.integer("n", lo=0, hi=MAX_DIMS)
        K = z.integer("K", lo=1, hi=MAX_COMPONENTS)
        D = (n + 1) * m
        if D > MAX_DIMS:
            z.fail(f"windows of (n+1)*m = {D} dims, more than the {MAX_DIMS} allowed", "n")
        q = z.integer("q", lo=0, hi=D - 1)
        fps = z.number("fps", positive=True)
        # the arrays' headers against the header integers before reading them
        try:
            for key, want in (("pi", (K,)), ("mu", (K, D)), ("W", (K, D, q)), ("sigma2", (K,))):
                z.check(key, "iuf", shape=want)
        except PriorFileError as e:
            raise PriorFileError(
                f"{e} (header says K={K}, D=(n+1)*m={D}, q={q}): inconsistent parameters"
            ) from None
        arrays = {
            k: finite_or_fail(z, k, z.array(k)).astype(np.float64, copy=False)
            for k in ("pi", "mu", "W", "sigma2")
        }
        summary = z.json("report") if "report" in z else {}
        if not isinstance(summary, dict):
            z.fail(f"expected a JSON object, got {type(summary).__name__}", "report")
    pi, sigma2 = arrays["pi"], arrays["sigma2"]
    if not np.all(sigma2 > 0):
        raise PriorFileError(
            f"{file}: sigma2 must be > 0, got {sigma2[~(sigma2 > 0)][:4].tolist()} (component noise)"
        )
    if np.any(pi < 0) or abs(float(pi.sum()) - 1.0) > PI_SUM_TOLERANCE:
        raise PriorFileError(
            f"{file}: pi must be >= 0 and sum to 1, got {pi[:8].tolist()} (sum {float(pi.sum()):.9g})"
        )
    params = MPPCAParams(*(torch.from_numpy(arrays[k]) for k in ("pi", "mu", "W", "sigma2")))
    if rig_names is not None:
        diff = name_differences(names, rig_names)
        if diff:
            raise PriorFileError(
                f"{file}: the prior's {len(names)} shapes do not match the rig's {len(rig_names)}: {diff}"
            )
    return Prior(params, n, names, fps, summary)
