"""libfreenect's fakenect layout (``fakenect:DIR``): reader, writer and replay plumbing.

What libfreenect's ``record`` tool writes, and what Debian's fakenect (0.5.3) replays::

    INDEX.txt                one file name per line, in time order
    d-<time>-<counter>.pgm   depth: header "P5 640 480 65535\\n" on ONE line, then 640x480 uint16
                             raw 11-bit disparity (FREENECT_DEPTH_11BIT, 2047 = no reading) in the
                             HOST's byte order (little-endian on x86/ARM), not the Netpbm
                             big-endian: ``record`` fwrite()s the driver's buffer, fakenect memcpy()s
                             it back
    r-<time>-<counter>.ppm   colour: "P6 640 480 255\\n", then 640x480 RGB
    a-<time>-<counter>.dump  optional: the raw freenect_raw_tilt_state (12 bytes: int16 x3
                             accelerometer counts, int8 tilt angle, pad, int32 tilt status)

``<time>`` is the wall-clock time of the dump in seconds (``%f``, 6 decimals), which fakenect
uses to pace replay; ``<counter>`` is the device's uint32 frame timestamp, which
``freenect.sync_get_depth()``/``sync_get_video()`` return beside the image. Debian's fakenect
only replays 640x480 FREENECT_DEPTH_11BIT depth and FREENECT_VIDEO_RGB colour (it asserts on
other modes and has no registration data), so that is what ``FakenectWriter`` writes. Newer
upstream fakenect can also derive millimetres/registered depth from a ``device.json``; we write none.

Depth conversion (reader and writer): the standard Kinect v1 disparity model (Burrus/ROS fit)
``z [m] = 1 / (-0.0030711016 * d + 3.3309495161)`` for ``d < 2047`` with a positive
denominator and ``z <= max_depth`` (10 m), else 0 = invalid. It is a generic fit, not the
device's own calibration (libfreenect's registration tables need the device's
``zero_plane_info``, which 0.5.3 recordings lack): expect a few millimetres of bias at 1 m,
centimetres beyond 3 m, from unit-to-unit variation. Our writer's metres -> disparity rounding
adds a quantisation error of at most ``0.5 * 0.0030711016 * z^2`` (1.5 mm at 1 m, 6.1 mm at
2 m); ``FakenectWriter.write_raw`` and ``FakenectSource.raw_depth`` move raw disparity exactly.
Raw Kinect depth is in the IR camera's frame, NOT registered to the colour image; this reader does
not register it. Intrinsics come from our sidecar ``intrinsics.json`` (ignored by fakenect)
when present, else the Kinect v1 default, and ``info()`` says which.

The reader also accepts big-endian (Netpbm-standard) 11-bit PGMs, told apart by the value
range, and ``depth_format="mm"`` for recordings of millimetre depth.

Replay through the real library: ``fakenect_env(dir)`` gives the environment variables for a
subprocess (``FAKENECT_PATH``, ``LD_LIBRARY_PATH`` to Debian's fakenect ``libfreenect.so``, and
``LD_PRELOAD`` of a stub that defines ``freenect_camera_to_world``: Debian's
``libfreenect_sync.so`` needs that symbol, which the fakenect library lacks, so importing the
``freenect`` binding fails without it). The stub is compiled with ``gcc`` into a cache directory
on first use. Note that Debian's fakenect does not loop: after the last INDEX line the sync
calls block forever, so a replaying process must stop reading after the last frame.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import shutil
import struct
import subprocess
import sysconfig
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import (
    FrameDecodeError,
    SourceError,
    pnm_bytes,
    read_pnm,
    read_regular,
    write_atomic,
)
from torchface.sensors.frame import Frame, Skipped
from torchface.sensors.recording import (
    INDEX_FILE_LIMIT,
    Entry,
    Folder,
    IndexedSource,
    check_intrinsics,
    drop_duplicates,
    intrinsics_from_json,
    keep_in_order,
    text_lines,
    timestamp_problem,
)
from torchface.sensors.tum import associate

log = logging.getLogger(__name__)

# z = 1 / (DISP_A * d + DISP_B), the Kinect v1 raw-disparity model
DISP_A = -0.0030711016
DISP_B = 3.3309495161
DISP_INVALID = 2047
MAX_DEPTH_M = 10.0
FRAME_W, FRAME_H = 640, 480
COUNTS_PER_G = 819.0
GRAVITY = 9.80665
_TILT = struct.Struct("<hhhbxi")  # freenect_raw_tilt_state on x86-64 / aarch64 (12 bytes)
DEPTH_FORMATS = ("disparity", "mm")

_NAME = re.compile(r"^([dra])-(\d+(?:\.\d*)?)-(\d+)\.(pgm|ppm|dump)$")
_EXT = {"d": "pgm", "r": "ppm", "a": "dump"}


def disparity_to_metres(d: np.ndarray, max_depth: float = MAX_DEPTH_M) -> np.ndarray:
    """Raw 11-bit Kinect v1 disparity -> depth in metres (0 = invalid).

    d: (...) integer disparity; returns (...) float32
    """
    d = np.asarray(d)
    denom = DISP_A * d.astype(np.float64) + DISP_B
    valid = (d < DISP_INVALID) & (denom > 1.0 / max_depth)
    z = np.zeros(d.shape, dtype=np.float64)
    z[valid] = 1.0 / denom[valid]
    return z.astype(np.float32)


def metres_to_disparity(z: np.ndarray, max_depth: float = MAX_DEPTH_M) -> np.ndarray:
    """Depth in metres -> nearest raw 11-bit disparity (uint16); invalid or out of range -> 2047.

    z: (...) metres, 0/NaN invalid; returns (...) uint16
    """
    z = np.asarray(z, dtype=np.float64)
    valid = np.isfinite(z) & (z > 0) & (z <= max_depth)
    d = np.full(z.shape, float(DISP_INVALID))
    d[valid] = np.rint((1.0 / z[valid] - DISP_B) / DISP_A)
    d[(d < 0) | (d >= DISP_INVALID)] = DISP_INVALID  # nearer than ~0.3 m: no reading
    out = d.astype(np.uint16)
    # rounding may cross the max_depth limit: such a code decodes to 0, so mark it invalid
    out[disparity_to_metres(out, max_depth) == 0] = DISP_INVALID
    return out


def disparity_step_m(z: float | np.ndarray) -> float | np.ndarray:
    """Depth change of one disparity unit at depth z (metres): |dz/dd| = 0.0030711016 z^2."""
    return -DISP_A * np.square(z)


# ----------------------------------------------------------------------------------------------
# reader


def _intrinsics(folder: Folder) -> tuple[Intrinsics, str]:
    if folder.has("intrinsics.json"):
        where = str(folder.root / "intrinsics.json")
        return intrinsics_from_json(where, folder.read_json("intrinsics.json")), "intrinsics.json"
    return Intrinsics.kinect_v1(), "default (Kinect v1: fakenect recordings carry no intrinsics)"


class FakenectSource(IndexedSource):
    """Read a fakenect recording (see the module docstring).

    pair_tolerance: seconds; each depth frame takes the nearest colour frame within it
    depth_format: "disparity" (FREENECT_DEPTH_11BIT, the record default) or "mm"
    """

    format = "fakenect"

    def __init__(
        self, path: str | os.PathLike[str], pair_tolerance: float = 0.04, depth_format: str = "disparity"
    ) -> None:
        root = Path(path)
        if depth_format not in DEPTH_FORMATS:
            raise TorchfaceError(f"depth_format: expected one of {DEPTH_FORMATS}, got {depth_format!r}")
        self.depth_format = depth_format
        index = root / "INDEX.txt"
        if not os.path.lexists(index):  # present but a FIFO, a link out...: reading it says so
            raise SourceError(f"{root}: missing INDEX.txt; not a fakenect recording")
        folder = Folder(root)
        self.skipped = []
        intrinsics, self.intrinsics_source = _intrinsics(folder)
        lines: list[Entry] = []
        name = str(index)
        for n, line in text_lines(name, folder.read("INDEX.txt", INDEX_FILE_LIMIT), self.skipped):
            s = line.strip()
            if not s:
                continue
            m = _NAME.match(s)
            if not m or _EXT[m.group(1)] != m.group(4):
                self.skipped.append(
                    Skipped(name, "not a fakenect file name (d-T-C.pgm, r-T-C.ppm, a-T-C.dump)", n)
                )
                continue
            t = float(m.group(2))
            why = timestamp_problem(t)
            if why is None and (len(m.group(3)) > 10 or int(m.group(3)) >= 2**32):
                why = "the counter in the file name is not a uint32"
            if why is not None:
                self.skipped.append(Skipped(name, f"{why}; skipped", n))
                continue
            why = folder.problem(s)
            if why is not None:
                self.skipped.append(folder.skipped(name, n, s, why))
                continue
            lines.append(Entry(t, (s,), n, {"type": m.group(1), "counter": int(m.group(3))}))
        lines = drop_duplicates(name, lines, self.skipped)
        # time order per stream: depth, colour and accelerometer dumps interleave in the index
        depth = keep_in_order(name, [e for e in lines if e.data["type"] == "d"], self.skipped)
        rgb = keep_in_order(name, [e for e in lines if e.data["type"] == "r"], self.skipped)
        self._accel = keep_in_order(name, [e for e in lines if e.data["type"] == "a"], self.skipped)
        pairs, lone_rgb, lone_depth = associate(rgb, depth, pair_tolerance)
        for e in lone_depth:
            self.skipped.append(
                Skipped(str(root / e.files[0]), f"no colour frame within {pair_tolerance} s", e.line)
            )
        for e in lone_rgb:
            self.skipped.append(
                Skipped(str(root / e.files[0]), f"no depth frame within {pair_tolerance} s", e.line)
            )
        at = np.array([e.timestamp for e in self._accel])
        entries = []
        for r, d in pairs:
            k = int(np.searchsorted(at, d.timestamp, side="right")) - 1 if at.size else -1
            data = {
                "counter": d.data["counter"],
                "rgb_counter": r.data["counter"],
                "rgb_timestamp": r.timestamp,
                "accel": self._accel[k].files[0] if k >= 0 else None,
            }
            entries.append(Entry(d.timestamp, (d.files[0], r.files[0]), d.line, data))
        super().__init__(root, intrinsics, entries, folder)

    def raw_depth(self, i: int) -> np.ndarray:
        """Frame ``i``'s depth as stored: (H, W) uint16 disparity (or mm), native byte order."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {self.path} with {len(self)} frames")
        return self._read_depth(self.folder.path(self.entries[i].files[0]))

    def _read_depth(self, path: Path) -> np.ndarray:
        d = read_pnm(path, "P5", "<", size=self._size)
        if d.dtype != np.uint16:
            raise FrameDecodeError(path, "expected a 16-bit PGM (maxval 65535), got an 8-bit one")
        if self.depth_format == "disparity" and d.max(initial=0) > DISP_INVALID:
            swapped = d.byteswap()
            if swapped.max(initial=0) <= DISP_INVALID:
                return swapped  # a Netpbm-standard (big-endian) PGM
            raise FrameDecodeError(
                path,
                f"values up to {int(d.max())} exceed 11-bit disparity in either byte order; "
                "millimetre depth? open with depth_format='mm'",
            )
        return d

    def _decode(self, position: int, entry: Entry) -> Frame:
        depth_file, rgb_file = (self.folder.path(f) for f in entry.files)
        raw = self._read_depth(depth_file)
        color = read_pnm(rgb_file, "P6", size=self._size)
        if color.dtype != np.uint8:
            raise FrameDecodeError(rgb_file, "expected an 8-bit PPM (maxval 255)")
        K = self.intrinsics
        if self.depth_format == "mm":
            depth = raw.astype(np.float32) / np.float32(1000.0)
        else:
            depth = disparity_to_metres(raw)
        d = entry.data
        extra: dict[str, Any] = {
            "counter": d["counter"],
            "rgb_counter": d["rgb_counter"],
            "rgb_timestamp": d["rgb_timestamp"],
        }
        if d["accel"] is not None:
            extra["accel"] = self._read_accel(d["accel"])
        return Frame(entry.timestamp, color, depth, K, position, None, extra)

    def _read_accel(self, name: str) -> dict[str, Any] | None:
        # an accelerometer sample rides along with the frame: a bad one loses only itself
        try:
            data = read_regular(self.folder.path(name), 4096)
            why = None if len(data) == _TILT.size else f"has {len(data)} bytes, expected {_TILT.size}"
        except FrameDecodeError as e:
            why = e.reason
        if why is not None:
            # fakenect itself substitutes dummy values for old-format dumps; so do we, with a record
            skip = Skipped(self.folder.display(name), f"accelerometer dump {why}; ignored")
            if skip not in self.skipped:
                self.skipped.append(skip)
            return None
        x, y, z, tilt, status = _TILT.unpack(data)
        return {
            "raw": (x, y, z),
            "mps2": tuple(v / COUNTS_PER_G * GRAVITY for v in (x, y, z)),
            "tilt_degs": tilt / 2.0,
            "tilt_status": status,
        }

    def info(self) -> dict[str, Any]:
        info = super().info()
        info.update(
            intrinsics_source=self.intrinsics_source,
            depth_format=self.depth_format,
            depth_model="z = 1 / (-0.0030711016 d + 3.3309495161), not registered to colour",
            accel_samples=len(self._accel),
        )
        return info


# ----------------------------------------------------------------------------------------------
# writer


class FakenectWriter:
    """Write a recording that Debian's fakenect replays (640x480, 11-bit disparity, RGB).

    Each frame's files are written (temp + rename) before their INDEX.txt lines are appended,
    so a killed writer leaves a replayable directory. ``intrinsics.json`` is our sidecar.
    The counter in each file name (the device timestamp fakenect hands back) is the frame index
    unless ``counter=`` is given.
    """

    def __init__(
        self,
        dir: str | os.PathLike[str],
        intrinsics: Intrinsics | None = None,
        overwrite: bool = False,
        fsync: bool = False,
    ) -> None:
        self.dir = Path(dir)
        self.intrinsics = check_intrinsics(intrinsics or Intrinsics.kinect_v1())
        if (self.intrinsics.width, self.intrinsics.height) != (FRAME_W, FRAME_H):
            raise ShapeError(
                f"intrinsics: fakenect replays {FRAME_W}x{FRAME_H} only, "
                f"got {self.intrinsics.width}x{self.intrinsics.height}"
            )
        self.fsync = fsync
        index = self.dir / "INDEX.txt"
        if index.exists():
            if not overwrite:
                raise SourceError(
                    f"{self.dir}: already holds a fakenect recording; pass overwrite=True to replace it"
                )
            for line in index.read_text(errors="replace").splitlines():
                if _NAME.match(line.strip()) and (self.dir / line.strip()).is_file():
                    (self.dir / line.strip()).unlink()
            index.unlink()
        self.dir.mkdir(parents=True, exist_ok=True)
        write_atomic(self.dir / "intrinsics.json", json.dumps(self.intrinsics.as_dict()).encode(), fsync)
        self._index = open(index, "a")  # noqa: SIM115 -- held open while writing
        self._count = 0
        self._last_t = -math.inf

    def write(
        self,
        frame: Frame | tuple[np.ndarray, np.ndarray],
        timestamp: float | None = None,
        accel: tuple[int, int, int] | None = None,
        counter: int | None = None,
    ) -> int:
        """Append a frame with depth in metres (quantised to disparity); returns its index."""
        if isinstance(frame, Frame):
            color, depth = frame.color, frame.depth
            timestamp = frame.timestamp if timestamp is None else timestamp
        else:
            color, depth = frame
        depth = np.asarray(depth)
        if depth.shape != (FRAME_H, FRAME_W):
            raise ShapeError(f"depth: expected ({FRAME_H}, {FRAME_W}), got {depth.shape}")
        return self.write_raw(color, metres_to_disparity(depth), timestamp, accel, counter)

    def write_raw(
        self,
        color: np.ndarray,
        disparity: np.ndarray,
        timestamp: float | None,
        accel: tuple[int, int, int] | None = None,
        counter: int | None = None,
    ) -> int:
        """Append a frame given raw disparity. color: (480, 640, 3) uint8; disparity: (480, 640)
        integers in [0, 2047]; accel: raw accelerometer counts (x, y, z), 819 per g."""
        if self._index.closed:
            raise TorchfaceError(f"{self.dir}: writer is closed")
        if timestamp is None:
            raise TorchfaceError("write: a timestamp is required when writing arrays")
        color, disparity = np.asarray(color), np.asarray(disparity)
        if color.shape != (FRAME_H, FRAME_W, 3) or color.dtype != np.uint8:
            raise ShapeError(
                f"color: expected ({FRAME_H}, {FRAME_W}, 3) uint8, got {color.shape} {color.dtype}"
            )
        if disparity.shape != (FRAME_H, FRAME_W) or not np.issubdtype(disparity.dtype, np.integer):
            raise ShapeError(
                f"disparity: expected ({FRAME_H}, {FRAME_W}) integers, "
                f"got {disparity.shape} {disparity.dtype}"
            )
        if disparity.min(initial=0) < 0 or disparity.max(initial=0) > DISP_INVALID:
            raise ShapeError(f"disparity: values must be in [0, {DISP_INVALID}]")
        t = float(timestamp)
        if not math.isfinite(t) or t < self._last_t:
            raise TorchfaceError(
                f"write: timestamp {t} is not finite or earlier than the previous {self._last_t}"
            )
        c = self._count if counter is None else int(counter)
        if not 0 <= c < 2**32:
            raise TorchfaceError(f"write: counter {c} is not a uint32")
        names = [f"d-{t:f}-{c}.pgm", f"r-{t:f}-{c}.ppm"]
        # host order on disk: fakenect memcpy()s the PGM body into the driver's buffer
        write_atomic(self.dir / names[0], pnm_bytes(disparity.astype(np.uint16), byteorder="="), self.fsync)
        write_atomic(self.dir / names[1], pnm_bytes(color), self.fsync)
        if accel is not None:
            names.append(f"a-{t:f}-{c}.dump")
            write_atomic(self.dir / names[2], _TILT.pack(*(int(v) for v in accel), 0, 0), self.fsync)
        self._index.write("".join(n + "\n" for n in names))
        self._index.flush()
        if self.fsync:
            os.fsync(self._index.fileno())
        self._count += 1
        self._last_t = t
        return self._count - 1

    def close(self) -> None:
        if not self._index.closed:
            self._index.close()

    def __enter__(self) -> FakenectWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# replay through Debian's fakenect library

# Ours. Debian's libfreenect_sync.so references freenect_camera_to_world, which the fakenect
# libfreenect.so does not define; this stands in for it with the default Kinect v1 reference
# plane (120 mm, 0.1042 mm pixels) as libfreenect's registration.c computes without device data.
_STUB_C = r"""
typedef struct _freenect_device freenect_device;
void freenect_camera_to_world(freenect_device *dev, int cx, int cy, int wz, double *wx, double *wy)
{
	const double factor = 2.0 * 0.1042 / 120.0;
	(void)dev;
	*wx = (cx - 320.0) * factor * wz;
	*wy = (cy - 240.0) * factor * wz;
}
"""


class FakenectUnavailableError(SourceError):
    """Debian's fakenect library, or a C compiler for the stub, is not on this machine."""


def fakenect_library_dir() -> Path:
    """Directory of fakenect's ``libfreenect.so`` (``$TORCHFACE_FAKENECT_DIR`` overrides)."""
    env = os.environ.get("TORCHFACE_FAKENECT_DIR")
    multiarch = sysconfig.get_config_var("MULTIARCH") or ""
    cands = [Path(env)] if env else []
    cands += [
        Path("/usr/lib") / multiarch / "fakenect",
        Path("/usr/lib/fakenect"),
        Path("/usr/local/lib") / multiarch / "fakenect",
        Path("/usr/local/lib/fakenect"),
        Path("/usr/lib64/fakenect"),
    ]
    for d in cands:
        if d.is_dir() and any(d.glob("libfreenect.so*")):
            return d
    raise FakenectUnavailableError(
        "fakenect's libfreenect.so not found in "
        + ", ".join(str(c) for c in cands)
        + "; install it with: apt-get install libfreenect-dev (or set TORCHFACE_FAKENECT_DIR)"
    )


def _cache_dir() -> Path:
    if os.environ.get("TORCHFACE_CACHE"):
        return Path(os.environ["TORCHFACE_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torchface"


def build_fakenect_stub(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Compile (once, cached by source hash) the ``freenect_camera_to_world`` stub; its path."""
    cache = Path(cache_dir) if cache_dir is not None else _cache_dir()
    digest = hashlib.sha256(_STUB_C.encode()).hexdigest()[:12]
    out = cache / f"libtorchface_fakenect_stub-{digest}.so"
    if out.is_file():
        return out
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if not cc:
        raise FakenectUnavailableError(
            "no C compiler (gcc/cc) to build the fakenect stub: apt-get install gcc"
        )
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as tmp:
        src = Path(tmp) / "stub.c"
        src.write_text(_STUB_C)
        so = Path(tmp) / "stub.so"
        r = subprocess.run(
            [cc, "-shared", "-fPIC", "-O2", "-o", str(so), str(src)], capture_output=True, text=True
        )
        if r.returncode != 0:
            raise FakenectUnavailableError(
                f"building the fakenect stub with {cc} failed:\n{r.stderr.strip()}"
            )
        os.replace(so, out)
    return out


def fakenect_env(recording_dir: str | os.PathLike[str], base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment variables that make a subprocess's ``freenect`` replay ``recording_dir``.

    Use as ``subprocess.run(cmd, env={**os.environ, **fakenect_env(d)})``. ``base`` (default
    ``os.environ``) supplies any existing ``LD_LIBRARY_PATH``/``LD_PRELOAD`` to extend.
    Variables take effect at process start only: they cannot redirect an already running
    interpreter.
    """
    base = dict(os.environ) if base is None else base
    d = Path(recording_dir).resolve()
    if not (d / "INDEX.txt").is_file():
        raise SourceError(f"{d}: missing INDEX.txt; not a fakenect recording")
    libdir = str(fakenect_library_dir())
    stub = str(build_fakenect_stub())
    ld = ":".join(p for p in (libdir, base.get("LD_LIBRARY_PATH", "")) if p)
    pre = " ".join(p for p in (stub, base.get("LD_PRELOAD", "")) if p)
    return {"FAKENECT_PATH": str(d), "LD_LIBRARY_PATH": ld, "LD_PRELOAD": pre}
