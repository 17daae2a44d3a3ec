"""Export a tracking result to animators' tools: Live Link Face CSV, glTF binary, USD, or a replay
over VMC or Live Link Face.

``torchface-track export --result OUTDIR --rig RIG --format csv|glb|usd|vmc|livelink
--out FILE|HOST[:PORT] [--target-rig RIG2] [--report R.json] [--realtime] [--subject NAME]``;
``run(ExportConfig) -> ExportResult``.

The result is read through ``track.result.load_result`` (every frame of the take, in order);
``RIG`` must be the rig it was tracked with: its shape names must be those of ``weights_rig.csv``
and its identity (vertex count, content hash) the one ``diagnostics.json`` records
(``track.rig_record``); another rig is refused (``--target-rig`` retargets onto one). A result
written before the record existed is exported with a warning.

Lost frames (status ``lost``: no pose, no weights) are **held**: every frame of the take gets a
key, and a lost frame repeats the last tracked pose and weights (lost frames before the first
tracked one take the first tracked values). All four formats follow this rule, so they agree
frame by frame; the report lists the held frames. A take with no tracked frame is an error.

Frames of the pose animation (GLB and USD): the scene is the tracking camera, with the axes of
glTF's and USD's cameras (x right, y up, looking along -z). Our ``cam_from_head`` maps the rig's
model frame into the OpenCV camera (x right, y down, z forward); the fixed axis change
``C = diag(1, -1, -1)`` (a half turn about x) takes OpenCV camera axes to those, so the head
node's / head joint's transform is ``C @ cam_from_head``: translation ``C t``, rotation ``C R``.
A vertex of the animated mesh at a keyframe time is therefore ``C (R v(w) + t)`` with
``v(w) = neutral + sum_k w_k deltas_k`` the tracked mesh. A head facing the camera has rotation
identity and sits at z < 0, its face (+z) toward the camera at the origin.

CSV (Live Link Face layout, exactly as the app writes its takes; the tracker's own
``weights.csv`` is the same file, line for line: both write ``track.outputs.livelink_result_row``
of the stored values, lost frames holding the last tracked ones) —
``Timecode`` (60 fps base, each frame's timestamp modulo a day),
``BlendShapeCount`` (61), the 52 ARKit shapes mapped from the rig by
``torchface.models.names.mapping_for``, then ``HeadYaw``, ``HeadPitch``, ``HeadRoll`` from the
tracked pose (``livelink.head_yaw_pitch_roll``: radians, the app's Unreal rotator convention;
yaw positive toward the subject's right, pitch positive chin down, roll positive toward the
left shoulder) and the six eye columns from the gaze shapes (``livelink.eye_yaw_pitch_roll``).

Retargeting (``--target-rig``): the source rig's weights are mapped onto the target rig's shapes
by ``torchface.models.retarget.retarget_map`` (same names first, then through ARKit 52); the
target rig's mesh is exported (GLB/USD) and its names are mapped to ARKit (CSV/VMC). Unmatched
source shapes and undriven target shapes are logged and in the report. The head pose is applied
to the target rig's model frame unchanged (rigs share the model frame convention, not an origin).

VMC (``--format vmc --out HOST[:PORT]``): replays the take through ``torchface.stream.VmcSender``,
one bundle per frame, as fast as possible or at the take's own pace with ``--realtime``.
Live Link Face (``--format livelink --out HOST[:PORT] [--subject NAME]``, Unreal's port 11111 by
default): replays it through ``torchface.stream.LiveLinkSender``, one packet per frame, always at
the take's own pace (Unreal shows the newest packet of each engine tick, so an unpaced burst
would show one frame), frame times from the take's timestamps (the CSV's timecodes).
A replay in which the kernel refused any frame (no route, a broadcast address) ends in an
``ExportError`` saying how many: a refused frame is never reported as sent.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError

log = logging.getLogger(__name__)

FORMATS = ("csv", "glb", "usd", "vmc", "livelink")
REPLAYS = ("vmc", "livelink")
C_CAMERA = np.diag([1.0, -1.0, -1.0])
"""OpenCV camera axes (y down, z forward) -> glTF / USD camera axes (y up, looking along -z)."""
LOST_POLICY = "hold"
_SUFFIXES = {"csv": (".csv",), "glb": (".glb",), "usd": (".usda", ".usdc", ".usd")}


class ExportError(TorchfaceError):
    """An export cannot be made as asked (rig and result disagree, nothing tracked, bad option)."""


@dataclass(frozen=True)
class ExportConfig:
    """What to export and where.

    result: tracking result folder; rig: the rig it was tracked with (file or ``default``)
    format: ``csv | glb | usd | vmc | livelink``; out: output file, or ``HOST[:PORT]`` for a replay
    target_rig: rig to retarget onto (file or ``default``), or None
    report: JSON report path, or None
    realtime: vmc only: send at the take's pace
    vmc_names, vmc_head: ``VmcSender``'s ``names`` and ``head`` options
    subject: livelink only: the Live Link subject name
    allow_incomplete: export an incomplete result (a killed or running tracking run: the frames
        written so far) instead of refusing it
    """

    result: Path
    rig: str
    format: str
    out: str
    target_rig: str | None = None
    report: Path | None = None
    realtime: bool = False
    vmc_names: str = "arkit"
    vmc_head: str = "bone"
    subject: str = "torchface"
    allow_incomplete: bool = False


@dataclass
class ExportResult:
    """What ``run`` did: the output, frame counts, and the report it wrote (if asked)."""

    out: str
    format: str
    frames: int
    held: list[int]
    report: dict[str, Any] = field(default_factory=dict)
    report_path: Path | None = None


# ------------------------------------------------------------------------------------ the maths
def hold_lost(has_pose: np.ndarray, *arrays: np.ndarray) -> tuple[list[np.ndarray], list[int]]:
    """Fill the frames without a pose with the last tracked frame's values (the first tracked
    frame's before it). has_pose: (T,) bool; arrays: (T, ...) each. Returns the filled copies and
    the held frame positions."""
    posed = np.nonzero(has_pose)[0]
    if len(posed) == 0:
        raise ExportError("the take has no tracked frame (every frame is lost): nothing to export")
    # src[k] = the last tracked frame at or before k (the first tracked frame before it)
    src = np.maximum.accumulate(np.where(has_pose, np.arange(len(has_pose)), -1))
    src = np.where(src < 0, posed[0], src)
    return [a[src].copy() for a in arrays], [int(k) for k in np.nonzero(~has_pose)[0]]


def scene_from_head(cam_from_head: np.ndarray) -> np.ndarray:
    """(..., 4, 4) ``cam_from_head`` (OpenCV camera) -> the same pose in glTF/USD camera axes."""
    out = np.array(cam_from_head, dtype=np.float64, copy=True)
    out[..., :3, :] = np.einsum("ij,...jk->...ik", C_CAMERA, out[..., :3, :])
    return out


def head_trs(cam_from_head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translations (T, 3), quaternions xyzw (T, 4)) of ``C @ cam_from_head`` (T, 4, 4)."""
    from torchface.sensors.tum import matrix_to_quat_xyzw

    M = scene_from_head(cam_from_head)
    return M[:, :3, 3].copy(), matrix_to_quat_xyzw(M[:, :3, :3])


def head_euler(cam_from_head: np.ndarray) -> dict[str, np.ndarray]:
    """Live Link Face's ``HeadYaw/HeadPitch/HeadRoll`` (T,) radians of (T, 4, 4) poses
    (``torchface.io.livelink.head_yaw_pitch_roll``)."""
    from torchface.io.livelink import head_yaw_pitch_roll

    a = head_yaw_pitch_roll(cam_from_head)
    return {"HeadYaw": a[:, 0], "HeadPitch": a[:, 1], "HeadRoll": a[:, 2]}


# ------------------------------------------------------------------------------------ the stage
def _rig_for(result_names: tuple[str, ...], spec: str) -> Any:
    from torchface.models import open_rig

    rig = open_rig(spec)
    if tuple(rig.names) != tuple(result_names):
        extra = sorted(set(result_names) - set(rig.names))
        lacking = sorted(set(rig.names) - set(result_names))
        raise ExportError(
            f"rig {spec}: its shapes differ from the result's weights_rig.csv (result only: {extra[:8]}, "
            f"rig only: {lacking[:8]}{'' if extra or lacking else ', same names in another order'}); "
            "pass the rig the take was tracked with"
        )
    return rig


def run(cfg: ExportConfig, progress: Callable[[int, int], None] | None = None) -> ExportResult:
    """Export ``cfg.result`` as ``cfg.format`` to ``cfg.out`` (module docstring); writes the report."""
    from torchface.models.names import mapping_for
    from torchface.models.retarget import retarget_map
    from track.result import load_result
    from track.rig_record import RigMismatchError, check_result_rig

    if cfg.format not in FORMATS:
        raise ExportError(f"format: expected one of {list(FORMATS)}, got {cfg.format!r}")
    dest = _destination(cfg) if cfg.format in REPLAYS else None  # a bad HOST[:PORT] fails first
    suffix = Path(cfg.out).suffix.lower()
    if cfg.format not in REPLAYS and suffix not in _SUFFIXES[cfg.format]:
        ends = " or ".join(_SUFFIXES[cfg.format])
        raise ExportError(f"--out {cfg.out}: a {cfg.format} file must end in {ends}")
    res = load_result(cfg.result)
    if not res.complete:
        # an old result beside a killed re-run is never passed on: the reader gives the new
        # run's frames only, and those are not the take unless the user says so
        if not cfg.allow_incomplete:
            raise ExportError(
                f"{res.incomplete_reason()}; export needs a finished result: track the take again "
                "(or pass --allow-incomplete to export the frames written so far)"
            )
        log.warning("exporting an incomplete result: %s", res.incomplete_reason())
    rig = _rig_for(res.names, cfg.rig)
    try:
        checked = check_result_rig(
            res.meta, rig, cfg.rig, res.dir,
            hint="pass the rig it was tracked with as --rig; --target-rig RIG2 exports onto another rig",
        )  # fmt: skip
    except RigMismatchError as e:
        raise ExportError(str(e)) from None
    (weights, poses), held = hold_lost(res.has_pose, res.weights, res.cam_from_head)
    if held:
        log.info("%d lost frame(s) hold the last tracked pose and weights: %s", len(held), held[:20])
    out_rig = rig
    report: dict[str, Any] = {
        "format": cfg.format,
        "out": str(cfg.out),
        "result": str(res.dir),
        "rig": str(cfg.rig),
        "rig_checked": checked,
        "target_rig": cfg.target_rig,
        "frames": res.frames,
        "complete": res.complete,
        "fps": res.fps,
        "lost_frames": LOST_POLICY,
        "held_frames": held,
    }
    if cfg.target_rig is not None:
        from torchface.models import open_rig

        out_rig = open_rig(cfg.target_rig)
        rt = retarget_map(rig.names, out_rig.names)
        weights = rt.apply(weights)
        report["retarget"] = rt.report()
        if rt.unmatched_source:
            log.warning("retarget: source shapes driving nothing: %s", list(rt.unmatched_source))
        if rt.missing_target:
            log.warning("retarget: target shapes left at 0: %s", list(rt.missing_target))
    weights = np.clip(weights, 0.0, 1.0)
    mapping = mapping_for(list(out_rig.names))
    if cfg.format in ("csv", *REPLAYS):
        report["arkit"] = {"unmatched": list(mapping.unmatched), "missing": list(mapping.missing)}
        if mapping.unmatched:
            log.info("shapes with no ARKit name, not in the %s output: %s", cfg.format, mapping.unmatched)
    times = res.times - res.times[0]

    if cfg.format == "csv":
        from torchface.io.atomic import atomic_write_text
        from torchface.io.livelink import LIVELINK_HEADER
        from track.outputs import livelink_result_row

        # the tracker's weights.csv line for line: the same function on the same stored values
        rows = [livelink_result_row(t, w, P[:3, :3], mapping) for t, w, P in zip(res.times, weights, poses)]
        atomic_write_text(cfg.out, "\n".join([LIVELINK_HEADER, *rows]) + "\n")
    elif cfg.format == "glb":
        from torchface.io.gltf import GltfAnimation, export_glb

        tr, q = head_trs(poses)
        export_glb(out_rig, cfg.out, animation=GltfAnimation(times, weights, tr, q))
    elif cfg.format == "usd":
        from torchface.io.usd import UsdAnimation, export_usd

        tr, q = head_trs(poses)
        export_usd(out_rig, cfg.out, animation=UsdAnimation(times, weights, res.fps, tr, q))
    else:
        assert dest is not None  # parsed above for every replay format
        report.update(_replay(cfg, dest, out_rig.names, res.times, weights, poses, progress))
    if progress is not None and cfg.format not in REPLAYS:
        progress(res.frames, res.frames)
    report_path = None
    if cfg.report is not None:
        from torchface.io.atomic import atomic_write_text

        report_path = atomic_write_text(cfg.report, json.dumps(report, indent=1) + "\n")
    return ExportResult(str(cfg.out), cfg.format, res.frames, held, report, report_path)


def _destination(cfg: ExportConfig) -> tuple[str, int]:
    """``--out`` of a replay as (host, port); the protocol's default port when it has none."""
    from torchface.stream import livelink, vmc
    from torchface.stream.net import parse_host_port

    default = vmc.DEFAULT_PORT if cfg.format == "vmc" else livelink.DEFAULT_PORT
    return parse_host_port(cfg.out, default, "--out")


def _replay(
    cfg: ExportConfig,
    dest: tuple[str, int],
    names: tuple[str, ...],
    times: np.ndarray,
    weights: np.ndarray,
    poses: np.ndarray,
    progress: Callable[[int, int], None] | None,
) -> dict[str, Any]:
    """Send the take to ``dest`` (vmc or livelink); returns the send counts for the report."""
    sender: Any
    if cfg.format == "vmc":
        from torchface.stream.vmc import VmcSender

        sender = VmcSender(*dest, names, names=cfg.vmc_names, head=cfg.vmc_head)
    else:
        from torchface.stream.livelink import LiveLinkSender

        sender = LiveLinkSender(*dest, names, subject=cfg.subject)
    paced = cfg.realtime or cfg.format == "livelink"
    t0, start = float(times[0]), time.monotonic()
    with sender:
        for k in range(len(times)):
            if paced:
                wait = (float(times[k]) - t0) - (time.monotonic() - start)
                if wait > 0:
                    time.sleep(wait)
            sender.send_frame(weights[k], poses[k], float(times[k]))
            if progress is not None:
                progress(k + 1, len(times))
    if sender.send_errors:
        raise ExportError(
            f"{cfg.format} replay to {sender.target.label}: the kernel refused {sender.send_errors} of "
            f"{len(times)} frames (last: {sender.target.last_error}); those frames were not sent"
        )
    return {"frames_sent": sender.frames_sent, "destination": sender.target.label}


# ------------------------------------------------------------------------------------ the CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--result", required=True, help="tracking result folder (what batch/live wrote)")
    p.add_argument("--rig", required=True, help="the rig the take was tracked with (file or 'default')")
    p.add_argument("--format", required=True, choices=FORMATS,
                   help="output format (vmc, livelink: replay over UDP)")  # fmt: skip
    p.add_argument(
        "--out", required=True,
        help="output file (.csv, .glb, .usda/.usdc/.usd) or HOST[:PORT] for vmc (39539) and livelink (11111)",
    )  # fmt: skip
    p.add_argument(
        "--target-rig", default=None, help="retarget onto this rig by shape names (file or 'default')"
    )
    p.add_argument("--report", default=None, help="write a JSON report (held frames, retarget names)")
    p.add_argument("--realtime", action="store_true",
                   help="vmc: send at the take's own pace (livelink always does)")  # fmt: skip
    p.add_argument("--subject", default="torchface", help="livelink: the Live Link subject name")
    p.add_argument("--allow-incomplete", action="store_true",
                   help="export a result whose run did not finish (the frames written so far)")  # fmt: skip
    p.add_argument("--vmc-names", choices=("arkit", "rig"), default="arkit",
                   help="vmc: ARKit Perfect Sync names or the rig's own")  # fmt: skip
    p.add_argument("--vmc-head", choices=("bone", "root", "both", "none"), default="bone",
                   help="vmc: head pose as the Head bone, the root, both or none")  # fmt: skip


def main(args: argparse.Namespace) -> None:
    from torchface.cli_common import Progress

    cfg = ExportConfig(
        result=Path(args.result), rig=args.rig, format=args.format, out=args.out, target_rig=args.target_rig,
        report=None if args.report is None else Path(args.report), realtime=args.realtime,
        vmc_names=args.vmc_names, vmc_head=args.vmc_head, subject=args.subject,
        allow_incomplete=args.allow_incomplete,
    )  # fmt: skip
    with Progress("exporting") as bar:
        result = run(cfg, progress=bar)
    verb = "sent" if result.format in REPLAYS else "wrote"
    held = f" ({len(result.held)} lost frames hold the last pose)" if result.held else ""
    print(f"{verb} {result.frames} frames as {result.format} -> {result.out}{held}")
    rt = result.report.get("retarget")
    if rt:
        print(f"retarget: {rt['exact']} shapes by name, {rt['arkit']} through ARKit")
        if rt["unmatched_source"]:
            print(f"  unmatched source shapes (dropped): {', '.join(rt['unmatched_source'])}")
        if rt["missing_target"]:
            print(f"  target shapes nothing drives (0): {', '.join(rt['missing_target'])}")
    ark = result.report.get("arkit")
    if ark and ark["unmatched"]:
        print(f"shapes with no ARKit name (not in the {result.format} output): {', '.join(ark['unmatched'])}")
    if result.report_path is not None:
        print(f"report: {result.report_path}")
