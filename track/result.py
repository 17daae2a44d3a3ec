"""Reading a tracking result folder back (what ``batch`` and ``live`` write; see track/batch.py).

``load_result(outdir)`` gives one aligned view of the take: every frame of ``diagnostics.json``
in order, with its status, and, for the frames with a pose, the pose from ``poses.txt`` and the
rig weights from ``weights_rig.csv`` (matched by timestamp). Exports and the QA video read
results through this one function, so they agree on which frames exist.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError
from torchface.io.table import read_weights_table
from torchface.sensors.tum import read_tum_trajectory
from track.outputs import DIAGNOSTICS, DIAGNOSTICS_FORMAT, POSES, WEIGHTS_RIG

MATCH_TOL_S = 1e-4  # result files keep 6 decimals of the source's timestamps


class ResultError(TorchfaceError):
    """A tracking result folder is missing a file or its files disagree."""


@dataclass(frozen=True)
class TrackingResult:
    """One take's tracking result, frame by frame (T frames, P of them with a pose).

    times: (T,) seconds, the source's timestamps
    indices: (T,) the source's frame indices
    status: (T,) ``init | tracking | lost | recovered``
    has_pose: (T,) bool
    cam_from_head: (T, 4, 4) float64; NaN where there is no pose
    weights: (T, m) float64 rig weights in ``names`` order; NaN where there is no pose
    names: the rig's shape names as written in ``weights_rig.csv``
    per_frame: the raw per-frame entries of ``diagnostics.json`` (residuals, timings, reasons)
    meta: the rest of ``diagnostics.json`` (source, rig, config, timings)
    fps: the take's frame rate (median frame step)
    """

    dir: Path
    times: np.ndarray
    indices: np.ndarray
    status: tuple[str, ...]
    has_pose: np.ndarray
    cam_from_head: np.ndarray
    weights: np.ndarray
    names: tuple[str, ...]
    per_frame: tuple[dict[str, Any], ...]
    meta: dict[str, Any]
    fps: float

    @property
    def frames(self) -> int:
        return len(self.times)

    def posed(self) -> np.ndarray:
        """(P,) positions of the frames with a pose."""
        return np.nonzero(self.has_pose)[0]


def match_times(stamps: np.ndarray, times: np.ndarray, tol: float = MATCH_TOL_S) -> np.ndarray:
    """For each of ``times`` (N,), the position in the sorted ``stamps`` (M,) of the nearest
    stamp within ``tol`` seconds, or -1: (N,) int. The one frame matcher of the result readers,
    the QA video and the evaluation."""
    stamps = np.asarray(stamps, np.float64)
    if len(stamps) == 0:
        return np.full(len(times), -1)
    j = np.clip(np.searchsorted(stamps, times), 0, len(stamps) - 1)
    j0 = np.clip(j - 1, 0, len(stamps) - 1)
    j = np.where(np.abs(stamps[j0] - times) < np.abs(stamps[j] - times), j0, j)
    return np.where(np.abs(stamps[j] - times) <= tol, j, -1)


def load_result(outdir: str | os.PathLike[str]) -> TrackingResult:
    """Read ``outdir`` (poses.txt, weights_rig.csv, diagnostics.json); raises ``ResultError``
    naming the file when one is missing, unreadable or disagrees with the others."""
    d = Path(outdir)
    if not d.is_dir():
        raise ResultError(f"{d}: no such tracking result folder")
    for name in (POSES, WEIGHTS_RIG, DIAGNOSTICS):
        if not (d / name).is_file():
            partial = (
                " (a .partial file is there: the run did not finish)" if any(d.glob("*partial*")) else ""
            )
            raise ResultError(f"{d / name}: missing; is {d} a torchface-track result?{partial}")
    try:
        diag = json.loads((d / DIAGNOSTICS).read_text())
    except (OSError, ValueError) as e:
        raise ResultError(f"{d / DIAGNOSTICS}: not readable JSON ({e})") from e
    if not isinstance(diag, dict) or diag.get("format") != DIAGNOSTICS_FORMAT:
        raise ResultError(f"{d / DIAGNOSTICS}: not a torchface-track diagnostics file")
    per_frame = diag.get("per_frame")
    if not isinstance(per_frame, list):
        raise ResultError(f"{d / DIAGNOSTICS}: field 'per_frame' missing or not a list")
    try:
        times = np.array([float(f["timestamp"]) for f in per_frame], dtype=np.float64)
        indices = np.array([int(f["index"]) for f in per_frame], dtype=np.int64)
        status = tuple(str(f["status"]) for f in per_frame)
    except (KeyError, TypeError, ValueError) as e:
        raise ResultError(
            f"{d / DIAGNOSTICS}: a per_frame entry lacks 'timestamp', 'index' or 'status' ({e})"
        ) from e
    t_pose, P = read_tum_trajectory(d / POSES)
    t_w, W, names = read_weights_table(d / WEIGHTS_RIG)
    T, m = len(times), len(names)
    cam_from_head = np.full((T, 4, 4), np.nan)
    weights = np.full((T, m), np.nan)
    ip, iw = match_times(t_pose, times), match_times(t_w, times)
    if (ip >= 0).sum() != len(t_pose):
        raise ResultError(
            f"{d / POSES}: {len(t_pose) - int((ip >= 0).sum())} poses match no frame of {DIAGNOSTICS}"
        )
    cam_from_head[ip >= 0] = P[ip[ip >= 0]]
    weights[iw >= 0] = W[iw[iw >= 0]]
    has_pose = ip >= 0
    if np.any((iw >= 0) != has_pose):
        raise ResultError(f"{d / WEIGHTS_RIG}: its frames differ from those of {POSES}")
    steps = np.diff(times)
    fps = float(1.0 / np.median(steps)) if len(steps) and np.median(steps) > 0 else 30.0
    meta = {k: v for k, v in diag.items() if k != "per_frame"}
    return TrackingResult(
        d, times, indices, status, has_pose, cam_from_head, weights, tuple(names), tuple(per_frame), meta, fps
    )
