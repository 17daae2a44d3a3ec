"""The landmark model's own cost and agreement: our LiteRT pipeline (torchface.landmarks) against
the mediapipe Tasks API on the same frames, one core each.

.venv/bin/python bench/landmarks.py [--frames DIR] [--tasks-python /tmp/mpvenv/bin/python]
                                    [--cpu 0] [--write-reference]

Rows, per runtime and mode, over the PNG frames of DIR (default shared/data/sample-tum-ict/rgb):
- ``detect``: every frame from scratch (the face detector on the whole frame, then the landmark
  model in the ROI from the detection); the Tasks API's IMAGE mode;
- ``track``: the frames in order, the ROI from the previous frame's landmarks (the detector only
  on the first frame or a loss); the Tasks API's VIDEO mode (which also smooths the points over
  frames, so its agreement with our unsmoothed ``track`` is not a like-for-like figure).
Time per frame (median / p95 ms): wall, and the process's CPU time (all its threads: the Tasks
API runs its graph in threads of its own), the process pinned to one core (``--cpu``), LiteRT
on 1 thread; image decoding is not counted. On a loaded machine the CPU time is the steadier.
Agreement: the distance in pixels between our points and the Tasks API's (median / p95 / max
over all points of all frames where both found a face), ``detect`` against IMAGE, ``track``
against VIDEO.

The Tasks API runs in a subprocess of a separate venv (mediapipe clashes with this venv's
opencv-python-headless): ``--tasks-python`` (default /tmp/mpvenv/bin/python when it exists);
without it those rows are skipped with a note. ``--write-reference`` rewrites
tests/torchface/landmarks/data/tasks_reference.npz from the Tasks API's IMAGE points.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import report  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FRAMES = ROOT.parent / "shared" / "data" / "sample-tum-ict" / "rgb"
TASKS_PYTHON = Path("/tmp/mpvenv/bin/python")
REFERENCE = ROOT / "tests" / "torchface" / "landmarks" / "data" / "tasks_reference.npz"

# run by the Tasks API's venv: argv = bundle, out.npz, cpu, frames...; prints nothing on success
TASKS_SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    import numpy as np
    import mediapipe as mp
    from mediapipe.tasks.python import BaseOptions, vision
    from PIL import Image
    bundle, out, cpu, files = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4:]
    os.sched_setaffinity(0, {cpu})
    def make(mode):
        o = vision.FaceLandmarkerOptions(base_options=BaseOptions(model_asset_path=bundle),
                                         num_faces=1, running_mode=mode)
        return vision.FaceLandmarker.create_from_options(o)
    res = {}
    for name, mode in (("image", vision.RunningMode.IMAGE), ("video", vision.RunningMode.VIDEO)):
        lm = make(mode)
        pts, wall, cpu_t = [], [], []
        for i, f in enumerate(files):
            im = np.ascontiguousarray(np.asarray(Image.open(f).convert("RGB")))
            H, W = im.shape[:2]
            m = mp.Image(image_format=mp.ImageFormat.SRGB, data=im)
            t, c = time.perf_counter(), time.process_time()
            r = lm.detect(m) if name == "image" else lm.detect_for_video(m, int(i * 1000 / 30))
            wall.append(time.perf_counter() - t); cpu_t.append(time.process_time() - c)
            if r.face_landmarks:
                pts.append([[q.x * W, q.y * H] for q in r.face_landmarks[0]])
            else:
                pts.append(np.full((478, 2), np.nan))
        res[name] = np.array(pts, float)
        res[name + "_wall"] = np.array(wall)
        res[name + "_cpu"] = np.array(cpu_t)
        lm.close()
    np.savez(out, **res)
    """
)


def stats_ms(seconds: list[float] | np.ndarray) -> tuple[float, float]:
    a = np.asarray(seconds) * 1e3
    return float(np.median(a)), float(np.percentile(a, 95))


def agreement(ours: np.ndarray, theirs: np.ndarray) -> dict[str, Any]:
    both = ~np.isnan(ours[:, 0, 0]) & ~np.isnan(theirs[:, 0, 0])
    if not both.any():
        return {"agree_frames": 0}
    d = np.linalg.norm(ours[both] - theirs[both], axis=-1).ravel()
    return {"agree_frames": int(both.sum()), "agree_median_px": float(np.median(d)),
            "agree_p95_px": float(np.percentile(d, 95)), "agree_max_px": float(d.max())}  # fmt: skip


def run_ours(images: list[np.ndarray], mode: str, threads: int) -> dict[str, Any]:
    from torchface.landmarks.landmarker import open_landmarker

    lm = open_landmarker(threads=threads)
    lm.detect(images[0])  # warm-up: the first call allocates
    lm.reset()
    step = lm.detect if mode == "detect" else lm.track
    pts, wall, cpu = [], [], []
    for im in images:
        t, c = time.perf_counter(), time.process_time()
        got = step(im)
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
        pts.append(np.full((478, 2), np.nan) if got is None else got.points)
    return {"points": np.array(pts), "wall": wall, "cpu": cpu}


def run_tasks(python: Path, files: list[Path], cpu: int) -> dict[str, np.ndarray]:
    from torchface.landmarks.bundle import find_bundle

    with tempfile.TemporaryDirectory() as t:
        script, out = Path(t) / "tasks.py", Path(t) / "out.npz"
        script.write_text(TASKS_SCRIPT)
        cmd = [str(python), str(script), str(find_bundle()), str(out), str(cpu), *map(str, files)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
        if done.returncode != 0:
            raise RuntimeError(f"the Tasks API run failed: {done.stderr.strip()[-800:]}")
        with np.load(out) as z:
            return {k: z[k] for k in z.files}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=Path, default=FRAMES, help="a folder of PNG frames")
    ap.add_argument("--tasks-python", type=Path, default=TASKS_PYTHON if TASKS_PYTHON.exists() else None)
    ap.add_argument("--cpu", type=int, default=0, help="the core the runs are pinned to")
    ap.add_argument("--threads", type=int, default=1, help="LiteRT threads")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--write-reference", action="store_true")
    args = ap.parse_args()

    from PIL import Image

    files = sorted(args.frames.glob("*.png"))[: args.max_frames]
    if not files:
        raise SystemExit(f"{args.frames}: no PNG frames")
    images = [np.asarray(Image.open(f).convert("RGB")) for f in files]
    os.sched_setaffinity(0, {args.cpu})

    tasks: dict[str, np.ndarray] | None = None
    note = None
    if args.tasks_python is None:
        note = f"Tasks API rows skipped: no mediapipe venv ({TASKS_PYTHON} absent; --tasks-python)"
    else:
        try:
            tasks = run_tasks(args.tasks_python, files, args.cpu)
        except Exception as e:  # the comparison is optional; our own rows still stand
            note = f"Tasks API rows skipped: {e}"
    if note:
        print(note)

    rows: list[dict[str, Any]] = []
    for mode, tmode in (("detect", "image"), ("track", "video")):
        ours = run_ours(images, mode, args.threads)
        wall, cpu = stats_ms(ours["wall"]), stats_ms(ours["cpu"])
        row: dict[str, Any] = {
            "runtime": f"litert ({args.threads} thread)", "mode": mode, "frames": len(files),
            "found": int((~np.isnan(ours["points"][:, 0, 0])).sum()),
            "ms_median": wall[0], "ms_p95": wall[1], "cpu_ms_median": cpu[0], "cpu_ms_p95": cpu[1],
        }  # fmt: skip
        if tasks is not None:
            row.update(agreement(ours["points"], tasks[tmode]))
        rows.append(row)
        if tasks is not None:
            tw, tc = stats_ms(tasks[tmode + "_wall"]), stats_ms(tasks[tmode + "_cpu"])
            rows.append({
                "runtime": "mediapipe Tasks", "mode": f"{mode} ({tmode.upper()})", "frames": len(files),
                "found": int((~np.isnan(tasks[tmode][:, 0, 0])).sum()),
                "ms_median": tw[0], "ms_p95": tw[1], "cpu_ms_median": tc[0], "cpu_ms_p95": tc[1],
            })  # fmt: skip
    if tasks is not None and args.write_reference:
        pick = [0, len(files) // 2, len(files) - 1]
        np.savez_compressed(REFERENCE, points=tasks["image"][pick].astype(np.float32),
                            frames=np.array([files[i].name for i in pick]))  # fmt: skip
        print(f"wrote {REFERENCE}")
    columns = ["runtime", "mode", "frames", "found", "ms_median", "ms_p95", "cpu_ms_median", "cpu_ms_p95",
               "agree_median_px", "agree_p95_px", "agree_max_px"]  # fmt: skip
    report("landmarks", columns, rows, {"frames_dir": str(args.frames), "cpu": args.cpu, "note": note,
                                         "bundle_sha256": _sha()})  # fmt: skip
    print(json.dumps({"note": note}) if note else "")


def _sha() -> str:
    from torchface.landmarks.bundle import BUNDLE_SHA256

    return BUNDLE_SHA256


if __name__ == "__main__":
    main()
