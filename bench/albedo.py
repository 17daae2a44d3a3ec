"""The person's albedo learnt while tracking (issue 17): synthetic people of the ICT face kit (which
ships no texture), each with a procedural look of their own (``torchface.synth.appearance``: skin
tone, lips, brows, lash lines; ``person_appearance(seed)``) that the tracker is not given, tracked
with the texture-less template (adapting its identity, as by default).

People: ``synthetic_user`` of the ICT kit, seeds 1000 + i (identity and expressions as
``bench/adaptation.py``), performing the held-out real take ``alex_rom_3`` from ``--start`` s
with head motion, at 0.6-0.9 m, Kinect v1 noise on depth and sensor noise on colour.

Variants (``texture_reference: rig`` throughout, the default):
- ``learnt``: ``adapt.albedo.enabled=true``: the texture term aims at the previous frame until
  the first texture is learnt, then at the learnt one;
- ``previous``: ``adapt.albedo.enabled=false`` (the default): a rig without a texture falls
  back to the previous frame;
- ``truth``: the person's own albedo baked into the template's UVs (the bound: a perfect
  texture, still shaded by the fitted first-order shading).

Figures: the learnt texture against the truth at the face's vertices the last fit saw (the
texture term's texel convention, after the best gain: the albedo's scale is free), RMS and
correlation of the grey albedo (``alb_rms``, ``alb_corr``; ``alb_std``: the truth's own spread,
what a uniform albedo would score), the share of the face seen (``seen``); then the tracking
figures of ``bench/adaptation.py``: tracked surface against the truth after 2 s (median, mm),
ARKit weight MAE, correlations of jawOpen, blinks, smiles and browInnerUp where the truth moves;
``alb_ms``: the mean duration of a texture update, ``alb_n`` their number.

Measured (``--people 4 --frames 150``, 2026-12-21, one core each, a loaded 2-core machine), per
person 1000..1003, the median after 2 s of the surface error (mm) and the whole take's ARKit MAE:

- learnt (from frame 60): surface 1.36 1.84 1.36 2.30 (median 1.60), MAE 0.067 0.115 0.071 0.111
  (0.091); learnt albedo RMS 0.050-0.096 against a truth spread of 0.075-0.112, correlation
  0.55-0.86 (median 0.74);
- previous (the default): surface 1.29 1.65 1.31 2.39 (1.48), MAE 0.069 0.105 0.069 0.107 (0.087);
- truth: surface 0.98 1.26 1.01 1.51 (1.14), MAE 0.063 0.093 0.070 0.094 (0.081) (its baked
  albedo: RMS 0.018-0.026, correlation 0.97).

The true texture helps much; the learnt one, ~0.75 correlated with it, tracks slightly worse than
the previous frame's: so ``adapt.albedo`` is off by default. With the true poses and the
person's own rig the same frames give a 0.90-correlated albedo: the tracked poses' 1-2 mm and
1-2 degrees are what it lacks (an alignment of each frame to the frames' consensus did not help).
``--no-landmarks`` gave the same figures: these takes' frames carry no landmarks, so the landmark
term was not measured. A texture update costs 170-890 ms wall (16 frames of 9,409 vertices).

    .venv/bin/python bench/albedo.py [--people 3] [--frames 150] [--no-landmarks] [--work DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from bench.adaptation import track as adaptation_track  # noqa: E402
from bench.track import DRIVE, KEYS, prior_for, rig_spec  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402

VARIANTS = ("learnt", "previous", "truth")


def take(rig: Rig, out: Path, frames: int, seed: int, start_s: float, distance_m: float) -> Path:
    from torchface.synth.sequence import SynthConfig, synthesize

    if not (out / "synth.json").is_file():
        cfg = SynthConfig(
            frames=frames, weights=DRIVE, start_s=start_s, seed=seed, yaw_deg=25.0, pitch_deg=15.0,
            distance_m=distance_m, appearance="procedural", person=seed, overwrite=True,
        )  # fmt: skip
        synthesize(rig, out, cfg)
    return out


def albedo_error(learnt: Rig, truth_grey: torch.Tensor, mask: torch.Tensor) -> dict[str, float]:
    """The learnt texture at the vertices ``mask`` (V,) against the truth's grey albedo (V,)."""
    from torchface.adaptation.albedo import texture_colors
    from torchface.registration.images import LUMA

    g = (texture_colors(learnt) @ torch.tensor(LUMA)).double()[mask]
    t = truth_grey.double()[mask]
    gain = float((g * t).sum() / (g * g).sum().clamp_min(1e-12))
    return {
        "alb_rms": float(((gain * g - t) ** 2).mean().sqrt()),
        "alb_corr": float(np.corrcoef(g.numpy(), t.numpy())[0, 1]),
        "alb_std": float(t.std()),
    }


def track(seq: Path, rig: Rig, truth: Rig, prior: Any, overrides: list[str]) -> tuple[dict[str, Any], Any]:
    """bench/adaptation.py's figures of the run, and its albedo updates."""
    row, tracker = adaptation_track(seq, rig, truth, prior, overrides)
    ups = tracker.adaptation_stage.albedo_updates
    row["alb_n"] = len(ups)
    row["alb_ms"] = float(np.mean([u["ms"] for u in ups])) if ups else None
    return row, tracker


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--people", type=int, default=3)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--start", type=float, default=60.0, help="where in the driving take (s)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--no-landmarks", action="store_true", help="without the landmark term")
    ap.add_argument("--set", action="append", default=[], help="a config override of the learnt variant")
    ap.add_argument("--tag", default="", help="appended to the result's name")
    ap.add_argument("--work", type=Path, default=Path("/tmp/torchface-bench-albedo"))
    args = ap.parse_args()
    from torchface.adaptation.albedo import UVRaster
    from torchface.priors.prior_file import load_prior
    from torchface.registration.images import LUMA
    from torchface.synth.sequence import SynthConfig, face_look
    from torchface.synth.user import synthetic_user

    torch.set_num_threads(1)  # the tracker's one core
    args.work.mkdir(parents=True, exist_ok=True)
    track_work = Path("/tmp/torchface-bench-track")
    track_work.mkdir(parents=True, exist_ok=True)
    got = rig_spec("ict", track_work)
    if got is None:
        print("the ICT kit is absent (../shared/data/ict-facekit): nothing to measure")
        return
    spec, template = got
    template = template.to(dtype=torch.float32)
    prior = load_prior(prior_for(spec, "ict", track_work)).window_prior(torch.float64)
    base = ["expression.landmarks.enabled=false"] if args.no_landmarks else []
    variants = args.variants.split(",")
    mask = template.regions.get("face_narrow", torch.ones(template.num_vertices, dtype=torch.bool))
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for i in range(args.people):
        seed = 1000 + i
        person, _ = synthetic_user(template, seed=seed)
        distance = 0.6 + 0.3 * (i % 4) / 3
        seq = take(person, args.work / f"ict_{seed}_{args.frames}", args.frames, seed, args.start, distance)
        look = face_look(person, SynthConfig(appearance="procedural", person=seed))
        assert look is not None
        colors = torch.from_numpy(look.colors).float() / 255.0
        truth_grey = colors @ torch.tensor(LUMA)
        for variant in variants:
            rig, sets = template, list(base)
            if variant == "learnt":
                sets += ["adapt.albedo.enabled=true", *args.set]
            if variant == "previous":
                sets.append("adapt.albedo.enabled=false")
            elif variant == "truth":
                assert template.uvs is not None
                tex = UVRaster.of(template.uvs, template.triangles, 256).bake(colors)
                rig = replace(template, texture=tex)
            row: dict[str, Any] = {"person": seed, "dist_m": round(distance, 2), "variant": variant}
            res, tracker = track(seq, rig, person, prior, sets)
            row.update(res)
            if variant in ("learnt", "truth"):
                final = tracker.adaptation_stage.rig() or tracker.rig
                if final.texture is not None:
                    seen = mask
                    if variant == "learnt" and tracker.adaptation_stage._albedo is not None:
                        from torchface.adaptation.albedo import fit_samples

                        learner = tracker.adaptation_stage._albedo
                        conf = fit_samples(learner._samples, learner.options).confidence
                        seen = mask & (conf > 0)
                    row.update(albedo_error(final, truth_grey, seen))
                    row["seen"] = float(seen.sum()) / float(mask.sum())
            rows.append(row)
            nan = float("nan")
            print(
                f"{seed} {variant:8s} surf {row['surf_2s']:.2f} mm mae {row['mae']:.3f} "
                f"alb_rms {row.get('alb_rms', nan):.3f} corr {row.get('alb_corr', nan):.2f}",
                flush=True,
            )
    summary: list[dict[str, Any]] = []
    for variant in variants:
        sel = [r for r in rows if r["variant"] == variant]
        if not sel:
            continue
        out: dict[str, Any] = {"person": "median", "variant": variant}
        spread: dict[str, Any] = {"person": "min..max", "variant": variant}
        for k in ("surf_2s", "mae", "alb_rms", "alb_corr", *KEYS.values()):
            v = np.array([r[k] for r in sel if r.get(k) is not None], dtype=float)
            if len(v):
                out[k] = float(np.median(v))
                spread[k] = f"{v.min():.3f}..{v.max():.3f}"
        summary += [out, spread]
    cols = ["person", "dist_m", "variant", "surf_2s", "mae", *KEYS.values(), "alb_rms", "alb_corr",
            "alb_std", "seen", "alb_n", "alb_ms", "cpu_med"]  # fmt: skip
    name = ("albedo_nolandmarks" if args.no_landmarks else "albedo") + args.tag
    report(name, cols, rows + summary, {"frames": args.frames, "start_s": args.start,
                                        "wall_s": round(time.perf_counter() - t0, 1)})  # fmt: skip


if __name__ == "__main__":
    main()
