"""Calibration figures: a synthetic user's rig built from a capture vs the user's true expressions.

For each template (the ICT-FaceKit face when ../shared/data has it, and the default rig): a
synthetic user (``torchface.synth.user``: identity from the template's modes, altered
expressions) performs the protocol (``configs/capture.yaml``) with perturbed weights. Scans:
``--scans sampled`` (default) samples each true expression mesh's camera-facing surface with
0.3 mm normal noise in the template frame (what a fused segment gives); ``--scans capture``
renders the performance with head turns and Kinect noise (``torchface.synth.capture``) and
aggregates it (``train.calibrate.scan``) — slower. Then ``build_user_rig`` (train/rig.py).

Errors (mm, per vertex of the face) against the user's true meshes, for the user rig and for the
untouched template, both at the true performed weights: on the protocol's expressions and on a
held-out performance (``held_out_performance``). Per-stage residuals and timings come from the
rig report.

    .venv/bin/python bench/calibrate.py [--templates ict default] [--scans sampled|capture]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.calibration.protocol import load_protocol  # noqa: E402
from torchface.models import open_rig  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.synth.user import held_out_performance, performed_weights, synthetic_user  # noqa: E402
from train.rig import build_user_rig, load_config  # noqa: E402

ICT = Path(__file__).resolve().parents[2] / "shared" / "data" / "ict-facekit"


class _Scan:
    def __init__(self, label: str, points: np.ndarray, normals: np.ndarray) -> None:
        self.label, self.points, self.normals = label, points, normals
        self.colors = None
        self.confidence = np.ones(len(points))


def sampled_scans(user: Rig, labels: list[str], W: np.ndarray, seed: int, n: int = 40000) -> list[Any]:
    """Noisy samples (0.3 mm along the normal) of each true mesh's camera-facing surface."""
    rng = np.random.default_rng(seed)
    tri = user.triangles.numpy()
    truth = user.to(torch.float64).evaluate(torch.from_numpy(W)).numpy()
    out = []
    for lab, v in zip(labels, truth):
        f = v[tri]
        nrm = np.cross(f[:, 1] - f[:, 0], f[:, 2] - f[:, 0])
        area = np.linalg.norm(nrm, axis=1) / 2
        nrm /= np.maximum(2 * area[:, None], 1e-15)
        p = area * (nrm[:, 2] > 0.2)
        fi = rng.choice(len(tri), n, p=p / p.sum())
        s, r2 = np.sqrt(rng.random(n)), rng.random(n)
        b = np.stack([1 - s, s * (1 - r2), s * r2], 1)
        pts = (f[fi] * b[:, :, None]).sum(1) + nrm[fi] * rng.normal(0, 0.0003, n)[:, None]
        out.append(_Scan(lab, pts, nrm[fi]))
    return out


def captured_scans(user: Rig, template: Rig, labels: list[str], W: np.ndarray, protocol: Any) -> list[Any]:
    from torchface.synth.capture import CaptureSynthConfig, script_from, synthesize_capture
    from train.rig import aggregate

    out = Path(tempfile.mkdtemp(prefix="calib-bench-")) / "capture"
    script = script_from(labels, W, [e.hold_s for e in protocol.expressions], protocol.countdown_s)
    synthesize_capture(user, script, out, CaptureSynthConfig(color_format="jpg"))
    scans, problems, _ = aggregate(f"rec:{out}", protocol, template, load_config())
    for p in problems:
        print("capture problem:", p)
    return scans


def rigid_alignment(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) minimising |R a + t - b| (Kabsch) for point sets (N, 3)."""
    a0, b0 = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - a0).T @ (b - b0))
    d = np.sign(np.linalg.det(U @ Vt))
    R = (U @ np.diag([1.0, 1.0, d]) @ Vt).T
    return R, b0 - R @ a0


def errors(a: np.ndarray, b: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    e = np.linalg.norm(a - b, axis=-1)[..., mask] * 1e3
    return {"median_mm": float(np.median(e)), "p95_mm": float(np.percentile(e, 95))}


def bench_one(name: str, template: Rig, scans_kind: str, seed: int) -> dict[str, Any]:
    protocol = load_protocol()
    labels = list(protocol.names)
    G = protocol.weights_for(template.names)
    user, info = synthetic_user(template, seed=seed)
    P = performed_weights(G, seed=seed + 1)
    t0 = time.perf_counter()
    scans = (
        sampled_scans(user, labels, P, seed)
        if scans_kind == "sampled"
        else captured_scans(user, template, labels, P, protocol)
    )
    t_scan = time.perf_counter() - t0
    res = build_user_rig(template, scans, {lab: G[i] for i, lab in enumerate(labels)}, load_config())
    got = [labels.index(s.label) for s in scans]
    U, T, truth = res.rig.to(torch.float64), template.to(torch.float64), user.to(torch.float64)
    mask = (
        template.regions["face"].numpy()
        if "face" in template.regions
        else np.ones(template.num_vertices, bool)
    )
    w = torch.from_numpy(P[got])
    expr_u = errors(U.evaluate(w).numpy(), truth.evaluate(w).numpy(), mask)
    expr_t = errors(T.evaluate(w).numpy(), truth.evaluate(w).numpy(), mask)
    # the model frame is a convention (the capture's frame may sit a rotation/translation off the
    # template's): also report errors after the best rigid alignment of the user's neutral
    Ra, ta = rigid_alignment(U.neutral.numpy()[mask], truth.neutral.numpy()[mask])
    expr_a = errors(U.evaluate(w).numpy() @ Ra.T + ta, truth.evaluate(w).numpy(), mask)
    _, H = held_out_performance(template, duration_s=10.0, seed=seed + 7)
    h = torch.from_numpy(H[::3])
    held_u = errors(U.evaluate(h).numpy(), truth.evaluate(h).numpy(), mask)
    held_t = errors(T.evaluate(h).numpy(), truth.evaluate(h).numpy(), mask)
    held_a = errors(U.evaluate(h).numpy() @ Ra.T + ta, truth.evaluate(h).numpy(), mask)
    rep = res.report
    nr = [v["nonrigid_rms_mm"][-1] for v in rep["expressions"].values()]
    row = {
        "template": name,
        "scans": scans_kind,
        "user_expr_median_mm": expr_u["median_mm"],
        "user_expr_p95_mm": expr_u["p95_mm"],
        "user_expr_aligned_median_mm": expr_a["median_mm"],
        "user_expr_aligned_p95_mm": expr_a["p95_mm"],
        "user_heldout_aligned_median_mm": held_a["median_mm"],
        # the user rig's head frame against the truth's (the template's), and its rigid region
        # against the template's (train/rig.py's report)
        "frame_offset_mm": float(np.linalg.norm(ta) * 1e3),
        "frame_offset_deg": float(np.degrees(np.arccos(np.clip((np.trace(Ra) - 1) / 2, -1, 1)))),
        "rigid_vs_template_deg": rep.get("head_frame", {}).get("rotation_deg"),
        "rigid_vs_template_mm": rep.get("head_frame", {}).get("rigid_region_mm"),
        "template_expr_median_mm": expr_t["median_mm"],
        "template_expr_p95_mm": expr_t["p95_mm"],
        "user_heldout_median_mm": held_u["median_mm"],
        "user_heldout_p95_mm": held_u["p95_mm"],
        "template_heldout_median_mm": held_t["median_mm"],
        "template_heldout_p95_mm": held_t["p95_mm"],
        "identity_rms_mm": rep["identity"]["rms_mm"][-1],
        "nonrigid_rms_median_mm": float(np.median(nr)),
        "ebfr_residual_mm": rep["ebfr"]["example_residual_mm"][-1],
        "weights_err_generic": float(np.abs(G[got] - P[got]).mean()),
        "weights_err_ebfr": float(np.abs(_weights(rep, template, labels, got) - P[got]).mean()),
        "scan_s": t_scan,
        **{k: v for k, v in rep["timings_s"].items()},
    }
    return {
        "row": row,
        "report": {k: rep[k] for k in ("identity", "expressions", "ebfr", "timings_s")},
        "user": info.to_dict(),
    }


def _weights(rep: dict[str, Any], template: Rig, labels: list[str], got: list[int]) -> np.ndarray:
    W = np.zeros((len(got), template.num_shapes))
    for e, i in enumerate(got):
        for k, v in rep["ebfr"]["weights"][labels[i]].items():
            W[e, template.index(k)] = v
    return W


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--templates", nargs="+", default=["ict", "default"], choices=["ict", "default"])
    ap.add_argument("--scans", choices=["sampled", "capture"], default="sampled")
    ap.add_argument("--seed", type=int, default=3)
    args = ap.parse_args()
    rows, details = [], {}
    for name in args.templates:
        if name == "ict":
            if not ICT.exists():
                print(f"skipping ict: {ICT} absent")
                continue
            from torchface.io.ict import import_ict

            template = import_ict(ICT)
        else:
            template = open_rig("default")
        out = bench_one(name, template, args.scans, args.seed)
        rows.append(out["row"])
        details[name] = out
    cols = [
        "template", "scans", "user_expr_median_mm", "user_expr_p95_mm", "user_expr_aligned_median_mm",
        "user_expr_aligned_p95_mm", "frame_offset_deg", "frame_offset_mm", "rigid_vs_template_deg",
        "rigid_vs_template_mm", "template_expr_median_mm",
        "template_expr_p95_mm", "user_heldout_median_mm", "template_heldout_median_mm", "identity_rms_mm",
        "nonrigid_rms_median_mm", "ebfr_residual_mm", "weights_err_generic", "weights_err_ebfr",
    ]  # fmt: skip
    report(f"calibrate-{args.scans}", cols, rows, {"details": details})


if __name__ == "__main__":
    main()
