"""Landmark embeddings per rig: how well the views agree, and how well the fused points predict
the landmark model in views it was not made from.

.venv/bin/python bench/embedding.py [--ict ../shared/data/ict-facekit] [--detector MODULE:FACTORY]

Per rig (the default rig; ICT-FaceKit's whole head when the kit is there) the embedding is made
as the project makes it (``make_embedding``, 7 views) and, for comparison, from the frontal view
alone. Rows per rig and landmark group:
- ``n``: landmarks of the group the embedding holds;
- ``spread_mm``: the median over the group of each landmark's views' spread (the median
  distance of its back-projected points from the fused point);
- ``reproj_px``: in held-out views (turns and distances the embedding was not made from: yaw
  +-18 deg with pitch +-6, yaw 8 at 0.8 m, yaw -32), the distance in pixels between the
  landmark model's detection and the projection of the embedding's point, median over the
  group's landmarks and the views (``p90_px``: their 90th percentile);
- ``frontal_px``: the same for the embedding made from the frontal view alone;
- ``canonical_mm``: the distance of the embedded points from MediaPipe's canonical face fitted
  to them by a similarity (``torchface.landmarks.canonical``; median over the group): how the
  rig's proportions differ from the canonical face's (not an error of the embedding);
- ``canon_px``: ``reproj_px`` of the alternative this module did not choose, the canonical face
  moved onto the rig (that similarity: a best case, fitted to the measured points) and snapped
  to the rig's skin (closest point), landmark by landmark.
Extra: the seconds each embedding took to make (render + detect + back-project + fuse).
JSON: bench/results/embedding.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.geometry.camera import Intrinsics  # noqa: E402
from torchface.landmarks import embedding as E  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402

HELD_OUT = (E.View(18.0, 6.0), E.View(-18.0, -6.0), E.View(8.0, 0.0, 0.8), E.View(-32.0, 0.0))
ORDER = (
    "eyelid_upper_left", "eyelid_lower_left", "eyelid_upper_right", "eyelid_lower_right", "eye_corners",
    "iris_left", "iris_right", "brow_left", "brow_right", "lips_outer", "lips_inner", "mouth_corners",
    "nose_tip", "nose_alae", "nose_bridge", "contour", "unstable",
)  # fmt: skip


def reprojection_px(
    emb: E.LandmarkEmbedding, rig: Rig, detections: list[Any], views: tuple[E.View, ...]
) -> np.ndarray:
    """(n_views, K) pixel distance between each view's detection and the projected embedding
    point (NaN where the view found no face)."""
    K = Intrinsics.kinect_v1()
    V = rig.neutral.double().numpy()
    P = emb.points(V)
    centre = E.face_centre(rig)
    out = np.full((len(views), len(emb.ids)), np.nan)
    for i, (view, lm) in enumerate(zip(views, detections)):
        if lm is None:
            continue
        R, t = E.view_pose(view, centre)
        cam = P @ R.T + t
        uv = cam[:, :2] / cam[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
        out[i] = np.linalg.norm(uv - lm.points[emb.ids], axis=1)
    return out


def bench_rig(name: str, rig: Rig, detect: E.Detector) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    from torchface.landmarks.canonical import canonical_face, canonical_residuals, fitted_canonical
    from torchface.landmarks.surface import closest_points

    made = E.make_embedding(rig, detect)
    V = rig.neutral.double().numpy()
    C = canonical_face()
    canon = canonical_residuals(made.embedding, V, C)
    # the alternative: the canonical face carried onto the rig, each point snapped to the skin
    skin, _ = E.landmark_surfaces(rig)
    ids_c = made.embedding.ids[made.embedding.ids < 468]
    snap = closest_points(fitted_canonical(made.embedding, V, C)[ids_c], V, skin)
    canon_emb = E.LandmarkEmbedding(ids_c, skin[snap.triangle], snap.bary)
    frontal = E.make_embedding(rig, detect, (E.View(0.0),), min_views=1)
    images = E.render_views(rig, HELD_OUT)
    detections = [detect(img) for img in images]
    err = reprojection_px(made.embedding, rig, detections, HELD_OUT)
    err_f = reprojection_px(frontal.embedding, rig, detections, HELD_OUT)
    err_c = reprojection_px(canon_emb, rig, detections, HELD_OUT)  # ids_c: the first len(ids_c)
    # the frontal-only embedding may hold other landmarks: compare on the ids both hold
    where_f = {int(i): k for k, i in enumerate(frontal.embedding.ids)}
    rows = []
    groups = made.embedding.groups
    for g in [g for g in ORDER if g in groups] + ["all"]:
        pos = groups[g] if g != "all" else np.arange(len(made.embedding.ids))
        ids = made.embedding.ids[pos]
        e = err[:, pos]
        pos_f = [where_f[int(i)] for i in ids if int(i) in where_f]
        e_f = err_f[:, pos_f]
        rows.append(
            {
                "rig": name,
                "group": g,
                "n": len(pos),
                "spread_mm": float(np.nanmedian(made.spread_mm[pos])),
                "reproj_px": float(np.nanmedian(e)),
                "p90_px": float(np.nanpercentile(e, 90)),
                "frontal_px": float(np.nanmedian(e_f)) if e_f.size else None,
                "canon_px": float(np.nanmedian(err_c[:, pos[pos < len(ids_c)]]))
                if (pos < len(ids_c)).any()
                else None,
                "canonical_mm": float(np.nanmedian(canon[pos]) * 1e3)
                if np.isfinite(canon[pos]).any()
                else None,
            }
        )
    extra = {
        "make_s": round(made.seconds, 2),
        "make_frontal_s": round(frontal.seconds, 2),
        "held_out_views_with_face": int(sum(d is not None for d in detections)),
        "landmarks": len(made.embedding.ids),
    }
    return rows, extra


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--ict", type=Path, default=Path(__file__).resolve().parents[2] / "shared/data/ict-facekit"
    )
    ap.add_argument("--detector", default=None, help="MODULE:FACTORY (default: the landmark runtime)")
    args = ap.parse_args()
    detect = E.detector_from_spec(args.detector)
    from torchface.models.default_rig import default_rig

    rigs: list[tuple[str, Rig]] = [("default", default_rig())]
    if args.ict.is_dir():
        from torchface.io.ict import import_ict

        rigs.append(("ict-whole_head", import_ict(args.ict, whole_head=True, max_identity_modes=0)))
    else:
        print(f"no ICT-FaceKit at {args.ict}: the default rig only")
    rows: list[dict[str, Any]] = []
    extra: dict[str, Any] = {}
    for name, rig in rigs:
        r, x = bench_rig(name, rig, detect)
        rows += r
        extra[name] = x
        made_s, front_s = x["make_s"], x["make_frontal_s"]
        print(f"{name}: made in {made_s:.1f} s ({x['landmarks']} landmarks), frontal-only {front_s:.1f} s")
    report(
        "embedding",
        ["rig", "group", "n", "spread_mm", "reproj_px", "p90_px", "frontal_px", "canon_px", "canonical_mm"],
        rows,
        {"per_rig": extra, "held_out_views": [[v.yaw_deg, v.pitch_deg, v.distance_m] for v in HELD_OUT]},
    )


if __name__ == "__main__":
    main()
