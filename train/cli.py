"""``torchface-train``: calibration (the user's rig) and animation-prior fitting.

Run ``torchface-train COMMAND --help`` for a command's options.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from torchface.cli_common import Parser, Progress, add_common, print_json, run_cli


def _prior(args: argparse.Namespace) -> None:
    from train.prior import load_config, run

    overrides = {
        "corpus": list(args.corpus),
        "out": args.out,
        "report": args.report,
        "dask": args.dask,
        "rig": args.rig,
        "missing": args.missing,
        "holdout": args.holdout,
        "K": args.K,
        "q": args.q,
        "n": args.n,
        "seed": args.seed,
        "max_iter": args.max_iter,
        "search.enabled": True if args.search else None,
    }
    cfg = load_config(args.config, overrides)
    with Progress("EM") as bar:
        rep = run(cfg, progress=bar)
    if args.json:
        print_json(rep.to_dict())
        return
    print(
        f"wrote {rep.prior_path} (K={rep.K}, q={rep.q}, n={rep.n}; EM {rep.em['iterations']} iterations, "
        f"{rep.fit_s:.1f} s)"
    )
    print(f"  train   ll/frame {rep.train['ll_per_frame']:.3f} nats ({rep.train['windows']} windows)")
    if rep.heldout and rep.heldout["windows"]:
        h = rep.heldout
        print(
            f"  held-out ll/frame {h['ll_per_frame']:.3f} nats, log p(x_t | history) "
            f"{h['cond_ll_per_frame']:.3f} nats ({h['windows']} windows of {', '.join(h['per_take'])})"
        )
    print(f"  report {rep.report_path}" + (f", picture {rep.picture_path}" if rep.picture_path else ""))


def _prior_eval(args: argparse.Namespace) -> None:
    from torchface.priors.prior_file import load_prior
    from train.corpus import load_corpus
    from train.prior import evaluate

    rig_names = None
    if args.rig:
        from torchface.models import open_rig

        rig_names = open_rig(args.rig).names
    prior = load_prior(args.prior, rig_names)
    corpus = load_corpus(args.corpus, prior.names, prior.fps, args.missing)
    ev = evaluate(prior, corpus)
    if not ev["windows"]:
        from train.corpus import CorpusError

        short = ", ".join(f"{t.path} ({t.frames} frames)" for t in corpus.takes)
        raise CorpusError(
            f"no take is longer than one window of n+1 = {prior.n + 1} frames at {prior.fps:g} fps: {short}"
        )
    if args.json:
        print_json(ev)
        return
    print(f"{args.prior}: {ev['windows']} windows from {ev['frames']} frames ({ev['skipped']} rows skipped)")
    print(
        f"  ll/frame {ev['ll_per_frame']:.3f} nats, log p(x_t | history) {ev['cond_ll_per_frame']:.3f} nats"
    )
    for name, d in ev["per_take"].items():
        ll = "n/a (shorter than one window)" if d["ll_per_frame"] is None else f"{d['ll_per_frame']:.3f}"
        print(f"  {name}: {d['windows']} windows, ll/frame {ll}")


def _rig(args: argparse.Namespace) -> None:
    from train.rig import load_config, run

    overrides = {
        "capture": args.capture,
        "template": args.template,
        "out": args.out,
        "report": args.report,
        "protocol": args.protocol,
    }
    cfg = load_config(args.config, overrides)
    with Progress("calibrate") as bar:
        res = run(cfg, progress=bar)
    if args.json:
        print_json(res.report)
        return
    rep = res.report
    print(f"wrote {res.rig_path} ({len(rep['scans'])} scans; {rep['timings_s']['total_s']:.1f} s)")
    print(f"  identity rms {rep['identity']['rms_mm'][-1]:.3f} mm")
    nr = [v["nonrigid_rms_mm"][-1] for v in rep["expressions"].values()]
    print(f"  non-rigid rms median {float(sorted(nr)[len(nr) // 2]):.3f} mm over {len(nr)} scans")
    print(f"  EBFR example residual {rep['ebfr']['example_residual_mm'][-1]:.3f} mm")
    for p in rep["problems"]:
        print(f"  problem: {p}")
    print(f"  report {res.report_path}" + (f", picture {res.picture_path}" if res.picture_path else ""))


def _embed(args: argparse.Namespace) -> None:
    from train.embed import run

    res = run(args.rig, args.out, args.detector)
    if args.json:
        print_json(res.report)
        return
    rep = res.report
    print(f"wrote {res.path} ({rep['landmarks']} landmarks, {rep['seconds']:.1f} s)")
    for g, d in rep["groups"].items():
        print(f"  {g:20s} {d['n']:3d} landmarks, views' spread {d['spread_mm_median']:.2f} mm (median)")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="torchface-train", description=__doc__)
    add_common(parser)
    sub = parser.add_subparsers(metavar="COMMAND")

    p = sub.add_parser("prior", help="fit an animation prior (MPPCA over windows) on a corpus of takes")
    p.add_argument(
        "--corpus", nargs="+", required=True, metavar="FILE", help="takes: .csv (Live Link Face), .npz, .json"
    )
    p.add_argument("--out", required=True, metavar="PRIOR", help="prior file to write (.npz)")
    p.add_argument("--config", default=None, help="YAML config (default: configs/prior.yaml)")
    p.add_argument(
        "--report",
        default=None,
        metavar="REPORT.json",
        help="report (default: PRIOR.report.json); a .png beside it",
    )
    p.add_argument(
        "--dask", default=None, metavar="ADDRESS|local",
        help="run the E-step on Dask: 'local' (two worker threads here, reachable from 127.0.0.1 "
        "only) or tcp://HOST:PORT, a scheduler you run: it is reachable on whatever network you put it on",
    )  # fmt: skip
    p.add_argument("--rig", default=None, help="fit for this rig's shape names (default: ARKit 52)")
    p.add_argument(
        "--missing",
        choices=("error", "zero"),
        default=None,
        help="a rig shape the corpus lacks: error, or 0 (default: the config's)",
    )
    p.add_argument(
        "--holdout", nargs="+", default=None, metavar="TAKE", help="take names held out (default: the last)"
    )
    p.add_argument("-K", type=int, default=None, help="mixture components (default: the config's)")
    p.add_argument(
        "-q",
        "--latent",
        dest="q",
        type=int,
        default=None,
        help="latent size per component (default: the config's)",
    )
    p.add_argument(
        "-n",
        "--history",
        dest="n",
        type=int,
        default=None,
        help="frames of history per window (default: the config's)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="random seed of the initialisation (default: the config's)"
    )
    p.add_argument("--max-iter", type=int, default=None, help="most EM iterations (default: the config's)")
    p.add_argument(
        "--search", action="store_true", help="search the config's (K, q, n) grid by held-out likelihood"
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_prior)

    p = sub.add_parser("prior-eval", help="log-likelihood of takes under a prior")
    p.add_argument("--prior", required=True, help="prior file (.npz)")
    p.add_argument(
        "--corpus", nargs="+", required=True, metavar="FILE", help="takes: .csv (Live Link Face), .npz, .json"
    )
    p.add_argument("--rig", default=None, help="check the prior against this rig's shape names")
    p.add_argument(
        "--missing",
        choices=("error", "zero"),
        default="error",
        help="a prior shape the takes lack: error, or 0",
    )
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(handler=_prior_eval)

    p = sub.add_parser("rig", help="build the user's own rig from a capture recording and a template rig")
    p.add_argument("--capture", required=True, metavar="SRC", help="capture recording (rec:DIR, ...)")
    p.add_argument("--template", required=True, metavar="RIG", help="template rig file or 'default'")
    p.add_argument("--out", required=True, metavar="USER_RIG", help="user rig to write (.npz)")
    p.add_argument("--config", default=None, help="YAML config (default: configs/rig.yaml)")
    p.add_argument("--protocol", default=None, help="capture protocol (default: configs/capture.yaml)")
    p.add_argument(
        "--report", default=None, metavar="R.json", help="report (default: USER_RIG.report.json); .png beside"
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_rig)

    p = sub.add_parser("embed", help="where the landmark model's 478 points sit on a rig (its embedding)")
    p.add_argument("--rig", required=True, metavar="RIG", help="rig file or 'default'")
    p.add_argument(
        "--out", default=None, metavar="FILE", help="embedding to write (default: RIG.landmarks.npz)"
    )
    p.add_argument("--detector", default=None, metavar="MODULE:FACTORY", help="another landmark detector")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(handler=_embed)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
