"""Expression tracking on synthetic Kinect sequences driven by real ARKit takes.

For the default rig and the ICT face rig (imported from ../shared/data/ict-facekit), each
tracked with the exact rig that rendered it:
- sequences: three segments of ``alex_rom_3`` (150 frames each from t = 15, 60 and 105 s, spread
  over the take: a single 5 s segment may hardly move some shapes — at 60 s browInnerUp spans
  0.10-0.21) drive the face, head motion of +-25 degrees yaw and +-15 pitch at 0.75 m, 640x480,
  Kinect v1 depth noise and colour noise (and noise-free twins); figures pool the segments
  (``track.evaluate.evaluate_many``);
- the animation prior is fitted on the *other* takes (``alex_rom_4``, ``jmtechart_myslate_3``),
  mapped onto the rig's shape names;
- variants: ``full`` (geometry + texture + prior, the default config), ``no-prior``,
  ``no-texture``, ``neither``, ``noise-free``, ``joint`` / ``sequential`` (whichever of pose and
  expression refinement is not the default), ``tex-previous`` / ``tex-first`` (the texture
  term aiming at the previous / the first tracked frame instead of the rig's shaded texture; a
  rig without a texture, the ICT face, uses ``previous`` in ``full`` already); for a rig without
  a texture also ``painted``: tracked with a copy painted in the uniform colour it was rendered
  with, so that the texture term has the rig's own (flat) texture to aim at;
- figures per row: face vertex error (head frame, mm) median / p95, the face as the camera sees it
  (``surf_med``: each side at its own pose, mm), the vertex error around the eyes and
  the mouth, ARKit MAE, correlation with the truth of the key shapes, jitter (mean vertex
  acceleration, mm/frame^2) vs the truth's, and speed on one thread: fps from the median and
  p95 of the whole per-frame time, the tracking thread's CPU time per frame (median, p95: ms;
  the wall time also holds what the frame reader thread beside it takes from the core and the
  memory bus), and the per-stage medians (ms);
- batch throughput on both cores: two recordings tracked by a pool of two processes vs one
  after another in one process (frames per second over both, and once the workers are up: the
  processes' start, about 2.5 s of importing torch, weighs on two short recordings; see
  ``bench/batch.py`` for an archive); solving recordings as one batch per time step instead is
  measured by ``bench/batching.py`` (slower: see there).

Sequences, priors and results are cached under ``--work`` (not the repo).

    .venv/bin/python bench/track.py [--quick] [--rigs default,ict] [--frames 150] [--work DIR]
        [--prior-names rig|arkit]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.tracking.config import load_config  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
TAKES = SHARED / "arkit-takes"
DRIVE = TAKES / "alex_rom_3.csv"
PRIOR_TAKES = (TAKES / "alex_rom_4.csv", TAKES / "jmtechart_myslate_3.csv")
KEYS = {
    "jawOpen": "jaw",
    "eyeBlinkLeft": "blinkL",
    "eyeBlinkRight": "blinkR",
    "mouthSmileLeft": "smileL",
    "mouthSmileRight": "smileR",
    "browInnerUp": "brow",
}


def rig_spec(name: str, work: Path) -> tuple[str, Rig] | None:
    """(spec for ``open_rig``, rig) of ``default`` or ``ict`` (saved once under ``work``)."""
    from torchface.models import open_rig

    if name == "default":
        return "default", open_rig("default")
    kit = SHARED / "ict-facekit"
    if not kit.is_dir():
        print(f"skipping the ICT rig: {kit} is absent")
        return None
    path = work / "ict.npz"
    if not path.is_file():
        from torchface.io.ict import import_ict
        from torchface.models.rig import save_rig

        save_rig(import_ict(kit), path)
    return str(path), open_rig(path)


def painted(spec: str, rig: Rig, work: Path) -> str | None:
    """For a rig without a texture (the ICT face): a copy painted in the renderer's uniform skin
    colour — what rendered its sequences — so that its own texture can be the texture term's
    target (``painted`` rows); None for a textured rig or one without UVs."""
    if rig.texture is not None or rig.uvs is None:
        return None
    from dataclasses import replace

    from torchface.models.rig import save_rig
    from torchface.render.offscreen import SKIN_RGB

    path = work / f"{Path(spec).stem}_painted.npz"
    if not path.is_file():
        skin = torch.tensor([round(c * 255) for c in SKIN_RGB], dtype=torch.uint8)
        save_rig(replace(rig, texture=skin.expand(8, 8, 3).clone()), path)
    return str(path)


def prior_for(
    spec: str, name: str, work: Path, names: str = "rig", takes: tuple[Path, ...] = PRIOR_TAKES
) -> Path:
    """The prior fitted on ``takes`` (PRIOR_TAKES) in the rig's shape names, or (``names="arkit"``)
    in ARKit's 52, which the tracker carries onto the rig through the name mapping."""
    from train.prior import PriorConfig, run

    # other takes (bench/settings.py's validation priors): their own cache file
    on = "" if takes == PRIOR_TAKES else "_on_" + "_".join(p.stem for p in takes)
    out = work / (f"prior_{name}{on}.npz" if names == "rig" else f"prior_arkit{on}.npz")
    if not out.is_file():
        rig = spec if names == "rig" else None
        run(PriorConfig(corpus=[str(p) for p in takes], out=str(out), rig=rig, holdout=[]))
    return out


STARTS_S = (15.0, 60.0, 105.0)
NOISES = ("kinect", "none")


def sequence(
    rig: Rig, name: str, work: Path, frames: int, noise: str, seed: int = 3, start_s: float = 60.0,
    drive: Path = DRIVE, distance_m: float = 0.75,
) -> Path:  # fmt: skip
    from torchface.synth.sequence import SynthConfig, synthesize

    at = "" if start_s == 60.0 else f"_at{start_s:g}"
    # another take or distance (bench/settings.py's validation sequences): its own cache folder
    at += "" if drive == DRIVE else f"_{drive.stem}"
    at += "" if distance_m == 0.75 else f"_{distance_m:g}m"
    out = work / f"seq_{name}_{noise}_{frames}_{seed}{at}"
    if not (out / "synth.json").is_file():
        cfg = SynthConfig(
            frames=frames, weights=drive, start_s=start_s, seed=seed, yaw_deg=25.0, pitch_deg=15.0,
            noise=noise, distance_m=distance_m, overwrite=True,
        )  # fmt: skip
        synthesize(rig, out, cfg)
    return out


def track_row(
    rig_name: str, variant: str, spec: str, rig: Rig, seqs: list[Path], prior: Path | None,
    overrides: list[str], work: Path,
) -> dict[str, Any]:  # fmt: skip
    from track.batch import BatchConfig, run
    from track.evaluate import evaluate_many

    torch.set_num_threads(1)
    pairs, results = [], []
    for k, seq in enumerate(seqs):
        out = work / "out" / f"{rig_name}_{variant}_{k}"
        res = run(
            BatchConfig(
                source=str(seq),
                rig=spec,
                out=out,
                prior=None if prior is None else str(prior),
                track=load_config(None, overrides),
                threads=1,
            )  # fmt: skip
        )
        pairs.append((out, seq))
        results.extend(res.results)
    ev = evaluate_many(pairs, rig)
    # per-frame speed: frames that tracked from the previous pose (the first lock is a detection)
    frames = [r for r in results if r.status == "tracking"]
    totals = torch.tensor([r.timings_ms["total"] for r in frames])
    cpu = torch.tensor([r.timings_ms.get("cpu", float("nan")) for r in frames])
    stage = {
        s: float(torch.tensor([r.timings_ms.get(s, 0.0) for r in frames]).median())
        for s in ("preprocess", "rigid", "filter", "expression")
    }
    jit = ev["jitter_mm_per_frame2"]
    row: dict[str, Any] = {
        "rig": rig_name,
        "variant": variant,
        "vert_med": ev["vertex_mm"]["median"],
        "surf_med": ev["surface_mm"]["median"],
        "vert_p95": ev["vertex_mm"]["p95"],
        "eyes_med": ev["region_vertex_mm"].get("eyes", {}).get("median"),
        "mouth_med": ev["region_vertex_mm"].get("mouth", {}).get("median"),
        "eye_mouth_p95": max(
            ev["region_vertex_mm"].get("eyes", {}).get("p95", 0.0),
            ev["region_vertex_mm"].get("mouth", {}).get("p95", 0.0),
        ),
        "mae": ev["arkit_mae"],
    }
    for name, short in KEYS.items():
        row[short] = ev["key_correlation"][name]
    row.update(
        jitter=jit.get("tracked"),
        jit_gt=jit.get("truth"),
        fps_med=1e3 / float(totals.median()),
        fps_p95=1e3 / float(totals.quantile(0.95)),
        cpu_med=float(cpu.median()),
        cpu_p95=float(cpu.quantile(0.95)),
        ms_pre=stage["preprocess"],
        ms_rigid=stage["rigid"],
        ms_expr=stage["expression"],
        lost=ev["lost"],
    )
    row["_eval"] = ev
    return row


def throughput(spec: str, seqs: list[Path], prior: Path, work: Path) -> list[dict[str, Any]]:
    """Both cores: the recordings on two worker processes vs one after another in this process."""
    from track.batch import BatchConfig
    from track.many import run_many

    rows = []
    for mode, workers in (("processes", 2), ("sequential", 1)):
        cfg = BatchConfig(source="", rig=spec, out=work / "out" / f"many_{mode}", prior=str(prior))
        t0 = time.perf_counter()
        results = run_many(cfg, [str(s) for s in seqs], workers=workers, resume=False)
        wall = time.perf_counter() - t0
        n = sum(r.frames for r in results)
        busy = sum(r.seconds for r in results) / workers  # the jobs' own time over the workers
        rows.append({"mode": mode, "recordings": len(seqs), "frames": n, "wall_s": wall, "fps": n / wall,
                     "fps_jobs": n / busy, "startup_s": wall - busy})  # fmt: skip
    return rows


def user_rows(work: Path, frames: int) -> None:
    """Calibration pays off: the demo's pipeline (synthetic user from the default rig, its protocol
    capture, the user rig, a held-out performance) with the performance tracked by the user rig
    and by the template; figures against the user's true meshes and weights."""
    from train.demo import DemoConfig, run

    res = run(DemoConfig(out=work / "user", frames=frames, video=False, capture_frames=12), report=print)
    rows = []
    for label, key in (("user rig", "tracking"), ("template", "tracking_template")):
        ev = res.summary[key]
        row: dict[str, Any] = {
            "rig": label,
            "vert_med": ev["vertex_mm"]["median"],
            "vert_p95": ev["vertex_mm"]["p95"],
            "eyes_med": ev["region_vertex_mm"].get("eyes", {}).get("median"),
            "mouth_med": ev["region_vertex_mm"].get("mouth", {}).get("median"),
            "mae": ev["arkit_mae"],
            "rot_med": ev["rotation_deg"]["median"],
            "trans_med": ev["translation_mm"]["median"],
        }
        row.update({short: ev["key_correlation"][k] for k, short in KEYS.items()})
        rows.append(row)
    cols = [
        "rig",
        "vert_med",
        "vert_p95",
        "eyes_med",
        "mouth_med",
        "mae",
        *KEYS.values(),
        "rot_med",
        "trans_med",
    ]
    report("track_user", cols, rows, {"frames": frames, "timings_s": res.timings_s})


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="60 frames, fewer variants (a few minutes)")
    ap.add_argument("--frames", type=int, default=None, help="frames per sequence (default 150, quick 60)")
    ap.add_argument("--rigs", default="default,ict")
    ap.add_argument("--work", default="/tmp/torchface-bench-track", help="cache of sequences and priors")
    ap.add_argument("--no-throughput", action="store_true")
    ap.add_argument("--variants", default=None, help="comma-separated subset, e.g. full (speed re-runs)")
    ap.add_argument("--prior-names", choices=("rig", "arkit"), default="rig",
                    help="fit the prior in the rig's shape names (default) or in ARKit's 52")  # fmt: skip
    ap.add_argument(
        "--user", action="store_true",
        help="only the calibration comparison: a synthetic user's held-out take tracked with the user rig "
        "built from its capture vs the untouched template",
    )  # fmt: skip
    args = ap.parse_args()
    frames = args.frames or (60 if args.quick else 150)
    if args.user:
        user_rows(Path(args.work), frames)
        return
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    joint_default = load_config(None).expression.joint
    other = (
        ("sequential", ["expression.joint=false"]) if joint_default else ("joint", ["expression.joint=true"])
    )
    variants: list[tuple[str, str, bool, list[str]]] = [  # name, noise, prior, overrides
        ("full", "kinect", True, []),
        ("no-prior", "kinect", False, []),
        ("no-texture", "kinect", True, ["expression.solver.use_texture=false"]),
        ("neither", "kinect", False, ["expression.solver.use_texture=false"]),
        ("noise-free", "none", True, []),
        (other[0], "kinect", True, other[1]),
        ("tex-previous", "kinect", True, ["expression.texture_reference=previous"]),
        ("tex-first", "kinect", True, ["expression.texture_reference=first"]),
    ]
    if args.quick:
        variants = [v for v in variants if v[0] in ("full", "no-prior", "no-texture", "noise-free", other[0])]
    rows: list[dict[str, Any]] = []
    if args.variants:
        keep = args.variants.split(",")
        variants = [v for v in variants if v[0] in keep]
    starts = STARTS_S[:1] if args.quick else STARTS_S
    extra: dict[str, Any] = {"frames": frames, "take": DRIVE.name, "start_s": list(starts), "evaluations": {}}
    tp_rows: list[dict[str, Any]] = []
    for rig_name in args.rigs.split(","):
        got = rig_spec(rig_name, work)
        if got is None:
            continue
        spec, rig = got
        t0 = time.perf_counter()
        prior = prior_for(spec, rig_name, work, args.prior_names)
        seqs = {n: [sequence(rig, rig_name, work, frames, n, start_s=t) for t in starts] for n in NOISES}
        print(f"{rig_name}: prior and sequences ready in {time.perf_counter() - t0:.0f} s", flush=True)
        paint = painted(spec, rig, work) if not args.variants or "painted" in args.variants else None
        extra_rows: list[tuple[str, str, bool, list[str]]] = (
            [("painted", "kinect", True, [])] if paint else []
        )
        for variant, noise, use_prior, overrides in variants + extra_rows:
            row = track_row(
                rig_name, variant, paint if variant == "painted" and paint else spec, rig, seqs[noise],
                prior if use_prior else None, overrides, work,
            )  # fmt: skip
            extra["evaluations"][f"{rig_name}/{variant}"] = row.pop("_eval")
            rows.append(row)
            print(
                f"  {variant}: vertex {row['vert_med']:.3f} / {row['vert_p95']:.2f} mm, "
                f"MAE {row['mae']:.3f}, {row['fps_med']:.1f} fps",
                flush=True,
            )
        if not args.no_throughput and rig_name == "default":
            second = sequence(rig, rig_name, work, frames, "kinect", seed=4)
            tp_rows = throughput(spec, [seqs["kinect"][0], second], prior, work)
    columns = [
        "rig", "variant", "vert_med", "vert_p95", "surf_med", "eyes_med", "mouth_med", "eye_mouth_p95", "mae",
        *KEYS.values(), "jitter", "jit_gt", "fps_med", "fps_p95", "cpu_med", "cpu_p95",
        "ms_pre", "ms_rigid", "ms_expr", "lost",
    ]  # fmt: skip
    extra["throughput"] = tp_rows
    name = "track_quick" if args.quick else "track"
    if args.variants:
        name += "_" + args.variants.replace(",", "_")
    if args.prior_names != "rig":
        name += f"_prior_{args.prior_names}"
    report(name, columns, rows, extra)
    if tp_rows:
        print()
        for r in tp_rows:
            print(f"throughput {r['mode']:>9}: {r['recordings']} recordings, {r['frames']} frames in "
                  f"{r['wall_s']:.1f} s = {r['fps']:.1f} frames/s; {r['fps_jobs']:.1f} frames/s once the "
                  f"workers are up ({r['startup_s']:.1f} s to start them)")  # fmt: skip


if __name__ == "__main__":
    main()
