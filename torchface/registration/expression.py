"""Expression fitting: blendshape weights of one frame by a MAP fit, the head pose fixed or
refined with them.

The energy (the MAP objective of Weise, Bouaziz, Li and Pauly 2011) over weights x (B, m) in
[0, 1] is a sum of terms, one file each in ``torchface.registration.terms``:

- geometry: point-to-plane distances from the posed model to the depth map (``terms.geometry``);
- texture: model-based optical flow against a target texture (``terms.texture``);
- landmarks: 2D facial landmarks of the colour image against the projections of their places on
  the rig (``terms.landmarks``);
- prior: ``prior_weight * -log p([X_n; x])`` of an animation prior (``terms.prior``);
- pose prior: with joint refinement, the start pose as a Gaussian (``terms.pose_prior``).

Each outer round re-associates and re-linearises: the model is posed at the current (pose, x)
(``View``), every term gives its normal equations over the round's unknowns (the weights, and
with ``joint`` the pose increment's 6 columns) and the box-constrained solver minimises their
sum (``torchface.solvers.solve_box``). Camera and frame conventions are those of
``torchface.geometry``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

import torch
from torch import Tensor

from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid, rodrigues
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionError, ExpressionOptions
from torchface.registration.terms.base import FitState, FitTerm, RowTerm, Unknowns, stacked_normal_equations
from torchface.registration.terms.geometry import GeometryTerm, associate
from torchface.registration.terms.landmarks import LandmarkTarget, LandmarkTerm
from torchface.registration.terms.pose_prior import PosePriorTerm
from torchface.registration.terms.prior import PriorTerm, WindowPriorLike
from torchface.registration.terms.texture import TextureTarget, TextureTerm
from torchface.registration.view import View
from torchface.solvers import QuadraticTerm, solve_box

INIT_GATE_DECAY = 0.6
"""From a first frame's start the correspondence gate shrinks by this factor per round, from
``init_distance_m`` down to ``max_distance_m``."""

_SOLVER_DAMPING = 1e-4  # initial Levenberg-Marquardt damping of each round's solve


@dataclass(frozen=True)
class ExpressionResult:
    """Per sample: weights (B, m), solver cost (B,), converged (B,), geometry RMS residual (m),
    inlier ratio of the geometry correspondences, texture RMS residual (intensity), landmark RMS
    reprojection error (pixels, over the landmarks kept) and the kept share of the landmarks
    offered (NaN without a landmark term), solver iterations, with ``joint`` the jointly
    refined ``cam_from_head`` (B,), and the vertices the texture term found on the measured
    surface (B, N) in the frame's first round (None without a texture term): the rounds move
    the face by a fraction of a pixel, so ``capture_texture`` at the solution takes them as its
    valid vertices."""

    weights: Tensor
    cost: Tensor
    converged: Tensor
    geometry_rms_m: Tensor
    inlier_ratio: Tensor
    texture_rms: Tensor
    landmark_rms_px: Tensor
    landmark_inliers: Tensor
    iterations: Tensor
    cam_from_head: Rigid | None = None  # the refined pose (joint refinement), else None
    on_surface: Tensor | None = None


def fit_expression(
    model: ExpressionModel,
    images: FrameImages,
    pose: Rigid,
    x0: Tensor,
    options: ExpressionOptions | None = None,
    *,
    texture: TextureTarget | None = None,
    prior: WindowPriorLike | None = None,
    history: Tensor | None = None,
    initial: bool = False,
    joint: bool = False,
    landmarks: LandmarkTarget | None = None,
    view: View | None = None,
) -> ExpressionResult:
    """Blendshape weights of a batch of frames with the head pose fixed (or refined: ``joint``).

    images: ``FrameImages`` of B frames; pose: ``cam_from_head`` (B,); x0: (B, m) start (the
    previous frame's weights); texture: target intensities, ``capture_texture`` output (a
    tracked frame's), ``"rig"`` (the rig's texture shaded as this frame shows it, as
    ``shaded_albedo`` at (pose, x0), fitted within the first round) or None (no texture term);
    prior + history (B, n, m): the previous n solutions, oldest first, or None (no prior term);
    initial: x0 is no previous solution (first frame, recovery): ``init_outer_iterations`` rounds
    with the correspondence gate shrinking from ``init_distance_m`` to ``max_distance_m``;
    joint: the head pose is 6 more (unbounded) unknowns of the same solve, an increment about the
    face's centroid per round (``terms.base.pose_columns``); the refined pose is
    ``result.cam_from_head``; landmarks: the frames' landmarks and their points on the rig
    (``terms.landmarks.LandmarkRig.observe``; the term's settings travel with them), or None
    (no landmark term; also with their ``options.enabled`` off); view: ``View.of(model, pose,
    x0 clamped to [0, 1], images.K)`` when the caller has it (the tracker's face box): the first
    round's, not computed again (a multi-start fit ignores it).
    """
    opt = options or ExpressionOptions()
    if isinstance(texture, str):
        if texture != "rig":
            raise ExpressionError(f"texture: expected 'rig', a (T, valid) pair or None, got {texture!r}")
        if opt.use_texture and model.albedo is None:
            raise ExpressionError("texture='rig': the rig has no texture (uvs and texture) to aim at")
    x0 = x0.clamp(0.0, 1.0)
    if not (initial and opt.init_starts > 0):
        return _fit_rounds(
            model, images, pose, x0, opt, texture, prior, history, initial, joint, landmarks, view
        )  # fmt: skip
    # multi-start: S starts per sample, solved as one batch of B * S problems
    B, m = x0.shape
    biggest = model.deltas.norm(dim=-1).amax(dim=-1).topk(min(opt.init_starts, m)).indices
    starts = [x0] + [x0.index_fill(1, k.view(1), opt.init_start_weight) for k in biggest]
    S = len(starts)
    xs = torch.stack(starts, dim=1).reshape(B * S, m)

    def rep(t: Tensor) -> Tensor:
        return t.repeat_interleave(S, dim=0)

    imgs = images.repeat(S)
    poses = Rigid(rep(pose.rotation), rep(pose.translation))
    tex = texture if texture is None or isinstance(texture, str) else (rep(texture[0]), rep(texture[1]))
    hist = None if history is None else rep(history)
    lmk = None if landmarks is None else landmarks.repeat(S)
    res = _fit_rounds(model, imgs, poses, xs, opt, tex, prior, hist, initial, joint, lmk)
    if res.cam_from_head is not None:
        poses = res.cam_from_head
    score = start_scores(model, poses, res.weights, imgs, opt, group=S).view(B, S)
    pick = torch.arange(B) * S + score.argmin(dim=1)
    picked: list[Any] = [getattr(res, f.name) for f in fields(ExpressionResult)]
    return ExpressionResult(*[None if v is None else v[pick] for v in picked])  # type: ignore[arg-type]


def start_scores(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    group: int = 1,
) -> Tensor:
    """How badly the posed model at x (B, m) explains the depth map, both ways: (B,) in m^2.

    - model -> data: mean squared point-to-plane residual over the accepted projective
      correspondences (a sample with under 30 % accepted scores the gate ``max_distance_m``^2);
    - data -> model: every valid depth pixel (stride 2) inside the model's projected bounding
      box and depth band, squared distance to the nearest posed model vertex (k-d tree),
      truncated at the gate. The box and band are the union over each ``group`` consecutive
      samples (the starts of one frame), so that all of them are judged on the same data.

    A chamfer-like score: the first term says how well the matched part fits, the second that
    all of the face in the data is explained. The first alone (or counting rejections) prefers
    a closed mouth over a wide-open jaw, whose chin slides along itself and exposes fewer
    vertices; the chin data below a closed model's jaw line tells them apart.
    """
    from scipy.spatial import cKDTree

    g2 = options.max_distance_m**2
    view = View.of(model, pose, x, images.K)
    corr = associate(model, pose, x, images, options, view)
    r2 = ((view.X - corr.points) * corr.normals).sum(-1) ** 2  # point-to-plane at x
    ok = corr.valid
    to_data = (r2 * ok).sum(-1) / ok.sum(-1).clamp_min(1)
    to_data = torch.where(ok.float().mean(-1) < 0.3, torch.full_like(to_data, g2), to_data)
    X = view.X.double()
    B, H, W = images.depth.shape
    K = images.K.double()
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    p = project(X, K)
    u, v, z = p.u, p.v, X[..., 2]

    def union(t: Tensor, fn: str) -> Tensor:
        # per sample, then over its group: (B,)
        r = getattr(t, fn)(dim=-1).view(-1, group)
        return getattr(r, fn)(dim=-1).repeat_interleave(group)

    box = torch.stack((union(u, "amin"), union(u, "amax"), union(v, "amin"), union(v, "amax")), -1)
    band = torch.stack((union(z, "amin") - options.max_distance_m, union(z, "amax")), -1)
    to_model = torch.zeros_like(to_data)
    for i in range(B):
        u0, u1 = max(int(box[i, 0]), 0), min(int(box[i, 1]) + 1, W)
        v0, v1 = max(int(box[i, 2]), 0), min(int(box[i, 3]) + 1, H)
        zi = images.depth[i, v0:v1:2, u0:u1:2].double()
        vv, uu = torch.meshgrid(
            torch.arange(v0, v1, 2, dtype=zi.dtype), torch.arange(u0, u1, 2, dtype=zi.dtype), indexing="ij"
        )
        inside = (zi > band[i, 0]) & (zi < band[i, 1])
        if not bool(inside.any()):
            to_model[i] = g2
            continue
        zs = zi[inside]
        P = torch.stack(((uu[inside] - cx[i]) / fx[i] * zs, (vv[inside] - cy[i]) / fy[i] * zs, zs), dim=-1)
        d, _ = cKDTree(X[i].numpy()).query(P.numpy(), k=1, distance_upper_bound=options.max_distance_m)
        to_model[i] = float((torch.from_numpy(d).clamp(max=options.max_distance_m) ** 2).mean())
    return to_data + to_model.to(to_data.dtype)


def fit_terms(
    opt: ExpressionOptions,
    texture: TextureTarget | None,
    prior: WindowPriorLike | None,
    history: Tensor | None,
    joint: bool,
    landmarks: LandmarkTarget | None = None,
) -> list[FitTerm]:
    """The terms of one fit: geometry, and as the options and inputs have them texture,
    landmarks, the animation prior and (joint) the pose prior."""
    terms: list[FitTerm] = [GeometryTerm()]
    if opt.use_texture and texture is not None:
        terms.append(TextureTerm(texture))
    if landmarks is not None and landmarks.options.enabled:
        terms.append(LandmarkTerm(landmarks))
    if opt.use_prior and prior is not None and history is not None and opt.prior_weight > 0:
        terms.append(PriorTerm(prior, history, opt.prior_weight))
    if joint:
        terms.append(PosePriorTerm(opt.joint_pose_sigma_deg, opt.joint_pose_sigma_m))
    return terms


def _fit_rounds(
    model: ExpressionModel,
    images: FrameImages,
    pose: Rigid,
    x: Tensor,
    opt: ExpressionOptions,
    texture: TextureTarget | None,
    prior: WindowPriorLike | None,
    history: Tensor | None,
    initial: bool,
    joint: bool = False,
    landmarks: LandmarkTarget | None = None,
    view: View | None = None,
) -> ExpressionResult:
    """The rounds of ``fit_expression`` from one start per sample (``view``: the first round's,
    if the caller has it)."""
    if landmarks is not None and landmarks.points.shape[0] != x.shape[0]:
        raise ExpressionError(
            f"landmarks: expected {x.shape[0]} samples (one per frame), got {landmarks.points.shape[0]}"
        )
    terms = fit_terms(opt, texture, prior, history, joint, landmarks)
    stacked = [t for t in terms if isinstance(t, RowTerm) and t.stacks]
    others = [t for t in terms if not (isinstance(t, RowTerm) and t.stacks)]
    B, m = x.shape
    unknowns = Unknowns(m, joint)
    lower, upper = unknowns.bounds(x)
    cost = x.new_zeros(B)
    converged = torch.zeros(B, dtype=torch.bool)
    iterations = torch.zeros(B, dtype=torch.long)
    moved = x.new_zeros(B, 6)  # the pose increments of earlier rounds, summed
    rounds = opt.init_outer_iterations if initial else opt.outer_iterations
    for k in range(rounds):
        gated = opt
        if initial:
            gated = replace(
                opt, max_distance_m=max(opt.max_distance_m, opt.init_distance_m * INIT_GATE_DECAY**k)
            )
        if k > 0 or view is None:
            view = View.of(model, pose, x, images.K)
        center = view.X.mean(1) if joint else x.new_zeros(B, 3)
        state = FitState(model, images, gated, pose, x, view, unknowns, center, moved, k == 0, initial)
        z = state.z
        # every term's normal equations, expanded about z, summed: the row terms on the
        # subsample in one product (``stacked_normal_equations``), the others one by one
        ne = stacked_normal_equations(stacked, state) if stacked else None
        for term in others:
            part = term.normal_equations(state)
            ne = part if ne is None else ne + part
        assert ne is not None  # the geometry term is always there
        energy = QuadraticTerm(ne.hessian, ne.gradient, ne.cost, center=z)
        res = solve_box(energy, z, lower, upper, max_iter=opt.inner_iterations, damping=_SOLVER_DAMPING)
        x, cost, converged = res.x[:, :m], res.cost, res.converged
        iterations = iterations + res.iterations
        if joint:
            step = res.x[:, m:]
            moved = moved + step
            dR = torch.from_numpy(rodrigues(step[:, :3].double().numpy())).to(x.dtype)
            c = center.unsqueeze(-1)
            # X' = dR (X - c) + c + tau with X = R v + t
            pose = Rigid(
                dR @ pose.rotation,
                ((dR @ (pose.translation.unsqueeze(-1) - c)) + c).squeeze(-1) + step[:, 3:],
            )
    # statistics at the solution, with the last round's correspondences and linearisation
    geometry, texture_term = terms[0], next((t for t in terms if isinstance(t, TextureTerm)), None)
    assert isinstance(geometry, GeometryTerm)
    geo_rms, inliers = geometry.rms(x)
    tex_rms = texture_term.rms(x)[0] if texture_term is not None else torch.full_like(geo_rms, math.nan)
    landmark_term = next((t for t in terms if isinstance(t, LandmarkTerm)), None)
    if landmark_term is not None:
        lmk_rms, lmk_inliers = landmark_term.stats(pose, x, images.K)
    else:
        lmk_rms, lmk_inliers = torch.full_like(geo_rms, math.nan), torch.full_like(geo_rms, math.nan)
    return ExpressionResult(
        x, cost, converged, geo_rms, inliers, tex_rms, lmk_rms, lmk_inliers, iterations,
        pose if joint else None, None if texture_term is None else texture_term.on_surface,
    )  # fmt: skip
