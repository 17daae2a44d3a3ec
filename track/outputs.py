"""The tracking outputs of a run, written frame by frame: used by ``batch`` and ``live``.

Artifacts in ``out`` (names fixed; see ``track.batch`` for their layout): ``poses.txt``,
``weights.csv``, ``weights_rig.csv``, ``diagnostics.json``.

``ResultWriter(out, ...)`` opens ``poses.txt.partial`` and ``diagnostics.partial.jsonl`` and
appends one line per result as it comes (flushed, so a killed run leaves what it tracked);
``finish()`` writes the four final files atomically and removes the partial ones. A writer that
is closed without ``finish()`` (an exception) leaves the partial files in place.
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

from torchface.io.atomic import atomic_write_text
from torchface.io.livelink import write_livelink_csv
from torchface.io.table import write_weights_table
from torchface.models.names import ARKIT52, mapping_for
from torchface.sensors.tum import matrix_to_quat_xyzw
from track.config import TrackConfig, as_dict
from track.tracker import FrameResult

log = logging.getLogger(__name__)

POSES = "poses.txt"
DIAGNOSTICS = "diagnostics.json"
WEIGHTS = "weights.csv"
WEIGHTS_RIG = "weights_rig.csv"
PARTIAL_POSES = POSES + ".partial"
PARTIAL_DIAGNOSTICS = "diagnostics.partial.jsonl"

DIAGNOSTICS_FORMAT = "torchface-track-diagnostics"
DIAGNOSTICS_VERSION = 1
# bumped whenever the tracker's results for one configuration change (a resumed batch run
# tracks a recording again when its result is of another revision): 2 = the prior from a
# track's first frame and the constant-velocity pose filter
RESULTS_REVISION = 2

POSES_HEADER = (
    "# cam_from_head (head pose in the OpenCV camera frame, rig model frame), metres\n"
    "# timestamp tx ty tz qx qy qz qw\n"
)


def pose_line(r: FrameResult) -> str:
    """One TUM line of a result with a pose."""
    assert r.cam_from_head is not None  # callers filter; not an input check
    R = r.cam_from_head.rotation.double().numpy()
    t = r.cam_from_head.translation.double().numpy()
    q = matrix_to_quat_xyzw(R[None])[0]
    return f"{r.timestamp:.6f} " + " ".join(f"{v:.9f}" for v in (*t, *q))


def timing_stats(values: list[float]) -> dict[str, float]:
    """median, p95, mean of ``values`` (milliseconds), rounded to 3 decimals."""
    a = np.asarray(values, dtype=np.float64)
    return {"median": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "mean": round(float(a.mean()), 3)}  # fmt: skip


@dataclass
class Outputs:
    """What ``ResultWriter.finish`` wrote."""

    out: Path
    poses: Path
    diagnostics: Path
    weights: Path
    weights_rig: Path
    frames: int
    status_counts: dict[str, int]
    timings_ms: dict[str, dict[str, float]]


class ResultWriter:
    """Write a run's results per frame (partial files), then the final artifacts.

    out: output folder (created)
    rig_names: (m,) the rig's shape names (weights are in this order)
    source, rig, prior: what diagnostics.json names as the run's inputs
    config: the tracker configuration stored in diagnostics.json

    Keeps per frame only what the final files need (a pose line, the (m,) weights and the
    diagnostics entry), not the ``FrameResult`` objects.
    """

    def __init__(
        self,
        out: str | Path,
        rig_names: list[str],
        source: str,
        rig: str,
        prior: str | None,
        config: TrackConfig,
    ) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.rig_names = list(rig_names)
        self.source, self.rig, self.prior, self.config = str(source), str(rig), prior, config
        self._statuses: list[str] = []
        self._has_pose: list[bool] = []
        self._timings: list[dict[str, float]] = []
        self._per_frame: list[dict[str, Any]] = []
        self._lines: list[str] = []
        self._tracked: list[tuple[float, np.ndarray]] = []
        self._fp: IO[str] = open(self.out / PARTIAL_POSES, "w")  # noqa: SIM115 -- held open while writing
        self._fd: IO[str] = open(self.out / PARTIAL_DIAGNOSTICS, "w")  # noqa: SIM115
        self._fp.write(POSES_HEADER)
        self.finished = False

    @property
    def frames(self) -> int:
        return len(self._statuses)

    def write(self, r: FrameResult) -> None:
        """Append one frame's result to the partial files (flushed)."""
        self._statuses.append(r.status)
        self._has_pose.append(r.has_pose)
        self._timings.append(dict(r.timings_ms))
        d = r.as_dict()
        self._per_frame.append(d)
        if r.has_pose:
            line = pose_line(r)
            self._lines.append(line)
            self._fp.write(line + "\n")
            self._fp.flush()
            if r.weights is not None:
                self._tracked.append((r.timestamp, r.weights.double().numpy().copy()))
        self._fd.write(json.dumps(d) + "\n")
        self._fd.flush()
        if r.status in ("lost", "recovered", "init"):
            log.info("frame %d (t=%.3f): %s %s", r.index, r.timestamp, r.status, r.reason)

    def close(self) -> None:
        """Close the partial files (kept on disk unless ``finish`` ran)."""
        for f in (self._fp, self._fd):
            if not f.closed:
                f.close()

    def finish(
        self,
        fps: float,
        wall_s: float,
        skipped: list[str] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> Outputs:
        """Write poses.txt, diagnostics.json, weights.csv, weights_rig.csv; remove the partial files.

        fps: the source's frame rate (Live Link CSV header; 0 -> 30); wall_s: the run's wall
        time; skipped: the source's skipped-frame messages; extra: more diagnostics.json keys
        (placed before ``config``).
        """
        self.close()
        counts = Counter(self._statuses)
        stages = sorted({k for t in self._timings for k in t})
        timings = {s: timing_stats([t.get(s, 0.0) for t in self._timings if s in t]) for s in stages}
        for s, st in timings.items():
            log.info("stage %-10s median %.2f ms, p95 %.2f ms", s, st["median"], st["p95"])
        first = next((i for i, p in enumerate(self._has_pose) if p), None)
        lost_after_start = (
            sum(1 for p in self._has_pose[first or 0 :] if not p) if first is not None else self.frames
        )
        poses_path = atomic_write_text(
            self.out / POSES, POSES_HEADER + "".join(line + "\n" for line in self._lines)
        )
        diag: dict[str, Any] = {
            "format": DIAGNOSTICS_FORMAT,
            "version": DIAGNOSTICS_VERSION,
            "results_revision": RESULTS_REVISION,
            "source": self.source,
            "rig": self.rig,
            "prior": self.prior,
            "frames": self.frames,
            "frames_with_pose": len(self._lines),
            "lost_after_first_lock": lost_after_start,
            "status_counts": dict(counts),
            "timings_ms": timings,
            "wall_s": round(wall_s, 3),
            "source_skipped": list(skipped or []),
            **(extra or {}),
            "config": as_dict(self.config),
            "per_frame": self._per_frame,
        }
        diag_path = atomic_write_text(self.out / DIAGNOSTICS, json.dumps(diag, indent=1) + "\n")
        times = np.array([t for t, _ in self._tracked], dtype=np.float64)
        m = len(self.rig_names)
        w_rig = np.stack([w for _, w in self._tracked]) if self._tracked else np.zeros((0, m))
        w_arkit = mapping_for(self.rig_names).rig_to_arkit(torch.from_numpy(w_rig)).numpy()
        fps = float(fps) or 30.0
        t_first = float(times[0]) if len(times) else 0.0
        # Live Link timecodes are time of day: the take starts at the first frame's clock time
        weights_path = write_livelink_csv(
            self.out / WEIGHTS, times - t_first, w_arkit, ARKIT52, fps=fps, start_s=t_first % 86400.0
        )
        weights_rig_path = write_weights_table(self.out / WEIGHTS_RIG, times, w_rig, self.rig_names)
        (self.out / PARTIAL_POSES).unlink(missing_ok=True)
        (self.out / PARTIAL_DIAGNOSTICS).unlink(missing_ok=True)
        self.finished = True
        return Outputs(
            self.out,
            poses_path,
            diag_path,
            weights_path,
            weights_rig_path,
            self.frames,
            dict(counts),
            timings,
        )

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
