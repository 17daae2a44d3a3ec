"""The landmark term: 2D facial landmarks of the colour image against their places on the rig.

``E_lmk(x) = sum_k w_k |pi(p_k(x)) - u_k|^2 / (2 sigma_px^2)`` over the landmarks k of the
rig's embedding (``torchface.landmarks.types.LandmarkEmbedding``): ``p_k(x) = sum_j b_kj
X_{v_kj}(x)`` is the barycentric point of landmark k on the posed, blended rig, ``pi`` the
pinhole projection and ``u_k`` the landmark the landmarker found (pixels, pixel centres at
integers). The points p_k are a point model of their own (``landmark_model``: neutral and
deltas interpolated from the full rig once), so the rows carry it (``Rows.model``) and the
weight and pose columns come from ``terms.base`` as for the vertices of the fit's subsample.

Linearised at the round's x, two rows per landmark (u, then v) are linear in the weights:
``r(x') ~= pi(p(x)) - u + J_pi(p) R D (x' - x)`` = ``A x' - b`` with directions ``d = J_pi``'s
rows, ``d(u)/dX = (fx/z, 0, -fx X/z^2)``, ``d(v)/dX = (0, fy/z, -fy Y/z^2)``, and ``b = d .
moved - r(x)`` (``moved`` the expression's displacement of the point, camera axes).

The weight of a landmark is by measurement: ``1 / sigma_px^2`` times its prior weight (the
landmarker's confidence times the product of its groups' weights, ``LandmarkRig``) times a robust
weight from its reprojection error e at the round's start (``robust_weights``, recomputed every
round: iteratively reweighted least squares), and 0 when e exceeds ``outlier_px``, when its
place on the rig faces away from the camera (``back_facing`` off) or lies behind it. Each
landmark is weighed by its own error only: nothing couples the left and the right (a wink is a
wink).

The colour image is registered to the depth only approximately (a Kinect v1's by 1-3 px), so
with ``offset_px`` > 0 every frame's landmarks share an unknown 2D offset delta (one per image
axis, a Gaussian prior of std ``offset_px``) that is eliminated exactly: per axis, the rows
``r_n + delta`` with ``1/2 sum_n w_n (r_n + delta)^2 + lambda delta^2 / 2`` minimised over delta
leave ``1/2 sum w r^2 - (sum w r)^2 / (2 (W + lambda))``, ``W = sum w``, ``lambda =
1 / offset_px^2``: the normal equations lose the rank-one part ``s s^T / (W + lambda)``, ``s =
sum_n w_n a_n`` (``offset_normal_equations``). The robust weights and the gate measure each
error from the offset's robust estimate (the median error per axis over the offered landmarks)
at the round's start. The offset is the same for all landmarks, so it couples no two of them.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from torchface.geometry.projective import MIN_DEPTH_M
from torchface.geometry.transforms import Rigid
from torchface.landmarks.groups import GROUP_NAMES, group_ids
from torchface.landmarks.types import LANDMARK_COUNT, LandmarkEmbedding, Landmarks
from torchface.models.rig import Rig
from torchface.registration.face_model import ExpressionModel
from torchface.registration.options import ExpressionError, LandmarkOptions
from torchface.registration.terms.base import FitState, KeptRows, Rows, RowTerm, kept_rows
from torchface.registration.view import View
from torchface.solvers.terms import NormalEquations

IRIS_FIRST = 468
"""MediaPipe's iris landmarks are ids 468..477 (after the 468 face-mesh points)."""

OTHER_GROUP = "other"
"""``LandmarkOptions.groups`` key of the face-mesh points in none of MediaPipe's named groups
(``torchface.landmarks.groups``: lids, lips, brows, nose, corners, contour, irises): cheeks,
forehead and chin, where the landmarker has little image evidence and places the points by its
own learned face shape (unless the embedding itself has a group of that name)."""

IRIS_MOVES_M = 5e-4
"""``irises: auto``: the iris landmarks take part when some shape moves one of them by more than
this (metres): the rig's eyes turn. A rig whose irises are painted on a fixed eyeball would
pull the pose and the lids towards where the person looks."""


def landmark_model(
    rig: Rig, embedding: LandmarkEmbedding, dtype: torch.dtype = torch.float32
) -> ExpressionModel:
    """The K landmark points of ``embedding`` as a point model of their own (in ``dtype``: the
    fit's float32, float64 for checks; computed in float64).

    neutral (K, 3) and deltas (m, K, 3): the barycentric points of the rig's neutral and deltas
    (exact: blending is linear); neutral_normals: the rig's vertex normals interpolated the same
    way, normalised; index: the vertex of largest barycentric weight of each point (the rig
    vertex nearest it); texture_gain: ones (no texture rows)."""
    V, K = rig.num_vertices, embedding.vertices.shape[0]
    if embedding.vertices.shape != (K, 3) or embedding.weights.shape != (K, 3):
        raise ExpressionError(
            f"landmark embedding: expected vertices and weights (K, 3), got "
            f"{embedding.vertices.shape} and {embedding.weights.shape}"
        )
    if embedding.ids.shape != (K,):
        raise ExpressionError(f"landmark embedding: expected ids ({K},), got {embedding.ids.shape}")
    if K and (embedding.vertices.min() < 0 or embedding.vertices.max() >= V):
        raise ExpressionError(f"landmark embedding: vertex indices outside [0, {V}) of the rig")
    if K and (embedding.ids.min() < 0 or embedding.ids.max() >= LANDMARK_COUNT):
        raise ExpressionError(f"landmark embedding: ids outside [0, {LANDMARK_COUNT})")
    if not np.isfinite(embedding.weights).all():
        raise ExpressionError("landmark embedding: barycentric weights are not finite")
    idx = torch.as_tensor(embedding.vertices, dtype=torch.long)
    w = torch.as_tensor(embedding.weights, dtype=torch.float64)
    neutral = rig.neutral.double()
    # p[k, c] = sum_j w[k, j] neutral[idx[k, j], c]; D[s, k, c] = sum_j w[k, j] deltas[s, idx[k, j], c]
    points = torch.einsum("kj,kjc->kc", w, neutral[idx])
    deltas = torch.einsum("kj,skjc->skc", w, rig.deltas.double()[:, idx])
    normals = torch.einsum("kj,kjc->kc", w, rig.normals(neutral)[idx])
    normals = normals / normals.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    deltas = deltas.to(dtype)
    return ExpressionModel(
        index=idx.gather(1, w.argmax(1, keepdim=True)).squeeze(1),
        neutral=points.to(dtype),
        deltas=deltas,
        deltas_cnk=deltas.permute(2, 1, 0).contiguous(),
        neutral_normals=normals.to(dtype),
        texture_gain=torch.ones(K, dtype=dtype),
    )


@dataclass(frozen=True)
class LandmarkTarget:
    """What the landmark term aims at in one fit: B frames' observations of the K points.

    model: the K points (``landmark_model``); points: (B, K, 2) observed pixels (non-finite:
    not observed); weight: (B, K) >= 0 each landmark's prior weight (confidence x group; 0:
    left out); options: the term's settings (``enabled`` off: the fit runs without the term)
    """

    model: ExpressionModel
    points: Tensor
    weight: Tensor
    options: LandmarkOptions = field(default_factory=LandmarkOptions)

    def __post_init__(self) -> None:
        K = self.model.neutral.shape[0]
        if self.points.dim() != 3 or self.points.shape[1:] != (K, 2):
            raise ExpressionError(f"landmarks: expected points (B, {K}, 2), got {tuple(self.points.shape)}")
        if self.weight.shape != self.points.shape[:2]:
            raise ExpressionError(
                f"landmarks: expected weight {tuple(self.points.shape[:2])}, got {tuple(self.weight.shape)}"
            )

    def repeat(self, S: int) -> LandmarkTarget:
        """Each sample S times in a row (the starts of a multi-start fit)."""
        rep = lambda t: t.repeat_interleave(S, dim=0)  # noqa: E731
        return LandmarkTarget(self.model, rep(self.points), rep(self.weight), self.options)


@dataclass(frozen=True)
class LandmarkRig:
    """A rig's landmarks as the fit uses them: made once per rig and embedding (``of``), then
    ``observe`` turns a frame's ``Landmarks`` into a ``LandmarkTarget``.

    ids: (K,) long the landmark ids of the points; model: the points (``landmark_model``);
    prior: (K,) the group weights (``LandmarkOptions.groups``, ``irises``); options: the term's
    settings
    """

    ids: Tensor
    model: ExpressionModel
    prior: Tensor
    options: LandmarkOptions

    @classmethod
    def of(cls, rig: Rig, embedding: LandmarkEmbedding, options: LandmarkOptions) -> LandmarkRig:
        model = landmark_model(rig, embedding)
        K = model.neutral.shape[0]
        prior = torch.ones(K)
        for name, weight in options.groups.items():
            if name not in embedding.groups:
                continue  # a group this embedding lacks: skipped, as a rig's missing regions
            members = torch.as_tensor(embedding.groups[name], dtype=torch.long)
            if members.numel() and (members.min() < 0 or members.max() >= K):
                raise ExpressionError(f"landmark embedding: group {name!r} indexes outside [0, {K})")
            inside = torch.zeros(K, dtype=torch.bool)
            inside[members] = True  # a group listing a point twice still counts once
            prior = torch.where(inside, prior * float(weight), prior)
        ids = torch.as_tensor(embedding.ids, dtype=torch.long)
        iris = ids >= IRIS_FIRST
        if OTHER_GROUP in options.groups and OTHER_GROUP not in embedding.groups:
            named_ids = np.concatenate([group_ids(g) for g in GROUP_NAMES])
            named = torch.as_tensor(np.isin(embedding.ids, named_ids))
            prior = torch.where(~named & ~iris, prior * float(options.groups[OTHER_GROUP]), prior)
        moves = float(model.deltas[:, iris].norm(dim=-1).amax()) > IRIS_MOVES_M if bool(iris.any()) else False
        if options.irises == "off" or (options.irises == "auto" and not moves):
            prior = torch.where(iris, 0.0, prior)
        return cls(ids, model, prior, options)

    def observe(self, landmarks: Landmarks | None) -> LandmarkTarget | None:
        """One frame's target (B = 1), or None: no landmarks, a face score under
        ``min_presence``, or no landmark with a weight."""
        opt = self.options
        if landmarks is None or not landmarks.presence >= opt.min_presence:
            return None
        dtype = self.model.neutral.dtype
        ids = self.ids.numpy()
        points = torch.as_tensor(landmarks.points[ids], dtype=dtype)
        conf = torch.as_tensor(landmarks.confidence[ids], dtype=dtype)
        ok = torch.isfinite(points).all(-1) & torch.isfinite(conf) & (conf >= opt.min_confidence)
        weight = torch.where(ok, self.prior.to(dtype) * conf.clamp(0.0, 1.0), 0.0)
        if not bool((weight > 0).any()):
            return None
        return LandmarkTarget(self.model, torch.where(ok[:, None], points, 0.0)[None], weight[None], opt)


def robust_weights(error: Tensor, options: LandmarkOptions) -> Tensor:
    """IRLS weights in [0, 1] of reprojection errors ``error`` (pixels, >= 0), any shape
    (``LandmarkOptions.robust``); the hard gate ``outlier_px`` is not applied here."""
    c = options.robust_scale_px
    if options.robust == "geman_mcclure":
        # rho(e) = c^2 e^2 / (2 (c^2 + e^2)): rho'(e) / e
        return (c * c / (c * c + error * error)) ** 2
    if options.robust == "huber":
        return (c / error.clamp_min(1e-12)).clamp(max=1.0)
    return torch.ones_like(error)


@dataclass(frozen=True)
class LandmarkResiduals:
    """The landmarks at one (pose, x): error (B, K, 2) the reprojection residuals ``pi(p) - u``
    (pixels; 0 where not offered); offered: (B, K) bool, a landmark with a prior weight, observed,
    in front of the camera and (unless ``back_facing``) facing it; kept: (B, K) bool, offered
    and within ``outlier_px`` of the offset; offset: (B, 2) the shared offset's robust estimate
    (the median error per axis over the offered landmarks; 0 with ``offset_px`` 0)."""

    error: Tensor
    offered: Tensor
    kept: Tensor
    offset: Tensor


def landmark_residuals(target: LandmarkTarget, view: View) -> LandmarkResiduals:
    """The reprojection residuals of the target's points seen in ``view`` (the view of
    ``target.model``) and which landmarks they gate in (module docstring)."""
    options = target.options
    obs = target.points
    X = view.X
    offered = (target.weight > 0) & torch.isfinite(obs).all(-1) & (X[..., 2] > MIN_DEPTH_M)
    if not options.back_facing:
        offered &= (X * view.n_cam).sum(-1) < 0  # the surface at the point faces the camera
    error = torch.stack((view.u, view.v), -1) - torch.where(offered[..., None], obs, 0.0)
    error = torch.where(offered[..., None], error, 0.0)
    offset = torch.zeros_like(error[:, 0])
    if options.offset_px > 0:
        median = torch.where(offered[..., None], error, math.nan).nanmedian(dim=1).values
        offset = torch.nan_to_num(median, nan=0.0)  # nothing offered: no offset
    centred = error - offset[:, None]
    kept = offered & ((centred * centred).sum(-1) <= options.outlier_px**2)
    return LandmarkResiduals(error, offered, kept, offset)


def landmark_rows(target: LandmarkTarget, view: View, K: Tensor) -> tuple[Rows, LandmarkResiduals]:
    """Two linearised rows per landmark at the view's (pose, x) (module docstring): row 2k is
    landmark k's u, row 2k + 1 its v. view: of ``target.model``; K: (B, 3, 3); the settings
    are ``target.options``."""
    options = target.options
    res = landmark_residuals(target, view)
    X, iz = view.X, view.iz
    B, Kp = iz.shape
    # rows of J_pi, (B, K, 2, 3): d(u)/dX = (fx/z, 0, -fx X/z^2), d(v)/dX = (0, fy/z, -fy Y/z^2)
    fiz = K.diagonal(dim1=1, dim2=2)[:, None, :2] * iz[..., None]  # (B, K, 2): fx/z, fy/z
    J = torch.cat((torch.diag_embed(fiz), (-fiz * X[..., :2] * iz[..., None])[..., None]), -1)
    # r(x') ~= r + d . (moved(x') - moved) = A x' - b
    b = (J * view.moved[:, :, None]).sum(-1) - res.error  # (B, K, 2)
    e = (res.error - res.offset[:, None]).norm(dim=-1)
    w = torch.where(res.kept, target.weight * robust_weights(e, options), 0.0) / options.sigma_px**2
    rows = Rows(
        b.reshape(B, 2 * Kp),
        w[..., None].expand(B, Kp, 2).reshape(B, 2 * Kp),
        J.reshape(B, 2 * Kp, 3),
        X[:, :, None].expand(B, Kp, 2, 3).reshape(B, 2 * Kp, 3),
        _row_points(Kp, X.device),
        model=target.model,
    )
    return rows, res


@functools.lru_cache(maxsize=8)
def _row_points(K: int, device: torch.device) -> Tensor:
    """(2K,) the landmark of each row, u and v rows in turn: 0, 0, 1, 1, ... (never modified:
    the cache shares it)."""
    return torch.arange(K, device=device).repeat_interleave(2)


def offset_normal_equations(kept: list[KeptRows], z: Tensor, precision: float) -> NormalEquations:
    """Normal equations of ``1/2 sum_n w_n (A_n z - b_n + delta_axis(n))^2 + precision / 2
    |delta|^2`` minimised over the offset delta (module docstring) at z (B, P), per sample.
    A landmark's two rows share its weight, so they are kept or rejected together: each
    sample's kept rows still alternate u, v."""
    Hs, gs, cs = [], [], []
    for k, zi in zip(kept, z):
        P = k.A.shape[-1]
        r = k.A @ zi - k.b
        Aw = k.A * k.weight.unsqueeze(-1)
        wr = k.weight * r
        # per axis a (u rows, v rows): s_a = sum_n w_n A_n, t_a = sum_n w_n r_n, 1 / (W_a + lambda)
        s = Aw.view(-1, 2, P).sum(0)  # (2, P)
        t = wr.view(-1, 2).sum(0)  # (2,)
        shrink = 1.0 / (k.weight.view(-1, 2).sum(0) + precision)
        st = s * shrink[:, None]
        # H[p, q] = sum_n A[n, p] w[n] A[n, q] - sum_a s_a[p] s_a[q] / (W_a + lambda)
        H = Aw.mT @ k.A - st.mT @ s
        Hs.append(0.5 * (H + H.mT))  # symmetric to the last bit (the solver checks)
        # g[p] = sum_n A[n, p] w[n] r[n] - sum_a s_a[p] t_a / (W_a + lambda)
        gs.append(wr @ k.A - (shrink * t) @ s)
        cs.append(0.5 * ((wr * r).sum() - (shrink * t * t).sum()))
    return NormalEquations(torch.stack(Hs), torch.stack(gs), torch.stack(cs))


class LandmarkTerm(RowTerm):
    """``E_lmk`` (module docstring) aiming at ``target``: rows and robust weights anew every
    round, the shared offset eliminated (``offset_px`` > 0). ``residuals`` holds the last
    round's gates (``stats``)."""

    name = "landmarks"
    stacks = False  # its rows are on the landmarks' own point model, its offset eliminated

    def __init__(self, target: LandmarkTarget) -> None:
        super().__init__()
        self.target = target
        self.residuals: LandmarkResiduals | None = None

    def rows(self, state: FitState) -> Rows:
        view = View.of(self.target.model, state.pose, state.x, state.images.K)
        rows, self.residuals = landmark_rows(self.target, view, state.images.K)
        return rows

    def normal_equations(self, state: FitState) -> NormalEquations:
        sigma = self.target.options.offset_px
        if sigma <= 0:
            return super().normal_equations(state)
        rows = self.rows(state)
        B = rows.b.shape[0]
        kept = [
            kept_rows(state.model, state.pose.rotation[i], rows, i, state.center[i], state.unknowns.pose)
            for i in range(B)
        ]
        self.remember(kept, rows.weight)
        return offset_normal_equations(kept, state.z, 1.0 / sigma**2)

    def stats(self, pose: Rigid, x: Tensor, K: Tensor) -> tuple[Tensor, Tensor]:
        """At the solution (pose, x (B, m)), with the last round's gates: the RMS reprojection
        error in pixels over the kept landmarks (B,; the shared offset left in: a colour
        misregistration shows here) and the kept share of the offered ones (B,) (NaN where none
        was offered)."""
        B = x.shape[0]
        if self.residuals is None:
            nan = x.new_full((B,), math.nan)
            return nan, nan
        view = View.of(self.target.model, pose, x, K)
        err = torch.stack((view.u, view.v), -1) - torch.nan_to_num(self.target.points)
        kept, offered = self.residuals.kept, self.residuals.offered
        n = kept.sum(-1)
        sq = torch.where(kept, (err * err).sum(-1), 0.0).sum(-1)
        rms = torch.where(n > 0, (sq / n.clamp_min(1)).sqrt(), math.nan)
        share = torch.where(offered.any(-1), n / offered.sum(-1).clamp_min(1), math.nan)
        return rms.to(x.dtype), share.to(x.dtype)
