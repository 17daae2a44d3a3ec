"""Reading a tracking result folder back (what ``batch`` and ``live`` write; see track/batch.py).

``load_result(outdir)`` gives one aligned view of the take: every frame of ``diagnostics.json``
in order, with its status, and, for the frames with a pose, the pose from ``poses.txt`` and the
rig weights from ``weights_rig.csv`` (matched by timestamp). Exports and the QA video read
results through this one function, so they agree on which frames exist.

An incomplete result (``incomplete.json`` there: a run that was killed or is still running, see
``track.outputs``) is read from its streams: the frames whose diagnostics line is whole, each
with its pose and weights; a torn last line of a stream is not a frame. Its ``complete`` is
False and its ``meta`` the run's settings from ``incomplete.json``; ``export`` refuses it
(unless told to export the frames so far), ``qa`` warns.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError
from torchface.io.table import parse_weights_row, read_weights_table
from torchface.sensors.tum import MAX_ABS_POSE_VALUE, quat_xyzw_to_matrix, read_tum_trajectory
from track.outputs import (
    DIAGNOSTICS,
    DIAGNOSTICS_FORMAT,
    INCOMPLETE,
    INCOMPLETE_FORMAT,
    PARTIAL_DIAGNOSTICS,
    PARTIAL_SUFFIX,
    POSES,
    WEIGHTS_RIG,
)

log = logging.getLogger(__name__)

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
    meta: the rest of ``diagnostics.json`` (source, rig, config, timings); of an incomplete
        result, ``incomplete.json`` (source, rig, config, when and where the run started)
    fps: the take's frame rate (median frame step)
    complete: False for an incomplete result (the frames written so far; module docstring)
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
    complete: bool = True

    @property
    def frames(self) -> int:
        return len(self.times)

    def posed(self) -> np.ndarray:
        """(P,) positions of the frames with a pose."""
        return np.nonzero(self.has_pose)[0]

    def incomplete_reason(self) -> str:
        """Why this result is not whole, for messages ('' when it is)."""
        if self.complete:
            return ""
        who = f"pid {self.meta.get('pid')} on {self.meta.get('host')}, started {self.meta.get('started')}"
        return (
            f"{self.dir}: an incomplete result ({INCOMPLETE} is there: the run, {who}, was killed "
            f"or is still running); {self.frames} frame(s) written so far"
        )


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
    """Read ``outdir`` (poses.txt, weights_rig.csv, diagnostics.json; or an incomplete result's
    streams: module docstring); raises ``ResultError`` naming the file when one is missing,
    unreadable or disagrees with the others."""
    d = Path(outdir)
    if not d.is_dir():
        raise ResultError(f"{d}: no such tracking result folder")
    if (d / INCOMPLETE).is_file():
        return _load_incomplete(d)
    for name in (POSES, WEIGHTS_RIG, DIAGNOSTICS):
        if not (d / name).is_file():
            raise ResultError(f"{d / name}: missing; is {d} a torchface-track result?")
    diag = _read_json(d / DIAGNOSTICS, DIAGNOSTICS_FORMAT, "diagnostics file")
    per_frame = diag.get("per_frame")
    if not isinstance(per_frame, list):
        raise ResultError(f"{d / DIAGNOSTICS}: field 'per_frame' missing or not a list")
    t_pose, P = read_tum_trajectory(d / POSES)
    t_w, W, names = read_weights_table(d / WEIGHTS_RIG)
    meta = {k: v for k, v in diag.items() if k != "per_frame"}
    return _assemble(d, d / DIAGNOSTICS, per_frame, t_pose, P, t_w, W, names, meta, True)


def _assemble(
    d: Path,
    diag_file: Path,
    per_frame: list[Any],
    t_pose: np.ndarray,
    P: np.ndarray,
    t_w: np.ndarray,
    W: np.ndarray,
    names: tuple[str, ...],
    meta: dict[str, Any],
    complete: bool,
) -> TrackingResult:
    try:
        times = np.array([float(f["timestamp"]) for f in per_frame], dtype=np.float64)
        indices = np.array([int(f["index"]) for f in per_frame], dtype=np.int64)
        status = tuple(str(f["status"]) for f in per_frame)
    except (KeyError, TypeError, ValueError) as e:
        raise ResultError(
            f"{diag_file}: a per_frame entry lacks 'timestamp', 'index' or 'status' ({e})"
        ) from e
    T, m = len(times), len(names)
    cam_from_head = np.full((T, 4, 4), np.nan)
    weights = np.full((T, m), np.nan)
    ip, iw = match_times(t_pose, times), match_times(t_w, times)
    if complete and (ip >= 0).sum() != len(t_pose):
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
    return TrackingResult(
        d, times, indices, status, has_pose, cam_from_head, weights, tuple(names), tuple(per_frame), meta,
        fps, complete,
    )  # fmt: skip


def _whole_lines(path: Path) -> list[str]:
    """The lines of a stream up to its last newline (a kill may tear the last one); none for a
    stream not there (the writer was killed before it opened it: it opens the diagnostics
    stream last, so no frame was written)."""
    if not path.exists():
        return []
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise ResultError(f"{path}: cannot be read ({e.strerror or e})") from None
    return text[: text.rfind("\n") + 1].splitlines()


def _stream(d: Path, name: str) -> Path:
    """A stream of an incomplete result: ``<name>.partial``, or ``<name>`` once ``finish`` renamed
    it (the writer removed an older run's ``<name>`` before it began)."""
    partial = d / (name + PARTIAL_SUFFIX)
    if partial.is_file() or not (d / name).is_file():
        return partial
    return d / name


def _read_json(path: Path, fmt: str, what: str) -> dict[str, Any]:
    """A result's JSON file whose ``format`` is ``fmt``; ``ResultError`` naming it otherwise."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ResultError(f"{path}: not readable JSON ({e})") from e
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ResultError(f"{path}: not a torchface-track {what}")
    return doc


def _load_incomplete(d: Path) -> TrackingResult:
    meta = _read_json(d / INCOMPLETE, INCOMPLETE_FORMAT, "run marker")
    diag_file = d / PARTIAL_DIAGNOSTICS
    per_frame = []
    for n, line in enumerate(_whole_lines(diag_file), start=1):
        try:
            per_frame.append(json.loads(line))
        except ValueError:
            raise ResultError(f"{diag_file}:{n}: not a JSON line") from None
    poses = _stream(d, POSES)
    rows = []
    for n, line in enumerate(_whole_lines(poses), start=1):
        if line.strip() and not line.startswith("#"):
            try:
                vals = [float(v) for v in line.split()]
            except ValueError:
                raise ResultError(f"{poses}:{n}: not numbers") from None
            if len(vals) != 8:
                raise ResultError(f"{poses}:{n}: expected 8 values, got {len(vals)}")
            if not all(math.isfinite(v) and abs(v) <= MAX_ABS_POSE_VALUE for v in vals):
                raise ResultError(f"{poses}:{n}: a value that is not finite or beyond {MAX_ABS_POSE_VALUE:g}")
            if math.hypot(*vals[4:]) < 1e-9:
                raise ResultError(f"{poses}:{n}: a zero quaternion")
            rows.append(vals)
    a = np.asarray(rows, dtype=np.float64).reshape(-1, 8)
    P = np.tile(np.eye(4), (len(a), 1, 1))
    P[:, :3, :3] = quat_xyzw_to_matrix(a[:, 4:]) if len(a) else P[:, :3, :3]
    P[:, :3, 3] = a[:, 1:4]
    table = _stream(d, WEIGHTS_RIG)
    lines = _whole_lines(table) or ["time_s"]  # not opened yet: no frame has weights
    if not lines[0].startswith("time_s"):
        raise ResultError(f"{table}: line 1: expected a header starting with 'time_s'")
    names = tuple(lines[0].split(",")[1:])
    table_rows = []
    for n, ln in enumerate(lines[1:], start=2):
        if ln:
            table_rows.append(parse_weights_row(ln.split(","), len(names), f"{table}:{n}", ResultError))
    tw = np.asarray(table_rows, dtype=np.float64).reshape(-1, len(names) + 1)
    # the streams may hold the pose and weights of one frame more than the diagnostics: a frame
    # counts once its diagnostics line is down; match_times keeps only the counted ones
    res = _assemble(d, diag_file, per_frame, a[:, 0], P, tw[:, 0], tw[:, 1:], names, meta, False)
    log.warning("%s", res.incomplete_reason())
    return res
