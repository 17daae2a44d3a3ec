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
camera-frame direction per row (the point-to-plane normal, d I / d X for intensity); the pose
columns follow from those directions, so a new data term writes only its rows, in one file.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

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

    @property
    def z(self) -> Tensor:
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
    """A data term's weighted rows for one round (``r = A_x x + A_pose d - b``).

    A: (B, N, m) d r / d x; b: (B, N); weight: (B, N) >= 0 (0: a rejected row);
    directions: (B, N, 3) camera-frame direction of each row's dependence on its vertex,
    ``d r / d X``; points: (B, N, 3) those vertices, camera frame.
    """

    A: Tensor
    b: Tensor
    weight: Tensor
    directions: Tensor
    points: Tensor


class RowTerm(FitTerm):
    """A data term given by rows (``Rows``): the pose columns and the normal equations follow.
    ``last`` holds the last round's rows for the statistics at the solution (``rms``)."""

    def __init__(self) -> None:
        self.last: Rows | None = None

    @abstractmethod
    def rows(self, state: FitState) -> Rows:
        """This round's rows at ``state``."""

    def normal_equations(self, state: FitState) -> NormalEquations:
        rows = self.last = self.rows(state)
        A = rows.A
        if state.unknowns.pose:
            A = torch.cat((A, pose_columns(rows.points, state.center, rows.directions)), -1)
        return row_normal_equations(A, rows.b, rows.weight, state.z)

    def rms(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """At weights x (B, m), with the last round's rows: the RMS of the unweighted residuals
        over the accepted rows (B,) and the fraction of rows accepted (B,)."""
        if self.last is None:
            nan = x.new_full((x.shape[0],), math.nan)
            return nan, nan
        A, b, w = self.last.A, self.last.b, self.last.weight
        ok = w > 0
        r = torch.where(ok, (A @ x.unsqueeze(-1)).squeeze(-1) - b, 0.0)
        return ((r * r).sum(-1) / ok.sum(-1).clamp_min(1)).sqrt(), ok.float().mean(-1)


def row_normal_equations(A: Tensor, b: Tensor, w: Tensor, z: Tensor) -> NormalEquations:
    """Normal equations of ``1/2 sum_n w_n (A_n z - b_n)^2`` at z: A (B, N, P), b, w (B, N), z
    (B, P). Per sample (B is 1 while tracking), so that a batch gives the per-sample results bit
    for bit; rejected rows (w = 0) add exact zeros."""
    Hs, gs, cs = [], [], []
    for i in range(z.shape[0]):
        Ai, wi = sample_of(A, i), w[i]
        r = Ai @ z[i] - b[i]
        Aw = Ai * wi.unsqueeze(-1)
        # H[p, q] = sum_n A[n, p] w[n] A[n, q]; g[p] = sum_n A[n, p] w[n] r[n]
        H = Aw.mT @ Ai
        Hs.append(0.5 * (H + H.mT))  # symmetric to the last bit (the solver checks)
        gs.append(r @ Aw)
        cs.append(0.5 * (r * r * wi).sum())
    return NormalEquations(torch.stack(Hs), torch.stack(gs), torch.stack(cs))


def pose_columns(X: Tensor, center: Tensor, directions: Tensor) -> Tensor:
    """Jacobian columns of rows ``r = d . (exp([w]) (X - c) + c + tau - q)`` in the pose
    increment (w, tau) at 0: (B, N, 6) = ((X - c) x d, d).

    X: (B, N, 3) posed vertices, camera frame; center: (B, 3) the rotation's centre c (the
    face's centroid: keeps rotation and translation apart); directions: (B, N, 3) the rows'
    camera-frame directions d (data normals for point-to-plane, d I / d X for texture).
    """
    # d/dw of d . (w x a) = (a x d) . w, the cross product written out (torch.linalg.cross costs
    # several times more at these sizes)
    a = X - center.unsqueeze(1)
    ax, ay, az = a.unbind(-1)
    dx, dy, dz = directions.unbind(-1)
    return torch.stack((ay * dz - az * dy, az * dx - ax * dz, ax * dy - ay * dx, dx, dy, dz), dim=-1)


def sample_of(t: Tensor, i: int) -> Tensor:
    """``t[i]`` in memory of its own: BLAS results can depend on where an operand starts in
    memory, and a batch's sample i > 0 starts mid-buffer; a copy starts where a lone sample's
    array does, so that a batch gives the per-sample results bit for bit (no copy for B = 1)."""
    return t[0] if t.shape[0] == 1 else t[i].clone()
