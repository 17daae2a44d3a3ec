"""``torchface``: model and data tools (rigs, recordings, synthetic sequences, Kinect devices).

Run ``torchface COMMAND --help`` for a command's options.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from torchface.cli_common import Parser, Progress, add_common, print_json, run_cli

# the commands import the library inside their functions: importing torch takes about a second,
# which ``torchface --help`` need not wait for


def _model_info(args: argparse.Namespace) -> None:
    from torchface.models import open_rig

    info = open_rig(args.rig).summary()
    if args.json:
        print_json(info)
        return
    bbox = " x ".join(f"{x * 100:.1f}" for x in info["bbox_m"])
    print(f"rig {info['name'] or args.rig}: {info['vertices']} vertices, {info['triangles']} triangles")
    print(f"  {info['shapes']} shapes: {', '.join(info['names'])}")
    print(
        f"  bounding box {bbox} cm; texture: {'yes' if info['has_texture'] else 'no'}; "
        f"identity modes: {info['identity_modes']}"
    )
    print(f"  regions: {', '.join(f'{k} ({v})' for k, v in info['regions'].items())}")
    print(f"  landmarks: {', '.join(info['landmarks'])}")


def _model_import_ict(args: argparse.Namespace) -> None:
    from torchface.io.ict import import_ict
    from torchface.models import save_rig

    rig = import_ict(args.kit_dir, whole_head=args.whole_head, include_extra_targets=args.extra_targets)
    save_rig(rig, args.out)
    print(f"wrote {args.out}: {rig.num_vertices} vertices, {rig.num_shapes} shapes")


def _model_export(args: argparse.Namespace) -> None:
    from torchface.io.gltf import export_glb
    from torchface.models import open_rig

    if Path(args.out).suffix.lower() != ".glb":
        raise SystemExit(f"torchface model export: --out must end in .glb, got {args.out}")
    export_glb(open_rig(args.rig), args.out)
    print(f"wrote {args.out}")


def _model_render_sheet(args: argparse.Namespace) -> None:
    from torchface.models import open_rig
    from torchface.render.sheet import render_sheet

    rig = open_rig(args.rig)
    shapes = args.shapes.split(",") if args.shapes else None
    with Progress("rendering") as bar:
        render_sheet(rig, args.out, shapes=shapes, cols=args.cols, progress=bar)
    print(f"wrote {args.out}")


def _synth(args: argparse.Namespace) -> None:
    from torchface.models import open_rig
    from torchface.synth.sequence import SynthConfig, synthesize

    cfg = SynthConfig(
        frames=args.frames,
        fps=args.fps,
        format=args.format,
        noise=args.noise,
        seed=args.seed,
        weights=Path(args.weights) if args.weights else None,
        start_s=args.start,
        distance_m=args.distance,
        yaw_deg=args.yaw,
        pitch_deg=args.pitch,
        roll_deg=args.roll,
        wall_m=None if args.no_wall else 1.6,
        appearance=args.appearance,
        person=args.person,
        overwrite=args.overwrite,
    )
    rig = open_rig(args.rig)
    with Progress("synthesising") as bar:
        result = synthesize(rig, args.out, cfg, progress=bar)
    t = result.timings_s
    print(
        f"wrote {result.frames} frames ({cfg.format}, noise {cfg.noise}) to {result.out}/ "
        f"with groundtruth.txt, weights_gt.csv, weights_gt_rig.csv; "
        f"render {t['render']:.1f} s, noise {t['noise']:.1f} s, write {t['write']:.1f} s"
    )


def _recording_info(args: argparse.Namespace) -> None:
    from torchface.sensors.sources import source_info

    info = source_info(args.source, verify=args.verify)
    if args.json:
        print_json(info)
        return
    print(
        f"{args.source}: {info.get('format', '?')}, {info['frames']} frames, "
        f"{info['width']}x{info['height']}, {info['fps']:.2f} fps, {info.get('duration_s', 0):.2f} s"
    )
    k = info["intrinsics"]
    print(f"  intrinsics fx={k['fx']} fy={k['fy']} cx={k['cx']} cy={k['cy']}")
    for seg in info.get("segments") or []:
        print(f"  segment {seg['name']}: frames {seg['first']}-{seg['last']}")
    for s in info["skipped"]:
        where = f"{s['file']}:{s['line']}" if s.get("line") is not None else s["file"]
        print(f"  skipped {where}: {s['reason']}")


def _devices(args: argparse.Namespace) -> int:
    from torchface.sensors.devices import list_devices, set_led, set_tilt, udev_rule

    devices = list_devices()
    done = []
    if args.tilt is not None:
        req = set_tilt(args.tilt)
        done.append({"action": "tilt", "degrees": max(-31.0, min(31.0, args.tilt)), "wValue": req.wValue})
    if args.led is not None:
        req = set_led(args.led)
        done.append({"action": "led", "mode": args.led, "wValue": req.wValue})
    denied = [d for d in devices if d.accessible is False]
    if args.json:
        print_json({"devices": [d.as_dict() for d in devices], "actions": done,
                    "udev_rule": udev_rule() if denied else None})  # fmt: skip
        return 0
    if not devices:
        print("no Kinect-class USB devices found (Microsoft 045e: 02ae camera, 02b0 motor, 02ad audio, ...)")
    for d in devices:
        access = {True: "you may open it", False: "NO ACCESS for this user", None: "node not found"}
        print(
            f"bus {d.bus} address {d.address}: {d.vendor_id}:{d.product_id} {d.model} {d.part} "
            f"({'supported' if d.supported else 'listed only'}); {d.node}: {access[d.accessible]}"
        )
    for a in done:
        print(f"sent {a['action']} ({a.get('degrees', a.get('mode'))}): wValue {a['wValue']}")
    if denied:
        print(
            "\nto fix access, install this udev rule (the repository ships it as "
            "configs/udev/51-torchface-kinect.rules; README: 'A real Kinect v1'):\n" + udev_rule()
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="torchface", description=__doc__)
    add_common(parser)
    sub = parser.add_subparsers(metavar="COMMAND")

    model = sub.add_parser("model", help="inspect, import and export rigs").add_subparsers(metavar="ACTION")
    p = model.add_parser("info", help="summary of a rig")
    p.add_argument("rig", help="rig file or 'default'")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(handler=_model_info)

    p = model.add_parser("import-ict", help="import an ICT-FaceKit download as a rig")
    p.add_argument("kit_dir", help="the kit's folder (holding FaceXModel/)")
    p.add_argument("--out", required=True, help="rig file to write (.npz)")
    p.add_argument("--whole-head", action="store_true", help="all parts, not only the face skin")
    p.add_argument("--extra-targets", action="store_true", help="also cheekRaiser_L/R, PupilDilate_L/R")
    p.set_defaults(handler=_model_import_ict)

    p = model.add_parser("export", help="write a rig as glTF 2.0 binary with morph targets")
    p.add_argument("rig", help="rig file or 'default'")
    p.add_argument("--out", required=True, help="FILE.glb")
    p.set_defaults(handler=_model_export)

    p = model.add_parser("render-sheet", help="PNG grid: neutral and every shape at weight 1")
    p.add_argument("rig", help="rig file or 'default'")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--shapes", help="comma-separated shape names (default: all)")
    p.add_argument("--cols", type=int, default=8, help="pictures per row")
    p.set_defaults(handler=_model_render_sheet)

    p = sub.add_parser(
        "synth", help="render a synthetic RGB-D take of a rig with ground truth (tum, fakenect or rec layout)"
    )
    p.add_argument("--rig", required=True, help="rig file or 'default'")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--format",
        choices=["tum", "fakenect", "rec"],
        default="tum",
        help="recording layout: TUM RGB-D, libfreenect's record (fakenect), or torchface's rec",
    )
    p.add_argument("--frames", type=int, default=90, help="frames to render")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of the recording")
    p.add_argument("--weights", help="a take to play (Live Link Face CSV, NPZ or JSON); without: generated")
    p.add_argument("--start", type=float, default=0.0, help="seconds into the take to start")
    p.add_argument(
        "--noise",
        choices=["none", "kinect"],
        default="kinect",
        help="none, or a Kinect v1's depth and colour noise (quantisation, holes, edge noise)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed of the animation, motion and noise")
    p.add_argument("--distance", type=float, default=0.75, help="head distance from the camera, m")
    p.add_argument("--yaw", type=float, default=20.0, help="head yaw amplitude, degrees")
    p.add_argument("--pitch", type=float, default=12.0, help="head pitch amplitude, degrees")
    p.add_argument("--roll", type=float, default=5.0, help="head roll amplitude, degrees")
    p.add_argument("--no-wall", action="store_true", help="no background wall (empty beyond the head)")
    p.add_argument(
        "--appearance",
        choices=["rig", "procedural", "auto"],
        default="rig",
        help="rig: its texture (or one skin colour); procedural: painted lips, brows, eyes and a mouth "
        "that a landmark model can read; auto: the rig's texture if it has one, else procedural",
    )
    p.add_argument("--person", type=int, default=0, help="seed of the procedural face's colours (0: default)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing recording in --out")
    p.set_defaults(handler=_synth)

    rec = sub.add_parser("recording", help="inspect recordings").add_subparsers(metavar="ACTION")
    p = rec.add_parser("info", help="frames, size, rate, intrinsics and unreadable parts of a source")
    p.add_argument("source", help="tum:DIR, fakenect:DIR, rec:DIR or a bare DIR")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument("--verify", action="store_true", help="decode every frame to find broken ones")
    p.set_defaults(handler=_recording_info)

    p = sub.add_parser("devices", help="Kinect-class USB devices, access rights (udev rule), tilt and LED")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.add_argument(
        "--tilt", type=float, default=None, metavar="DEG", help="tilt the Kinect v1 (-31..31 degrees)"
    )
    p.add_argument(
        "--led", default=None, choices=["off", "green", "red", "yellow", "blink-green", "blink-red-yellow"],
        help="set the Kinect v1 LED",
    )  # fmt: skip
    p.set_defaults(handler=_devices)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(build_parser(), argv)


if __name__ == "__main__":
    raise SystemExit(main())
