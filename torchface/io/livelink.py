"""Blendshape-weight takes on disk: Live Link Face CSV, and a plain NPZ / JSON weights format.

Live Link Face (Epic's iPhone app; read by Unreal/MetaHuman and Blender add-ons) writes one CSV
per take::

    Timecode,BlendShapeCount,EyeBlinkLeft,...,TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,...
    13:13:04:31.652,61,0.1236470118,...

- ``Timecode`` is SMPTE ``HH:MM:SS:FF.fff``: hours, minutes, seconds, frame number and the
  fraction of a frame. The timecode base (frames per second of the ``FF`` field, 60 in the
  app's takes) is not written anywhere: it is inferred from the frames (``FF`` runs 0..base-1
  and wraps when the seconds tick). Rows need not be one per timecode frame: a 30 rows/s take
  on a 60 fps timecode steps ``FF`` by 2.
- ``BlendShapeCount`` (``BlendshapeCount`` in newer app versions; both are read) is the number
  of value columns that follow (61); readers ignore it. Lines end in ``\\n``; values have 10 decimals.
- The 52 ARKit shapes in PascalCase, in the app's own order (``JawRight`` before ``JawLeft``,
  ``MouthRight`` before ``MouthLeft``), so columns are read by *name*, never by position; any
  spelling ``torchface.models.names.to_arkit`` accepts is read.
- Then head and eye rotations (``HeadYaw`` ... ``RightEyeRoll``), kept as ``Take.extra``: radians,
  Unreal rotators of ARKit's transforms. ``head_yaw_pitch_roll`` (from ``cam_from_head``),
  ``eye_yaw_pitch_roll`` (from the gaze shapes) and ``livelink_rotations`` (all nine) compute
  them as the app does; the CSV writer and the Live Link stream both use them.

Real takes contain truncated rows. A row with the wrong number of fields, a cell that is not a
number, or a NaN/inf is skipped and reported in ``Take.skipped`` with its file and line number
(1-based, the header is line 1); a take never silently drops rows.

In memory a take is always ``ARKIT52`` order: ``weights (T, 52)`` float64 in [0, 1] (values
outside are clipped on read, as on write), ``times (T,)`` seconds from the first row.

The NPZ / JSON format (this project's own): ``names`` (m,), ``times`` (T,), ``weights`` (T, m),
``fps``; any spelling of ARKit names, in any order. ``read_weights`` / ``write_weights`` pick the
format by suffix (``.csv``, ``.npz``, ``.json``). Every writer is atomic (temp file + rename).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from torchface.errors import ShapeError, TorchfaceError, abbrev
from torchface.io.atomic import atomic_path
from torchface.io.npz import NpzLimits, NpzReader
from torchface.io.safe_json import read_json_file
from torchface.models.names import ARKIT52, to_arkit
from torchface.sensors.frame import Skipped

log = logging.getLogger(__name__)

LIVELINK_SHAPES: tuple[str, ...] = tuple(n[0].upper() + n[1:] for n in ARKIT52)
"""The 52 shape columns as Live Link Face writes them (its column order, PascalCase)."""

LIVELINK_EXTRA: tuple[str, ...] = (
    "HeadYaw", "HeadPitch", "HeadRoll",
    "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip
"""The rotation columns Live Link Face writes after the shapes, in its order."""

TIMECODE_RATES: tuple[int, ...] = (24, 25, 30, 48, 50, 60, 120)
"""Timecode bases considered when inferring the base from the frame numbers."""

_BASE_PREFERENCE: tuple[int, ...] = (60, 30, 25, 24, 50, 48, 120)  # tie-break order, app's first

# bounded digit counts: a 400-digit hour or frame number would overflow the float64 time axis
_TIMECODE = re.compile(r"^(\d{1,4}):(\d{1,2}):(\d{1,2})[:;.](\d{1,6})(?:\.(\d{1,12}))?$")


class WeightsFileError(TorchfaceError):
    """A weights file (CSV / NPZ / JSON) cannot be read; the message names the file and why."""


@dataclass
class Take:
    """One take of blendshape weights over time, in ARKit 52 order.

    times: (T,) float64 seconds since the first row
    weights: (T, 52) float64 in [0, 1], columns ``names``
    names: ``ARKIT52``
    fps: row rate (frames of the take per second), estimated from the times
    timecode_fps: base of the timecode's frame field (60 for Live Link Face); None if not a CSV
    start_s: time of the first row (seconds since midnight of the timecode), 0 if unknown
    extra: non-shape columns (``HeadYaw``, ...), each (T,) float64
    skipped: rows not read and why (file, line, reason)
    missing: ARKit shapes the file had no column for (their weights are 0)
    """

    times: np.ndarray
    weights: np.ndarray
    names: tuple[str, ...] = ARKIT52
    fps: float = 30.0
    timecode_fps: int | None = None
    start_s: float = 0.0
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    skipped: list[Skipped] = field(default_factory=list)
    missing: tuple[str, ...] = ()
    path: str | None = None

    def __len__(self) -> int:
        return int(self.times.shape[0])


# ----------------------------------------------------------------------------------------- timecode


def parse_timecode(text: str) -> tuple[int, int, int, float]:
    """``"13:13:04:31.652"`` -> ``(13, 13, 4, 31.652)`` (hours, minutes, seconds, frame + fraction).

    >>> parse_timecode("13:13:04:31.652")
    (13, 13, 4, 31.652)
    """
    m = _TIMECODE.match(text.strip())
    if not m:
        raise TorchfaceError(f"timecode {abbrev(text)} is not HH:MM:SS:FF.fff")
    h, mi, s, f = (int(m.group(i)) for i in range(1, 5))
    if mi >= 60 or s >= 60:
        raise TorchfaceError(f"timecode {abbrev(text)} has minutes or seconds >= 60")
    frac = float("0." + m.group(5)) if m.group(5) else 0.0
    return h, mi, s, f + frac


def format_timecode(t: float, timecode_fps: int) -> str:
    """Seconds since midnight -> ``HH:MM:SS:FF.fff`` on a ``timecode_fps`` base.

    >>> format_timecode(13 * 3600 + 13 * 60 + 4 + 31.652 / 60, 60)
    '13:13:04:31.652'
    """
    milli = round(t * timecode_fps * 1000.0)  # thousandths of a frame; rounding first avoids 1.000
    whole, sub = divmod(milli, 1000)
    secs, frame = divmod(whole, timecode_fps)
    mins, s = divmod(secs, 60)
    h, mi = divmod(mins, 60)
    return f"{h % 24:02d}:{mi:02d}:{s:02d}:{frame:02d}.{sub:03d}"


def _infer_timecode_fps(secs: np.ndarray, frames: np.ndarray, file: str) -> int:
    """The timecode base: a standard rate >= max frame + 1 whose times step most regularly.

    When the take crosses a second boundary only the right base makes the step across it equal
    to the others. A take that never crosses one cannot tell the candidates apart; it gets the
    first of ``_BASE_PREFERENCE`` (60, the app's own base, first) that fits.
    """
    need = int(np.floor(frames.max())) + 1
    candidates = [r for r in _BASE_PREFERENCE if r >= need]
    if not candidates:
        raise WeightsFileError(f"{file}: timecode frame numbers reach {need - 1}, above every known base")
    crosses = len(secs) >= 3 and np.any(np.diff(secs) != 0)
    if not crosses:
        log.info("%s: timecode base ambiguous (no second boundary); assuming %d", file, candidates[0])
        return candidates[0]
    spreads = []
    for r in candidates:
        dt = np.diff(secs + frames / r)
        dt = dt[dt > -43200]  # midnight wrap is handled later; ignore it here
        spreads.append(float(np.std(dt) / max(abs(float(np.median(dt))), 1e-9)))
    best = min(spreads)
    return next(r for r, s in zip(candidates, spreads) if s <= best + 1e-9)


def _row_rate(times: np.ndarray) -> float:
    """Rows per second from the median step, snapped to a standard rate within 2 %."""
    if len(times) < 2:
        return 30.0
    dt = float(np.median(np.diff(times)))
    if dt <= 0:
        return 30.0
    rate = 1.0 / dt
    for r in (24, 25, 30, 48, 50, 60, 90, 100, 120):
        if abs(rate - r) <= 0.02 * r:
            return float(r)
    return rate


# ----------------------------------------------------------------------------------------- rotations

# The app's rotation columns are Unreal rotators (yaw, pitch, roll; radians) of ARKit transforms
# brought into Unreal's axes. ARKit's face frame is the rig model frame (x the subject's left,
# y up, z out of the face); its camera frame has y up and z toward the viewer, so a face looking
# straight into the camera has the identity rotation. Unreal's axes (left-handed: X forward,
# Y right, Z up) take ARKit's as X = -z, Y = x, Z = y. Checked on the real takes: these signs
# give the eye columns' signs (gaze down = positive pitch, gaze toward the subject's right =
# positive yaw); the takes' head columns are all 0, so the head shares the eye's convention.
_ARKIT_FROM_CV = np.diag([1.0, -1.0, -1.0])  # OpenCV camera axes -> ARKit camera axes
_UE_FROM_ARKIT = np.array([[0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # a reflection

EYE_YAW_PER_WEIGHT: tuple[float, float] = (0.620, 0.571)
"""Eye yaw (radians) per unit of ``eyeLookIn`` and ``eyeLookOut``: a least-squares fit of the
three real takes' eye columns on their gaze shapes (rms 0.0028 rad over 8,167 frames)."""
EYE_PITCH_PER_WEIGHT: tuple[float, float] = (0.614, 0.471)
"""Eye pitch (radians) per unit of ``eyeLookDown`` and ``eyeLookUp`` (same fit, rms 0.0046 rad)."""
EYE_YAW_REST = 0.0663
"""The app's eyes at rest (every gaze shape 0) each point this far outward (radians)."""


def head_yaw_pitch_roll(cam_from_head: np.ndarray) -> np.ndarray:
    """Live Link Face's ``HeadYaw, HeadPitch, HeadRoll`` (radians) of a head pose.

    cam_from_head: (..., 3, 3) rotation or (..., 4, 4) pose, rig model frame -> OpenCV camera
    returns: (..., 3) yaw (positive: the face turns toward the subject's right), pitch
        (positive: chin down), roll (positive: the head tilts toward the subject's left
        shoulder); all 0 for a face looking straight into the camera

    >>> np.round(head_yaw_pitch_roll(np.diag([1.0, -1.0, -1.0])), 6) + 0.0
    array([0., 0., 0.])
    """
    R = np.asarray(cam_from_head, dtype=np.float64)
    if R.ndim < 2 or R.shape[-2:] not in ((3, 3), (4, 4)):
        raise ShapeError(f"cam_from_head: expected (..., 3, 3) or (..., 4, 4), got {R.shape}")
    R = R[..., :3, :3]
    # Q = U F R U^T: the head's rotation relative to facing the camera, in Unreal's axes
    Q = _UE_FROM_ARKIT @ (_ARKIT_FROM_CV @ R) @ _UE_FROM_ARKIT.T
    x = Q[..., :, 0]  # where the rotator takes Unreal's X axis
    yaw = np.arctan2(x[..., 1], x[..., 0])
    pitch = np.arctan2(x[..., 2], np.hypot(x[..., 0], x[..., 1]))
    # Unreal's rotator matrix has Q[2, 1] = -sin(roll) cos(pitch), Q[2, 2] = cos(roll) cos(pitch)
    roll = np.arctan2(-Q[..., 2, 1], Q[..., 2, 2])
    return np.stack([yaw, pitch, roll], axis=-1)


def head_rotation(yaw_pitch_roll: np.ndarray) -> np.ndarray:
    """The inverse of ``head_yaw_pitch_roll``: (..., 3) radians -> (..., 3, 3) ``cam_from_head``
    rotation (OpenCV camera axes), e.g. to place the head of a real take."""
    a = np.asarray(yaw_pitch_roll, dtype=np.float64)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ShapeError(f"yaw_pitch_roll: expected (..., 3), got {a.shape}")
    cy, sy = np.cos(a[..., 0]), np.sin(a[..., 0])
    cp, sp = np.cos(a[..., 1]), np.sin(a[..., 1])
    cr, sr = np.cos(a[..., 2]), np.sin(a[..., 2])
    # Unreal's rotator matrix (row i = the image of axis i); Q is its transpose
    M = np.stack(
        [
            np.stack([cp * cy, cp * sy, sp], axis=-1),
            np.stack([sr * sp * cy - cr * sy, sr * sp * sy + cr * cy, -sr * cp], axis=-1),
            np.stack([-(cr * sp * cy + sr * sy), cy * sr - cr * sp * sy, cr * cp], axis=-1),
        ],
        axis=-2,
    )
    Q = np.swapaxes(M, -1, -2)
    return _ARKIT_FROM_CV @ (_UE_FROM_ARKIT.T @ Q @ _UE_FROM_ARKIT)


def eye_yaw_pitch_roll(weights: np.ndarray) -> np.ndarray:
    """Live Link Face's six eye columns from the gaze shapes of ARKit weights.

    weights: (..., 52) in ``ARKIT52`` order
    returns: (..., 6) ``LeftEyeYaw, LeftEyePitch, LeftEyeRoll, RightEyeYaw, RightEyePitch,
        RightEyeRoll`` radians (signs as ``head_yaw_pitch_roll``: gaze toward the subject's
        right and gaze down are positive). Linear in the shapes (``EYE_*`` constants, fitted
        on the app's takes); the roll columns are 0 (the shapes carry no eye roll)
    """
    w = np.asarray(weights, dtype=np.float64)
    if w.ndim < 1 or w.shape[-1] != len(ARKIT52):
        raise ShapeError(f"weights: expected (..., {len(ARKIT52)}) in ARKIT52 order, got {w.shape}")
    col = {n: w[..., j] for j, n in enumerate(ARKIT52)}
    k_in, k_out = EYE_YAW_PER_WEIGHT
    k_down, k_up = EYE_PITCH_PER_WEIGHT
    out = np.zeros((*w.shape[:-1], 6), dtype=np.float64)
    for base, side, toward_right in ((0, "Left", 1.0), (3, "Right", -1.0)):
        # the left eye looks toward the subject's right when it looks in, the right eye out
        inward = k_in * col[f"eyeLookIn{side}"] - k_out * col[f"eyeLookOut{side}"] - EYE_YAW_REST
        out[..., base] = toward_right * inward
        out[..., base + 1] = k_down * col[f"eyeLookDown{side}"] - k_up * col[f"eyeLookUp{side}"]
    return out


def livelink_rotations(cam_from_head: np.ndarray | None, weights: np.ndarray) -> np.ndarray:
    """The nine rotation columns (``LIVELINK_EXTRA`` order) of frames: (..., 9) radians.

    cam_from_head: (..., 3, 3) / (..., 4, 4) head poses, or None (head columns 0)
    weights: (..., 52) ARKit weights (the eye columns, ``eye_yaw_pitch_roll``)
    """
    eyes = eye_yaw_pitch_roll(weights)
    head = np.zeros((*eyes.shape[:-1], 3)) if cam_from_head is None else head_yaw_pitch_roll(cam_from_head)
    if head.shape[:-1] != eyes.shape[:-1]:
        raise ShapeError(f"cam_from_head {head.shape[:-1]} and weights {eyes.shape[:-1]}: frames differ")
    return np.concatenate([head, eyes], axis=-1)


# ----------------------------------------------------------------------------------------- CSV


def _map_header(header: Sequence[str], file: str) -> tuple[int, dict[int, int], dict[int, str]]:
    """Column of the timecode; shape columns -> ARKit index; other value columns -> name."""
    col_of_arkit = {n: j for j, n in enumerate(ARKIT52)}
    tc_col = None
    shapes: dict[int, int] = {}
    seen: dict[str, int] = {}
    extra: dict[int, str] = {}
    for i, raw in enumerate(header):
        name = raw.strip().lstrip("\ufeff")
        low = name.lower()
        if low == "timecode":
            tc_col = i
            continue
        if low == "blendshapecount" or not name:
            continue
        a = to_arkit(name)
        if a is not None:
            if a in seen:
                raise WeightsFileError(
                    f"{file}: columns {seen[a] + 1} ({header[seen[a]]!r}) and {i + 1} ({name!r}) are both {a}"
                )
            seen[a] = i
            shapes[i] = col_of_arkit[a]
        else:
            extra[i] = name
    if not shapes:
        raise WeightsFileError(
            f"{file}: no blendshape columns in the header (expected ARKit names such as EyeBlinkLeft; "
            f"got {[h.strip() for h in header[:6]]}...)"
        )
    if tc_col is None:
        raise WeightsFileError(f"{file}: no 'Timecode' column in the header")
    return tc_col, shapes, extra


MAX_CSV_BYTES = 1 << 30
"""Largest CSV take read (an hour at 60 rows/s is about 150 MB)."""

MAX_LINE_CHARS = 64 << 10
"""A longer line is skipped as damaged (a row of 61 values is under 1 KiB); it also keeps every
field below the ``csv`` module's 128 KiB field limit, whose error would stop the whole reader."""


def _csv_lines(path: str | os.PathLike[str], file: str) -> list[str]:
    """The file's lines (UTF-8, BOM dropped, ``\\r\\n`` or ``\\n``); ``WeightsFileError`` if unreadable."""
    try:
        size = os.stat(path).st_size
        if size > MAX_CSV_BYTES:
            raise WeightsFileError(f"{file}: {size} bytes, more than the {MAX_CSV_BYTES} a take may have")
        text = Path(path).read_text(encoding="utf-8-sig", errors="strict")
    except (OSError, UnicodeDecodeError) as e:
        raise WeightsFileError(f"{file}: cannot read: {e}") from None
    # split on \n only: str.splitlines also splits on form feeds, U+2028 etc., which would shift
    # the reported line numbers away from what an editor shows
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    return [ln[:-1] if ln.endswith("\r") else ln for ln in lines]


def _csv_row(line: str) -> list[str]:
    """One CSV line as fields (raises ``csv.Error`` or ``ValueError`` on a damaged one)."""
    if len(line) > MAX_LINE_CHARS:
        raise ValueError(f"line of {len(line)} characters, longer than the {MAX_LINE_CHARS} allowed")
    return next(csv.reader([line]), [])


def read_livelink_csv(path: str | os.PathLike[str]) -> Take:
    """Read a Live Link Face CSV take (layout in the module docstring).

    Returns a ``Take`` in ARKit 52 order; rows that cannot be read are in ``take.skipped``.
    Raises ``WeightsFileError`` naming the file if it has no header, no blendshape columns, no
    Timecode column, or no readable row.
    """
    file = str(path)
    lines = _csv_lines(path, file)
    if not lines:
        raise WeightsFileError(f"{file}: empty file")
    try:
        header = _csv_row(lines[0])
    except (csv.Error, ValueError) as e:
        raise WeightsFileError(f"{file}: line 1 (the header): {e}") from None
    tc_col, shape_cols, extra_cols = _map_header(header, file)
    n_fields = len(header)
    shape_idx = np.fromiter(shape_cols.keys(), dtype=np.int64)
    shape_dst = np.fromiter(shape_cols.values(), dtype=np.int64)
    extra_idx = list(extra_cols)
    value_idx = np.concatenate([shape_idx, np.asarray(extra_idx, dtype=np.int64)])
    names_by_col = {i: header[i].strip() for i in range(n_fields)}

    tc: list[tuple[int, int, int, float]] = []
    values: list[list[float]] = []
    skipped: list[Skipped] = []
    for line, text in enumerate(lines[1:], start=2):
        try:
            row = _csv_row(text)
        except (csv.Error, ValueError) as e:
            skipped.append(Skipped(file, str(e), line))
            continue
        if not row or all(not c.strip() for c in row):
            continue  # blank line: not a row
        if len(row) != n_fields:
            why = "truncated row" if len(row) < n_fields else "too many fields"
            skipped.append(Skipped(file, f"{why}: expected {n_fields} fields, got {len(row)}", line))
            continue
        try:
            code = parse_timecode(row[tc_col])
        except ValueError as e:
            skipped.append(Skipped(file, str(e), line))
            continue
        vals: list[float] = []
        bad = None
        for i in value_idx:
            cell = row[i].strip()
            try:
                v = float(cell)
            except ValueError:
                bad = f"column {names_by_col[int(i)]}: {abbrev(cell)} is not a number"
                break
            if not math.isfinite(v):
                bad = f"column {names_by_col[int(i)]}: {abbrev(cell)} is not finite"
                break
            vals.append(v)
        if bad is not None:
            skipped.append(Skipped(file, bad, line))
            continue
        tc.append(code)
        values.append(vals)
    if skipped:
        log.warning("%s: skipped %d unreadable row(s), first: %s", file, len(skipped), skipped[0])
    if not values:
        raise WeightsFileError(f"{file}: no readable rows ({len(skipped)} skipped)")

    codes = np.asarray(tc, dtype=np.float64)  # (T, 4): h, m, s, frame+fraction
    secs = codes[:, 0] * 3600.0 + codes[:, 1] * 60.0 + codes[:, 2]
    tc_fps = _infer_timecode_fps(secs, codes[:, 3], file)
    absolute = secs + codes[:, 3] / tc_fps
    # a take that runs past midnight: the timecode wraps from 23:59:59 to 00:00:00
    wraps = np.concatenate([[0.0], np.cumsum(np.diff(absolute) < -43200.0) * 86400.0])
    absolute = absolute + wraps
    if np.any(np.diff(absolute) <= 0):
        log.warning("%s: timecodes are not strictly increasing", file)

    vals_arr = np.asarray(values, dtype=np.float64)
    ns = len(shape_idx)
    weights = np.zeros((len(values), len(ARKIT52)), dtype=np.float64)
    weights[:, shape_dst] = vals_arr[:, :ns]
    n_clip = int(np.count_nonzero((weights < 0) | (weights > 1)))
    if n_clip:
        log.info("%s: clipped %d weight value(s) outside [0, 1]", file, n_clip)
    np.clip(weights, 0.0, 1.0, out=weights)
    extra = {extra_cols[i]: vals_arr[:, ns + k].copy() for k, i in enumerate(extra_idx)}
    times = absolute - absolute[0]
    present = set(shape_dst.tolist())
    return Take(
        times=times,
        weights=weights,
        names=ARKIT52,
        fps=_row_rate(times),
        timecode_fps=tc_fps,
        start_s=float(absolute[0]),
        extra=extra,
        skipped=skipped,
        missing=tuple(n for j, n in enumerate(ARKIT52) if j not in present),
        path=file,
    )


def _to_arkit_matrix(weights: np.ndarray, names: Sequence[str], what: str) -> np.ndarray:
    """(T, m) weights with shape ``names`` (any spelling) -> (T, 52) ARKit order, 0 where absent."""
    if weights.ndim != 2 or weights.shape[1] != len(names):
        raise ShapeError(
            f"{what}: expected weights (T, {len(names)}) for {len(names)} names, got {weights.shape}"
        )
    out = np.zeros((weights.shape[0], len(ARKIT52)), dtype=np.float64)
    col = {n: j for j, n in enumerate(ARKIT52)}
    seen: set[str] = set()
    for k, n in enumerate(names):
        a = to_arkit(str(n))
        if a is None:
            log.info("%s: shape %r is not an ARKit shape; ignored", what, n)
            continue
        if a in seen:
            raise ShapeError(f"{what}: two names map to {a}")
        seen.add(a)
        out[:, col[a]] = weights[:, k]
    if not seen:
        raise ShapeError(f"{what}: none of the names is an ARKit shape (got {list(names)[:6]}...)")
    return out


def _times_for(times: np.ndarray | None, T: int, fps: float, what: str) -> np.ndarray:
    if times is None:
        return np.arange(T, dtype=np.float64) / float(fps)
    t = np.asarray(times, dtype=np.float64)
    if t.shape != (T,):
        raise ShapeError(f"{what}: expected times ({T},), got {t.shape}")
    return t


COUNT_COLUMN = "BlendShapeCount"
"""The count column's header as in the real takes (newer app versions spell it
``BlendshapeCount``; the reader takes either)."""

LIVELINK_HEADER = ",".join(("Timecode", COUNT_COLUMN, *LIVELINK_SHAPES, *LIVELINK_EXTRA))
"""The app's header line: 2 + 61 columns."""

_PERM = np.array([ARKIT52.index(to_arkit(n) or "") for n in LIVELINK_SHAPES])  # ARKit -> app order


def livelink_row(
    time_of_day_s: float, weights: np.ndarray, rotations: np.ndarray, timecode_fps: int = 60
) -> str:
    """One CSV line (no newline) as the app writes it.

    time_of_day_s: the frame's time, seconds since midnight (timecode ``HH:MM:SS:FF.fff``)
    weights: (52,) ARKit weights in ``ARKIT52`` order (clipped to [0, 1])
    rotations: (9,) radians in ``LIVELINK_EXTRA`` order (``livelink_rotations``)
    """
    w = np.asarray(weights, dtype=np.float64)
    r = np.asarray(rotations, dtype=np.float64)
    if w.shape != (len(ARKIT52),) or r.shape != (len(LIVELINK_EXTRA),):
        raise ShapeError(
            f"livelink_row: expected weights (52,) and rotations (9,), got {w.shape} and {r.shape}"
        )
    values = np.concatenate([np.clip(w[_PERM], 0.0, 1.0), r])
    # +0.0: a -0.0 would print as "-0.0000000000", which the app never writes
    cells = ",".join(f"{v + 0.0:.10f}" for v in values)
    return f"{format_timecode(time_of_day_s, timecode_fps)},{len(values)},{cells}"


def write_livelink_csv(
    path: str | os.PathLike[str],
    times: np.ndarray | None,
    weights: np.ndarray,
    names: Sequence[str] = ARKIT52,
    fps: float = 30.0,
    extra: Mapping[str, np.ndarray] | None = None,
    *,
    timecode_fps: int = 60,
    start_s: float = 0.0,
) -> Path:
    """Write a take as Live Link Face writes it (atomically): ``LIVELINK_HEADER``, then one
    ``livelink_row`` per frame (61 values).

    times: (T,) seconds (None: ``arange(T) / fps``); the timecode is ``start_s + times`` on a
        ``timecode_fps`` base (60, as the app)
    weights: (T, m) with shape ``names`` (any accepted spelling); clipped to [0, 1]; ARKit shapes
        not among ``names`` are written as 0
    extra: rotation columns (``LIVELINK_EXTRA`` names), each (T,) radians, written unclipped;
        head columns not given are 0, eye columns not given come from the gaze shapes
        (``eye_yaw_pitch_roll``)
    """
    w = _to_arkit_matrix(np.asarray(weights, dtype=np.float64), list(names), str(path))
    T = w.shape[0]
    t = _times_for(times, T, fps, str(path))
    if timecode_fps not in TIMECODE_RATES:
        raise TorchfaceError(f"timecode_fps: expected one of {TIMECODE_RATES}, got {timecode_fps}")
    extra = dict(extra or {})
    unknown = [n for n in extra if n not in LIVELINK_EXTRA]
    if unknown:
        raise TorchfaceError(
            f"{path}: extra columns {unknown}: the app's layout has only {list(LIVELINK_EXTRA)}"
        )
    rot = livelink_rotations(None, w)
    for n, a in extra.items():
        a = np.asarray(a, dtype=np.float64)
        if a.shape != (T,):
            raise ShapeError(f"extra[{n!r}]: expected ({T},), got {a.shape}")
        rot[:, LIVELINK_EXTRA.index(n)] = a
    lines = [LIVELINK_HEADER]
    lines += [livelink_row(start_s + t[i], w[i], rot[i], timecode_fps) for i in range(T)]
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return Path(path)


# ----------------------------------------------------------------------------------------- NPZ / JSON


TAKE_LIMITS = NpzLimits(max_array_bytes=1 << 30, max_total_bytes=2 << 30)
"""Bounds on an NPZ take's archive."""

MAX_JSON_TAKE_BYTES = 512 << 20
"""Largest JSON take read (parsed, a JSON number takes ~3x its text in memory)."""


def _take_from_arrays(names, times, weights, fps, file: str) -> Take:
    try:
        w = np.asarray(weights, dtype=np.float64)
        t = np.asarray(times, dtype=np.float64)
        names = [str(n) for n in names]
        fps = float(fps)
    except (TypeError, ValueError, OverflowError) as e:
        raise WeightsFileError(f"{file}: bad field: {e}") from None
    if t.ndim != 1 or w.ndim != 2 or w.shape[0] != t.shape[0]:
        raise WeightsFileError(f"{file}: expected times (T,) and weights (T, m), got {t.shape} and {w.shape}")
    if t.shape[0] == 0:
        raise WeightsFileError(f"{file}: the take has no frames")
    if not (math.isfinite(fps) and fps > 0):
        raise WeightsFileError(f"{file}: fps must be a finite number > 0, got {fps}")
    if not np.all(np.isfinite(w)) or not np.all(np.isfinite(t)):
        bad = int(np.nonzero(~np.isfinite(w).all(axis=1) | ~np.isfinite(t))[0][0])
        raise WeightsFileError(f"{file}: frame {bad} has a NaN or inf")
    try:
        a = _to_arkit_matrix(w, names, file)
    except ShapeError as e:
        raise WeightsFileError(str(e)) from None
    present = {to_arkit(n) for n in names}
    return Take(
        times=t,
        weights=np.clip(a, 0.0, 1.0),
        fps=fps,
        missing=tuple(n for n in ARKIT52 if n not in present),
        path=file,
    )


def _read_npz_take(path: str | os.PathLike[str], file: str) -> Take:
    with NpzReader(path, WeightsFileError, TAKE_LIMITS, "weights file") as z:
        missing = [k for k in ("names", "times", "weights", "fps") if k not in z]
        if missing:
            z.fail(f"lacks the arrays {missing} (has {list(z.files)})")
        m = z.check("names", "U", ndim=1).shape[0]
        T = z.check("times", "iuf", ndim=1).shape[0]
        z.check("weights", "iuf", shape=(T, m))
        return _take_from_arrays(
            z.strings("names"), z.array("times"), z.array("weights"), z.number("fps"), file
        )


def _read_json_take(path: str | os.PathLike[str], file: str) -> Take:
    d = read_json_file(path, WeightsFileError, max_bytes=MAX_JSON_TAKE_BYTES, max_depth=8)
    if not isinstance(d, dict):
        raise WeightsFileError(f"{file}: expected a JSON object with names, times, weights, fps")
    missing = [k for k in ("names", "times", "weights", "fps") if k not in d]
    if missing:
        raise WeightsFileError(f"{file}: lacks the fields {missing} (has {sorted(d)})")
    names, fps = d["names"], d["fps"]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise WeightsFileError(f"{file}: names must be a list of strings")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)):
        raise WeightsFileError(f"{file}: fps must be a number, got {fps!r}")
    if not isinstance(d["times"], list) or not isinstance(d["weights"], list):
        raise WeightsFileError(f"{file}: times and weights must be lists")
    return _take_from_arrays(names, d["times"], d["weights"], fps, file)


def read_weights(path: str | os.PathLike[str]) -> Take:
    """Read a take of weights, by suffix: ``.csv`` (Live Link Face), ``.npz`` or ``.json``.

    Any damage gives ``WeightsFileError`` naming the file (NPZ: ``torchface.io.npz`` checks;
    JSON: ``torchface.io.safe_json`` bounds); NaN/inf values, no frames or fps <= 0 are refused.
    """
    file = str(path)
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return read_livelink_csv(path)
    if suffix == ".npz":
        return _read_npz_take(path, file)
    if suffix == ".json":
        return _read_json_take(path, file)
    raise WeightsFileError(f"{file}: unknown weights format {suffix!r} (expected .csv, .npz or .json)")


def write_weights(
    path: str | os.PathLike[str],
    times: np.ndarray | None,
    weights: np.ndarray,
    names: Sequence[str] = ARKIT52,
    fps: float = 30.0,
) -> Path:
    """Write a take of weights, by suffix: ``.csv`` (Live Link Face), ``.npz`` or ``.json`` (atomic).

    times: (T,) seconds or None (``arange(T) / fps``); weights: (T, m) for ``names``, clipped to
    [0, 1]. NPZ/JSON keep ``names`` as given.
    """
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return write_livelink_csv(path, times, weights, names, fps)
    w = np.asarray(weights, dtype=np.float64)
    names = [str(n) for n in names]
    if w.ndim != 2 or w.shape[1] != len(names):
        raise ShapeError(f"weights: expected (T, {len(names)}), got {w.shape}")
    t = _times_for(times, w.shape[0], fps, str(path))
    w = np.clip(w, 0.0, 1.0)
    if suffix == ".npz":
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, names=np.asarray(names), times=t, weights=w, fps=np.float64(fps))
        return Path(path)
    if suffix == ".json":
        doc = {"format": "torchface.weights", "version": 1, "fps": float(fps), "names": names}
        doc["times"] = t.tolist()
        doc["weights"] = w.tolist()
        with atomic_path(path) as tmp:
            tmp.write_text(json.dumps(doc), encoding="utf-8")
        return Path(path)
    raise TorchfaceError(f"{path}: unknown weights format {suffix!r} (expected .csv, .npz or .json)")
