"""Weights in a rig's own shape names: a CSV table ``time_s,<name>,<name>,...``, one row a frame.

Live Link Face CSV (``torchface.io.livelink``) carries ARKit's 52; this table carries any rig's
shapes unchanged (ICT's ``browInnerUp_L``, a user rig's own names), so nothing is lost by mapping.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path


class WeightsTableError(TorchfaceError):
    """A weights table is malformed; the message names the file and line."""


def write_weights_table(
    path: str | os.PathLike[str], times: np.ndarray, weights: np.ndarray, names: Sequence[str]
) -> Path:
    """Write ``times`` (T,) seconds and ``weights`` (T, m) under ``names`` (m), atomically."""
    weights = np.asarray(weights)
    if weights.ndim != 2 or weights.shape != (len(times), len(names)):
        raise WeightsTableError(
            f"{path}: weights must be (T={len(times)}, m={len(names)}), got {weights.shape}"
        )
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time_s", *names])
        for t, row in zip(times, weights):
            w.writerow([f"{t:.6f}", *(f"{v:.6f}" for v in row)])
    return Path(path)


WEIGHT_TOLERANCE = 1e-6
"""How far outside [0, 1] a stored weight may be (six decimals are written)."""


def parse_weights_row(
    fields: Sequence[str], m: int, where: str, error: type[TorchfaceError] = WeightsTableError
) -> list[float]:
    """The numbers of one row ``time, w_1..w_m``, checked: ``m + 1`` fields, all numbers, finite,
    the weights in [0, 1]. Raises ``error`` with ``where`` (file and line) in front."""
    if len(fields) != m + 1:
        raise error(f"{where}: expected {m + 1} fields, got {len(fields)}")
    try:
        values = [float(v) for v in fields]
    except ValueError:
        raise error(f"{where}: a value is not a number") from None
    if not all(math.isfinite(v) for v in values):
        raise error(f"{where}: a time or weight is not finite")
    if any(not -WEIGHT_TOLERANCE <= v <= 1.0 + WEIGHT_TOLERANCE for v in values[1:]):
        raise error(f"{where}: a weight outside [0, 1]")
    return values


def read_weights_table(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """(times (T,), weights (T, m), names) of a table written by ``write_weights_table``.

    Raises ``WeightsTableError`` naming the file and line for text that is not UTF-8, a row of
    the wrong length, a value that is not a number, a non-finite time or weight, or a weight
    outside [0, 1].
    """
    path = Path(path)
    try:
        data_bytes = path.read_bytes()
    except OSError as e:
        raise WeightsTableError(f"{path}: cannot read ({e.strerror or e})") from None
    try:
        text = data_bytes.decode("utf-8")
    except UnicodeDecodeError as e:
        line = data_bytes.count(b"\n", 0, e.start) + 1
        raise WeightsTableError(f"{path}: line {line}: not UTF-8 text (byte {e.start})") from None
    try:
        rows = list(csv.reader(text.splitlines()))
    except csv.Error as e:  # a field over the csv module's size limit, a NUL byte
        raise WeightsTableError(f"{path}: not a CSV table ({e})") from None
    if not rows or rows[0][:1] != ["time_s"]:
        raise WeightsTableError(f"{path}: line 1: expected a header starting with 'time_s'")
    names = tuple(rows[0][1:])
    data = [
        parse_weights_row(row, len(names), f"{path}: line {i}") for i, row in enumerate(rows[1:], start=2)
    ]
    arr = np.asarray(data, dtype=np.float64).reshape(-1, len(names) + 1)
    return arr[:, 0], arr[:, 1:], names
