"""``torchface-demo``: the whole system, end to end, on synthetic data and the embedded default rig.

It runs train stages (the prior, the user's rig) and then tracks, so it lives in ``train/``,
which may import ``track/`` (never the other way round).

Stages (each logged and reported with its wall time), all under ``cfg.out``:

1. the template (the default rig, or ``cfg.rig``): summary and contact sheet;
2. an animation corpus (Live Link Face CSV takes, generated) and the animation prior fitted on it;
3. a synthetic user: the template with identity weights from its identity modes and
   expressions of their own (``torchface.synth.user``) — the person in front of the camera;
4. the calibration capture: that user performing the protocol (``configs/capture.yaml``,
   a few frames per expression while the head turns, Kinect noise), a ``rec:`` recording with
   labelled segments, as ``torchface-track capture`` would record it;
5. the user's rig, built from the capture and the template (``train/rig.py``, as
   ``torchface-train rig`` does);
6. a held-out performance of the user (generated animation the prior never saw, head motion,
   Kinect noise) with ground truth;
7. tracking it with the user's rig as the live path does (``track/live.py`` on the recording,
   every frame taken in order), and once more with the template for comparison (both runs adapt
   their rig to the person while they track: ``adapt``);
8. the animation written for the tools (Live Link Face CSV beside the tracking result, a glTF
   with the user's rig and the animation), the QA overlay video and the summary picture;
9. the figures against the ground truth: pose, face vertices (user rig and template), ARKit
   weights.

``cfg.calibrate=False`` skips 3-5 and tracks the template's own performance (quicker).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from torchface.cli_common import Parser, add_common, run_cli
from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_write_text

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """out: folder; rig: the template; frames: of the performance; seed: of everything random;
    corpus_*: the prior's corpus; calibrate: build a user rig (else track the template's own
    take); capture_frames: frames per protocol expression (a real capture holds each for
    seconds: ``configs/capture.yaml``); capture_fps: their rate (slow, so a few frames still
    span a head turn); video: write the QA video and summary."""

    out: Path
    rig: str = "default"
    frames: int = 120
    seed: int = 0
    corpus_takes: int = 3
    corpus_seconds: float = 40.0
    calibrate: bool = True
    capture_frames: int = 10
    capture_fps: float = 6.0
    video: bool = True


@dataclass
class DemoResult:
    outputs: dict[str, Path] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)


@contextmanager
def _stage(result: DemoResult, name: str, report: Callable[[str], None]) -> Iterator[None]:
    t0 = time.perf_counter()
    yield
    result.timings_s[name] = round(time.perf_counter() - t0, 3)
    report(f"  {name}: {result.timings_s[name]:.2f} s")
    log.info("stage %s took %.2f s", name, result.timings_s[name])


def run(cfg: DemoConfig, report: Callable[[str], None] = log.info) -> DemoResult:
    """Run the demo, writing its artifacts under ``cfg.out``."""
    from torchface.io.livelink import write_livelink_csv
    from torchface.models import open_rig
    from torchface.render.sheet import render_sheet
    from torchface.synth.animation import generate_take
    from torchface.synth.sequence import SynthConfig, synthesize
    from track.evaluate import evaluate
    from track.export import ExportConfig
    from track.export import run as export
    from track.live import LiveConfig
    from track.live import run as live
    from train.prior import PriorConfig
    from train.prior import run as fit_prior

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    result = DemoResult()
    with _stage(result, "template rig and contact sheet", report):
        template = open_rig(cfg.rig)
        result.summary = template.summary()
        result.outputs["sheet"] = render_sheet(template, out / "rig_sheet.png")
    with _stage(result, "corpus and prior", report):
        takes = []
        for k in range(cfg.corpus_takes):
            # corpus seeds differ from the performance's: the prior never sees the take it tracks
            times, weights = generate_take(cfg.corpus_seconds, fps=30.0, seed=1000 + cfg.seed + k)
            takes.append(str(write_livelink_csv(out / "corpus" / f"take{k}.csv", times, weights)))
        prior = fit_prior(PriorConfig(corpus=takes, out=str(out / "prior.npz"), rig=cfg.rig))
        result.outputs["prior"] = Path(prior.prior_path)

    performer, tracked_rig = template, cfg.rig
    if cfg.calibrate:
        performer, tracked_rig = _calibrate(cfg, template, out, result, report)
    with _stage(result, "performance", report):
        synth = SynthConfig(frames=cfg.frames, seed=cfg.seed, format="tum", overwrite=True)
        performance = synthesize(performer, out / "performance", synth).out
        result.outputs["performance"] = performance
    with _stage(result, "track (live path)", report):
        # the recording read in order, every frame tracked: what the live loop does with a sensor
        tracked = live(LiveConfig(source=f"tum:{performance}", rig=tracked_rig, prior=prior.prior_path,
                                  out=out / "tracked"))  # fmt: skip
        result.outputs["weights"] = out / "tracked" / "weights.csv"
        result.outputs["poses"] = out / "tracked" / "poses.txt"
    figures = evaluate(out / "tracked", performance, open_rig(tracked_rig), truth_rig=performer)
    if tracked.error:
        raise TorchfaceError(f"tracking the performance failed: {tracked.error}")
    result.summary["tracking"] = {**figures, "frame_ms": tracked.outputs.timings_ms.get("total", {})}
    if cfg.calibrate:
        with _stage(result, "track with the template (comparison)", report):
            live(LiveConfig(source=f"tum:{performance}", rig=cfg.rig, prior=prior.prior_path,
                            out=out / "tracked_template"))  # fmt: skip
            result.summary["tracking_template"] = evaluate(
                out / "tracked_template", performance, template, truth_rig=performer
            )
    with _stage(result, "animation (glTF)", report):
        glb = export(ExportConfig(result=out / "tracked", rig=tracked_rig, format="glb",
                                  out=str(out / "animation.glb")))  # fmt: skip
        result.outputs["glb"] = Path(glb.out)
    if cfg.video:
        from track.qa import QAConfig
        from track.qa import run as qa

        with _stage(result, "QA video and summary", report):
            qa(QAConfig(source=f"tum:{performance}", result=out / "tracked", rig=tracked_rig,
                        out=out / "qa.mp4", summary=out / "summary.png"))  # fmt: skip
            result.outputs["qa_video"] = out / "qa.mp4"
            result.outputs["qa_summary"] = out / "summary.png"
    result.timings_s["total"] = round(time.perf_counter() - t_start, 3)
    _report_figures(result, report)
    result.outputs["summary"] = atomic_write_text(
        out / "demo.json",
        json.dumps(
            {
                "rig": {k: v for k, v in result.summary.items() if not k.startswith(("tracking", "user"))},
                **{k: v for k, v in result.summary.items() if k.startswith(("tracking", "user"))},
                "timings_s": result.timings_s,
                "outputs": {k: str(v) for k, v in result.outputs.items()},
            },
            indent=2,
            default=str,
        ),
    )
    return result


def _calibrate(
    cfg: DemoConfig, template: Any, out: Path, result: DemoResult, report: Callable[[str], None]
) -> tuple[Any, str]:
    """Stages 3-5: the synthetic user, its capture and its rig; returns (true user rig, user rig path)."""
    from torchface.calibration.protocol import load_protocol, script_for
    from torchface.models.rig import save_rig
    from torchface.synth.capture import CaptureSynthConfig, synthesize_capture
    from torchface.synth.user import performed_weights, synthetic_user
    from train.rig import RigConfig
    from train.rig import run as build_rig

    with _stage(result, "synthetic user", report):
        user, info = synthetic_user(template, seed=cfg.seed)
        result.outputs["user_true"] = save_rig(user, out / "user_true.npz")
    with _stage(result, "calibration capture", report):
        protocol = load_protocol()
        performed = performed_weights(protocol.weights_for(template.names), seed=cfg.seed)
        script = script_for(protocol, template.names, performed)
        frames = {name: cfg.capture_frames for name in protocol.names}
        capture = synthesize_capture(
            user, script, out / "capture",
            CaptureSynthConfig(fps=cfg.capture_fps, seed=cfg.seed, frames=frames, overwrite=True),
        )  # fmt: skip
        result.outputs["capture"] = capture.out
    with _stage(result, "user rig (calibration)", report):
        rig_cfg = RigConfig(capture=f"rec:{capture.out}", template=cfg.rig, out=str(out / "user_rig.npz"),
                            report=str(out / "user_rig_report.json"))  # fmt: skip
        built = build_rig(rig_cfg)
        assert built.rig_path is not None  # run() was given an out path
        result.outputs["user_rig"] = built.rig_path
        if built.picture_path is not None:
            result.outputs["user_rig_picture"] = built.picture_path
        result.summary["user"] = {
            "capture_frames": capture.frames,
            "expressions": len(protocol.names),
            "report": {k: v for k, v in built.report.items() if k in ("stages", "timings_s", "problems")},
        }
    result.summary["user_identity"] = info.to_dict()
    return user, str(built.rig_path)


def _report_figures(result: DemoResult, report: Callable[[str], None]) -> None:
    f = result.summary["tracking"]
    ms = f["frame_ms"].get("median", float("nan")) if f.get("frame_ms") else float("nan")
    report(
        f"tracked {f['tracked']}/{f['frames']} frames, median {ms:.1f} ms/frame "
        f"({1e3 / ms:.0f} frames/s); against the ground truth: rotation "
        f"{f['rotation_deg']['median']:.2f} deg, translation {f['translation_mm']['median']:.2f} mm, "
        "face vertices median "
        f"{f['vertex_mm']['median']:.2f} mm (p95 {f['vertex_mm']['p95']:.2f} mm) in the head frame, "
        f"{f['surface_mm']['median']:.2f} mm as the camera sees it, ARKit weights MAE {f['arkit_mae']:.3f}"
    )
    t = result.summary.get("tracking_template")
    if t:
        report(
            f"the same take tracked with the template (adapting to the person): face vertices median "
            f"{t['vertex_mm']['median']:.2f} mm (p95 {t['vertex_mm']['p95']:.2f} mm) in the head frame "
            f"(the template's: the person's skull sits elsewhere), {t['surface_mm']['median']:.2f} mm as "
            f"the camera sees it, ARKit weights MAE {t['arkit_mae']:.3f}"
        )
    report(f"demo wall time {result.timings_s['total']:.0f} s")


# ------------------------------------------------------------------------------ the command
def _main(args: argparse.Namespace) -> None:
    print(f"torchface demo on rig '{args.rig}', writing to {args.out}/")
    cfg = DemoConfig(out=Path(args.out), rig=args.rig, frames=args.frames, calibrate=not args.no_calibrate,
                     capture_frames=args.capture_frames, video=not args.no_video)  # fmt: skip
    result = run(cfg, report=print)
    s = result.summary
    print(
        f"rig: {s['vertices']} vertices, {s['triangles']} triangles, {s['shapes']} shapes, "
        f"bbox {' x '.join(f'{x * 100:.1f}' for x in s['bbox_m'])} cm"
    )
    for name, path in result.outputs.items():
        print(f"  {name}: {path}")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="torchface-demo", description=__doc__)
    add_common(p)
    p.add_argument("--out", default="demo-out", help="output folder")
    p.add_argument("--rig", default="default", help="rig file, or 'default' for the embedded rig")
    p.add_argument("--frames", type=int, default=120, help="frames of the synthetic performance")
    p.add_argument("--capture-frames", type=int, default=10, help="frames per calibration expression")
    p.add_argument("--no-calibrate", action="store_true", help="track the template's own take (no user rig)")
    p.add_argument("--no-video", action="store_true", help="skip the QA video and summary picture")
    p.set_defaults(handler=_main)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
