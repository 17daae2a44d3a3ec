"""Tracking results against ground truth (synthetic takes from ``torchface synth``).

``evaluate(result_dir, truth_dir, rig)`` compares a ``torchface-track batch`` output folder with
the ground truth written beside a synthetic sequence:

- pose: rotation error (degrees) and translation error (mm) of ``poses.txt`` vs ``groundtruth.txt``;
- face geometry: per-vertex distance (mm) between the tracked and the true expression *in the head
  frame* (``weights_rig.csv`` vs ``weights_gt_rig.csv``), so pose and expression errors stay
  apart; over the rig's ``face`` region when it has one; with the result's adapted rig
  (``rig.npz``) when the run adapted one, since its weights are that rig's;
- the face as the camera sees it: the same distance with each side posed by its own pose
  (``poses.txt`` vs ``groundtruth.txt``), so pose and shape errors add up and a rig whose head
  frame is not the truth's (an adapted rig keeps the template's) is not charged for the frame
  itself; frames with a pose and weights on both sides;
- ARKit weights: mean absolute error over all 52 and the correlation with the truth per shape
  (``weights.csv`` vs ``weights_gt.csv``); shapes that never move in the truth get no correlation;
- jitter: the mean vertex acceleration (second difference, mm per frame^2) of the tracked face
  against the truth's — smoothness that error statistics do not show.

Frames are matched by timestamp; a frame the tracker lost counts in ``lost`` and nowhere else.
``evaluate_many`` pools the figures over several takes (e.g. segments spread over a long
performance). ``write_truth_result`` writes a take's ground truth as a result folder (what a
perfect tracker would write: for checking the QA and export paths against the truth).

``torchface-track evaluate --result DIR --truth SYNTH_DIR [--rig RIG] [--truth-rig RIG] [--json]``
prints these figures as a table (or the dict as JSON); ``--result``/``--truth`` repeated pool
several takes. The rig defaults to the one the result names in ``diagnostics.json``, and is
checked against the result's rig record (``track.rig_record``).
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.io.atomic import atomic_write_text
from torchface.io.livelink import read_livelink_csv, write_livelink_csv
from torchface.io.table import read_weights_table, write_weights_table
from torchface.models.names import ARKIT52
from torchface.models.rig import Rig
from torchface.sensors.tum import read_tum_trajectory, write_tum_trajectory
from track.outputs import DIAGNOSTICS, DIAGNOSTICS_FORMAT, DIAGNOSTICS_VERSION, POSES, WEIGHTS, WEIGHTS_RIG
from track.result import match_times
from track.rig_record import ADAPTED_RIG

TRUTH_FILES = ("groundtruth.txt", "weights_gt_rig.csv", "weights_gt.csv")
RESULT_FILES = (POSES, WEIGHTS_RIG, WEIGHTS)


class EvaluateError(TorchfaceError):
    """A result or ground-truth folder lacks a file, or no rig to evaluate them with."""


KEY_SHAPES = ("jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "mouthSmileLeft", "mouthSmileRight", "browInnerUp")


def _match(t_est: np.ndarray, t_true: np.ndarray, tol: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (est, true) of equal timestamps."""
    pos = match_times(t_true, t_est, tol)
    ie = np.nonzero(pos >= 0)[0]
    return ie, pos[ie]


def _stats(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {"median": math.nan, "p95": math.nan, "mean": math.nan}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "mean": float(a.mean())}


@dataclass(frozen=True)
class _Take:
    """Raw per-frame comparisons of one take (pooled by ``evaluate_many``)."""

    frames: int
    tracked: int
    rot_deg: np.ndarray  # (P,)
    trans_mm: np.ndarray  # (P,)
    vert_mm: np.ndarray  # (F, Vface)
    surface_mm: np.ndarray  # (S, Vface) camera frame
    region_masks: dict[str, np.ndarray]  # label -> (Vface,) bool
    accel_mm: tuple[np.ndarray, np.ndarray] | None  # (F-2, Vface) tracked, truth; None with gaps
    a_est: np.ndarray  # (F, 52)
    a_gt: np.ndarray  # (F, 52)


def _compare(result_dir: Path, truth_dir: Path, rig: Rig, truth_rig: Rig | None = None) -> _Take:
    t_gt, P_gt = read_tum_trajectory(truth_dir / "groundtruth.txt")
    t_est, P_est = read_tum_trajectory(result_dir / "poses.txt")
    ie, ig = _match(t_est, t_gt)
    R_rel = np.einsum("nji,njk->nik", P_gt[ig, :3, :3], P_est[ie, :3, :3])
    cos = np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    rot_deg = np.degrees(np.arccos(cos))
    trans_mm = np.linalg.norm(P_gt[ig, :3, 3] - P_est[ie, :3, 3], axis=1) * 1e3

    tw_gt, w_gt, names_gt = read_weights_table(truth_dir / "weights_gt_rig.csv")
    tw_est, w_est, names_est = read_weights_table(result_dir / "weights_rig.csv")
    true_rig = rig if truth_rig is None else truth_rig
    if names_gt != names_est or names_est != rig.names or true_rig.names != rig.names:
        raise TorchfaceError(f"{result_dir}: weights_rig.csv names differ from the truth's or the rig's")
    if true_rig.num_vertices != rig.num_vertices:
        raise TorchfaceError(
            f"truth rig: {true_rig.num_vertices} vertices, the tracked rig {rig.num_vertices}: not one mesh"
        )
    je, jg = _match(tw_est, tw_gt)
    face = rig.regions.get("face", torch.ones(rig.num_vertices, dtype=torch.bool))
    # a run that adapted the rig to the person: its weights are the adapted rig's (rig.npz)
    adapted = result_dir / ADAPTED_RIG
    from torchface.models import open_rig

    est_rig = open_rig(adapted).to(dtype=rig.neutral.dtype) if adapted.is_file() else rig
    if est_rig.names != rig.names or est_rig.num_vertices != rig.num_vertices:
        raise TorchfaceError(f"{adapted}: not an adaptation of the rig (other names or vertices)")
    with torch.no_grad():
        v_est = est_rig.evaluate(torch.from_numpy(w_est[je]).to(rig.neutral.dtype))[:, face]
        v_gt = true_rig.evaluate(torch.from_numpy(w_gt[jg]).to(true_rig.neutral.dtype))[:, face]
    vert_mm = ((v_est - v_gt).norm(dim=-1) * 1e3).numpy()
    # camera frame: a weights row's pose is the pose row of its timestamp, on each side
    pe, pg = match_times(t_est, tw_est[je], 1e-3), match_times(t_gt, tw_gt[jg], 1e-3)
    ok = (pe >= 0) & (pg >= 0)
    sel = torch.from_numpy(ok)
    cam_est = Rigid.from_matrix(torch.from_numpy(P_est[pe[ok]]).to(v_est.dtype)).apply(v_est[sel])
    cam_gt = Rigid.from_matrix(torch.from_numpy(P_gt[pg[ok]]).to(v_gt.dtype)).apply(v_gt[sel])
    surface_mm = ((cam_est - cam_gt).norm(dim=-1) * 1e3).numpy()
    masks: dict[str, np.ndarray] = {}
    for label, parts in (("eyes", ("eye_left", "eye_right")), ("mouth", ("mouth",))):
        have = [rig.regions[p] for p in parts if p in rig.regions]
        if have:
            masks[label] = torch.stack(have).any(0)[face].numpy()

    def accel(v: torch.Tensor) -> np.ndarray:
        return ((v[2:] - 2 * v[1:-1] + v[:-2]).norm(dim=-1) * 1e3).numpy()

    # consecutive frames only: a gap (lost frames) is no acceleration
    consecutive = bool(np.all(np.diff(jg) == 1)) and len(jg) >= 3
    a_gt = read_livelink_csv(truth_dir / "weights_gt.csv").weights
    a_est = read_livelink_csv(result_dir / "weights.csv").weights
    return _Take(
        frames=int(len(t_gt)),
        tracked=int(len(ie)),
        rot_deg=rot_deg,
        trans_mm=trans_mm,
        vert_mm=vert_mm,
        surface_mm=surface_mm,
        region_masks=masks,
        accel_mm=(accel(v_est), accel(v_gt)) if consecutive else None,
        a_est=a_est[je],
        a_gt=a_gt[jg],
    )


def evaluate(
    result_dir: str | Path, truth_dir: str | Path, rig: Rig, truth_rig: Rig | None = None
) -> dict[str, Any]:
    """Figures of the module docstring as a JSON-ready dict. ``truth_rig``: the rig that made the
    take when it is not the tracked one (a user rig built by calibration, tracked against the
    user's true rig; same names and topology); its meshes are the truth."""
    return evaluate_many([(result_dir, truth_dir)], rig, truth_rig)


def evaluate_many(
    pairs: Sequence[tuple[str | Path, str | Path]], rig: Rig, truth_rig: Rig | None = None
) -> dict[str, Any]:
    """The figures pooled over several takes of ``rig``, ``pairs`` of (result_dir, truth_dir):
    statistics over all their frames together, correlations over the concatenated series
    (a take where a shape barely moves says little on its own), jitter over the takes
    without gaps."""
    if not pairs:
        raise TorchfaceError("evaluate_many: no takes given")
    takes = [_compare(Path(r), Path(t), rig, truth_rig) for r, t in pairs]
    cat = np.concatenate
    vert_mm = cat([t.vert_mm.reshape(-1) for t in takes])
    regions: dict[str, dict[str, float]] = {}
    for label in takes[0].region_masks:
        regions[label] = _stats(cat([t.vert_mm[:, t.region_masks[label]].reshape(-1) for t in takes]))
    smooth = [t.accel_mm for t in takes if t.accel_mm is not None]
    jitter = (
        {"tracked": float(cat([a.reshape(-1) for a, _ in smooth]).mean()),
         "truth": float(cat([b.reshape(-1) for _, b in smooth]).mean())}
        if smooth and sum(a.size for a, _ in smooth) else {}
    )  # fmt: skip
    a_est, a_gt = cat([t.a_est for t in takes]), cat([t.a_gt for t in takes])
    corr: dict[str, float | None] = {}
    for k, name in enumerate(ARKIT52):
        x, y = a_est[:, k], a_gt[:, k]
        corr[name] = float(np.corrcoef(x, y)[0, 1]) if y.std() > 1e-3 and x.std() > 1e-9 else None
    frames, tracked = sum(t.frames for t in takes), sum(t.tracked for t in takes)
    return {
        "takes": len(takes),
        "frames": frames,
        "tracked": tracked,
        "lost": frames - tracked,
        "rotation_deg": _stats(cat([t.rot_deg for t in takes])),
        "translation_mm": _stats(cat([t.trans_mm for t in takes])),
        "vertex_mm": _stats(vert_mm),
        "surface_mm": _stats(cat([t.surface_mm.reshape(-1) for t in takes])),
        "region_vertex_mm": regions,
        "arkit_mae": float(np.abs(a_est - a_gt).mean()) if len(a_gt) else math.nan,
        "correlation": corr,
        "key_correlation": {k: corr[k] for k in KEY_SHAPES},
        "jitter_mm_per_frame2": jitter,
    }


def write_truth_result(take: Path, out: Path, lost: Collection[int] = ()) -> Path:
    """A result folder (``poses.txt``, ``weights.csv``, ``weights_rig.csv``,
    ``diagnostics.json``, as ``torchface-track batch`` writes them) holding the synthetic take's
    ground truth (frames matched by row); frames in ``lost`` are written as lost (no pose).
    ``out`` must not exist yet."""
    t, P = read_tum_trajectory(take / "groundtruth.txt")
    tw, W, names = read_weights_table(take / "weights_gt_rig.csv")
    arkit = read_livelink_csv(take / "weights_gt.csv").weights
    if not len(t) == len(tw) == len(arkit):
        raise TorchfaceError(f"{take}: the ground-truth files have different frame counts")
    outside = sorted(i for i in lost if not 0 <= i < len(t))
    if outside:
        raise TorchfaceError(f"lost: frames {outside} are not in {take} ({len(t)} frames)")
    keep = np.array([i not in lost for i in range(len(t))], dtype=bool)
    out.mkdir(parents=True)
    write_tum_trajectory(out / POSES, t[keep], P[keep])
    write_weights_table(out / WEIGHTS_RIG, tw[keep], W[keep], names)
    write_livelink_csv(out / WEIGHTS, tw[keep], arkit[keep])
    per_frame: list[dict[str, Any]] = [
        {"index": i, "timestamp": round(float(ti), 6), "status": "lost" if i in lost else "tracking",
         "rmse_m": None if i in lost else 0.0, "reason": "ground truth: marked lost" if i in lost else "",
         "timings_ms": {}}
        for i, ti in enumerate(t)
    ]  # fmt: skip
    diag = {"format": DIAGNOSTICS_FORMAT, "version": DIAGNOSTICS_VERSION, "source": str(take)}
    atomic_write_text(out / DIAGNOSTICS, json.dumps({**diag, "per_frame": per_frame}))
    return out


# ------------------------------------------------------------------------------------ the CLI
def _check_folder(d: Path, files: Sequence[str], what: str) -> None:
    if not d.is_dir():
        raise EvaluateError(f"{d}: no such {what} folder")
    for name in files:
        if not (d / name).is_file():
            raise EvaluateError(f"{d / name}: missing; is {d} a {what}?")


def _rig_of(result: Path, meta: dict[str, Any], spec: str | None) -> tuple[Rig, str]:
    """The rig to evaluate ``result`` with: ``spec``, else the one its diagnostics ``meta`` names."""
    from torchface.models import open_rig

    if spec is None:
        spec = meta.get("rig")
        if not isinstance(spec, str) or not spec or (spec != "default" and not Path(spec).is_file()):
            why = "names none" if not spec else f"names {spec!r}, which is not a file here"
            raise EvaluateError(f"{result / DIAGNOSTICS}: {why}; pass the tracked rig with --rig")
    return open_rig(spec), spec


def format_table(ev: dict[str, Any]) -> str:
    """The figures of ``evaluate`` as an aligned text table (what the command prints)."""

    def stats(d: dict[str, float], unit: str) -> str:
        return "  ".join(f"{k} {d[k]:7.3f}" for k in ("median", "p95", "mean")) + f"  {unit}"

    rows = [
        ("takes / frames", f"{ev['takes']} / {ev['frames']} (tracked {ev['tracked']}, lost {ev['lost']})"),
        ("rotation", stats(ev["rotation_deg"], "deg")),
        ("translation", stats(ev["translation_mm"], "mm")),
        ("face vertices", stats(ev["vertex_mm"], "mm (head frame)")),
        ("face surface", stats(ev["surface_mm"], "mm (camera frame)")),
    ]
    rows += [(f"  {k}", stats(v, "mm")) for k, v in ev["region_vertex_mm"].items()]
    rows.append(("ARKit MAE", f"{ev['arkit_mae']:.4f}"))
    jit = ev["jitter_mm_per_frame2"]
    if jit:
        rows.append(("jitter", f"tracked {jit['tracked']:.4f}, truth {jit['truth']:.4f} mm/frame^2"))
    for name, c in ev["key_correlation"].items():
        rows.append((f"corr {name}", "-" if c is None else f"{c:.3f}"))
    moving = [c for c in ev["correlation"].values() if c is not None]
    if moving:
        rows.append(("corr, all moving", f"median {float(np.median(moving)):.3f} over {len(moving)} shapes"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--result", required=True, action="append", help="tracking result folder (repeat to pool)")
    p.add_argument(
        "--truth",
        required=True,
        action="append",
        help="the synthetic take it tracked (torchface synth output)",
    )
    p.add_argument("--rig", default=None, help="the tracked rig (default: the one diagnostics.json names)")
    p.add_argument("--truth-rig", default=None, help="the rig that rendered the take, if not the tracked one")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")


def main(args: argparse.Namespace) -> None:
    from torchface.models import open_rig
    from track.result import load_result
    from track.rig_record import check_result_rig

    results, truths = [Path(r) for r in args.result], [Path(t) for t in args.truth]
    if len(results) != len(truths):
        raise EvaluateError(
            f"--result given {len(results)} times, --truth {len(truths)}: one truth per result"
        )
    for r, t in zip(results, truths):
        _check_folder(r, RESULT_FILES, "torchface-track result")
        _check_folder(t, TRUTH_FILES, "synthetic take (torchface synth)")
    metas = [load_result(r).meta for r in results]  # a broken result folder: an error naming its file
    rig, spec = _rig_of(results[0], metas[0], args.rig)
    for r, meta in zip(results, metas):
        check_result_rig(meta, rig, spec, r, hint="pass the rig it was tracked with as --rig")
    truth_rig = None if args.truth_rig is None else open_rig(args.truth_rig)
    ev = evaluate_many(list(zip(results, truths)), rig, truth_rig)
    print(json.dumps(ev, indent=1) if args.json else format_table(ev))
