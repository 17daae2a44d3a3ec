"""Frame decoding: CPU ms per 640x480 frame of the recording readers, Pillow only (as before
OpenCV decoded frames, and as on a machine without the detect extra) against the readers today.

.venv/bin/python bench/decode.py [--repeat 50]

Each row reads one file through ``read_color`` / ``read_depth_png`` (file read, header checks,
decode): the median of ``--repeat`` calls of this thread's CPU time (time.thread_time), so other
agents' load on the machine counts less than in wall time; the two ways alternate call by call.
Files: the first frame pair of shared/data/sample-tum-ict (PNGs from a renderer outside the
project) when it is there, and the same pixels written by the project's own encoder (png_bytes)
at zlib level 1 (recordings) and 0 (live capture: rows unfiltered), and at level 0 with OpenCV's
row filters (as png_bytes wrote live recordings before); without the sample, a synthetic
gradient frame.
"""

from __future__ import annotations

import argparse
import functools
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import report  # noqa: E402
from torchface.sensors import _images  # noqa: E402
from torchface.sensors._images import png_bytes, read_color, read_depth_png  # noqa: E402

SAMPLE = Path(__file__).resolve().parents[2] / "shared" / "data" / "sample-tum-ict"


def cpu_ms(before: Callable[[], object], after: Callable[[], object], repeat: int) -> tuple[float, float]:
    """Median thread CPU ms of each, called in turn so that a change of load hits both alike."""
    for _ in range(3):
        before()
        after()
    times: tuple[list[float], list[float]] = ([], [])
    for _ in range(repeat):
        for fn, out in ((before, times[0]), (after, times[1])):
            t0 = time.thread_time()
            fn()
            out.append((time.thread_time() - t0) * 1e3)
    return float(np.median(times[0])), float(np.median(times[1]))


def pillow_only(fn: Callable[[], object]) -> Callable[[], object]:
    """``fn`` run with OpenCV hidden from the readers."""

    def run() -> object:
        saved = sys.modules.get("cv2")
        sys.modules["cv2"] = None  # type: ignore[assignment]
        _images._cv2.cache_clear()
        try:
            return fn()
        finally:
            if saved is None:
                del sys.modules["cv2"]
            else:
                sys.modules["cv2"] = saved
            _images._cv2.cache_clear()

    return run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=50)
    args = ap.parse_args()
    if SAMPLE.is_dir():
        rgb_file = sorted((SAMPLE / "rgb").glob("*.png"))[0]
        depth_file = sorted((SAMPLE / "depth").glob("*.png"))[0]
        rgb, depth = read_color(rgb_file), read_depth_png(depth_file)
        files = {"sample colour": rgb_file, "sample depth": depth_file}
    else:
        y, x = np.mgrid[0:480, 0:640]
        rgb = np.dstack([x * 255 // 639, y * 255 // 479, (x + y) % 256]).astype(np.uint8)
        depth = (600 + (x - 320) ** 2 // 200 + (y - 240) ** 2 // 200).astype(np.uint16)
        files = {}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for level in (1, 0):
            for name, arr in (("colour", rgb), ("depth", depth)):
                p = Path(tmp) / f"{name}-{level}.png"
                p.write_bytes(png_bytes(arr, level))
                files[f"png_bytes level {level} {name}"] = p
        try:
            import cv2
        except ImportError:
            pass
        else:  # level 0 as png_bytes wrote it before its rows were left unfiltered
            for name, arr in (("colour", rgb[..., ::-1]), ("depth", depth)):
                p = Path(tmp) / f"{name}-0-filtered.png"
                ok, data = cv2.imencode(".png", np.ascontiguousarray(arr), [cv2.IMWRITE_PNG_COMPRESSION, 0])
                p.write_bytes(data.tobytes())
                files[f"level 0 filtered (before) {name}"] = p
        for name, path in files.items():
            read = read_depth_png if "depth" in name else read_color
            after = functools.partial(read, path)
            before = pillow_only(after)
            assert np.array_equal(before(), after())  # type: ignore[arg-type]
            ms_before, ms_after = cpu_ms(before, after, args.repeat)
            rows.append(
                {
                    "file": name,
                    "kb": path.stat().st_size // 1024,
                    "pillow_ms": ms_before,
                    "now_ms": ms_after,
                    "saved_ms": ms_before - ms_after,
                }
            )
    report("decode", ["file", "kb", "pillow_ms", "now_ms", "saved_ms"], rows, {"repeat": args.repeat})


if __name__ == "__main__":
    main()
