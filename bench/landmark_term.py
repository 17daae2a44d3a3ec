"""The landmark term alone: tracking a wink with and without it, landmarks known up to noise.

Take: the default rig at 0.7 m, turning by +-8.6 degrees, the left lid closing once a second and
the right one out of phase (a wink each way), a smile and the jaw moving; Kinect v1 depth noise
(``torchface.synth.noise.KinectNoise``) on a wall at 1.6 m. Landmarks: the rig's shipped
embedding (``torchface.landmarks.embedding.embedding_for``) projected at the truth, plus
Gaussian pixel noise (``--noise-px``) and a constant shift of every point (``--shift-px``: the
colour image misregistered to the depth by that many pixels in u). This isolates the term from
the landmark model (``bench/landmarks_track.py`` runs the model on rendered takes).

Variants: texture term on (the default config; the default rig has an albedo) or off (a rig
without one), the landmark term off, on, and on without the shared offset
(``expression.landmarks.offset_px=0``). Per row: eyeBlinkLeft/Right MAE and correlation with the
truth, the MAE over all 52 weights, the median translation error of the pose, the landmark RMS
(pixels, raw), the tracking thread's CPU time per frame (median; other load inflates it less
than wall time) and the landmark term's own cost per round (``landmark_ms``, one sample's normal
equations, measured apart). No prior. A minute or two on 2 cores.

    .venv/bin/python bench/landmark_term.py [--frames 45] [--noise-px 1.0] [--shift-px 0,3]
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from torchface.geometry.camera import Intrinsics  # noqa: E402
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head  # noqa: E402
from torchface.landmarks.types import LANDMARK_COUNT, LandmarkEmbedding, Landmarks  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402
from torchface.sensors.frame import Frame  # noqa: E402
from torchface.tracking.config import load_config  # noqa: E402
from torchface.tracking.tracker import Tracker  # noqa: E402

K = Intrinsics.kinect_v1()
VARIANTS: dict[str, list[str]] = {
    # name -> (landmark term on?) tracker overrides
    "off": [],
    "on": [],
    "on, no offset": ["expression.landmarks.offset_px=0"],
}
TEXTURE = {"texture": [], "no texture": ["expression.solver.use_texture=false"]}


def pose_at(i: int) -> Rigid:
    base = look_at_head(0.7)
    R = base.rotation @ axis_angle_to_matrix(torch.tensor([0.05, 0.15 * math.sin(i / 15), 0.0]))
    return Rigid(R, base.translation)


def truth_at(rig: Rig, i: int) -> torch.Tensor:
    t = i / 30
    w = rig.zeros()
    w[rig.index("eyeBlinkLeft")] = 0.95 * max(math.sin(2 * math.pi * t), 0.0) ** 0.7
    w[rig.index("eyeBlinkRight")] = 0.95 * max(math.sin(2 * math.pi * (t - 0.5) / 1.5), 0.0) ** 0.7
    w[rig.index("mouthSmileLeft")] = 0.3 + 0.2 * math.sin(i / 7)
    w[rig.index("jawOpen")] = 0.15 + 0.1 * math.sin(i / 5)
    return w


def projected(rig: Rig, emb: LandmarkEmbedding, w: torch.Tensor, pose: Rigid) -> np.ndarray:
    """(K, 2) pixels: the embedding's points at (w, pose)."""
    X = emb.points(rig.evaluate(w).double().numpy())
    Xc = X @ pose.rotation.double().numpy().T + pose.translation.double().numpy()
    return np.stack((K.fx * Xc[:, 0] / Xc[:, 2] + K.cx, K.fy * Xc[:, 1] / Xc[:, 2] + K.cy), -1)


def make_take(rig: Rig, emb: LandmarkEmbedding, n: int, noise_px: float) -> tuple[list[Frame], list, list]:
    """Frames without landmarks, the truths, and each frame's clean landmark pixels + noise."""
    from torchface.render.offscreen import Renderer
    from torchface.synth.noise import KinectNoise

    rng = np.random.default_rng(0)
    kn = KinectNoise()
    frames, truths, marks = [], [], []
    with Renderer(K) as r:
        for i in range(n):
            w, pose = truth_at(rig, i), pose_at(i)
            out = r.render_rig(rig, w, pose)
            assert out.color is not None
            depth = kn.apply(np.where(out.depth > 0, out.depth, 1.6).astype(np.float32), K, rng)
            color = np.where((out.depth > 0)[..., None], out.color, 90).astype(np.uint8)
            frames.append(Frame(i / 30, color, depth.astype(np.float32), K, index=i))
            truths.append((w, pose))
            marks.append(projected(rig, emb, w, pose) + noise_px * rng.standard_normal((len(emb.ids), 2)))
    return frames, truths, marks


def with_marks(
    frames: list[Frame], emb: LandmarkEmbedding, marks: list[np.ndarray], shift: float
) -> list[Frame]:
    from dataclasses import replace

    out = []
    for f, uv in zip(frames, marks, strict=True):
        points = np.tile(uv.mean(0), (LANDMARK_COUNT, 1))  # a landmarker gives every point
        points[emb.ids] = uv + np.array([shift, 0.0])
        out.append(replace(f, landmarks=Landmarks(points, np.ones(LANDMARK_COUNT), presence=0.95)))
    return out


def term_cost_ms(rig: Rig, emb: LandmarkEmbedding, frame: Frame, repeat: int = 100) -> float:
    """One round's landmark normal equations (one sample, joint: the pose columns too), CPU ms."""
    from torchface.registration.face_model import ExpressionModel
    from torchface.registration.images import FrameImages
    from torchface.registration.options import ExpressionOptions, LandmarkOptions
    from torchface.registration.terms.base import FitState, Unknowns
    from torchface.registration.terms.landmarks import LandmarkRig, LandmarkTerm
    from torchface.registration.view import View

    opt = ExpressionOptions()
    model = ExpressionModel.from_rig(rig, opt)
    target = LandmarkRig.of(rig, emb, LandmarkOptions()).observe(frame.landmarks)
    assert target is not None
    p = pose_at(0)
    pose = Rigid(p.rotation[None], p.translation[None])
    x = rig.zeros(1)
    images = FrameImages.prepare(torch.from_numpy(frame.depth), frame.color, K.K())
    view = View.of(model, pose, x, images.K)
    unknowns = Unknowns(rig.num_shapes, True)
    state = FitState(
        model, images, opt, pose, x, view, unknowns, view.X.mean(1), x.new_zeros(1, 6), False, False
    )
    term = LandmarkTerm(target)
    for _ in range(5):
        term.normal_equations(state)
    c0 = time.thread_time()
    for _ in range(repeat):
        term.normal_equations(state)
    return (time.thread_time() - c0) / repeat * 1e3


def run_variant(
    rig: Rig, emb: LandmarkEmbedding | None, frames: list[Frame], truths: list, overrides: list[str]
) -> dict[str, Any]:
    tracker = Tracker(rig, load_config(None, overrides), embedding=emb)
    res = [tracker.process(f) for f in frames]
    ok = [i for i, r in enumerate(res) if r.weights is not None and r.cam_from_head is not None]
    W = torch.stack([res[i].weights for i in ok])  # type: ignore[misc]
    T = torch.stack([truths[i][0] for i in ok])
    L, R = rig.index("eyeBlinkLeft"), rig.index("eyeBlinkRight")

    def corr(a: torch.Tensor, b: torch.Tensor) -> float:
        return float(np.corrcoef(a.numpy(), b.numpy())[0, 1])

    t_err = [
        1e3 * float((res[i].cam_from_head.translation - truths[i][1].translation.double()).norm())  # type: ignore[union-attr]
        for i in ok
    ]
    lrms = [r.expression.get("landmark_rms_px", math.nan) for r in res]
    return {
        "frames": f"{len(ok)}/{len(frames)}",
        "blinkL_mae": float((W[:, L] - T[:, L]).abs().mean()),
        "blinkL_corr": corr(W[:, L], T[:, L]),
        "blinkR_mae": float((W[:, R] - T[:, R]).abs().mean()),
        "blinkR_corr": corr(W[:, R], T[:, R]),
        "weights_mae": float((W - T).abs().mean()),
        "pose_mm": float(np.median(t_err)),
        "landmark_rms_px": float(np.nanmean(lrms)) if not all(math.isnan(v) for v in lrms) else None,
        "cpu_ms": float(np.median([r.timings_ms["cpu"] for r in res[1:]])),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=45)
    ap.add_argument("--noise-px", type=float, default=1.0, help="landmark noise std, pixels")
    ap.add_argument("--shift-px", default="0,3", help="misregistrations to run (pixels, comma-separated)")
    args = ap.parse_args()
    from torchface.landmarks.embedding import embedding_for
    from torchface.models import open_rig

    torch.set_num_threads(1)
    rig = open_rig("default").to(dtype=torch.float32)
    emb = embedding_for(open_rig("default"))
    frames, truths, marks = make_take(rig, emb, args.frames, args.noise_px)
    rows: list[dict[str, Any]] = []
    for shift in (float(s) for s in args.shift_px.split(",")):
        marked = with_marks(frames, emb, marks, shift)
        for tex, tex_over in TEXTURE.items():
            for name, over in VARIANTS.items():
                if name == "off" and shift != float(args.shift_px.split(",")[0]):
                    continue  # the landmarks' shift does not change a run without them
                row = {"shift_px": shift, "texture": tex, "landmarks": name}
                emb_or_none = None if name == "off" else emb
                row.update(run_variant(rig, emb_or_none, marked, truths, [*tex_over, *over]))
                rows.append(row)
                print(f"  {row}", flush=True)
    cost = term_cost_ms(rig, emb, with_marks(frames, emb, marks, 0.0)[0])
    cols = ["shift_px", "texture", "landmarks", "frames", "blinkL_mae", "blinkL_corr", "blinkR_mae",
            "blinkR_corr", "weights_mae", "pose_mm", "landmark_rms_px", "cpu_ms"]  # fmt: skip
    extra = {"frames": args.frames, "noise_px": args.noise_px, "landmarks": len(emb.ids), "landmark_ms": cost}
    report("landmark_term", cols, rows, extra)
    print(f"landmark term: {cost:.2f} ms per round ({len(emb.ids)} landmarks, one sample, joint)")


if __name__ == "__main__":
    main()
