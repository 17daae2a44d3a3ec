"""Online adaptation (issue 17): synthetic people the template was not built for, tracked with the
template as it is, with the template adapting while it tracks, and with their own exact rig.

People: ``synthetic_user`` of the ICT face kit (identities from its 10 modes) and of the default
rig (its 8 modes), each with its own expressions (every delta scaled, given a smooth gain field,
some smoothed, some mixed with a neighbour shape); seeds 1000 + i (``--first-seed``), none of
which chose a setting (the settings were chosen on seed 101 driven by ``alex_rom_4`` at 20 s, and
on seeds 2000-2007 at 20 s). Each person performs a held-out real ARKit take (``alex_rom_3``,
from ``--start`` s; the prior is fitted on the other two takes, as ``bench/track.py``) with head
motion, at 0.6-0.9 m, with Kinect v1 noise.

Figures per person and variant:
- ``surf_2s``: the tracked face surface against the truth, in the camera frame (the rig in use,
  posed, vertex by vertex), median over the frames after the first 2 s (mm); ``surf_p95``: the
  95th percentile of the per-frame medians there; ``s1``..``s5``: the median of each second
  (how fast it converges); ``surf_n_2s``: the same along the true surface's normals only (what
  depth sees: the rest is the face sliding along itself, which only the identity basis's shape
  pins);
- ``mae``: ARKit weight MAE over the whole take (the rig's weights mapped as the batch writes
  them); correlations of jawOpen, blinks, smiles and browInnerUp where the truth moves (std >=
  0.05);
- ``adapt_ms``: the adaptation's share of the tracking loop per frame (mean of the ``adapt``
  stage, updates included: the batch mode runs them in the loop), and ``cpu_med``: the tracking
  thread's CPU time per frame.
``identity``: the template with the person's true neutral and the template's expressions, not
adapting: what an adaptation of the identity alone (no per-shape corrections) could reach at best.
A ``+lmk`` suffix (``adapted+lmk``, ``exact+lmk``, ...): the same with the landmark term on, the
frames carrying our landmarker's points on the take's colour (cached beside the take; with
``--appearance auto`` for a rig without a texture, so that there is a face to read).
``exact-adapted``: the person's own rig adapting too (an exact rig must track at least as well
adapting as not). The exact rig is the person's own true rig; ``calibrated`` is the person's rig
from ``torchface-train rig`` on a capture of the protocol (bench/calibrate.py's sampled scans, the
protocol performed imperfectly), tracked without adapting. ``ratio`` is adapted / exact and
``ratio_cal`` adapted / calibrated (after 2 s): the issue's "within 1.3x of the calibrated rig".

    .venv/bin/python bench/adaptation.py [--people 4] [--rigs ict,default] [--frames 150] [--work DIR]
        [--first-seed 1000] [--set KEY=VALUE ...] [--name adaptation]

``--first-seed`` and ``--start`` make other people and takes (choosing a setting on them, not on
the benchmark's); ``--set`` adds tracker config overrides to every variant (what is being chosen);
``--name`` names the JSON (bench/results/NAME.json) so that runs side by side keep theirs.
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
from bench.track import DRIVE, KEYS, prior_for, rig_spec  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402

VARIANTS = ("template", "adapted", "exact", "exact-adapted", "identity", "calibrated")


def take(
    rig: Rig, out: Path, frames: int, seed: int, start_s: float, distance_m: float, appearance: str = "rig"
) -> Path:
    from torchface.synth.sequence import SynthConfig, synthesize

    if not (out / "synth.json").is_file():
        cfg = SynthConfig(
            frames=frames, weights=DRIVE, start_s=start_s, seed=seed, yaw_deg=25.0, pitch_deg=15.0,
            distance_m=distance_m, appearance=appearance, overwrite=True,
        )  # fmt: skip
        synthesize(rig, out, cfg)
    return out


def calibrated(template: Rig, person: Rig, seed: int, path: Path) -> Rig:
    """The person's rig from ``torchface-train rig`` on a capture of the protocol
    (bench/calibrate.py's sampled scans; the protocol's weights performed imperfectly), cached
    at ``path``."""
    from bench.calibrate import sampled_scans
    from torchface.calibration.protocol import load_protocol
    from torchface.models import open_rig
    from torchface.models.rig import save_rig
    from torchface.synth.user import performed_weights
    from train.rig import build_user_rig, load_config

    if path.is_file():
        return open_rig(path).to(dtype=template.neutral.dtype)
    protocol = load_protocol()
    labels = list(protocol.names)
    G = protocol.weights_for(template.names)
    P = performed_weights(G, seed=seed + 1)
    res = build_user_rig(
        template, sampled_scans(person, labels, P, seed), dict(zip(labels, G)), load_config()
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    save_rig(res.rig, path)
    return res.rig.to(dtype=template.neutral.dtype)


def track(
    seq: Path, rig: Rig, truth: Rig, prior: Any, overrides: list[str], embedding: Any = None
) -> tuple[dict[str, Any], Any]:
    """Track ``seq`` with ``rig`` (config ``overrides``) against the person's ``truth``: the row's
    figures (module docstring) and the tracker, as it ended. ``embedding``: the landmark term on,
    with this embedding and the frames carrying our landmarker's points (cached beside the take)."""
    from torchface.io.livelink import read_livelink_csv
    from torchface.io.table import read_weights_table
    from torchface.models.names import mapping_for
    from torchface.sensors.sources import open_source
    from torchface.sensors.tum import read_tum_trajectory
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import Tracker

    if embedding is not None:
        overrides = [*overrides, "expression.landmarks.enabled=true"]
    tracker = Tracker(rig, load_config(None, overrides), prior=prior, embedding=embedding)
    _, P = read_tum_trajectory(seq / "groundtruth.txt")
    _, W, _ = read_weights_table(seq / "weights_gt_rig.csv")
    A_gt = read_livelink_csv(seq / "weights_gt.csv").weights
    to_arkit = mapping_for(rig.names).to_arkit.double()
    face = rig.regions.get("face", torch.ones(rig.num_vertices, dtype=torch.bool))
    surf, surf_n, arkit, times, adapt_ms, cpu = [], [], [], [], [], []
    fps = 30.0
    src: Any = open_source(str(seq))
    if embedding is not None:
        from bench.landmarks_track import WithLandmarks, landmarks_for, our_landmarker

        opener = our_landmarker()
        if opener is None:
            raise SystemExit("the landmark variants need the landmark runtime ('landmarks' extra)")
        src = WithLandmarks(src, landmarks_for(seq, opener))
    try:
        fps = float(getattr(src, "fps", fps)) or fps
        for f in src:
            r = tracker.process(f)
            cpu.append(r.timings_ms.get("cpu", float("nan")))
            adapt_ms.append(r.timings_ms.get("adapt", 0.0))
            if r.cam_from_head is None or r.weights is None:
                surf.append(np.nan)
                surf_n.append(np.nan)
                arkit.append(np.full(A_gt.shape[1], np.nan))
                continue
            with torch.no_grad():
                est = tracker.rig.evaluate(r.weights.float())[face].double()
                est = est @ r.cam_from_head.rotation.T.double() + r.cam_from_head.translation.double()
                gt = truth.evaluate(torch.from_numpy(W[f.index]).to(truth.neutral.dtype)).double()
                gt = gt @ torch.from_numpy(P[f.index, :3, :3]).T + torch.from_numpy(P[f.index, :3, 3])
                n_gt = truth.normals(gt)[face]
                gt = gt[face]
            surf.append(float((est - gt).norm(dim=-1).median()) * 1e3)
            surf_n.append(float(((est - gt) * n_gt).sum(-1).abs().median()) * 1e3)
            arkit.append((r.weights.double() @ to_arkit.T).clamp(0, 1).numpy())
            times.append(f.index)
    finally:
        src.close()
    e = np.asarray(surf)
    A = np.asarray(arkit)
    first = int(2 * fps)
    row: dict[str, Any] = {
        "surf_2s": float(np.nanmedian(e[first:])),
        "surf_p95": float(np.nanpercentile(e[first:], 95)),
        "surf_n_2s": float(np.nanmedian(np.asarray(surf_n)[first:])),
        **{f"s{k + 1}": float(np.nanmedian(e[int(k * fps) : int((k + 1) * fps)])) for k in range(5)},
        "mae": float(np.nanmean(np.abs(A - A_gt[: len(A)]))),
        "adapt_ms": float(np.mean(adapt_ms)),
        "cpu_med": float(np.nanmedian(cpu)),
        "updates": sum(u["applied"] for u in tracker.adaptation_stage.updates),
    }
    from torchface.models.names import ARKIT52

    for name, short in KEYS.items():
        j = list(ARKIT52).index(name)
        g, a = A_gt[: len(A), j], A[:, j]
        ok = np.isfinite(a)
        row[short] = float(np.corrcoef(g[ok], a[ok])[0, 1]) if g[ok].std() >= 0.05 else None
    return row, tracker


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--people", type=int, default=4, help="synthetic people per template")
    ap.add_argument("--rigs", default="ict,default")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--start", type=float, default=60.0, help="where in the driving take (s)")
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--work", type=Path, default=Path("/tmp/torchface-bench-adapt"))
    ap.add_argument("--first-seed", type=int, default=1000, help="person i is seed first-seed + i")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="tracker config override")
    ap.add_argument("--name", default="adaptation", help="the JSON's name in bench/results")
    ap.add_argument(
        "--appearance", default="rig", choices=("rig", "auto"),
        help="the takes' colour: the rig's own (the ICT kit has no texture), or 'auto' (a procedural "
        "face with lips, brows and eyes where the rig has none: what the landmark variants need)",
    )  # fmt: skip
    args = ap.parse_args()
    from torchface.landmarks.embedding import embedding_for
    from torchface.priors.prior_file import load_prior
    from torchface.synth.user import synthetic_user

    args.work.mkdir(parents=True, exist_ok=True)
    track_work = Path("/tmp/torchface-bench-track")
    track_work.mkdir(parents=True, exist_ok=True)
    if any(o.split("=", 1)[0].strip() == "adapt.enabled" for o in args.set):
        ap.error("--set adapt.enabled: the variants say whether they adapt")
    variants = args.variants.split(",")
    unknown = [v for v in variants if v.removesuffix("+lmk") not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown}; known: {', '.join(VARIANTS)}, each also with +lmk")
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for rig_name in args.rigs.split(","):
        got = rig_spec(rig_name, track_work)
        if got is None:
            print(f"{rig_name}: skipped (no ../shared data)")
            continue
        spec, template = got
        template = template.to(dtype=torch.float32)
        prior = load_prior(prior_for(spec, rig_name, track_work)).window_prior(torch.float64)
        for i in range(args.people):
            seed = args.first_seed + i
            person, info = synthetic_user(template, seed=seed)
            distance = 0.6 + 0.3 * (i % 4) / 3  # 0.6, 0.7, 0.8, 0.9 m
            # the takes of a textured rig look the same either way
            look = "" if args.appearance == "rig" or template.texture is not None else f"_{args.appearance}"
            # the benchmark's takes keep their names
            at = "" if args.start == ap.get_default("start") else f"_at{args.start:g}"
            seq = take(
                person,
                args.work / f"{rig_name}_{seed}_{args.frames}{look}{at}",
                args.frames,
                seed,
                args.start,
                distance,
                args.appearance,
            )
            for variant in variants:
                base, lmk = variant.removesuffix("+lmk"), variant.endswith("+lmk")
                rig = person if base.startswith("exact") else template
                if base == "identity":  # the person's neutral, the template's expressions
                    rig = replace(template, neutral=person.neutral)
                if base == "calibrated":
                    rig = calibrated(template, person, seed, args.work / f"{rig_name}_{seed}_calibrated.npz")
                row = {"rig": rig_name, "person": seed, "dist_m": round(distance, 2), "variant": variant}
                adapt = "true" if base.endswith("adapted") else "false"
                emb = embedding_for(template) if lmk else None  # the rigs share its topology
                row.update(track(seq, rig, person, prior, [f"adapt.enabled={adapt}", *args.set], emb)[0])
                rows.append(row)
                print(
                    f"{rig_name} {seed} {variant:9s} surf {row['surf_2s']:.2f} mm (s1..s5 "
                    + " ".join(f"{row[f's{k}']:.2f}" for k in range(1, 6))
                    + f") mae {row['mae']:.3f} adapt {row['adapt_ms']:.1f} ms",
                    flush=True,
                )
    # the spread over people, per rig and variant, and the adapted/exact ratio per person
    summary: list[dict[str, Any]] = []
    for rig_name in sorted({r["rig"] for r in rows}):
        for variant in variants:
            sel = [r for r in rows if r["rig"] == rig_name and r["variant"] == variant]
            if not sel:
                continue
            s = np.array([r["surf_2s"] for r in sel])
            m = np.array([r["mae"] for r in sel])
            summary.append({
                "rig": rig_name, "person": "all", "dist_m": None, "variant": variant,
                "surf_2s": float(np.median(s)), "surf_p95": float(s.max()),
                "surf_n_2s": float(np.median([r["surf_n_2s"] for r in sel])),
                **{f"s{k}": float(np.median([r[f"s{k}"] for r in sel])) for k in range(1, 6)},
                "mae": float(np.median(m)), "adapt_ms": float(np.mean([r["adapt_ms"] for r in sel])),
                "cpu_med": float(np.median([r["cpu_med"] for r in sel])), "updates": None,
                "mae_max": float(m.max()),
            })  # fmt: skip

    def same(r: dict[str, Any], variant: str) -> dict[str, Any] | None:
        key = (r["rig"], r["person"], variant)
        return next((x for x in rows if (x["rig"], x["person"], x["variant"]) == key), None)

    for r in rows:
        if r["variant"].removesuffix("+lmk") == "adapted":  # against exact / calibrated, landmarks alike
            lmk = "+lmk" if r["variant"].endswith("+lmk") else ""
            ex, cal = same(r, "exact" + lmk), same(r, "calibrated" + lmk)
            r["ratio"] = r["surf_2s"] / ex["surf_2s"] if ex else None
            r["ratio_cal"] = r["surf_2s"] / cal["surf_2s"] if cal else None
    cols = ["rig", "person", "dist_m", "variant", "surf_2s", "surf_p95", "surf_n_2s", "s1", "s2", "s3", "s4",
            "s5", "mae", *KEYS.values(), "ratio", "ratio_cal", "adapt_ms", "cpu_med", "updates"]  # fmt: skip
    report(args.name, cols, rows + summary, {"frames": args.frames, "start_s": args.start, "set": args.set,
                                              "first_seed": args.first_seed,
                                              "wall_s": round(time.perf_counter() - t0, 1)})  # fmt: skip


if __name__ == "__main__":
    main()
