"""The person's identity in the template's identity basis, from keyframes.

Unknowns: identity coefficients y (k,) of the head-frame-keeping modes ``I'`` (``basis``),
unit-variance so N(0, 1) a priori, and a rigid correction per keyframe f (its pose was tracked
with an earlier identity), the increment (w_f, tau_f) about the face's centroid c_f as in the
expression fit. Model vertex v of keyframe f, at its tracked weights x_f:

    X_fv = exp([w_f]) (R_f (N_v + sum_k x_fk D_kv + sum_j y_j I'_jv) + t_f - c_f) + c_f + tau_f

Each Gauss-Newton iteration pairs vertices with the keyframe's depth (the geometry term's
projective association and rejections, ``terms.geometry.associate``) and minimises

    sum_f sum_v (n_fv . (X_fv - q_fv))^2 / (rho (sigma^2 + (u d_fv)^2)) + |y|^2
        + sum_f |(w_f, tau_f)|^2_P  (+ the landmarks' rows and their offsets' prior, below)

with n_fv the normal of the posed neutral (the model's, not the depth's) and d_fv = n_fv . R_f
sum_k x_fk D_kv the keyframe's expression displacement there. The template's expressions are the
person's only roughly (a smile of another face moves the cheeks by more or less), and a row at a
vertex the keyframe's expression moves carries that error: its variance grows with the
displacement (``u``, ``expression_uncertainty``, the error as a fraction of it), so the neutral
is learnt from where the face is at rest in each keyframe rather than from expressions it gets wrong.

Depth sees the face along its normals only, and not in ``skip_regions``: some combinations of the
identity modes (a mouth a little wider, the face sliding along itself) cost it next to nothing,
and the prior alone sets them. With ``landmarks`` the keyframes' 2D landmarks (the expression
fit's target, ``registration.terms.landmarks``) add reprojection rows that see those: ``sum_f
sum_k w_k |pi(p_fk) - u_fk + delta_f|^2 / (rho_l (sigma_px^2 + (u d_fk)^2))``, p_fk the
landmark's barycentric point on the posed model, delta_f the keyframe's colour-to-depth offset
(two more unknowns of its block, prior std ``offset_px``), d_fk the keyframe expression's
displacement of the point in pixels (the depth rows' reason) and ``rho_l``
(``landmark_row_correlation``) the rows per independent measurement. That is large: where a
landmarker places a point on a face differs from the embedding's point by a pixel or so, the
same in every keyframe (averaging keyframes does not remove it) and alike for neighbouring
points (it regresses the whole mesh at once); at the rigs' identity scale a pixel is a
millimetre of shape, so the landmarks may only settle what the depth leaves open. Measured on
synthetic people they helped some and hurt others as much (configs/track.yaml): off by default.

The same fit takes any modes whose coefficients are N(0, 1) a priori: the smooth corrections of
``correctives`` (scaled by their prior std) join the identity modes as further columns.

``rho`` (``row_correlation``) counts how many rows make one independent measurement: Kinect
depth noise is correlated over several pixels and the subsample has several vertices per such
patch, so without it thousands of rows would drown the prior and fit the noise. The poses are
eliminated per keyframe (Schur complement on the 8 x 8 blocks: the rigid correction and the
landmarks' offset), so a keyframe costs one
association and one (K x (k + 8)) Jacobian per iteration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.adaptation.keyframes import Keyframe
from torchface.config import ranged
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix
from torchface.landmarks.types import LandmarkEmbedding
from torchface.models.rig import Rig
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionOptions, LandmarkOptions
from torchface.registration.terms.base import pose_columns
from torchface.registration.terms.geometry import associate
from torchface.registration.terms.landmarks import LandmarkTarget, landmark_model, landmark_rows
from torchface.registration.view import View


@dataclass(frozen=True)
class IdentityOptions:
    """iterations: Gauss-Newton iterations per update; sigma_m: depth noise of one row;
    row_correlation: rows per independent measurement (module docstring);
    calibrated_row_correlation: the same for a rig calibrated to the person (``torchface-train
    rig``: ``meta['calibration']``), whose identity the capture already measured, so that tracking
    refines it rather than refits it; pose_sigma_deg / pose_sigma_m: the per-keyframe correction's
    prior std; max_distance_m: the association's gate; max_vertices: the template's vertices used
    (evenly strided; a few hundred rows per keyframe determine ten coefficients well); final_rms:
    re-associate once more after the last iteration, for its RMS (diagnostics; one more pass over
    the keyframes); max_expression_m: vertices that some expression of the rig moves farther than
    this give no rows either (0: no such limit; the same reason, found from the rig's own deltas
    rather than named); expression_uncertainty: the std of the template's expression
    displacement as an error of the person's, relative to the displacement (module docstring;
    0: every row alike); skip_regions: rig regions whose vertices give no rows (where expressions
    move the face most and depth sees least: a mouth or a lid the tracked weights got slightly
    wrong would otherwise be learnt as the person's shape); landmark_row_correlation: rows per
    independent measurement of the keyframes' landmark rows (module docstring), which take part
    once the rig adapts (``OnlineAdaptation``) and where the keyframes carry landmarks; 0: none."""

    iterations: int = ranged(3, 1, 100)
    sigma_m: float = ranged(0.002, 0.0, 1.0, lo_open=True)
    row_correlation: float = ranged(5.0, 1.0, 1e6)
    calibrated_row_correlation: float = ranged(30.0, 1.0, 1e6)
    pose_sigma_deg: float = ranged(2.0, 0.0, 90.0, lo_open=True)
    pose_sigma_m: float = ranged(0.005, 0.0, 1.0, lo_open=True)
    max_distance_m: float = ranged(0.01, 0.0, 1.0, lo_open=True)
    max_vertices: int = ranged(1500, 10, 1_000_000)
    final_rms: bool = False
    max_expression_m: float = ranged(0.0, 0.0, 1.0)
    expression_uncertainty: float = ranged(1.0, 0.0, 100.0)
    skip_regions: list[str] = field(
        default_factory=lambda: ["mouth", "eye_left", "eye_right", "brow_left", "brow_right"]
    )
    landmark_row_correlation: float = ranged(0.0, 0.0, 1e9)


@dataclass(frozen=True)
class LandmarkPoints:
    """The landmarks' places on the template as the identity fit uses them (``of``).

    model: the K points' expression model (``landmark_model`` of the template); modes: the
    points' identity modes (as ``identity_model``: its deltas are the modes at the points);
    vertices, weights: (K, 3) the barycentric points (an adapted neutral's points and normals);
    options: the landmark term's settings (noise, robust weights, gates, offset prior)."""

    model: ExpressionModel
    modes: ExpressionModel
    vertices: Tensor
    weights: Tensor
    options: LandmarkOptions

    @classmethod
    def of(
        cls, template: Rig, embedding: LandmarkEmbedding, basis: Tensor, options: LandmarkOptions
    ) -> LandmarkPoints:
        """``basis``: (k, V, 3) the identity modes of the template's vertices."""
        model = landmark_model(template, embedding)
        idx = torch.as_tensor(embedding.vertices, dtype=torch.long)
        w = torch.as_tensor(embedding.weights, dtype=torch.float32)
        # modes[j, k, c] = sum_i w[k, i] basis[j, idx[k, i], c]
        modes = torch.einsum("ki,jkic->jkc", w, basis[:, idx].float())
        point_modes = replace(model, deltas=modes, deltas_cnk=modes.permute(2, 1, 0).contiguous())
        return cls(model, point_modes, idx, w, options)

    def at(self, neutral: Tensor, normals: Tensor) -> ExpressionModel:
        """The points' model on the rig's neutral (V, 3) with its normals (V, 3)."""
        w = self.weights[..., None]
        p = (w * neutral.float()[self.vertices]).sum(1)
        n = (w * normals.float()[self.vertices]).sum(1)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        return replace(self.model, neutral=p, neutral_normals=n)


@dataclass(frozen=True)
class IdentityFit:
    """coeffs (k,) float64; corrections: per keyframe, the rigid correction (1,) to compose
    before its pose (``corrected = correction.compose(pose)``); rms_m: the geometry RMS
    residual over accepted rows before each iteration, and at the end with ``final_rms``;
    rows: accepted depth rows of the last iteration; landmark_rows: its landmark rows with a
    weight; information: (k, k) what the depth of the last
    iteration says of the coefficients (the normal equations with the poses eliminated, without
    the prior; ``evidence`` weighs the coefficients by it)."""

    coeffs: Tensor
    corrections: list[Rigid]
    rms_m: list[float]
    rows: int
    information: Tensor
    landmark_rows: int = 0


def identity_model(model: ExpressionModel, basis: Tensor) -> ExpressionModel:
    """``model`` with the identity modes (k, V, 3) of its vertices as its shapes: its ``rows``
    then give the identity's Jacobian rows."""
    modes = basis[:, model.index].to(model.neutral.dtype)
    return replace(model, deltas=modes, deltas_cnk=modes.permute(2, 1, 0).contiguous(), normal_deltas=None)


def with_neutral(model: ExpressionModel, neutral: Tensor, normals: Tensor) -> ExpressionModel:
    """``model`` with the rig's neutral (V, 3) and its normals (V, 3) replaced (full rig arrays)."""
    i = model.index
    return replace(
        model, neutral=neutral[i].to(model.neutral.dtype), neutral_normals=normals[i].to(model.neutral.dtype)
    )


def fit_identity(
    model: ExpressionModel,
    modes: ExpressionModel,
    neutral_of: Callable[[Tensor], tuple[Tensor, Tensor]],
    keyframes: Sequence[Keyframe],
    coeffs: Tensor,
    options: IdentityOptions | None = None,
    association: ExpressionOptions | None = None,
    rows: Tensor | None = None,
    landmarks: LandmarkPoints | None = None,
) -> IdentityFit:
    """Gauss-Newton over the keyframes (module docstring) from ``coeffs`` (k,).

    model: the expression model of the template; modes: ``identity_model(model, basis)``;
    neutral_of: y (k,) -> (neutral (V, 3), normals (V, 3)) of the full rig at those coefficients
    (the neutral's normals, which the association's rejections use); rows: (N,) bool over the
    model's subsample, the vertices that may give rows (None: all; ``data_rows``); landmarks:
    the landmarks' places on the template, for the keyframes that carry landmarks (None, or
    ``landmark_row_correlation`` 0: depth alone).
    """
    opt = options or IdentityOptions()
    assoc = replace(association or ExpressionOptions(), max_distance_m=opt.max_distance_m)
    y = coeffs.double().clone()
    k = y.shape[0]
    data_w = 1.0 / (opt.row_correlation * opt.sigma_m**2)
    use_landmarks = landmarks is not None and opt.landmark_row_correlation > 0
    offset_px = landmarks.options.offset_px if landmarks is not None else 0.0
    # a keyframe's block: (w, tau), then the landmarks' colour-to-depth offset (held at 0 without
    # landmarks or with ``offset_px`` 0)
    P = torch.tensor(
        [1 / math.radians(opt.pose_sigma_deg) ** 2] * 3
        + [1 / opt.pose_sigma_m**2] * 3
        + [1 / offset_px**2 if offset_px > 0 else _HELD] * 2,
        dtype=torch.float64,
    )
    corr_vec = [torch.zeros(_BLOCK, dtype=torch.float64) for _ in keyframes]  # accumulated (w, tau, delta)
    corrections = [Rigid.identity(1, dtype=torch.float32) for _ in keyframes]
    rms: list[float] = []
    rows_used = landmark_rows_used = 0
    information = torch.zeros(k, k, dtype=torch.float64)
    for it in range(opt.iterations + int(opt.final_rms)):
        neutral, normals = neutral_of(y.to(model.neutral.dtype))
        m_y = with_neutral(model, neutral, normals)
        points = landmarks.at(neutral, normals) if use_landmarks and landmarks is not None else None
        H = torch.eye(k, dtype=torch.float64)  # the prior |y|^2
        g = y.clone()
        sq, n_rows, n_landmark = 0.0, 0, 0
        blocks: list[tuple[Tensor, Tensor, Tensor, Tensor] | None] = []
        for f, kf in enumerate(keyframes):
            pose = corrections[f].compose(kf.cam_from_head)
            K = kf.K[None]
            x = kf.weights[None].to(model.neutral.dtype)
            view = View.of(m_y, pose, x, K)
            images = FrameImages(kf.depth[None], kf.depth.new_zeros(1, 3, 1, 1), (0, 0), K)
            c = associate(m_y, pose, x, images, assoc, view)
            ok = c.valid[0] if rows is None else c.valid[0] & rows
            keep = ok.nonzero().squeeze(-1)
            lmk = None
            if points is not None and landmarks is not None:
                lmk = _landmark_rows(points, landmarks, kf, pose, x, corr_vec[f][6:], opt)
            if keep.numel() == 0 and lmk is None:
                blocks.append(None)
                continue
            # the model's normals, not the depth's: a 3 x 3 stencil's normal on Kinect depth turns
            # by tens of degrees from pixel to pixel, and every row would carry that noise
            n = view.n_cam[0, keep]
            X = view.X[0, keep]
            r = ((X - c.points[0, keep]) * n).sum(-1).double()
            sq += float((r * r).sum())
            n_rows += int(keep.numel())
            A_y = modes.rows(n @ pose.rotation[0], keep).double()  # (R^T n) . I'_jv
            center = view.X[0].mean(0)
            A_p = F.pad(pose_columns(X, center, n).double(), (0, _BLOCK - 6))  # depth has no offset
            w = data_w * _expression_weight(m_y, x[0], keep, n @ pose.rotation[0], opt)
            if lmk is not None:
                r_l, w_l, A_yl, d_l, X_l, axis = lmk
                A_pl = torch.cat((pose_columns(X_l, center, d_l).double(), F.one_hot(axis, 2).double()), -1)
                r, w = torch.cat((r, r_l)), torch.cat((w, w_l))
                A_y, A_p = torch.cat((A_y, A_yl)), torch.cat((A_p, A_pl))
                n_landmark += int((w_l > 0).sum())
            Aw_y, Aw_p = A_y * w[:, None], A_p * w[:, None]
            H_yy = Aw_y.T @ A_y
            H_yp = Aw_y.T @ A_p
            H_pp = Aw_p.T @ A_p + torch.diag(P)
            g_y = Aw_y.T @ r
            g_p = Aw_p.T @ r + P * corr_vec[f]
            H += H_yy
            g += g_y
            blocks.append((H_yp, H_pp, g_p, center))
        rms.append(math.sqrt(sq / max(n_rows, 1)))
        rows_used, landmark_rows_used = n_rows, n_landmark
        if it == opt.iterations:
            break
        dy, steps, S = eliminated_step(H, g, [None if b is None else b[:3] for b in blocks])
        information = S - torch.eye(k, dtype=torch.float64)
        y = y + dy
        for f, (b, dp) in enumerate(zip(blocks, steps)):
            if b is None or dp is None:
                continue
            corr_vec[f] = corr_vec[f] + dp
            corrections[f] = _increment(dp[:6], b[3]).compose(corrections[f])
    return IdentityFit(y, corrections, rms, rows_used, information, landmark_rows_used)


def eliminated_step(
    H: Tensor, g: Tensor, blocks: Sequence[tuple[Tensor, Tensor, Tensor] | None]
) -> tuple[Tensor, list[Tensor | None], Tensor]:
    """The Gauss-Newton step of the joint normal equations over the coefficients (k) and each
    keyframe's own block (P), with the blocks eliminated (the coefficients couple the keyframes;
    no keyframe couples another):

        [H      H_y1 ... ] [dy ]     [g  ]
        [H_1y   H_11     ] [dp1] = - [g_1]
        [ ...        ... ] [...]     [...]

    H (k, k), g (k,): the coefficients' block (prior included); blocks: per keyframe (H_yp (k, P),
    H_pp (P, P), g_p (P,)) or None (no rows). Returns dy (k,), each keyframe's dp (P,) (None
    where its block is), and the Schur complement S = H - sum H_yp H_pp^-1 H_py (k, k)."""
    k = H.shape[0]
    # (H - sum H_yp H_pp^-1 H_py) dy = -(g - sum H_yp H_pp^-1 g_p)
    S, s = H.clone(), g.clone()
    for b in blocks:
        if b is None:
            continue
        H_yp, H_pp, g_p = b
        L = torch.linalg.solve(H_pp, torch.cat((H_yp.T, g_p[:, None]), 1))
        S -= H_yp @ L[:, :k]
        s -= H_yp @ L[:, k]
    S = 0.5 * (S + S.T)
    dy = -torch.linalg.solve(S, s)
    steps = [None if b is None else -torch.linalg.solve(b[1], b[2] + b[0].T @ dy) for b in blocks]
    return dy, steps, S


_BLOCK = 8
"""A keyframe's own unknowns: its rigid correction (w, tau), then its landmarks' 2D offset."""

_HELD = 1e12
"""The prior precision of an unknown held at 0 (the offset, without landmarks)."""


def _landmark_rows(
    points: ExpressionModel,
    landmarks: LandmarkPoints,
    kf: Keyframe,
    pose: Rigid,
    x: Tensor,
    offset: Tensor,
    opt: IdentityOptions,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor] | None:
    """A keyframe's landmark rows (module docstring), two per landmark (u, then v), or None (it
    has no landmarks, or none is kept): residuals r (2K,) float64 with the offset ``offset`` (2,)
    so far, weights (2K,) float64, identity Jacobian (2K, k) float64, camera-frame directions
    (2K, 3), points (2K, 3) and each row's image axis (2K,) long. ``points``: the landmarks'
    model on the current neutral (``LandmarkPoints.at``)."""
    if kf.landmarks is None or kf.landmark_weight is None:
        return None
    target = LandmarkTarget(points, kf.landmarks[None], kf.landmark_weight[None], landmarks.options)
    view = View.of(points, pose, x.to(points.neutral.dtype), kf.K[None])
    rows, res = landmark_rows(target, view, kf.K[None])
    if not bool(res.kept.any()) or rows.vertices is None:
        return None
    d, X = rows.directions[0], rows.points[0]
    axis = torch.arange(d.shape[0]) % 2
    r = res.error[0].reshape(-1).double() + offset[axis]
    A_y = landmarks.modes.rows(d @ pose.rotation[0], rows.vertices).double()
    # the keyframe expression's displacement of each row's point, in pixels (``_expression_weight``)
    moved_px = (d * view.moved[0, rows.vertices]).sum(-1).double()
    s2 = landmarks.options.sigma_px**2
    share = s2 / (s2 + (opt.expression_uncertainty * moved_px) ** 2)
    return r, rows.weight[0].double() * share / opt.landmark_row_correlation, A_y, d, X, axis


def evidence(coeffs: Tensor, information: Tensor) -> tuple[float, int]:
    """How strongly the depth says the face is not the template's, and its degrees of freedom.

    ``coeffs`` is the MAP estimate from zero under the N(0, I) prior, ``(I + F) y = F y_ml``, so
    ``b = (I + F) y`` is ``F`` times the depth's own estimate ``y_ml`` and the statistic is
    ``y_ml F y_ml = b F^+ b``: chi-square with rank(F) degrees of freedom where the template is
    exact (each direction of F contributes one, however little the depth constrains it; the
    shrunken ``y F y`` would not be, and would fall short of it most where F is weakest).
    """
    F = 0.5 * (information + information.T).double()
    lam, U = torch.linalg.eigh(F)
    keep = lam > 1e-9 * max(float(lam.max()), 1e-300)
    if not bool(keep.any()):
        return 0.0, 0
    b = U.T @ (coeffs.double() + F @ coeffs.double())  # (I + F) y in F's eigenbasis
    return float((b[keep] ** 2 / lam[keep]).sum()), int(keep.sum())


def chi2_quantile(p: float, dof: int) -> float:
    """The chi-square quantile at ``p`` for ``dof`` degrees of freedom (Wilson-Hilferty: at p up
    to 0.999 within 2 % from 3 degrees of freedom on and 1 % from 8, slightly above where it
    errs; scipy's import alone would cost an update half a second)."""
    from statistics import NormalDist

    if dof <= 0:
        return 0.0
    z = NormalDist().inv_cdf(p)
    a = 2.0 / (9.0 * dof)
    return float(dof * max(1.0 - a + z * math.sqrt(a), 0.0) ** 3)


def _expression_weight(
    model: ExpressionModel, x: Tensor, keep: Tensor, directions: Tensor, opt: IdentityOptions
) -> Tensor:
    """Each row's share of a depth row's weight (K,) float64: ``sigma^2 / (sigma^2 + (u d)^2)``,
    ``d`` the keyframe's expression displacement at the row's vertex along its normal
    (``directions``, model frame), ``u`` = ``expression_uncertainty``."""
    if opt.expression_uncertainty == 0 or model.deltas.shape[0] == 0:
        return torch.ones(keep.shape[0], dtype=torch.float64)
    d = (model.rows(directions, keep) @ x.to(directions.dtype)).double()  # n . sum_k x_k delta_kv
    s2 = opt.sigma_m**2
    return s2 / (s2 + (opt.expression_uncertainty * d) ** 2)


def _increment(dp: Tensor, center: Tensor) -> Rigid:
    """The pose increment (w, tau) about ``center`` as a camera-frame rigid motion (1,):
    ``X' = exp([w]) (X - c) + c + tau``."""
    R = axis_angle_to_matrix(dp[:3].float()[None])
    c = center.float()
    t = c - (R[0] @ c) + dp[3:].float()
    return Rigid(R, t[None])


def data_rows(
    model: ExpressionModel, regions: dict[str, Tensor], skip: Sequence[str], max_expression_m: float = 0.0
) -> Tensor:
    """(N,) bool over the model's subsample: vertices in none of the ``skip`` regions (those the
    rig has) and, with ``max_expression_m`` > 0, that no expression moves farther than that."""
    out = torch.ones(model.index.shape[0], dtype=torch.bool)
    if max_expression_m > 0 and model.deltas.shape[0]:
        out &= model.deltas.norm(dim=-1).amax(0) <= max_expression_m
    for name in skip:
        if name in regions:
            out &= ~regions[name][model.index]
    return out
