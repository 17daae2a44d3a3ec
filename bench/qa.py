"""QA video speed at 640x480: frames/s of the frame loop and ms per stage (read, render,
composite, panels, encode), on a synthetic take of the default rig with its ground truth as
the tracking result.

.venv/bin/python bench/qa.py [--frames 90] [--keep DIR]

The machine is shared: the table gives wall time and this process's CPU time per frame (all its
threads: reader, frame loop, encoder, llvmpipe), and the JSON the load average at the start and
end. Reading runs ahead on a thread of its own and encoding on one too where the process has 3
CPUs (else on the frame loop's: QAConfig.encode_thread), so the per-stage medians (wall) need not
sum to the frame's wall time; cpu_read/loop/encode_ms are each stage's CPU per frame (median),
whose sum is what one core spends on a frame.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

# as track.qa.run sets it, but before synthesize creates the process's first OSMesa context
os.environ.setdefault("LP_NUM_THREADS", "0")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from bench._common import report  # noqa: E402
from torchface.models import open_rig  # noqa: E402
from torchface.synth.sequence import SynthConfig, synthesize  # noqa: E402
from track.evaluate import write_truth_result  # noqa: E402
from track.qa import STAGES, QAConfig, run  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=90)
    ap.add_argument(
        "--keep", default=None, help="write the take, result and videos here (default: a temp dir)"
    )
    args = ap.parse_args()
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.keep or tmp)
        take = root / "take"
        if not (take / "groundtruth.txt").is_file():
            synthesize(open_rig("default"), take, SynthConfig(frames=args.frames, overwrite=True))
        gt = root / "gt"
        if not gt.is_dir():
            write_truth_result(take, gt, lost={args.frames // 2})
        rows = []
        for name, wireframe in (("overlay", False), ("overlay+wireframe", True)):
            summary = None if wireframe else root / "summary.png"
            cfg = QAConfig(source=f"tum:{take}", result=gt, rig="default", out=root / f"qa-{name}.mp4",
                           summary=summary, wireframe=wireframe)  # fmt: skip
            r = run(cfg)
            rows.append(
                {
                    "variant": name,
                    "frames": r.frames,
                    "size": f"{r.size[0]}x{r.size[1]}",
                    "fps": r.frames / r.loop_s,
                    "wall_ms": r.loop_s / r.frames * 1e3,
                    "cpu_ms": r.loop_cpu_s / r.frames * 1e3,
                    **{f"{s}_ms": r.timings_ms[s] for s in STAGES},
                    **{f"cpu_{k}_ms": v for k, v in r.thread_cpu_ms.items()},
                }
            )
    columns = ["variant", "frames", "size", "fps", "wall_ms", "cpu_ms", *(f"{s}_ms" for s in STAGES),
               *(f"cpu_{k}_ms" for k in ("read", "loop", "encode"))]  # fmt: skip
    report("qa", columns, rows, extra={"loadavg_start": load_start, "loadavg_end": os.getloadavg()})


if __name__ == "__main__":
    main()
