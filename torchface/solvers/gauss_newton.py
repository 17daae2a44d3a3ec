"""Box-constrained Gauss-Newton / Levenberg-Marquardt over a batch of independent problems.

Minimise ``E(x) = sum_k E_k(x)`` subject to ``lower <= x <= upper`` (blendshape weights: 0 and 1)
for B problems at once, x: (B, P). Bounds are treated properly, not by clamping after an
unconstrained step:

1. Active set: a variable at a bound whose gradient pushes it outward is held fixed; its row and
   column leave the system.
2. The reduced, Levenberg-Marquardt-damped system ``(H_F + lam D_F) d_F = -g_F`` over the free
   variables F (D = diag H) is solved by a Cholesky factorisation per sample (the linear solver
   is passed in); a sample whose matrix is not positive definite retries with more damping.
3. The step is projected onto the box, ``x_t = clip(x + d)``, and accepted per sample by the gain
   ratio ``rho = (E(x) - E(x_t)) / (m(0) - m(x_t - x))`` of the Gauss-Newton model m along the
   projected step; the damping follows Nielsen's rule (shrink on good steps, double on rejects).

Every iterate and every trial point lies inside the box. Each sample keeps its own damping,
acceptance and convergence; a converged sample stops changing (and stops being solved for) while
the others go on, and the arithmetic is per sample, so a batch gives the results of a loop over
its samples.

Convergence of sample b (any of): projected gradient ``max |pg| <= gtol``; the model decrease of
the reduced step ``<= ftol * E`` (or an accepted step decreased E by at most ``ftol * E``) while
the damping is Gauss-Newton-like (lam <= 1); the projected step ``|dx| <= xtol (xtol + |x|)``.

One evaluation of the terms' normal equations per iteration (at the trial point: if accepted it
is the next linearisation), plus a (P_F, P_F) Cholesky factorisation and solve per sample.

Implementation: the terms are torch and batched (``Term.normal_equations`` sees x (B, P) as a
tensor of x0's dtype and device, once per iteration for the whole batch); the iteration's own
work runs per sample in numpy float64 ((P,) vectors, Python floats for the scalars, LAPACK for
the Cholesky solve). At a tracker's sizes (P ~ 60, B = 1) torch's per-operation dispatch would
cost far more than the arithmetic. Trial points are rounded to x0's dtype before they are
evaluated, so every iterate is exactly a point the terms saw, and the results come back as
tensors of x0's dtype and device. An energy that is exactly quadratic (``Term.as_quadratic``: a
``QuadraticTerm``, or a sum of them such as the expression fit's terms of one round) is
evaluated in closed form in numpy: the same energy, in float64, with no call into the terms
per iteration.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray
from scipy.linalg.lapack import dposv
from torch import Tensor

from torchface.errors import ShapeError, TorchfaceError
from torchface.solvers.terms import QuadraticTerm, Term, TermSum, check_normal_equations

Array = NDArray[np.float64]

LinearSolver = Callable[[Array, Array], "Array | None"]
"""``(A (n, n) symmetric float64, b (n,)) -> x (n,)``, or None where A is not positive definite.

A and b are the solver's scratch copies (A may be overwritten); n is the number of free variables."""

# default tolerances by dtype: (ftol, xtol, gtol)
DEFAULT_TOLERANCES = {
    torch.float32: (1e-6, 1e-6, 1e-6),
    torch.float64: (1e-12, 1e-10, 1e-10),
}
_MAX_DAMPING = 1e16  # a sample whose damping passes this has stalled
_RESTART_DAMPING = 1e-6  # damping after a rejected Gauss-Newton (lam = 0) step
_MIN_GAIN = 1e-4  # accept a step when the gain ratio exceeds this
_RESOLUTION = 16.0  # cost changes below this many ulps of the cost are rounding noise
_TINY = float(np.finfo(np.float64).tiny)
_NUMPY_DTYPES: dict[torch.dtype, type[np.floating]] = {torch.float32: np.float32, torch.float64: np.float64}


@dataclass(frozen=True)
class SolveResult:
    """Outcome of ``solve_box``, per sample (tensors of x0's dtype and device).

    x: (B, P) solution, inside the box
    cost: (B,) energy at x
    iterations: (B,) long, linear solves made before the sample converged or the loop ended
    converged: (B,) bool
    active: (B, P) bool, at a bound with the gradient pushing outward (held at the solution)
    gradient_norm: (B,) max |projected gradient| at x
    """

    x: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    active: Tensor
    gradient_norm: Tensor


@dataclass(frozen=True)
class Iterate:
    """What a ``solve_box`` callback sees after each iteration (whole batch, x0's dtype).

    x: (B, P) iterate after this iteration's accept/reject
    trial: (B, P) the projected point tried this iteration (equal to x for finished samples)
    cost: (B,) energy at x
    accepted: (B,) bool, the trial was taken
    damping: (B,) Levenberg-Marquardt lam for the next iteration
    done: (B,) bool, converged or stalled (frozen from now on)
    """

    iteration: int
    x: Tensor
    trial: Tensor
    cost: Tensor
    accepted: Tensor
    damping: Tensor
    done: Tensor


def cholesky_solver(A: Array, b: Array) -> Array | None:
    """Solve ``A x = b`` (A (n, n) symmetric, lower triangle used) by LAPACK Cholesky.

    returns x (n,), or None when A is not positive definite (or the solution is not finite).
    A is overwritten.
    """
    # A.T is Fortran-ordered (no copy for LAPACK); its upper triangle is A's lower one
    _, x, info = dposv(A.T, b, lower=0, overwrite_a=1)
    return x if info == 0 and np.isfinite(x).all() else None


def active_set(x: Tensor, g: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """(B, P) bool: variables at a bound whose gradient g pushes them outward."""
    return ((x <= lower) & (g > 0)) | ((x >= upper) & (g < 0))


def projected_gradient(x: Tensor, g: Tensor, lower: Tensor, upper: Tensor) -> Tensor:
    """(B, P): the gradient with the components of held variables zeroed (0 at a KKT point)."""
    return torch.where(active_set(x, g, lower, upper), 0.0, g)


def reduced_step(
    H: Array,
    g: Array,
    held: NDArray[np.bool_],
    lam: float,
    linear_solver: LinearSolver = cholesky_solver,
    retries: int = 8,
) -> tuple[Array, float]:
    """Damped Gauss-Newton step of one sample with the ``held`` variables fixed (float64 numpy).

    H (P, P), g (P,), held (P,) bool. Solves ``(H_F + lam D_F) d_F = -g_F`` over the free
    variables F with D = diag(H) (floored); d = 0 on held variables. A matrix that is not
    positive definite retries with 10x the damping (at least 1e-6); one that never is gives a
    scaled gradient step.
    returns: d (P,) and the damping actually used
    """
    free = (~held).nonzero()[0]
    d = np.zeros(g.shape[-1])
    if free.size:
        d[free], lam = _free_step(H, g.take(free), free, lam, linear_solver, retries)
    return d, lam


def _free_step(
    H: Array, g_F: Array, free: NDArray[np.intp], lam: float, linear_solver: LinearSolver, retries: int
) -> tuple[Array, float]:
    """``reduced_step`` on the free variables (indices ``free``, g_F = g[free]): (d_F, lam)."""
    diag = H.diagonal()
    floor = 1e-9 * float(np.abs(diag).max()) + _TINY
    D_F = np.maximum(diag.take(free), floor)  # diag(H) clamped at 0, floored
    rhs = -g_F
    n = free.size
    for _ in range(retries):
        A = H.take(free, 0).take(free, 1)  # a copy: the solver may overwrite it
        A.flat[:: n + 1] += lam * D_F
        step = linear_solver(A, rhs.copy())
        if step is not None:
            return step, lam
        lam = max(10.0 * lam, 1e-6)
    # last resort (never PD): a scaled gradient step
    return rhs / (D_F * (1.0 + lam)), lam


class _Sample:
    """One sample's state in ``solve_box``: its iterate, linearisation and damping."""

    __slots__ = ("H", "accepted", "converged", "cost", "done", "g", "iterations", "lam", "nu", "trial", "x")

    def __init__(self, x: Array, H: Array, g: Array, cost: float, lam: float) -> None:
        self.x, self.H, self.g, self.cost = x, H, g, cost
        self.lam, self.nu = lam, 2.0
        self.done = self.converged = self.accepted = False
        self.iterations = 0
        self.trial = x


class _Boundary:
    """Conversions between the solver's float64 numpy arrays and the terms' torch tensors."""

    def __init__(self, like: Tensor) -> None:
        self.dtype, self.device = like.dtype, like.device
        self.cpu = like.device.type == "cpu"
        self.np_dtype = _NUMPY_DTYPES.get(like.dtype)  # None: no numpy twin (half, bfloat16)

    def round(self, x: Array) -> Array:
        """x rounded to the terms' dtype, as float64."""
        if self.np_dtype is np.float64:
            return x
        if self.np_dtype is not None:
            return x.astype(self.np_dtype).astype(np.float64)
        return self.array(torch.from_numpy(np.array(x)).to(self.dtype))

    def point(self, x: Array) -> tuple[Tensor, Array]:
        """x rounded to the terms' dtype: as a tensor (a copy) and as float64, the same values."""
        if self.np_dtype is not None and self.cpu:
            xr = x.astype(self.np_dtype)
            return torch.from_numpy(xr), xr.astype(np.float64, copy=False)
        t = torch.from_numpy(x).to(device=self.device, dtype=self.dtype)
        return t, self.array(t)

    @staticmethod
    def array(t: Tensor) -> Array:
        """A tensor as float64 numpy (a view when it already is float64 on the CPU)."""
        if t.requires_grad:
            t = t.detach()
        if t.device.type == "cpu" and t.dtype in _NUMPY_DTYPES:
            a = t.numpy()
            return a if a.dtype == np.float64 else a.astype(np.float64)
        return t.to(device="cpu", dtype=torch.float64).numpy()

    def tensor(self, a: Array) -> Tensor:
        """A float64 numpy array as a tensor of the terms' dtype and device (a copy)."""
        if self.np_dtype is not None:
            t = torch.from_numpy(a.astype(self.np_dtype))  # astype copies
        else:
            t = torch.from_numpy(np.array(a)).to(self.dtype)
        return t if self.cpu else t.to(self.device)

    def flags(self, values: list[bool] | list[int], dtype: type) -> Tensor:
        """A list of per-sample flags or counts as a tensor on the terms' device."""
        t = torch.from_numpy(np.array(values, dtype=dtype).reshape(len(values)))
        return t if self.cpu else t.to(self.device)


Evaluate = Callable[[Array], tuple[Array, Array, Array, Array]]
"""x (B, P) float64 -> (x rounded to the terms' dtype, H (B, P, P), g (B, P), cost (B,))."""


def _torch_evaluator(term: Term, io: _Boundary) -> Evaluate:
    """The terms' normal equations at a numpy point, through torch."""

    def evaluate(x: Array) -> tuple[Array, Array, Array, Array]:
        xt, xr = io.point(x)
        ne = term.normal_equations(xt)
        return xr, io.array(ne.hessian), io.array(ne.gradient), io.array(ne.cost)

    return evaluate


def _quadratic_evaluator(term: QuadraticTerm, io: _Boundary, B: int, P: int) -> Evaluate:
    """A QuadraticTerm's normal equations in closed form, float64 numpy (no torch per call)."""
    H = _broadcast("term hessian", io.array(term.H), (B, P, P))  # constant
    g0 = None if term.g is None else _broadcast("term gradient", io.array(term.g), (B, P))
    c = _broadcast("term cost", io.array(term.c) if isinstance(term.c, Tensor) else np.array(term.c), (B,))
    center = None if term.center is None else _broadcast("term center", io.array(term.center), (B, P))

    def evaluate(x: Array) -> tuple[Array, Array, Array, Array]:
        xr = io.round(x)
        d = xr if center is None else xr - center
        Hd = np.matmul(H, d[:, :, None])[:, :, 0]  # Hd[b, p] = sum_q H[b, p, q] d[b, q]
        grad = Hd if g0 is None else Hd + g0
        # E = 1/2 d^T H d + g0^T d + c = d . (Hd / 2 + g0) + c
        cost = (d * (0.5 * Hd if g0 is None else 0.5 * Hd + g0)).sum(-1) + c
        return xr, H, grad, cost

    return evaluate


def solve_box(
    terms: Term | Sequence[Term],
    x0: Tensor,
    lower: float | Tensor = 0.0,
    upper: float | Tensor = 1.0,
    *,
    max_iter: int = 20,
    ftol: float | None = None,
    xtol: float | None = None,
    gtol: float | None = None,
    damping: float = 0.0,
    linear_solver: LinearSolver = cholesky_solver,
    callback: Callable[[Iterate], None] | None = None,
) -> SolveResult:
    """Minimise the sum of ``terms`` over ``lower <= x <= upper``, per sample of the batch.

    terms: a Term or a sequence of them (summed)
    x0: (B, P) start (warm start: the previous frame's solution); projected onto the box first
    lower, upper: floats or tensors broadcastable to (B, P); +-inf leaves a side open
    max_iter: linear solves per sample at most
    ftol, xtol, gtol: see the module docstring; None takes ``DEFAULT_TOLERANCES[x0.dtype]``
    damping: initial Levenberg-Marquardt lam relative to diag(H); 0 starts as Gauss-Newton
    linear_solver: ``(A (n, n), b (n,)) -> x or None`` (float64 numpy), LAPACK Cholesky by default
    callback: called with an ``Iterate`` after every iteration (e.g. to record iterates)

    >>> import torch
    >>> from torchface.solvers import LinearTerm, solve_box
    >>> A = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    >>> term = LinearTerm(A, torch.tensor([[2.0, 0.25]], dtype=torch.float64))  # r = A x - b
    >>> res = solve_box(term, torch.zeros(1, 2, dtype=torch.float64))
    >>> res.x.tolist(), res.converged.tolist(), res.active.tolist(), res.iterations.tolist()
    ([[1.0, 0.25]], [True], [[True, False]], [1])
    """
    if isinstance(terms, Term):
        term = terms
    else:
        terms = list(terms)
        term = terms[0] if len(terms) == 1 else TermSum(terms)
    if x0.ndim != 2 or not x0.is_floating_point():
        raise ShapeError(f"x0: expected a floating-point (B, P) tensor, got {tuple(x0.shape)} {x0.dtype}")
    if max_iter < 0:
        raise TorchfaceError(f"max_iter must be >= 0, got {max_iter}")
    if damping < 0:
        raise TorchfaceError(f"damping must be >= 0, got {damping}")
    io = _Boundary(x0)
    x = io.array(x0)
    if not np.isfinite(x).all():
        raise TorchfaceError(f"x0 has {int((~np.isfinite(x)).sum())} NaN or infinite values")
    lo, hi = _bounds(lower, x0, io), _bounds(upper, x0, io)
    if (lo > hi).any():
        raise TorchfaceError("lower bound above upper bound")
    f_def, x_def, g_def = DEFAULT_TOLERANCES.get(x0.dtype, DEFAULT_TOLERANCES[torch.float32])
    ftol = f_def if ftol is None else ftol
    xtol = x_def if xtol is None else xtol
    gtol = g_def if gtol is None else gtol

    B, P = x.shape
    with torch.no_grad(), np.errstate(all="ignore"):
        x = np.minimum(np.maximum(x, lo), hi)  # bounds and x0 share a dtype: no rounding needed
        quadratic = term.as_quadratic()
        if quadratic is not None:
            evaluate = _quadratic_evaluator(quadratic, io, B, P)
            _, H, g, cost = evaluate(x)
        else:
            evaluate = _torch_evaluator(term, io)
            xt = io.tensor(x)
            ne = term.normal_equations(xt)
            check_normal_equations(ne, xt)
            H, g, cost = io.array(ne.hessian), io.array(ne.gradient), io.array(ne.cost)
        samples = [_Sample(x[b], H[b], g[b], float(cost[b]), float(damping)) for b in range(B)]
        resolution = _RESOLUTION * torch.finfo(x0.dtype).eps

        for it in range(max_iter):
            stepped = pending = False
            for b, s in enumerate(samples):
                s.accepted = False
                if not s.done:
                    stepped |= _propose(s, lo[b], hi[b], ftol, xtol, gtol, linear_solver)
                    pending |= not s.done
            if not pending:
                if stepped:  # every remaining sample stopped on its step: nothing tried
                    _notify(callback, io, it, samples, tried=False)
                break
            # one evaluation for the batch; finished samples try their own point (discarded)
            trial, H, g, cost = evaluate(_rows([s.x if s.done else s.trial for s in samples]))
            for b, s in enumerate(samples):
                if not s.done:
                    _judge(s, trial[b], H[b], g[b], float(cost[b]), ftol, resolution)
            _notify(callback, io, it, samples, tried=True)

        if B:
            x, g = _rows([s.x for s in samples]), _rows([s.g for s in samples])
        held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))  # active_set, in numpy
        gradient_norm = np.abs(np.where(held, 0.0, g)).max(-1, initial=0.0)
        # the last iterate may satisfy gtol
        converged = [s.converged or (not s.done and gn <= gtol) for s, gn in zip(samples, gradient_norm)]
        return SolveResult(
            x=io.tensor(x),
            cost=io.tensor(np.array([s.cost for s in samples])),
            iterations=io.flags([s.iterations for s in samples], np.int64),
            converged=io.flags(converged, np.bool_),
            active=torch.from_numpy(held) if io.cpu else torch.from_numpy(held).to(io.device),
            gradient_norm=io.tensor(gradient_norm),
        )


def _propose(
    s: _Sample, lo: Array, hi: Array, ftol: float, xtol: float, gtol: float, linear_solver: LinearSolver
) -> bool:
    """First half of an iteration of sample s: the KKT test, the reduced step and the stopping
    tests on it; sets ``s.trial`` (projected, not yet rounded). returns whether a step was made."""
    x, g = s.x, s.g
    free = (~(((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0)))).nonzero()[0]  # not active_set
    g_F = g.take(free)
    # the projected gradient is g on the free variables, 0 on the held ones
    if free.size == 0 or np.abs(g_F).max() <= gtol:
        s.converged = s.done = True
        s.trial = x
        return False
    d = np.zeros(x.shape[-1])
    d[free], s.lam = _free_step(s.H, g_F, free, s.lam, linear_solver, retries=8)
    s.iterations += 1
    # decrease of the Gauss-Newton model along the unprojected reduced step (>= 0)
    model_decrease = _model_decrease(s.H, g, d)
    s.trial = trial = np.minimum(np.maximum(x + d, lo), hi)
    step = trial - x
    flat = model_decrease <= ftol * abs(s.cost) and s.lam <= 1.0
    tiny = math.sqrt(step @ step) <= xtol * (xtol + math.sqrt(x @ x))
    if flat or tiny:
        s.converged = s.done = True
        s.trial = x
    return True


def _judge(s: _Sample, trial: Array, H: Array, g: Array, cost: float, ftol: float, resolution: float) -> None:
    """Second half: accept or reject the (rounded) trial point with its normal equations,
    Nielsen's damping update and the stopping tests on the decrease."""
    s.trial = trial
    step = trial - s.x
    cost0 = s.cost
    actual = cost0 - cost
    predicted = _model_decrease(s.H, s.g, step)
    rho = actual / predicted if predicted > 0 else actual
    # below the resolution of the cost, rho is rounding noise: trust the model there
    noise = resolution * abs(cost0)
    unresolved = 0 < predicted <= noise and actual >= -noise
    if unresolved:
        rho = 1.0
    s.accepted = accept = predicted > 0 and ((actual > 0 and rho > _MIN_GAIN) or unresolved)
    # Nielsen's damping update
    lam = s.lam
    if accept:
        t = 2.0 * rho - 1.0
        s.lam = lam * max(1.0 - t * t * t, 1.0 / 3.0)  # t * t * t: inf, not OverflowError
        s.nu = 2.0
        s.x, s.H, s.g, s.cost = trial, H, g, cost
    else:
        s.lam = max(lam * s.nu, _RESTART_DAMPING)
        s.nu = 2.0 * s.nu
    if accept and actual <= ftol * abs(cost0) and lam <= 1.0:  # decreased by at most ftol E
        s.converged = s.done = True
    elif s.lam > _MAX_DAMPING:  # stalled
        s.done = True
    if s.done:
        s.trial = s.x


def _broadcast(name: str, a: np.ndarray, shape: tuple[int, ...]) -> Array:
    if a.shape == shape:
        return a
    if shape[0] == 1 and a.shape == shape[1:]:
        return a[None]
    try:
        return np.broadcast_to(a, shape)
    except ValueError:
        raise ShapeError(f"{name}: expected shape {shape} or broadcastable to it, got {a.shape}") from None


def _bounds(value: float | Tensor, x: Tensor, io: _Boundary) -> Array:
    """A bound as float64 (B, P), its values rounded to x's dtype first (as x's own are)."""
    if isinstance(value, Tensor):
        a = _Boundary.array(value if value.dtype == x.dtype else value.to(x.dtype))
    else:
        a = io.round(np.asarray(value, dtype=np.float64))
    shape = tuple(x.shape)
    if a.ndim == 0:
        return np.full(shape, float(a))
    try:
        return _broadcast("bounds", a, shape)
    except ShapeError:
        raise ShapeError(
            f"bounds: expected a float or shape broadcastable to {shape}, got {tuple(a.shape)}"
        ) from None


def _rows(rows: list[Array]) -> Array:
    """Stack per-sample rows into a batch (no copy of a single row)."""
    return rows[0][None] if len(rows) == 1 else np.stack(rows)


def _model_decrease(H: Array, g: Array, d: Array) -> float:
    """m(0) - m(d) = -g.d - 1/2 d^T H d for one sample."""
    return -float(d @ (g + 0.5 * (H @ d)))


def _notify(
    callback: Callable[[Iterate], None] | None, io: _Boundary, it: int, samples: list[_Sample], tried: bool
) -> None:
    if callback is None:
        return
    x = io.tensor(np.stack([s.x for s in samples]))
    flags = torch.tensor([[s.accepted and tried, s.done] for s in samples], dtype=torch.bool)
    callback(
        Iterate(
            it,
            x,
            io.tensor(np.stack([s.trial for s in samples])) if tried else x.clone(),
            io.tensor(np.array([s.cost for s in samples])),
            flags[:, 0].to(io.device),
            io.tensor(np.array([s.lam for s in samples])),
            flags[:, 1].to(io.device),
        )
    )
