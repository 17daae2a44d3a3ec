"""The TUM RGB-D benchmark layout (``tum:DIR``): reader, writer and trajectory files.

Layout::

    rgb/<t>.png         8-bit RGB
    depth/<t>.png       16-bit, metres * ``depth_scale`` (5000: 0.2 mm steps, 13.1 m range), 0 = invalid
    rgb.txt, depth.txt  "timestamp filename" per line, "#" comments
    associations.txt    optional "t_rgb rgb/<t>.png t_depth depth/<t>.png" per line
    groundtruth.txt     optional "timestamp tx ty tz qx qy qz qw" per line
    intrinsics.json     optional (ours): fx, fy, cx, cy, width, height, depth_scale
    camera.txt          optional: first non-comment line "fx fy cx cy [width height]"

Without ``associations.txt``, each depth frame is paired with the nearest-in-time colour frame
within ``tolerance`` (default 0.02 s), one to one (greedy on the time difference, as TUM's
``associate.py``); unpaired frames are reported in ``skipped``. A frame's timestamp is its depth
timestamp; the colour's is ``frame.extra["rgb_timestamp"]``.

``groundtruth.txt`` poses are 4x4 matrices ``frame.extra["groundtruth"]`` mapping the pose's
source frame to its target as the file means it (TUM: ``world_from_cam``; our synthetic
samples: ``cam_from_head``): translation interpolated linearly and rotation by slerp between
the two samples around the frame's time when they are at most ``gt_max_gap`` apart, else the
nearest sample within ``tolerance``; no key when neither exists. Quaternions in the file are
``qx qy qz qw`` (scalar last, TUM's order).

Without ``intrinsics.json``/``camera.txt`` the intrinsics default to Kinect v1 (640x480,
fx = fy = 525, cx = 319.5, cy = 239.5); ``info()["intrinsics_source"]`` says so.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import (
    SourceError,
    png_bytes,
    read_color,
    read_depth_png,
    read_regular,
    write_atomic,
)
from torchface.sensors.frame import Frame, Skipped
from torchface.sensors.recording import (
    INDEX_FILE_LIMIT,
    META_FILE_LIMIT,
    Entry,
    Folder,
    IndexedSource,
    check_intrinsics,
    checked_intrinsics,
    checked_scale,
    depth_m_to_units,
    drop_duplicates,
    intrinsics_from_json,
    keep_in_order,
    text_lines,
    timestamp_problem,
)

TUM_DEPTH_SCALE = 5000.0
DEPTH_SCALE_RANGE = (1.0, 1e6)  # stored units per metre: 1 m to 1 um steps
# metres or quaternion components: beyond it a ground-truth value is a corrupt number (and a
# quaternion's norm would overflow)
MAX_ABS_POSE_VALUE = 1e6


# ----------------------------------------------------------------------------------------------
# rotations (numpy, float64); quaternions here are (x, y, z, w) as in TUM files


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of quaternions. q: (..., 4) as (x, y, z, w), any norm > 0 -> (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    R = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )  # fmt: skip
    return R.reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w), w >= 0, of rotation matrices. R: (..., 3, 3) -> (..., 4)."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        # Shepperd: branch on the largest of (trace, diagonal) so the sqrt argument is >= 1
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
        if k == 0:
            s = 2.0 * math.sqrt(1.0 + tr)
            q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
        elif k == 1:
            s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
            q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
        elif k == 2:
            s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
            q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
        else:
            s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
            q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
        q = np.array(q) / np.linalg.norm(q)
        out[i] = -q if q[3] < 0 else q
    return out.reshape(*R.shape[:-2], 4)


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    if np.dot(q0, q1) < 0:  # take the short way round
        q1 = -q1
    d = float(np.clip(np.dot(q0, q1), -1.0, 1.0))  # clip: arccos has infinite slope at +-1
    if d > 0.9995:
        q = q0 + a * (q1 - q0)
    else:
        th = math.acos(d)
        q = (math.sin((1 - a) * th) * q0 + math.sin(a * th) * q1) / math.sin(th)
    return q / np.linalg.norm(q)


# ----------------------------------------------------------------------------------------------
# trajectory files


def read_tum_trajectory(
    path: str | os.PathLike[str], skipped: list[Skipped] | None = None, folder: Folder | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Read "timestamp tx ty tz qx qy qz qw" lines.

    skipped: None = a malformed line (not UTF-8, not 8 numbers, non-finite, zero quaternion,
        time going back) is a ``SourceError`` naming the file and line; a list = such lines
        are appended to it and left out (how ``TumSource`` reads ``groundtruth.txt``)
    folder: the recording's folder, to which ``path`` (a name inside it) is then confined
    returns: times (N,) float64 seconds; poses (N, 4, 4) float64 homogeneous matrices
    """
    path = Path(path)
    if folder is not None:
        data = folder.read(str(path), INDEX_FILE_LIMIT)
        path = folder.root / path
    else:
        data = read_regular(path, INDEX_FILE_LIMIT, SourceError)
    name = str(path)

    def bad(n: int, why: str) -> None:
        if skipped is None:
            raise SourceError(f"{name}:{n}: {why}")
        skipped.append(Skipped(name, f"{why}; ground-truth line skipped", n))

    times, rows = [], []
    prev = -math.inf
    for n, line in text_lines(name, data, skipped):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            bad(n, "not numbers")
            continue
        if len(vals) != 8:
            bad(n, f"expected 8 values 'timestamp tx ty tz qx qy qz qw', got {len(vals)}")
            continue
        why = timestamp_problem(vals[0])
        if why is not None:
            bad(n, why)
            continue
        if not all(math.isfinite(v) and abs(v) <= MAX_ABS_POSE_VALUE for v in vals[1:]):
            bad(n, f"a pose value that is not finite or beyond {MAX_ABS_POSE_VALUE:g}")
            continue
        if math.hypot(*vals[4:]) < 1e-9:
            bad(n, "a zero quaternion")
            continue
        if vals[0] < prev:
            bad(n, f"timestamp {vals[0]:.6f} is earlier than the previous {prev:.6f}")
            continue
        prev = vals[0]
        times.append(vals[0])
        rows.append(vals[1:])
    arr = np.array(rows, dtype=np.float64).reshape(-1, 7)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = quat_xyzw_to_matrix(arr[:, 3:]) if len(rows) else poses[:, :3, :3]
    poses[:, :3, 3] = arr[:, :3]
    return np.array(times, dtype=np.float64), poses


def write_tum_trajectory(
    path: str | os.PathLike[str],
    times: np.ndarray,
    poses: np.ndarray | tuple[np.ndarray, np.ndarray],
    comment: str | None = None,
) -> None:
    """Write "timestamp tx ty tz qx qy qz qw" lines (6 decimals for time, 9 for the pose).

    times: (N,) seconds
    poses: (N, 4, 4) homogeneous, or a pair (R (N, 3, 3), t (N, 3))
    """
    times = np.asarray(times, dtype=np.float64).reshape(-1)
    if isinstance(poses, tuple):
        R, t = (np.asarray(a, dtype=np.float64) for a in poses)
    else:
        P = np.asarray(poses, dtype=np.float64)
        if P.shape != (times.shape[0], 4, 4):
            raise ShapeError(f"poses: expected ({times.shape[0]}, 4, 4), got {P.shape}")
        R, t = P[:, :3, :3], P[:, :3, 3]
    if R.shape != (times.shape[0], 3, 3) or t.shape != (times.shape[0], 3):
        raise ShapeError(
            f"R, t: expected ({times.shape[0]}, 3, 3) and ({times.shape[0]}, 3), got {R.shape}, {t.shape}"
        )
    q = matrix_to_quat_xyzw(R) if times.size else np.zeros((0, 4))
    lines = [f"# {comment}"] if comment else []
    lines.append("# timestamp tx ty tz qx qy qz qw")
    for ti, tt, qq in zip(times, t, q):
        lines.append(f"{ti:.6f} " + " ".join(f"{v:.9f}" for v in (*tt, *qq)))
    write_atomic(Path(path), ("\n".join(lines) + "\n").encode(), fsync=False)


def interpolate_pose(
    times: np.ndarray, poses: np.ndarray, t: float, tolerance: float, max_gap: float
) -> np.ndarray | None:
    """Pose at time ``t``: slerp/lerp between the bracketing samples if they are at most
    ``max_gap`` apart, else the nearest sample within ``tolerance``, else None."""
    if times.size == 0:
        return None
    k = int(np.searchsorted(times, t))
    if 0 < k < times.size and times[k] - times[k - 1] <= max_gap:
        t0, t1 = times[k - 1], times[k]
        a = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        q0, q1 = matrix_to_quat_xyzw(poses[[k - 1, k], :3, :3])
        q = _slerp(q0, q1, a)
        out = np.eye(4)
        out[:3, :3] = quat_xyzw_to_matrix(q)
        out[:3, 3] = (1 - a) * poses[k - 1, :3, 3] + a * poses[k, :3, 3]
        return out
    cand = [j for j in (k - 1, k) if 0 <= j < times.size]
    j = min(cand, key=lambda j: abs(times[j] - t))
    return poses[j].copy() if abs(times[j] - t) <= tolerance else None


# ----------------------------------------------------------------------------------------------
# reader


def _timestamp(field: str) -> tuple[float | None, str | None]:
    """(seconds, None) or (None, why not) of a timestamp field of a TUM list."""
    try:
        t = float(field)
    except ValueError:
        return None, "the timestamp is not a number"
    why = timestamp_problem(t)
    return (None, why) if why else (t, None)


def _read_list(folder: Folder, name: str, skipped: list[Skipped]) -> list[Entry]:
    """Entries of rgb.txt / depth.txt; bad lines and missing files are reported and left out."""
    path = str(folder.root / name)
    entries: list[Entry] = []
    for n, line in text_lines(path, folder.read(name, INDEX_FILE_LIMIT), skipped):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) < 2:
            skipped.append(Skipped(path, f"expected 'timestamp filename', got {len(parts)} field", n))
            continue
        t, why = _timestamp(parts[0])
        f = parts[1]
        if t is None:
            skipped.append(Skipped(path, f"expected 'timestamp filename': {why}", n))
            continue
        why = folder.problem(f)
        if why is not None:
            skipped.append(folder.skipped(path, n, f, why))
            continue
        entries.append(Entry(t, (f,), n))
    entries = drop_duplicates(path, entries, skipped)
    return keep_in_order(path, entries, skipped)


def associate(
    rgb: list[Entry], depth: list[Entry], tolerance: float
) -> tuple[list[tuple[Entry, Entry]], list[Entry], list[Entry]]:
    """One-to-one nearest-time pairs (rgb, depth) within ``tolerance``, in depth order;
    also the unpaired rgb and depth entries."""
    tr = np.array([e.timestamp for e in rgb])
    cands: list[tuple[float, int, int]] = []
    for di, d in enumerate(depth):
        if tr.size == 0:
            break
        k = int(np.searchsorted(tr, d.timestamp))
        for ri in (k - 2, k - 1, k, k + 1):
            if 0 <= ri < tr.size and abs(tr[ri] - d.timestamp) <= tolerance:
                cands.append((abs(tr[ri] - d.timestamp), di, ri))
    cands.sort()
    used_r: set[int] = set()
    pair_of: dict[int, int] = {}
    for _, di, ri in cands:
        if di not in pair_of and ri not in used_r:
            pair_of[di] = ri
            used_r.add(ri)
    pairs = [(rgb[pair_of[di]], depth[di]) for di in sorted(pair_of)]
    return (
        pairs,
        [r for ri, r in enumerate(rgb) if ri not in used_r],
        [d for di, d in enumerate(depth) if di not in pair_of],
    )


def read_intrinsics_file(root: str | os.PathLike[str] | Folder) -> tuple[Intrinsics, float, str]:
    """(intrinsics, depth_scale, where from) of a TUM-layout directory; a ``SourceError``
    naming the file, line and field if its intrinsics or depth scale are unusable."""
    folder = root if isinstance(root, Folder) else Folder(root)
    if folder.has("intrinsics.json"):
        where = str(folder.root / "intrinsics.json")
        d = folder.read_json("intrinsics.json")
        K = intrinsics_from_json(where, d)
        scale = checked_scale(where, "depth_scale", d.get("depth_scale", TUM_DEPTH_SCALE), *DEPTH_SCALE_RANGE)
        return K, scale, "intrinsics.json"
    if folder.has("camera.txt"):
        ct = str(folder.root / "camera.txt")
        for n, line in text_lines(ct, folder.read("camera.txt", META_FILE_LIMIT), None):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            try:
                v = [float(x) for x in s.split()]
            except ValueError:
                raise SourceError(f"{ct}:{n}: expected 'fx fy cx cy [width height]': not numbers") from None
            if len(v) not in (4, 6):
                raise SourceError(f"{ct}:{n}: expected 'fx fy cx cy [width height]', got {len(v)} values")
            w, h = (v[4], v[5]) if len(v) == 6 else (640, 480)
            K = checked_intrinsics(f"{ct}:{n}", w, h, v[0], v[1], v[2], v[3])
            return K, TUM_DEPTH_SCALE, "camera.txt"
        raise SourceError(f"{ct}: no intrinsics line")
    return Intrinsics.kinect_v1(), TUM_DEPTH_SCALE, "default (Kinect v1: no intrinsics.json or camera.txt)"


def _reason(e: SourceError) -> str:
    """An error's message without its leading 'file: ' (the Skipped record names the file)."""
    return str(e).split(": ", 1)[-1]


class TumSource(IndexedSource):
    """Read a TUM RGB-D layout directory (see the module docstring).

    tolerance: seconds; rgb/depth pairing and nearest ground truth
    gt_max_gap: seconds; ground-truth samples further apart are not interpolated between
    """

    format = "tum"

    def __init__(
        self, path: str | os.PathLike[str], tolerance: float = 0.02, gt_max_gap: float = 0.1
    ) -> None:
        root = Path(path)
        if not root.is_dir():
            raise SourceError(f"{root}: not a directory")
        folder = Folder(root)
        self.tolerance = tolerance
        self.skipped = []
        intrinsics, self.depth_scale, self.intrinsics_source = read_intrinsics_file(folder)
        if folder.has("associations.txt"):
            self.association = "associations.txt"
            entries = self._read_associations(folder)
        else:
            self.association = f"nearest timestamp within {tolerance} s"
            for f in ("rgb.txt", "depth.txt"):
                if not folder.has(f):
                    raise SourceError(f"{root}: missing {f} (and no associations.txt)")
            rgb = _read_list(folder, "rgb.txt", self.skipped)
            depth = _read_list(folder, "depth.txt", self.skipped)
            pairs, lone_rgb, lone_depth = associate(rgb, depth, tolerance)
            for e in lone_depth:
                self.skipped.append(
                    Skipped(str(root / "depth.txt"), f"no rgb frame within {tolerance} s", e.line)
                )
            for e in lone_rgb:
                self.skipped.append(
                    Skipped(str(root / "rgb.txt"), f"no depth frame within {tolerance} s", e.line)
                )
            entries = [
                Entry(d.timestamp, (d.files[0], r.files[0]), d.line, {"rgb_timestamp": r.timestamp})
                for r, d in pairs
            ]
        self.gt_times: np.ndarray = np.zeros(0)
        self.gt_poses: np.ndarray = np.zeros((0, 4, 4))
        if folder.has("groundtruth.txt"):
            # ground truth rides along with the frames: a bad line (or file) loses only itself
            try:
                self.gt_times, self.gt_poses = read_tum_trajectory("groundtruth.txt", self.skipped, folder)
            except SourceError as e:
                self.skipped.append(
                    Skipped(str(root / "groundtruth.txt"), f"{_reason(e)}; ground truth ignored")
                )
        self.gt_max_gap = gt_max_gap
        super().__init__(root, intrinsics, entries, folder)

    def _read_associations(self, folder: Folder) -> list[Entry]:
        path = str(folder.root / "associations.txt")
        entries = []
        form = "expected 't_rgb rgb_file t_depth depth_file'"
        for n, line in text_lines(path, folder.read("associations.txt", INDEX_FILE_LIMIT), self.skipped):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            p = s.split()
            if len(p) < 4:
                self.skipped.append(Skipped(path, f"{form}, got {len(p)} fields", n))
                continue
            (t1, why1), (t2, why2) = _timestamp(p[0]), _timestamp(p[2])
            if t1 is None or t2 is None:
                self.skipped.append(Skipped(path, f"{form}: {why1 or why2}", n))
                continue
            f1, f2 = p[1], p[3]
            # TUM's associate.py writes rgb first; accept depth first too, told by the folder name
            (tr, fr), (td, fd) = ((t2, f2), (t1, f1)) if f1.startswith("depth") else ((t1, f1), (t2, f2))
            problems = [(f, w) for f in (fd, fr) if (w := folder.problem(f)) is not None]
            if problems:
                f, why = problems[0]
                self.skipped.append(folder.skipped(path, n, f, why))
                continue
            entries.append(Entry(td, (fd, fr), n, {"rgb_timestamp": tr}))
        entries = drop_duplicates(path, entries, self.skipped)
        return keep_in_order(path, entries, self.skipped)

    def _decode(self, position: int, entry: Entry) -> Frame:
        depth_file, rgb_file = (self.folder.path(f) for f in entry.files)
        units = read_depth_png(depth_file, size=self._size)
        color = read_color(rgb_file, size=self._size)
        K = self.intrinsics
        depth = units.astype(np.float32) / np.float32(self.depth_scale)
        extra: dict[str, Any] = {"rgb_timestamp": entry.data.get("rgb_timestamp")}
        pose = interpolate_pose(
            self.gt_times, self.gt_poses, entry.timestamp, self.tolerance, self.gt_max_gap
        )
        if pose is not None:
            extra["groundtruth"] = pose
        return Frame(entry.timestamp, color, depth, K, position, None, extra)

    def info(self) -> dict[str, Any]:
        info = super().info()
        info.update(
            intrinsics_source=self.intrinsics_source,
            depth_scale=self.depth_scale,
            association=self.association,
            groundtruth=int(self.gt_times.size),
        )
        return info


# ----------------------------------------------------------------------------------------------
# writer


class TumWriter:
    """Write frames in the TUM RGB-D layout, with intrinsics.json and optional groundtruth.txt.

    Each frame's images are written (temp + rename) before its lines are appended to rgb.txt,
    depth.txt and associations.txt, so a killed writer leaves a readable directory.
    groundtruth.txt is written at ``close`` from the poses given to ``write`` (``groundtruth=``
    or ``frame.extra["groundtruth"]``, (4, 4)).
    """

    def __init__(
        self,
        dir: str | os.PathLike[str],
        intrinsics: Intrinsics,
        overwrite: bool = False,
        depth_scale: float = TUM_DEPTH_SCALE,
        fsync: bool = False,
    ) -> None:
        self.dir = Path(dir)
        self.intrinsics = check_intrinsics(intrinsics)
        self.depth_scale = checked_scale("TumWriter", "depth_scale", depth_scale, *DEPTH_SCALE_RANGE)
        self.fsync = fsync
        names = (
            "rgb.txt",
            "depth.txt",
            "associations.txt",
            "groundtruth.txt",
            "intrinsics.json",
            "rgb",
            "depth",
        )
        ours = [self.dir / n for n in names]
        if any(p.exists() for p in ours):
            if not overwrite:
                raise SourceError(
                    f"{self.dir}: already holds a TUM recording; pass overwrite=True to replace it"
                )
            for p in ours:
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        (self.dir / "rgb").mkdir(parents=True, exist_ok=True)
        (self.dir / "depth").mkdir(parents=True, exist_ok=True)
        meta = {**intrinsics.as_dict(), "depth_scale": self.depth_scale}
        write_atomic(self.dir / "intrinsics.json", (json.dumps(meta, indent=1) + "\n").encode(), fsync)
        self._files = {}
        for name, head in (
            ("rgb.txt", "# color images\n# written by torchface\n# timestamp filename\n"),
            ("depth.txt", "# depth maps\n# written by torchface\n# timestamp filename\n"),
            ("associations.txt", ""),
        ):
            f = open(self.dir / name, "a")  # noqa: SIM115 -- held open while writing
            f.write(head)
            f.flush()
            self._files[name] = f
        self._gt_t: list[float] = []
        self._gt_p: list[np.ndarray] = []
        self._last_name = ""
        self._last_t = -math.inf

    def write(
        self,
        frame: Frame | tuple[np.ndarray, np.ndarray],
        timestamp: float | None = None,
        groundtruth: np.ndarray | None = None,
    ) -> None:
        """Append one frame. depth: float metres (0/NaN invalid); timestamps must increase."""
        if isinstance(frame, Frame):
            color, depth = frame.color, frame.depth
            timestamp = frame.timestamp if timestamp is None else timestamp
            if groundtruth is None:
                groundtruth = frame.extra.get("groundtruth")
        else:
            color, depth = frame
        if timestamp is None:
            raise TorchfaceError("write: a timestamp is required when writing arrays")
        K = self.intrinsics
        color, depth = np.asarray(color), np.asarray(depth)
        if color.shape != (K.height, K.width, 3) or color.dtype != np.uint8:
            raise ShapeError(
                f"color: expected ({K.height}, {K.width}, 3) uint8, got {color.shape} {color.dtype}"
            )
        if depth.shape != (K.height, K.width):
            raise ShapeError(f"depth: expected ({K.height}, {K.width}), got {depth.shape}")
        name = f"{float(timestamp):.6f}"
        if float(timestamp) < self._last_t or name == self._last_name:
            raise TorchfaceError(f"write: timestamp {name} is not after the previous {self._last_name}")
        units = depth_m_to_units(depth, 1.0 / self.depth_scale, f"{self.dir} t={name}")
        write_atomic(self.dir / "depth" / f"{name}.png", png_bytes(units), self.fsync)
        write_atomic(self.dir / "rgb" / f"{name}.png", png_bytes(color), self.fsync)
        for fname, text in (
            ("rgb.txt", f"{name} rgb/{name}.png\n"),
            ("depth.txt", f"{name} depth/{name}.png\n"),
            ("associations.txt", f"{name} rgb/{name}.png {name} depth/{name}.png\n"),
        ):
            f = self._files[fname]
            f.write(text)
            f.flush()
            if self.fsync:
                os.fsync(f.fileno())
        if groundtruth is not None:
            g = np.asarray(groundtruth, dtype=np.float64)
            if g.shape != (4, 4):
                raise ShapeError(f"groundtruth: expected (4, 4), got {g.shape}")
            self._gt_t.append(float(name))
            self._gt_p.append(g)
        self._last_name, self._last_t = name, float(timestamp)

    def close(self) -> None:
        for f in self._files.values():
            f.close()
        if self._gt_t:
            write_tum_trajectory(self.dir / "groundtruth.txt", np.array(self._gt_t), np.stack(self._gt_p))
            self._gt_t = []

    def __enter__(self) -> TumWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
