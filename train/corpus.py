"""Animation corpora for the prior: takes read, resampled, mapped onto a rig's shapes, windowed.

- Reading is ``torchface.io.livelink.read_weights`` (Live Link Face CSV, NPZ, JSON); rows it
  skips are carried through (file, line, reason) and counted.
- Resampling: linear interpolation on the time axis to ``fps`` (30 Hz, the tracker's rate). A
  gap longer than ``max_gap_s`` (dropped rows, a paused take) splits the take into segments
  instead of being bridged; windows never cross a segment or a take.
- Names: ARKit 52 weights are mapped onto the target names (a rig's) with
  ``mapping_for(names).arkit_to_rig``. A target shape the take has no data for (not an ARKit
  shape, or its ARKit source column absent from the file) is *missing*: ``missing="error"``
  refuses the take naming the file and the shapes, ``missing="zero"`` fills 0 and reports it.
- Windows: ``n + 1`` consecutive frames stacked oldest first, current last (the layout of
  ``torchface.priors.runtime``): ``y[j * m + i]`` = frame j of the window, shape i.
- Sides apart (``with_sides_apart``): real takes move the two lids together nearly always, so a
  prior fitted on them alone ties one lid to the other (measured on the shared takes: given the
  history, the current frame's eyeBlink left and right correlate 0.93) and reads a wink as half a
  blink of both eyes. Copies of each take whose right-side channels of chosen shapes come from
  another time of the same take keep every channel's own dynamics (a real blink's speed, a real
  squint's hold) while making the two sides independent in the copies.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.io.livelink import read_weights
from torchface.models.names import ARKIT52, mapping_for, mirror_name, split_side
from torchface.sensors.frame import Skipped

log = logging.getLogger(__name__)

MISSING_POLICIES = ("error", "zero")


class CorpusError(TorchfaceError):
    """A corpus cannot be used as asked; the message names the file and what is wrong."""


@dataclass
class CorpusTake:
    """One take, resampled and mapped.

    name: file stem; path: the file
    segments: list of (T_s, m) float64 arrays at ``fps`` (one unless the take had gaps)
    source_fps: the file's own row rate; source_frames: rows read
    skipped: rows the reader skipped; missing: target shapes zero-filled
    """

    name: str
    path: str
    segments: list[np.ndarray]
    fps: float
    source_fps: float
    source_frames: int
    skipped: list[Skipped] = field(default_factory=list)
    missing: tuple[str, ...] = ()

    @property
    def frames(self) -> int:
        return sum(s.shape[0] for s in self.segments)

    def windows(self, n: int) -> np.ndarray:
        """(N, (n + 1) m) windows within each segment, oldest frame first."""
        m = self.segments[0].shape[1] if self.segments else 0
        parts = [window_stack(s, n) for s in self.segments if s.shape[0] > n]
        return np.concatenate(parts) if parts else np.zeros((0, (n + 1) * m))

    def summary(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "path": self.path,
            "frames": self.frames,
            "segments": len(self.segments),
            "source_fps": self.source_fps,
            "source_frames": self.source_frames,
            "skipped": len(self.skipped),
            "missing": list(self.missing),
        }


@dataclass
class Corpus:
    """Takes mapped onto ``names`` at ``fps``."""

    takes: list[CorpusTake]
    names: tuple[str, ...]
    fps: float

    @property
    def skipped(self) -> list[Skipped]:
        return [s for t in self.takes for s in t.skipped]

    @property
    def frames(self) -> int:
        return sum(t.frames for t in self.takes)

    def windows(self, n: int, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """All takes' windows, (N, (n + 1) m), in take order."""
        parts = [t.windows(n) for t in self.takes]
        arr = np.concatenate(parts) if parts else np.zeros((0, (n + 1) * len(self.names)))
        return torch.from_numpy(arr).to(dtype)

    def subset(self, names: Sequence[str]) -> Corpus:
        keep = set(names)
        return Corpus([t for t in self.takes if t.name in keep], self.names, self.fps)


def window_stack(frames: np.ndarray, n: int) -> np.ndarray:
    """frames: (T, m) -> (T - n, (n + 1) m); row t holds frames t .. t + n, oldest first.

    >>> window_stack(np.arange(6.0).reshape(3, 2), 1)
    array([[0., 1., 2., 3.],
           [2., 3., 4., 5.]])
    """
    if n < 0:
        raise CorpusError(f"n: expected >= 0, got {n}")
    T, m = frames.shape
    if n >= T:
        return np.zeros((0, (n + 1) * m), dtype=frames.dtype)
    # w[t, j, i] = frames[t + j, i]
    w = np.lib.stride_tricks.sliding_window_view(frames, (n + 1, m))[:, 0]  # (T - n, n + 1, m)
    return np.ascontiguousarray(w.reshape(T - n, (n + 1) * m))


MAX_SEGMENT_FRAMES = 100_000_000
"""Frames one resampled segment may have (about 38 days at 30 fps): a guard against garbage times."""


def resample(
    times: np.ndarray, values: np.ndarray, fps: float, max_gap_s: float = 0.5, what: str = "take"
) -> list[np.ndarray]:
    """Linear interpolation of ``values (T, m)`` at ``times (T,)`` onto a grid of step 1 / fps.

    Returns segments, split where consecutive rows are more than ``max_gap_s`` apart; each
    segment's grid starts at its first row. A row whose time is not later than every row before
    it is dropped (so one wild timestamp costs the rows it overtakes, never the axis's order).
    what: the take's name in messages.
    """
    if fps <= 0:
        raise CorpusError(f"fps: expected > 0, got {fps}")
    if len(times) == 0:
        raise CorpusError(f"{what}: no frames")
    # keep[i]: later than the latest time kept before it (the running maximum of the earlier rows)
    keep = np.concatenate([[True], times[1:] > np.maximum.accumulate(times)[:-1]])
    if not keep.all():
        log.warning("%s: dropping %d row(s) with non-increasing time", what, int((~keep).sum()))
        times, values = times[keep], values[keep]
    cuts = np.nonzero(np.diff(times) > max_gap_s)[0] + 1
    out = []
    for t, v in zip(np.split(times, cuts), np.split(values, cuts)):
        span = float((t[-1] - t[0]) * fps)
        if not span <= MAX_SEGMENT_FRAMES:
            raise CorpusError(
                f"{what}: a segment spans {t[-1] - t[0]:.4g} s without a gap over {max_gap_s} s, "
                f"more than {MAX_SEGMENT_FRAMES} frames at {fps:g} fps: the times are damaged"
            )
        grid = t[0] + np.arange(int(np.floor(span + 1e-9)) + 1) / fps
        out.append(np.stack([np.interp(grid, t, v[:, i]) for i in range(v.shape[1])], axis=1))
    return out


def load_take(
    path: str | os.PathLike[str],
    names: Sequence[str] = ARKIT52,
    fps: float = 30.0,
    missing: Literal["error", "zero"] = "error",
    max_gap_s: float = 0.5,
) -> CorpusTake:
    """Read one take and map it onto ``names`` at ``fps`` (module docstring)."""
    if missing not in MISSING_POLICIES:
        raise CorpusError(f"missing: expected one of {MISSING_POLICIES}, got {missing!r}")
    file = str(path)
    take = read_weights(path)
    mapping = mapping_for(list(names))
    from_arkit = mapping.from_arkit.numpy()  # (m, 52)
    absent = {ARKIT52.index(a) for a in take.missing}
    lacking = []
    for i, name in enumerate(names):
        src = np.nonzero(from_arkit[i])[0]
        if len(src) == 0 or all(int(j) in absent for j in src):
            lacking.append(name)
    if lacking and missing == "error":
        raise CorpusError(
            f"{file}: no data for the target shape(s) {lacking}; "
            "pass missing='zero' (--missing zero) to fill them with 0"
        )
    if lacking:
        log.warning("%s: shape(s) %s absent from the take: filled with 0", file, lacking)
    mapped = take.weights @ from_arkit.T  # (T, m): x = a @ from_arkit^T
    segments = resample(take.times, mapped, fps, max_gap_s, what=file)
    return CorpusTake(
        name=Path(file).stem,
        path=file,
        segments=segments,
        fps=float(fps),
        source_fps=float(take.fps),
        source_frames=len(take),
        skipped=list(take.skipped),
        missing=tuple(lacking),
    )


def load_corpus(
    paths: Sequence[str | os.PathLike[str]],
    names: Sequence[str] = ARKIT52,
    fps: float = 30.0,
    missing: Literal["error", "zero"] = "error",
    max_gap_s: float = 0.5,
) -> Corpus:
    """Read every take (module docstring); take names (file stems) must be distinct."""
    if not paths:
        raise CorpusError("corpus: no files given")
    takes = [load_take(p, names, fps, missing, max_gap_s) for p in paths]
    seen: dict[str, str] = {}
    for t in takes:
        if t.name in seen:
            raise CorpusError(f"{t.path}: take name {t.name!r} repeats {seen[t.name]}; rename one")
        seen[t.name] = t.path
    for t in takes:
        log.info(
            "%s: %d rows at %.3g fps -> %d frames at %.3g fps (%d skipped)",
            t.path,
            t.source_frames,
            t.source_fps,
            t.frames,
            fps,
            len(t.skipped),
        )
    return Corpus(takes, tuple(names), float(fps))


def split_by_take(corpus: Corpus, holdout: Sequence[str] | str = "auto") -> tuple[Corpus, Corpus]:
    """(train, held-out) split by whole takes, never by frame.

    holdout: take names (file stems) to hold out, or "auto" (the last take, if there are at
    least two; else nothing is held out).
    """
    names = [t.name for t in corpus.takes]
    if isinstance(holdout, str):
        auto = names[-1:] if len(names) >= 2 else []
        holdout = auto if holdout == "auto" else [holdout]
    unknown = [h for h in holdout if h not in names]
    if unknown:
        raise CorpusError(f"holdout: unknown take(s) {unknown}; the takes are {names}")
    train = [n for n in names if n not in holdout]
    if not train:
        raise CorpusError(f"holdout: every take is held out ({names}); keep at least one to fit on")
    return corpus.subset(train), corpus.subset(list(holdout))


def side_columns(names: Sequence[str], stems: Sequence[str]) -> list[int]:
    """Columns of ``names`` that are the right side of a shape stem in ``stems`` (case-insensitive:
    ``eyeBlink`` names ``eyeBlinkRight``, ``EyeBlinkRight`` and ``eyeBlink_R``) and whose left side
    is in ``names`` too."""
    want = {s.lower() for s in stems}
    sides: dict[tuple[str, str], int] = {}
    for i, name in enumerate(names):
        base, side = split_side(name)
        if side is not None and base.lower() in want:
            sides[(base.lower(), side)] = i
    return sorted(i for (base, side), i in sides.items() if side == "Right" and (base, "Left") in sides)


def with_sides_apart(corpus: Corpus, stems: Sequence[str], copies: int) -> Corpus:
    """``corpus`` and ``copies`` copies of each take whose columns of one side of ``stems``
    (``side_columns``: the right side in odd copies, the left in even ones, so that neither side
    is the one the rest of the face predicts less) are taken from another time of the same
    segment (module docstring).

    Copy c of a segment of T frames reads those columns ``s = round(c T / (copies + 1))`` frames
    later, wrapping round; it is split where the wrap falls, so no window of a copy jumps. A
    copy's take is named ``NAME~sides{c}``. Nothing to move (no such columns, ``copies`` 0): the
    corpus itself."""
    right = side_columns(corpus.names, stems)
    left = [corpus.names.index(mirror_name(corpus.names[i]) or "") for i in right]
    if copies < 0:
        raise CorpusError(f"sides apart: copies must be >= 0, got {copies}")
    if not right or copies == 0:
        return corpus
    out = list(corpus.takes)
    for take in corpus.takes:
        for c in range(1, copies + 1):
            cols = right if c % 2 else left  # both sides in turn: neither lid becomes the freer one
            segments = []
            for seg in take.segments:
                T = seg.shape[0]
                s = round(c * T / (copies + 1)) % T if T else 0
                moved = seg.copy()
                # moved[t, cols] = seg[(t + s) mod T, cols]: that side from s frames later
                moved[:, cols] = np.roll(seg[:, cols], -s, axis=0)
                segments += [part for part in (moved[: T - s], moved[T - s :]) if len(part)]
            out.append(
                CorpusTake(
                    f"{take.name}~sides{c}",
                    take.path,
                    segments,
                    take.fps,
                    take.source_fps,
                    take.source_frames,
                    [],
                    take.missing,
                )  # fmt: skip
            )
    log.info("sides apart: %d copies of %d takes, columns %s", copies, len(corpus.takes),
             [corpus.names[i] for i in right + left])  # fmt: skip
    return Corpus(out, corpus.names, corpus.fps)
