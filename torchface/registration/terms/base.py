"""The interface every term of the expression fit implements, and what a round shares.

The fit (``torchface.registration.expression``) runs rounds: each round poses the model at the
current (pose, weights), asks every term for its normal equations over the round's unknowns, and
hands them to the box-constrained solver. The unknowns (``Unknowns``) are the m blendshape
weights and, with joint refinement, a 6-column block of the head pose increment (w, tau) about
the face's centroid: ``X' = exp([w]) (X - c) + c + tau`` (``pose_columns``).

A term's normal equations are exact for the round: data terms are linear in the unknowns once
their correspondences (geometry) or linearisation point (texture) are fixed, the prior gives its
Gauss-Newton majorizer, the pose prior is quadratic. So each round solves a sum of quadratics,
expanded about ``z = (x, 0)``.

A data term is a ``RowTerm``: it gives weighted rows ``r = A_x x + A_pose d - b`` with a
camera-frame direction per row (the point-to-plane normal, d I / d X for intensity, a row of the
pinhole Jacobian for a landmark's pixel coordinate) and the model point it belongs to; the
weight columns and the pose columns follow from those, so a new data term writes only its rows,
in one file. A row's point is a vertex of the fit's subsample (``FitState.model``) or of a point
model of the term's own (``Rows.model``: the landmarks' barycentric points on the rig, say),
built the same way as the subsample. Each round the fit stacks the rows of all such terms and
builds their Jacobian and normal equations in one pass, one product per sample for the rows on
the subsample (``stacked_normal_equations``); a term that does more with its rows than their
least squares (``RowTerm.stacks`` False) builds its own.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionOptions
from torchface.registration.view import View
from torchface.solvers.terms import NormalEquations

POSE_COLUMNS = 6
"""The joint pose increment: rotation w (axis-angle, radians), then translation tau (metres)."""


@dataclass(frozen=True)
class Unknowns:
    """The columns of one round's solve: m weights in [0, 1], then (``pose``) the 6 unbounded
    columns of the pose increment."""

    m: int
    pose: bool

    @property
    def size(self) -> int:
        return self.m + (POSE_COLUMNS if self.pose else 0)

    def start(self, x: Tensor) -> Tensor:
        """z = (x, 0): (B, size)."""
        return torch.cat((x, x.new_zeros(x.shape[0], POSE_COLUMNS)), -1) if self.pose else x

    def bounds(self, x: Tensor) -> tuple[Tensor | float, Tensor | float]:
        """(lower, upper) of z for the solver."""
        if not self.pose:
            return 0.0, 1.0
        inf = torch.full((POSE_COLUMNS,), math.inf, dtype=x.dtype, device=x.device)
        return torch.cat((x.new_zeros(self.m), -inf)), torch.cat((x.new_ones(self.m), inf))

    def pad(self, ne: NormalEquations, first: int = 0) -> NormalEquations:
        """Normal equations over columns ``first .. first + P`` placed in the round's ``size``."""
        P = ne.gradient.shape[-1]
        after = self.size - first - P
        if first == 0 and after == 0:
            return ne
        return NormalEquations(
            F.pad(ne.hessian, (first, after, first, after)), F.pad(ne.gradient, (first, after)), ne.cost
        )


@dataclass(frozen=True)
class FitState:
    """One round of the fit, as every term sees it.

    model, images: the rig's subsample and the frame(s); options: the fit's settings, with this
    round's correspondence gate in ``options.max_distance_m``; pose: ``cam_from_head`` (B,) at
    the round's start; x: (B, m) weights; view: the model posed at (pose, x); unknowns: the
    round's columns; center: (B, 3) the pose increment's centre (the face's centroid); moved:
    (B, 6) the pose increments of the earlier rounds, summed; first: the first round of a frame
    (the terms decide their gates there); initial: x is no previous solution (start, recovery).
    """

    model: ExpressionModel
    images: FrameImages
    options: ExpressionOptions
    pose: Rigid
    x: Tensor
    view: View
    unknowns: Unknowns
    center: Tensor
    moved: Tensor
    first: bool
    initial: bool

    @cached_property
    def z(self) -> Tensor:
        """The round's unknowns at its start, (x, 0): (B, size); every term expands about it."""
        return self.unknowns.start(self.x)


class FitTerm(ABC):
    """One piece of the fit's energy (module docstring). Made once per fit call; it may keep
    what it decides in a frame's first round (a visibility gate, a shading) for the later ones."""

    name: str = "term"

    @abstractmethod
    def normal_equations(self, state: FitState) -> NormalEquations:
        """H (B, P, P), g (B, P), cost (B,) over ``state.unknowns`` at ``state.z``."""


@dataclass(frozen=True)
class Rows:
    """A data term's weighted rows for one round, each of one vertex: to first order in its vertex's
    move ``dX_n`` from the round's (pose, x), row n's residual changes by ``d_n . dX_n``.

    b: (B, N); weight: (B, N) >= 0 (0: a rejected row); directions: (B, N, 3) ``d r / d X`` of
    each row's vertex, camera frame; points: (B, N, 3) those vertices, camera frame;
    vertices: (N,) the rows' positions in the model (None: row n is vertex n; several rows may
    share a vertex); model: the point model the rows' vertices belong to (None: the fit's
    subsample, ``FitState.model``).

    The Jacobian in the weights follows: ``A[n, k] = (R^T d_n) . delta_k,v(n)`` (a weight moves
    vertex v by ``R delta_kv``), and so do the pose columns (``pose_columns``); ``b`` is given
    at the round's x, i.e. ``r = A x' - b`` in the weights x'.
    """

    b: Tensor
    weight: Tensor
    directions: Tensor
    points: Tensor
    vertices: Tensor | None = None
    model: ExpressionModel | None = None


@dataclass(frozen=True)
class KeptRows:
    """One sample's accepted rows (weight > 0) with their Jacobian: A (K, P) over the round's
    unknowns, b (K,), weight (K,); source (K,) long: their positions among the rows offered
    (ascending; the stack's rows when several terms share the product)."""

    A: Tensor
    b: Tensor
    weight: Tensor
    source: Tensor | None = None


class RowTerm(FitTerm):
    """A data term given by rows (``Rows``): the Jacobian, the pose columns and the normal
    equations follow, over the accepted rows only (a rejected row adds nothing; at a tracker's
    sizes most of a head's vertices face away or miss the depth). ``last`` holds the last
    round's accepted rows per sample (with ``span``, this term's share of them when its rows
    were stacked with other terms'), for the statistics at the solution (``rms``)."""

    stacks: bool = True
    """The term's normal equations are its rows' own: the fit stacks its rows with the other
    such terms' rows on the fit's subsample and builds all of them in one product per round
    (``stacked_normal_equations``; rows on a point model of their own get a product of their
    own). A term that does more with its rows (the landmarks' offset elimination) says False
    and builds its own."""

    def __init__(self) -> None:
        self.last: list[KeptRows] | None = None
        self.span: tuple[int, int] | None = None  # this term's rows in ``last``'s sources
        self._weight: Tensor | None = None  # the last round's row weights (B, N)

    @abstractmethod
    def rows(self, state: FitState) -> Rows:
        """This round's rows at ``state``."""

    def normal_equations(self, state: FitState) -> NormalEquations:
        return stacked_normal_equations([self], state)

    def remember(self, kept: list[KeptRows], weight: Tensor, span: tuple[int, int] | None = None) -> None:
        """Keep a round's accepted rows (``kept``), the term's row weights (B, N) and its rows'
        positions ``span`` (first, end) among the sources of ``kept`` (None: all of them)."""
        self.last, self._weight, self.span = kept, weight, span

    @property
    def accepted(self) -> Tensor | None:
        """The share of the last round's rows accepted, (B,) (None before a round)."""
        return None if self._weight is None else (self._weight > 0).float().mean(-1)

    def rms(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """At weights x (B, m), with the last round's rows: the RMS of the unweighted residuals
        over the accepted rows (B,) and the fraction of rows accepted (B,)."""
        accepted = self.accepted
        if self.last is None or accepted is None:
            nan = x.new_full((x.shape[0],), math.nan)
            return nan, nan
        m = x.shape[-1]
        rms = []
        for k, xi in zip(self.last, x):
            A, b = k.A, k.b
            if self.span is not None and k.source is not None:
                # the sources ascend: this term's kept rows are one run of the stack's
                first, end = torch.searchsorted(k.source, k.source.new_tensor(self.span)).tolist()
                A, b = A[first:end], b[first:end]
            r = A[:, :m] @ xi - b
            rms.append(((r * r).sum() / max(r.numel(), 1)).sqrt())
        return torch.stack(rms), accepted


def stack_rows(rows: Sequence[Rows]) -> Rows:
    """Several terms' rows on the fit's subsample as one ``Rows``, in order (each term's rows
    keep their vertices: ``vertices`` is given whenever more than one term is stacked)."""
    if len(rows) == 1:
        return rows[0]
    if any(r.model is not None for r in rows):
        raise TorchfaceError("stack_rows: rows on a point model of their own cannot be stacked")

    def vertices(r: Rows) -> Tensor:
        return r.vertices if r.vertices is not None else torch.arange(r.b.shape[-1], device=r.b.device)

    return Rows(
        torch.cat([r.b for r in rows], 1),
        torch.cat([r.weight for r in rows], 1),
        torch.cat([r.directions for r in rows], 1),
        torch.cat([r.points for r in rows], 1),
        torch.cat([vertices(r) for r in rows]),
    )


def stacked_normal_equations(terms: Sequence[RowTerm], state: FitState) -> NormalEquations:
    """The summed normal equations of row terms (``RowTerm.stacks``) in one pass: the rows on
    the fit's subsample stacked, one Jacobian of their accepted rows and one product per sample
    (``row_normal_equations``); a term whose rows are on a point model of its own
    (``Rows.model``) gets a product of its own, added. Each term remembers its share of the
    rows (``RowTerm.rms``)."""
    rows = [t.rows(state) for t in terms]
    shared = [(t, r) for t, r in zip(terms, rows) if r.model is None]
    groups = [shared] if shared else []
    groups += [[(t, r)] for t, r in zip(terms, rows) if r.model is not None]
    total: NormalEquations | None = None
    for group in groups:
        stack = stack_rows([r for _, r in group])
        kept = [
            kept_rows(state.model, state.pose.rotation[i], stack, i, state.center[i], state.unknowns.pose)
            for i in range(stack.b.shape[0])
        ]
        first = 0
        for t, r in group:
            end = first + r.b.shape[-1]
            t.remember(kept, r.weight, None if len(group) == 1 else (first, end))
            first = end
        ne = row_normal_equations(kept, state.z)
        total = ne if total is None else total + ne
    if total is None:
        raise TorchfaceError("stacked_normal_equations: no term given")
    return total


def kept_rows(model: ExpressionModel, R: Tensor, rows: Rows, i: int, center: Tensor, pose: bool) -> KeptRows:
    """Sample i's accepted rows with their Jacobian (``Rows``): model the fit's (``rows.model``
    takes its place when given), R (3, 3) the sample's rotation, center (3,) the pose
    increment's centre, pose: with the 6 pose columns."""
    model = rows.model if rows.model is not None else model
    keep = (rows.weight[i] > 0).nonzero().squeeze(-1)
    d = rows.directions[i].index_select(0, keep)
    vertices = keep if rows.vertices is None else rows.vertices.index_select(0, keep)
    A = model.rows(d @ R, vertices)  # d @ R = R^T d as row vectors
    if pose:
        A = torch.cat((A, pose_columns(rows.points[i].index_select(0, keep), center, d)), -1)
    return KeptRows(A, rows.b[i].index_select(0, keep), rows.weight[i].index_select(0, keep), keep)


def row_normal_equations(kept: list[KeptRows], z: Tensor) -> NormalEquations:
    """Normal equations of ``1/2 sum_n w_n (A_n z - b_n)^2`` at z (B, P), per sample (B is 1
    while tracking; each sample's rows are arrays of their own, so that a batch gives the
    per-sample results bit for bit)."""
    Hs, gs, cs = [], [], []
    for k, zi in zip(kept, z):
        r = k.A @ zi - k.b
        Aw = k.A * k.weight.unsqueeze(-1)
        # H[p, q] = sum_n A[n, p] w[n] A[n, q]; g[p] = sum_n A[n, p] w[n] r[n]
        H = Aw.mT @ k.A
        Hs.append(0.5 * (H + H.mT))  # symmetric to the last bit (the solver checks)
        gs.append(r @ Aw)
        cs.append(0.5 * (r * r * k.weight).sum())
    return NormalEquations(torch.stack(Hs), torch.stack(gs), torch.stack(cs))


def jacobian(model: ExpressionModel, pose: Rigid, rows: Rows) -> Tensor:
    """The dense Jacobian of every row (accepted or not) in the weights: (B, N, m) (for tests
    and diagnostics; the fit builds only the accepted rows). ``rows.model`` replaces ``model``
    when given."""
    model = rows.model if rows.model is not None else model
    d = rows.directions @ pose.rotation  # R^T d
    return torch.stack([model.rows(d[i], rows.vertices) for i in range(d.shape[0])])


def pose_columns(X: Tensor, center: Tensor, directions: Tensor) -> Tensor:
    """Jacobian columns of rows ``r = d . (exp([w]) (X - c) + c + tau - q)`` in the pose
    increment (w, tau) at 0: (..., N, 6) = ((X - c) x d, d).

    X: (..., N, 3) posed vertices, camera frame; center: (..., 3) the rotation's centre c (the
    face's centroid: keeps rotation and translation apart); directions: (..., N, 3) the rows'
    camera-frame directions d (data normals for point-to-plane, d I / d X for texture).
    """
    # d/dw of d . (w x a) = (a x d) . w, the cross product written out (torch.linalg.cross costs
    # several times more at these sizes)
    a = X - center.unsqueeze(-2)
    ax, ay, az = a.unbind(-1)
    dx, dy, dz = directions.unbind(-1)
    return torch.stack((ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx, dx, dy, dz), dim=-1)
