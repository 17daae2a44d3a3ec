"""Terms of least-squares energies, in the two forms the solvers consume.

A term is one piece of an energy ``E(x)`` over a batch of B independent problems with P unknowns
each, ``x: (B, P)``. Row independence is part of the contract: ``E[b]`` (and every residual of
sample b) depends on ``x[b]`` only, so a batch solves exactly like a loop over its samples.

- Every term gives its *normal equations* at x (``Term.normal_equations``): the Gauss-Newton
  Hessian ``H (B, P, P)``, the gradient ``g = dE/dx (B, P)`` and ``cost = E(x) (B,)``. The solver
  sums these over terms, so a term that only knows H and g (a quadratic prior, the MPPCA
  majorizer) plugs in like any other.
- A ``ResidualTerm`` is ``E(x) = 1/2 sum_n w_n r_n(x)^2``. It gives its residuals ``r (B, N)``
  and Jacobian ``J = dr/dx (B, N, P)`` (``linearize``); its normal equations ``H = J^T W J``,
  ``g = J^T W r`` follow.

Weights ``w`` are a float or a tensor broadcastable to ``(B, N)`` (one weight per residual, e.g.
``1 / sigma^2`` or 0 for a rejected correspondence); they multiply squared residuals.

Jacobians: ``AutogradTerm`` gets them from ``torch.func`` forward mode (the generic path and the
reference); hand-written terms (``LinearTerm`` here, the geometry and texture terms elsewhere)
are tested against it in float64.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.errors import ShapeError, TorchfaceError, check_shape

Weight = float | Tensor


@dataclass(frozen=True)
class NormalEquations:
    """Gauss-Newton normal equations of an energy at one point.

    hessian: (B, P, P) symmetric positive semi-definite (J^T W J for residual terms)
    gradient: (B, P) dE/dx
    cost: (B,) E(x)
    """

    hessian: Tensor
    gradient: Tensor
    cost: Tensor

    def __add__(self, other: NormalEquations) -> NormalEquations:
        return NormalEquations(
            self.hessian + other.hessian, self.gradient + other.gradient, self.cost + other.cost
        )

    def scaled(self, weight: float) -> NormalEquations:
        return NormalEquations(self.hessian * weight, self.gradient * weight, self.cost * weight)

    def where(self, mask: Tensor, other: NormalEquations) -> NormalEquations:
        """Per sample: ``self`` where ``mask (B,)`` is true, else ``other``."""
        return NormalEquations(
            torch.where(mask[:, None, None], self.hessian, other.hessian),
            torch.where(mask[:, None], self.gradient, other.gradient),
            torch.where(mask, self.cost, other.cost),
        )


@dataclass(frozen=True)
class Linearization:
    """Residuals and their Jacobian at one point.

    residuals: (B, N)
    jacobian: (B, N, P), jacobian[b, n, p] = d residuals[b, n] / d x[b, p]
    """

    residuals: Tensor
    jacobian: Tensor


class Term(ABC):
    """Anything that gives normal equations and a cost for x (B, P)."""

    @abstractmethod
    def normal_equations(self, x: Tensor) -> NormalEquations:
        """H (B, P, P), g (B, P) and cost (B,) at x (B, P)."""

    @abstractmethod
    def cost(self, x: Tensor) -> Tensor:
        """E(x): (B,) for x (B, P)."""

    def as_quadratic(self) -> QuadraticTerm | None:
        """The term as one ``QuadraticTerm`` when its energy is exactly quadratic in x (its
        Hessian constant, its normal equations exact everywhere), else None. The solver then
        evaluates it in closed form, with no call back into the term per iteration."""
        return None


class ResidualTerm(Term):
    """``E(x) = 1/2 sum_n w_n r_n(x)^2``: subclasses give residuals and their Jacobian."""

    def __init__(self, weight: Weight = 1.0) -> None:
        if isinstance(weight, Tensor):
            if bool((weight < 0).any()):
                raise TorchfaceError("residual weights must be >= 0")
        elif weight < 0:
            raise TorchfaceError(f"weight must be >= 0, got {weight}")
        self.weight = weight

    @abstractmethod
    def residuals(self, x: Tensor) -> Tensor:
        """r (B, N) at x (B, P)."""

    @abstractmethod
    def linearize(self, x: Tensor) -> Linearization:
        """r (B, N) and J (B, N, P) at x (B, P)."""

    def cost(self, x: Tensor) -> Tensor:
        r = self.residuals(x)
        return 0.5 * (self.weight * r * r).sum(-1)

    def normal_equations(self, x: Tensor) -> NormalEquations:
        lin = self.linearize(x)
        return gauss_newton_system(lin.residuals, lin.jacobian, self.weight)


def gauss_newton_system(r: Tensor, J: Tensor, weight: Weight = 1.0) -> NormalEquations:
    """Normal equations of ``1/2 sum_n w_n r_n^2`` from r (B, N), J (B, N, P), w (float or (B, N))."""
    if isinstance(weight, Tensor):
        wr = weight * r
        Jw = J * weight.expand_as(r).unsqueeze(-1)
        # H[b, p, q] = sum_n w[b, n] J[b, n, p] J[b, n, q]
        H = Jw.mT @ J
    else:
        wr = weight * r
        H = weight * (J.mT @ J)
    # g[b, p] = sum_n w[b, n] r[b, n] J[b, n, p]  (row vector times J: torch's fast batched layout)
    g = (wr.unsqueeze(-2) @ J).squeeze(-2)
    return NormalEquations(H, g, 0.5 * (wr * r).sum(-1))


class AutogradTerm(ResidualTerm):
    """A residual function with Jacobians from ``torch.func`` forward mode: the reference path.

    fn: x (B, P) -> r (B, N), row-wise (r[b] depends on x[b] only) and composable with
        ``torch.func`` (no in-place ops on x, no ``.item()``).
    weight: float or (B, N)/(N,) per-residual weights.

    The Jacobian is P forward-mode products with the tangent e_p applied to every sample at once
    (``vmap`` over ``jvp``, which is what ``torch.func.jacfwd`` does per sample): row independence
    makes column p of J[b] the b-th row of that product, so the cost is P, not B * P, products.

    Speed trap: under ``vmap`` a product of the tangent with a large *per-sample* matrix
    (B, N, P) is expanded P-fold (gigabytes at tracking size, seconds per call). Keep the big
    arrays shared by the batch inside ``fn`` (the blendshape basis), apply per-sample data
    elementwise (normals, rotations, targets), or hand-write the term.
    """

    def __init__(self, fn: Callable[[Tensor], Tensor], weight: Weight = 1.0) -> None:
        super().__init__(weight)
        self.fn = fn

    def residuals(self, x: Tensor) -> Tensor:
        return self.fn(x)

    def linearize(self, x: Tensor) -> Linearization:
        P = x.shape[-1]
        eye = torch.eye(P, dtype=x.dtype, device=x.device)
        tangents = eye.unsqueeze(1).expand(P, *x.shape)  # tangents[p, b, :] = e_p

        def column(t: Tensor) -> tuple[Tensor, Tensor]:
            out = torch.func.jvp(self.fn, (x,), (t,))
            return out[0], out[1]

        # out_dims None: r does not depend on the tangent, so it comes back once
        r, cols = torch.func.vmap(column, out_dims=(None, 0))(tangents)  # type: ignore[arg-type]
        # cols[p, b, n] = d r[b, n] / d x[b, p]
        return Linearization(r, cols.permute(1, 2, 0))


class LinearTerm(ResidualTerm):
    """``r = A x - b``: regularisers, fixed-correspondence geometry, tests.

    A: (N, P) shared by the batch, or (B, N, P) per sample
    b: (N,) or (B, N)
    weight: float or (N,)/(B, N) per-residual weights

    ``H = A^T W A`` does not depend on x: it is computed on first use and kept, so each later
    call costs one product with A for r and one with A^T for g.
    """

    def __init__(self, A: Tensor, b: Tensor, weight: Weight = 1.0) -> None:
        super().__init__(weight)
        if A.ndim not in (2, 3):
            raise ShapeError(f"A: expected shape (N, P) or (B, N, P), got {tuple(A.shape)}")
        if b.shape[-1] != A.shape[-2] or b.ndim not in (1, 2):
            raise ShapeError(f"b: expected shape (N={A.shape[-2]},) or (B, N), got {tuple(b.shape)}")
        self.A = A
        self.b = b
        self._hessian: Tensor | None = None

    def residuals(self, x: Tensor) -> Tensor:
        # r[b, n] = sum_p A[(b,) n, p] x[b, p] - b[(b,) n]
        if self.A.ndim == 2:
            return x @ self.A.mT - self.b
        # row vector times A^T: batched matrix-vector products are several times slower on CPU
        return (x.unsqueeze(-2) @ self.A.mT).squeeze(-2) - self.b

    def linearize(self, x: Tensor) -> Linearization:
        J = self.A if self.A.ndim == 3 else self.A.expand(x.shape[0], *self.A.shape)
        return Linearization(self.residuals(x), J)

    def hessian(self) -> Tensor:
        """A^T W A: (P, P) or (B, P, P)."""
        if self._hessian is None:
            w = self.weight
            if isinstance(w, Tensor):
                # H[(b,) p, q] = sum_n A[(b,) n, p] w[(b,) n] A[(b,) n, q]
                self._hessian = (self.A * w.unsqueeze(-1)).mT @ self.A
            else:
                self._hessian = w * (self.A.mT @ self.A)
        return self._hessian

    def normal_equations(self, x: Tensor) -> NormalEquations:
        r = self.residuals(x)
        wr = self.weight * r
        # g[b, p] = sum_n w[b, n] r[b, n] A[(b,) n, p]
        g = wr @ self.A if self.A.ndim == 2 else (wr.unsqueeze(-2) @ self.A).squeeze(-2)
        H = self.hessian()
        return NormalEquations(H.expand(x.shape[0], *H.shape[-2:]), g, 0.5 * (wr * r).sum(-1))


class QuadraticTerm(Term):
    """An energy already in normal form: ``E(x) = 1/2 d^T H d + g^T d + c`` with ``d = x - center``.

    H: (P, P) or (B, P, P), symmetric positive semi-definite
    g: (P,) or (B, P), gradient at ``center`` (default 0)
    c: float or (B,), energy at ``center`` (default 0)
    center: (P,) or (B, P) expansion point (default 0); expanding about a point near the
        solution keeps float32 costs free of cancellation.
    symmetric: the caller vouches that H is symmetric (an H derived from checked ones: the
        same energy about another point, a weighted sum): the check is skipped. Left False, H
        is checked (exactly first, then to float32 round-off).
    """

    def __init__(
        self,
        H: Tensor,
        g: Tensor | None = None,
        c: Weight = 0.0,
        center: Tensor | None = None,
        *,
        symmetric: bool = False,
    ) -> None:
        if H.ndim not in (2, 3) or H.shape[-1] != H.shape[-2]:
            raise ShapeError(f"H: expected shape (P, P) or (B, P, P), got {tuple(H.shape)}")
        P = H.shape[-1]
        for name, v in (("g", g), ("center", center)):
            if v is not None and (v.ndim not in (1, 2) or v.shape[-1] != P):
                raise ShapeError(f"{name}: expected shape (P={P},) or (B, P), got {tuple(v.shape)}")
        # exact symmetry first: the normal equations of rows are symmetric by construction
        if (
            not symmetric
            and not torch.equal(H, H.mT)
            and not torch.allclose(H, H.mT, rtol=1e-5, atol=1e-8 * float(H.abs().max().clamp_min(1e-30)))
        ):
            raise TorchfaceError("QuadraticTerm: H must be symmetric")
        self.H = H
        self.g = g
        self.c = c
        self.center = center

    def _d(self, x: Tensor) -> Tensor:
        return x if self.center is None else x - self.center

    def as_quadratic(self) -> QuadraticTerm:
        return self

    def about(self, center: Tensor | None) -> QuadraticTerm:
        """The same energy expanded about ``center`` (None: 0): with ``e = center - c_old``,
        ``E = 1/2 d^T H d + (H e + g)^T d + 1/2 e^T H e + g^T e + c``."""
        if center is self.center:
            return self
        P = self.H.shape[-1]
        zero = self.H.new_zeros(P)
        e = (zero if center is None else center) - (zero if self.center is None else self.center)
        He = (self.H @ e.unsqueeze(-1)).squeeze(-1) if self.H.ndim == 3 else e @ self.H
        g = He if self.g is None else He + self.g
        c = 0.5 * (e * He).sum(-1) + self.c
        if self.g is not None:
            c = c + (self.g * e).sum(-1)
        return QuadraticTerm(self.H, g, c, center=center, symmetric=True)

    def cost(self, x: Tensor) -> Tensor:
        d = self._d(x)
        Hd = (self.H @ d.unsqueeze(-1)).squeeze(-1) if self.H.ndim == 3 else d @ self.H
        e = 0.5 * (d * Hd).sum(-1) + self.c
        return e if self.g is None else e + (self.g * d).sum(-1)

    def normal_equations(self, x: Tensor) -> NormalEquations:
        d = self._d(x)
        # Hd[b, p] = sum_q H[(b,) p, q] d[b, q]  (H symmetric)
        Hd = (self.H @ d.unsqueeze(-1)).squeeze(-1) if self.H.ndim == 3 else d @ self.H
        grad = Hd if self.g is None else Hd + self.g
        cost = 0.5 * (d * Hd).sum(-1) + self.c
        if self.g is not None:
            cost = cost + (self.g * d).sum(-1)
        B, P = x.shape
        return NormalEquations(self.H.expand(B, P, P), grad, cost.expand(B))


class TermSum(Term):
    """``E(x) = sum_k weight_k E_k(x)``; the solver sums the terms' normal equations."""

    def __init__(self, terms: Sequence[Term], weights: Sequence[float] | None = None) -> None:
        if not terms:
            raise TorchfaceError("TermSum needs at least one term")
        weights = [1.0] * len(terms) if weights is None else list(weights)
        if len(weights) != len(terms):
            raise TorchfaceError(f"TermSum: {len(terms)} terms but {len(weights)} weights")
        if any(w < 0 for w in weights):
            raise TorchfaceError(f"TermSum: weights must be >= 0, got {weights}")
        self.terms = list(terms)
        self.weights = weights

    def normal_equations(self, x: Tensor) -> NormalEquations:
        parts = [
            ne if w == 1.0 else ne.scaled(w)
            for ne, w in ((t.normal_equations(x), w) for t, w in zip(self.terms, self.weights))
        ]
        total = parts[0]
        for ne in parts[1:]:
            total = total + ne
        return total

    def cost(self, x: Tensor) -> Tensor:
        return sum((w * t.cost(x) for t, w in zip(self.terms, self.weights)), x.new_zeros(x.shape[0]))

    def as_quadratic(self) -> QuadraticTerm | None:
        """The weighted sum as one quadratic when every term is one (expanded about the first
        term's centre)."""
        quads = [t.as_quadratic() for t in self.terms]
        if any(q is None for q in quads):
            return None
        first = quads[0]
        assert first is not None
        H, g, c = None, None, None
        for q, w in zip(quads, self.weights):
            assert q is not None
            q = q.about(first.center)
            Hq, gq, cq = w * q.H, None if q.g is None else w * q.g, w * q.c
            H = Hq if H is None else H + Hq
            g = gq if g is None else (g if gq is None else g + gq)
            c = cq if c is None else c + cq
        assert H is not None and c is not None
        # a weighted sum of checked symmetric matrices is symmetric
        return QuadraticTerm(H, g, c, center=first.center, symmetric=True)


def check_normal_equations(ne: NormalEquations, x: Tensor, who: str = "term") -> None:
    """Raise ``ShapeError`` naming ``who`` unless ``ne`` fits x (B, P)."""
    B, P = x.shape
    check_shape(f"{who} hessian", ne.hessian, (B, P, P))
    check_shape(f"{who} gradient", ne.gradient, (B, P))
    check_shape(f"{who} cost", ne.cost, (B,))
