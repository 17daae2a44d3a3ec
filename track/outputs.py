"""The tracking outputs of a run, written frame by frame: used by ``batch`` and ``live``.

Artifacts in ``out`` (names fixed; see ``track.batch`` for their layout): ``poses.txt``,
``weights.csv`` (Live Link Face, exactly the app's layout: ``torchface.io.livelink``),
``weights_rig.csv``, ``diagnostics.json``.

What a kill (``kill -9``, a crash, a power cut after the last flush) leaves, and how:

- ``ResultWriter(out, ...)`` first writes ``incomplete.json`` (atomically: the run's source, rig,
  prior, configuration, process) and removes an earlier run's final files and leftovers, so a
  folder never holds an old result beside a new, half-written one;
- every frame is streamed as it comes to ``poses.txt.partial``, ``weights.csv.partial``,
  ``weights_rig.csv.partial`` (a pose line and weight rows for a frame with a pose) and then
  ``diagnostics.partial.jsonl`` (its diagnostics entry), each flushed: a frame's diagnostics line
  is written only after its pose and weights, so a frame counts as written (``frames``) once its
  diagnostics line is down, and every such frame is readable with its pose and weights;
- ``finish()`` fsyncs the streams and renames them onto the final names (each appears whole),
  writes ``diagnostics.json`` atomically, and only then removes ``incomplete.json``: the folder
  is a whole result exactly when ``incomplete.json`` is absent and ``diagnostics.json`` there.

``track.result.load_result`` reads either state; an incomplete result (marker present) is read
from its streams, frames up to the last whole diagnostics line, and flagged ``complete=False``
(``export`` refuses it unless asked, ``qa`` warns). A writer closed without ``finish()`` (an
exception) leaves the incomplete result as it is.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
from array import array
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np

from torchface.config import as_dict
from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path, atomic_write_text, remove_stale_temporaries
from torchface.io.livelink import LIVELINK_HEADER, livelink_rotations, livelink_row
from torchface.models.names import ShapeMapping, mapping_for
from torchface.sensors.tum import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from torchface.tracking.config import TrackConfig
from torchface.tracking.tracker import FrameResult

log = logging.getLogger(__name__)

POSES = "poses.txt"
DIAGNOSTICS = "diagnostics.json"
WEIGHTS = "weights.csv"
WEIGHTS_RIG = "weights_rig.csv"
INCOMPLETE = "incomplete.json"
PARTIAL_SUFFIX = ".partial"
PARTIAL_POSES = POSES + PARTIAL_SUFFIX
PARTIAL_WEIGHTS = WEIGHTS + PARTIAL_SUFFIX
PARTIAL_WEIGHTS_RIG = WEIGHTS_RIG + PARTIAL_SUFFIX
PARTIAL_DIAGNOSTICS = "diagnostics.partial.jsonl"
STREAMS = (POSES, WEIGHTS, WEIGHTS_RIG)
"""The files streamed as ``<name>.partial`` and renamed onto ``<name>`` by ``finish``."""

DIAGNOSTICS_FORMAT = "torchface-track-diagnostics"
DIAGNOSTICS_VERSION = 1
INCOMPLETE_FORMAT = "torchface-track-incomplete"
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


def table_header(names: list[str]) -> str:
    """The header of ``weights_rig.csv`` (``torchface.io.table``'s layout)."""
    return ",".join(["time_s", *names])


def table_row(t: float, w: np.ndarray) -> str:
    """One row of ``weights_rig.csv``, as ``torchface.io.table.write_weights_table`` writes it."""
    return ",".join([f"{t:.6f}", *(f"{v:.6f}" for v in w)])


def livelink_result_row(
    t: float, rig_weights: np.ndarray, rotation: np.ndarray, mapping: ShapeMapping
) -> str:
    """The Live Link Face CSV line of one result frame: the tracker's ``weights.csv`` and
    ``export --format csv`` both write this, from the values as stored in the result (time to 6
    decimals, ``weights_rig.csv``'s weights, ``poses.txt``'s quaternion), so they are one file.

    t: seconds (the timecode is its time of day); rig_weights: (m,) in the mapping's rig order;
    rotation: (3, 3) ``cam_from_head`` rotation
    """
    w = np.clip(np.asarray(rig_weights, dtype=np.float64), 0.0, 1.0)
    arkit = w @ mapping.to_arkit.double().numpy().T  # a = x @ to_arkit^T, (52,)
    return livelink_row(t % 86400.0, arkit, livelink_rotations(rotation, arkit))


def timing_stats(values: Sequence[float]) -> dict[str, float]:
    """median, p95, mean of ``values`` (milliseconds), rounded to 3 decimals."""
    a = np.asarray(values, dtype=np.float64)
    return {"median": round(float(np.median(a)), 3), "p95": round(float(np.percentile(a, 95)), 3),
            "mean": round(float(a.mean()), 3)}  # fmt: skip


def leftovers(out: Path) -> list[Path]:
    """The files of a result folder that a writer starting there replaces or removes."""
    names = [*STREAMS, DIAGNOSTICS, *(n + PARTIAL_SUFFIX for n in STREAMS), PARTIAL_DIAGNOSTICS]
    return [out / n for n in names if (out / n).exists()]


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
    """Write a run's results frame by frame (streams), then make them the final artifacts.

    out: output folder (created; an earlier result there is replaced: module docstring)
    rig_names: (m,) the rig's shape names (weights are in this order)
    source, rig, prior: what diagnostics.json names as the run's inputs
    config: the tracker configuration stored in diagnostics.json
    rig_identity: the rig's record (names, vertex count, content hash), kept in the diagnostics

    Keeps per frame only the statuses, timings and diagnostics entries (for diagnostics.json);
    poses and weights go to disk as they come.
    """

    def __init__(
        self,
        out: str | Path,
        rig_names: list[str],
        source: str,
        rig: str,
        prior: str | None,
        config: TrackConfig,
        rig_identity: dict[str, Any] | None = None,
    ) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.rig_names = list(rig_names)
        self.source, self.rig, self.prior, self.config = str(source), str(rig), prior, config
        self.rig_identity = rig_identity
        self._mapping = mapping_for(self.rig_names)
        # what diagnostics.json summarises, kept compact: a live run of hours writes 10^5 frames,
        # whose per-frame entries are read back from the diagnostics stream at finish
        self._frames = 0
        self._status_counts: Counter[str] = Counter()
        self._lost_after_first_lock = 0
        self._timings: dict[str, array[float]] = {}
        self._posed = 0
        # weights.csv holds lost frames like export: (rig weights, rotation) of the last tracked
        # frame, and the times of the frames lost before the first one
        self._held: tuple[np.ndarray, np.ndarray] | None = None
        self._leading_lost: list[float] = []
        self.finished = False
        # the marker goes down before anything of the old result is removed: at every moment
        # the folder is the old whole result, an incomplete one, or the new whole result. An
        # older killed run's frames go first (its diagnostics stream, without which none of its
        # frames counts), so the new marker never stands over the old run's frames
        (self.out / PARTIAL_DIAGNOSTICS).unlink(missing_ok=True)
        _fsync_dir(self.out)
        atomic_write_text(self.out / INCOMPLETE, json.dumps(self.run_meta(), indent=1) + "\n")
        for p in leftovers(self.out):
            p.unlink()
        for n in (*STREAMS, DIAGNOSTICS, INCOMPLETE):
            remove_stale_temporaries(self.out / n)
        self._streams: list[IO[str]] = []
        self._fp = self._open(PARTIAL_POSES, POSES_HEADER)
        self._fw = self._open(PARTIAL_WEIGHTS, LIVELINK_HEADER + "\n")
        self._fr = self._open(PARTIAL_WEIGHTS_RIG, table_header(self.rig_names) + "\n")
        self._fd = self._open(PARTIAL_DIAGNOSTICS, "")

    def _open(self, name: str, header: str) -> IO[str]:
        f = open(self.out / name, "w", encoding="utf-8", newline="")  # noqa: SIM115 -- held open while writing
        self._streams.append(f)
        if header:
            f.write(header)
            f.flush()
        return f

    def run_meta(self) -> dict[str, Any]:
        """The run's inputs and settings (in ``incomplete.json`` and ``diagnostics.json``)."""
        return {
            "format": INCOMPLETE_FORMAT,
            "results_revision": RESULTS_REVISION,
            "source": self.source,
            "rig": self.rig,
            **({"rig_identity": self.rig_identity} if self.rig_identity is not None else {}),
            "prior": self.prior,
            "config": as_dict(self.config),
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "host": socket.gethostname(),
            "pid": os.getpid(),
        }

    @property
    def frames(self) -> int:
        """Frames written: each is readable with its pose and weights from now on."""
        return self._frames

    def write(self, r: FrameResult) -> None:
        """Stream one frame's result (flushed; the diagnostics line last: module docstring)."""
        d = r.as_dict()
        if r.has_pose:
            line = pose_line(r)
            self._fp.write(line + "\n")
            self._fp.flush()
            if r.weights is not None:
                row = table_row(r.timestamp, r.weights.double().numpy())
                self._fr.write(row + "\n")
                # the Live Link row from the values as stored, as export computes it from them
                stored = [float(v) for v in row.split(",")]
                rotation = quat_xyzw_to_matrix(np.array([float(v) for v in line.split()[4:8]]))
                self._held = (np.array(stored[1:]), rotation)
                for t in [*self._leading_lost, stored[0]]:
                    self._fw.write(livelink_result_row(t, *self._held, self._mapping) + "\n")
                self._leading_lost.clear()
                self._fw.flush()
                self._fr.flush()
            self._posed += 1
        elif self._held is None:  # lost before the first lock: its row waits for the first pose
            self._leading_lost.append(float(f"{r.timestamp:.6f}"))
        else:  # lost: the app's CSV goes on at the frame rate; the last tracked values hold
            self._fw.write(
                livelink_result_row(float(f"{r.timestamp:.6f}"), *self._held, self._mapping) + "\n"
            )
            self._fw.flush()
        self._fd.write(json.dumps(d) + "\n")
        self._fd.flush()
        self._frames += 1
        self._status_counts[r.status] += 1
        if self._posed and not r.has_pose:
            self._lost_after_first_lock += 1
        for stage, ms in r.timings_ms.items():
            self._timings.setdefault(stage, array("d")).append(ms)
        if r.status in ("lost", "recovered", "init"):
            log.info("frame %d (t=%.3f): %s %s", r.index, r.timestamp, r.status, r.reason)

    def close(self) -> None:
        """Close the streams (the incomplete result stays on disk unless ``finish`` ran)."""
        for f in self._streams:
            if not f.closed:
                f.close()

    def finish(
        self,
        fps: float,
        wall_s: float,
        skipped: list[str] | None = None,
        extra: dict[str, Any] | None = None,
    ) -> Outputs:
        """Make the streams poses.txt, weights.csv and weights_rig.csv, write diagnostics.json,
        then remove the incomplete marker (module docstring).

        fps: the source's frame rate (0 -> 30); wall_s: the run's wall time; skipped: the
        source's skipped-frame messages; extra: more diagnostics.json keys (before ``config``).
        """
        for f in self._streams:
            if not f.closed:
                f.flush()
                os.fsync(f.fileno())
        self.close()
        counts = dict(self._status_counts)
        timings = {s: timing_stats(self._timings[s]) for s in sorted(self._timings)}
        for s, st in timings.items():
            log.info("stage %-10s median %.2f ms, p95 %.2f ms", s, st["median"], st["p95"])
        lost_after_start = self._lost_after_first_lock if self._posed else self.frames
        for name in STREAMS:
            os.replace(self.out / (name + PARTIAL_SUFFIX), self.out / name)
        meta = self.run_meta()
        diag: dict[str, Any] = {
            "format": DIAGNOSTICS_FORMAT,
            "version": DIAGNOSTICS_VERSION,
            "results_revision": RESULTS_REVISION,
            "source": self.source,
            "rig": self.rig,
            **({"rig_identity": self.rig_identity} if self.rig_identity is not None else {}),
            "prior": self.prior,
            "frames": self.frames,
            "frames_with_pose": self._posed,
            "lost_after_first_lock": lost_after_start,
            "status_counts": dict(counts),
            "timings_ms": timings,
            "fps": float(fps) or 30.0,
            "wall_s": round(wall_s, 3),
            "started": meta["started"],
            "source_skipped": list(skipped or []),
            **(extra or {}),
            "config": as_dict(self.config),
        }
        diag_path = self._write_diagnostics(diag)
        _fsync_dir(self.out)  # the renames are down before the marker goes
        (self.out / INCOMPLETE).unlink()
        (self.out / PARTIAL_DIAGNOSTICS).unlink(missing_ok=True)
        _fsync_dir(self.out)
        self.finished = True
        return Outputs(
            self.out,
            self.out / POSES,
            diag_path,
            self.out / WEIGHTS,
            self.out / WEIGHTS_RIG,
            self.frames,
            dict(counts),
            timings,
        )

    def _write_diagnostics(self, diag: dict[str, Any]) -> Path:
        """diagnostics.json, atomically: ``diag`` and, as ``per_frame``, the diagnostics stream's
        entries copied line by line (never all in memory: a long live run has 10^5 of them)."""
        if "per_frame" in diag:
            raise TorchfaceError("diagnostics: 'per_frame' is written from the diagnostics stream")
        head = json.dumps(diag, indent=1)
        cut = len(head) - 2  # before the closing "\n}": per_frame is appended as the last key
        path = self.out / DIAGNOSTICS
        with (
            atomic_path(path) as tmp,
            open(tmp, "w", encoding="utf-8") as f,
            open(self.out / PARTIAL_DIAGNOSTICS, encoding="utf-8") as stream,
        ):
            f.write(head[:cut] + ',\n "per_frame": [')
            sep = "\n  "
            for line in stream:
                if line.strip():
                    f.write(sep + line.strip())
                    sep = ",\n  "
            f.write("\n ]" + head[cut:] + "\n")
        return path

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):  # not every file system lets a directory be opened
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
