"""The animation prior as the tracker uses it: ``-log p([X_n; x])`` and its Gauss-Newton terms.

Window layout (the same in training, ``train/corpus.py``): a window of n+1 frames of m weights
is stacked **oldest first, current last**::

    y = [x_{t-n}, ..., x_{t-1}, x_t]   (D = (n+1) m),   y[j * m + i] = frame j, shape i

so ``history (B, n, m)`` is oldest first and the current frame ``x (B, m)`` is the last block.

The majorizer at the current iterate y0 (responsibilities gamma_k = p(k | y0)) is

    Q(y) = sum_k gamma_k 1/2 (y - mu_k)^T C_k^-1 (y - mu_k) + const,

restricted to the x-block: ``H = sum_k gamma_k (C_k^-1)_xx`` (PSD) and
``g = sum_k gamma_k (C_k^-1 (y0 - mu_k))_x``, which equals the gradient of ``-log p`` at y0 (the
majorizer touches ``-log p`` there). The x-blocks ``(C_k^-1)_xx`` are precomputed with the
Woodbury identity at construction; a call costs O(B K D q + B K m^2), no D x D inverse.

A prior fitted in other shape names than the rig's (ARKit's, from Live Link Face takes) reaches
the rig through a linear map ``a = A x`` of rig weights x (m) onto the prior's shapes (p):
``prior_for_rig`` builds ``A`` with ``torchface.models.retarget.retarget_map`` (same names
first, then through ARKit 52: ICT's ``browInnerUp_L``/``_R`` both feed ARKit's
``browInnerUp`` as their mean, ``eyeBlink_L`` feeds ``eyeBlinkLeft``), and ``MappedWindowPrior``
carries the terms through it, exactly since A is linear: ``-log p(A y)``, gradient ``A^T g_a``
and majorizer Hessian ``A^T H_a A``. Where the two name sets differ:

- a prior shape no rig shape reaches (ICT has no ``tongueOut``) is marginalised out of the
  MPPCA (its rows of mu and W in every frame of the window, same sigma2): the exact prior of
  the shapes the rig has;
- rig weights the map does not see, its null space N (a rig shape with no counterpart, such as
  a ``cheekRaiser_L``; the difference of two split halves), get no prior on their *values*:
  the corpus says nothing about them, and a Gaussian there (the halves equal, an unmatched
  shape at 0) would be a bias no data supports. They get only a random walk,
  ``N (x_t - x_{t-1}) ~ N(0, s2 I)``, with s2 the median over the prior's shapes of the variance
  of one frame's step under the mixture (``step_variance``): they may go anywhere the data
  take them, no faster than the corpus's shapes move. Measured on the ICT rig with a prior in
  ARKit names (``bench/track.py --rigs ict --variants full --prior-names arkit``): without the
  walk the brows' left-right difference jittered (its mean second difference 0.15 per frame^2,
  vertex jitter 0.15 mm/frame^2); with it 0.005 and 0.115, as with a prior in the rig's own
  names (0.110), vertex error 0.221 / 1.11 mm either way. A prior without history (n = 0) and
  a track's first frame have no walk. A prior fitted in the rig's own names remains the way to
  give those weights a prior of their own.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchface.errors import ShapeError, TorchfaceError, check_shape
from torchface.priors.mppca import MPPCAParams, component_log_prob, dense_covariances, factors

log = logging.getLogger(__name__)


class GaussNewtonTerms(NamedTuple):
    """The prior's x-block Gauss-Newton terms at the current x.

    H: (B, m, m) PSD majorizer Hessian; g: (B, m) gradient of -log p; value: (B,) -log p
    """

    H: Tensor
    g: Tensor
    value: Tensor


class ResidualTerms(NamedTuple):
    """Square-root form: ``H = L^T L`` and ``L^T r = g``, so ``1/2 |L dx + r|^2`` has the same
    gradient and Hessian at dx = 0 as the majorizer. L: (B, m, m) upper triangular; r: (B, m);
    value: (B,) -log p.
    """

    L: Tensor
    r: Tensor
    value: Tensor


class WindowPrior(nn.Module):
    """An MPPCA over windows of n+1 frames of m shapes, ready for the tracker.

    Buffers (dtype of the module; ``.to(torch.float32)`` for a float32 copy):
    mu (K, D), U (K, D, q), lam (K, q), sigma2 (K,), log_norm (K,), Hxx (K, m, m) = (C_k^-1)_xx.
    """

    mu: Tensor
    U: Tensor
    lam: Tensor
    sigma2: Tensor
    log_norm: Tensor
    Hxx: Tensor

    def __init__(
        self,
        params: MPPCAParams,
        n: int,
        names: Sequence[str],
        fps: float,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        super().__init__()
        m = len(names)
        if (n + 1) * m != params.D:
            raise ShapeError(f"prior: D = {params.D} but (n + 1) * m = ({n} + 1) * {m} = {(n + 1) * m}")
        self.n, self.m, self.names, self.fps = int(n), m, tuple(names), float(fps)
        self.params = params.to(torch.float64)  # kept for sampling and saving
        fac = factors(self.params)
        # (C^-1)_xx = (I - U_x diag(s^2 / lam) U_x^T) / sigma2 with s^2 = lam - sigma2 (Woodbury)
        Ux = fac.U[:, n * m :, :]  # (K, m, q)
        shrink = (fac.lam - fac.sigma2[:, None]) / fac.lam  # (K, q) = s^2 / lam
        eye = torch.eye(m, dtype=torch.float64)
        Hxx = (eye - torch.einsum("kiq,kq,kjq->kij", Ux, shrink, Ux)) / fac.sigma2[:, None, None]
        Hxx = 0.5 * (Hxx + Hxx.transpose(-1, -2))
        for name, t in (
            ("mu", self.params.mu),
            ("U", fac.U),
            ("lam", fac.lam),
            ("sigma2", fac.sigma2),
            ("log_norm", fac.log_norm),
            ("Hxx", Hxx),
        ):
            self.register_buffer(name, t.to(dtype))

    @property
    def K(self) -> int:
        return int(self.mu.shape[0])

    @property
    def D(self) -> int:
        return int(self.mu.shape[1])

    def shorter(self, k: int) -> WindowPrior:
        """The exact marginal over the last k+1 frames (0 <= k <= n): the prior of a frame with
        only k previous solutions, such as the first frames of a track (k = 0: x alone)."""
        if not 0 <= k <= self.n:
            raise ShapeError(f"prior: a window of k = {k} previous frames is not in [0, {self.n}]")
        if k == self.n:
            return self
        dims = torch.arange((self.n - k) * self.m, (self.n + 1) * self.m, device=self.params.mu.device)
        return WindowPrior(self.params.marginal(dims), k, self.names, self.fps, dtype=self.mu.dtype)

    def stack(self, x: Tensor, history: Tensor) -> Tensor:
        """x: (B, m), history: (B, n, m) oldest first -> y: (B, D) window, current last."""
        check_shape("x", x, (None, self.m))
        check_shape("history", history, (x.shape[0], self.n, self.m))
        return torch.cat([history.reshape(x.shape[0], -1), x], dim=-1)

    def _components(self, y: Tensor) -> tuple[Tensor, Tensor]:
        """y: (B, D) -> log pi_k N_k (B, K) and C_k^-1 (y - mu_k) (B, K, D)."""
        e = y[:, None, :] - self.mu  # (B, K, D)
        z = torch.einsum("bkd,kdq->bkq", e, self.U)  # coordinates in span(W_k)
        resid = e - torch.einsum("bkq,kdq->bkd", z, self.U)  # formed before squaring (see mppca)
        s2 = self.sigma2[None, :, None]
        maha = (z.square() / self.lam).sum(-1) + resid.square().sum(-1) / self.sigma2
        cinv_e = torch.einsum("bkq,kdq->bkd", z / self.lam, self.U) + resid / s2
        return self.log_norm - 0.5 * maha, cinv_e

    def neg_log_prior(self, x: Tensor, history: Tensor) -> Tensor:
        """Exact -log p([history; x]) in nats. x: (B, m), history: (B, n, m) -> (B,)."""
        return -torch.logsumexp(self._components(self.stack(x, history))[0], dim=-1)

    def gauss_newton_terms(self, x: Tensor, history: Tensor) -> GaussNewtonTerms:
        """The majorizer at x (module docstring). x: (B, m), history: (B, n, m)."""
        y = self.stack(x, history)
        lp, cinv_e = self._components(y)
        ll = torch.logsumexp(lp, dim=-1)  # (B,)
        gamma = torch.exp(lp - ll[:, None])  # (B, K) responsibilities at the current point
        g = torch.einsum("bk,bki->bi", gamma, cinv_e[:, :, self.n * self.m :])
        H = torch.einsum("bk,kij->bij", gamma, self.Hxx)
        return GaussNewtonTerms(H, g, -ll)

    def residual_terms(self, x: Tensor, history: Tensor) -> ResidualTerms:
        """Square-root form of ``gauss_newton_terms`` for a least-squares solver.

        L = chol(H)^T (upper), r = chol(H)^-1 g, so L^T L = H and L^T r = g. H is positive
        definite (each (C_k^-1)_xx is, having eigenvalues >= 1 / max eig C_k).
        """
        H, g, value = self.gauss_newton_terms(x, history)
        R = torch.linalg.cholesky(H)  # (B, m, m) lower, H = R R^T
        r = torch.linalg.solve_triangular(R, g[..., None], upper=False)[..., 0]
        return ResidualTerms(R.transpose(-1, -2), r, value)

    # ------------------------------------------------------------------------------- sampling

    def sample(self, T: int, start: Tensor, generator: torch.Generator, clip: bool = True) -> Tensor:
        """Sample T more frames autoregressively from p(x_t | X_n) (dense D x D; not a hot path).

        start: (n, m) initial history, oldest first -> (T, m) float64; with ``clip`` each frame
        is clipped to [0, 1] before it becomes history (weights are bounded, as in tracking).
        """
        check_shape("start", start, (self.n, self.m))
        p = self.params
        C = dense_covariances(p)  # (K, D, D)
        h = self.n * self.m
        Chh, Cxh, Cxx = C[:, :h, :h], C[:, h:, :h], C[:, h:, h:]
        marg = p.marginal(range(h)) if h else None
        marg_fac = factors(marg) if marg is not None else None  # once: an SVD per step is slow
        # conditional of each component: x | hist ~ N(mu_x + A (hist - mu_h), Cxx - A Chx)
        A = torch.linalg.solve(Chh, Cxh.transpose(-1, -2)).transpose(-1, -2) if h else None
        Lc = torch.linalg.cholesky(Cxx - A @ Cxh.transpose(-1, -2) if A is not None else Cxx)
        hist = start.to(torch.float64).reshape(-1).clone()
        out = []
        for _ in range(T):
            # component weights given the history: p(k | hist) under the marginal
            w = (
                p.pi
                if marg is None
                else torch.softmax(component_log_prob(marg, hist[None], marg_fac)[0], dim=-1)
            )
            k = int(torch.multinomial(w, 1, generator=generator))
            mean = p.mu[k, h:]
            if A is not None:
                mean = mean + A[k] @ (hist - p.mu[k, :h])
            x = mean + Lc[k] @ torch.randn(self.m, dtype=torch.float64, generator=generator)
            if clip:
                x = x.clamp(0.0, 1.0)
            out.append(x)
            if h:
                hist = torch.cat([hist[self.m :], x])
        return torch.stack(out) if out else p.mu.new_zeros(0, self.m)


# ----------------------------------------------------------------------- a prior in other names


class PriorNamesError(TorchfaceError):
    """A prior's shape names cannot be mapped onto a rig's (nothing in common, duplicates)."""


class MappedWindowPrior(nn.Module):
    """A ``WindowPrior`` over p shapes carried onto a rig's m shapes by ``a = x @ A.T``, plus a
    random walk on the rig weights A does not see (module docstring).

    prior: the prior over the p mapped shapes (already marginalised to the ones A reaches)
    A: (p, m) rig weights -> the prior's shapes; names: (m,) the rig's shape names
    step_var: variance of one frame's step along null(A) (0: no term there)
    unconstrained: rig shapes A does not see at all; marginalised: the prior's shapes no rig
        shape reaches (integrated out of ``prior``)

    Buffers: A, N (r, m) orthonormal rows spanning null(A).
    Same interface as ``WindowPrior`` for the tracker: ``n``, ``m``, ``names``, ``shorter``,
    ``neg_log_prior``, ``gauss_newton_terms`` and ``residual_terms``, all in rig weights.
    """

    A: Tensor
    N: Tensor

    def __init__(
        self,
        prior: WindowPrior,
        A: Tensor,
        names: Sequence[str],
        step_var: float = 0.0,
        unconstrained: Sequence[str] = (),
        marginalised: Sequence[str] = (),
    ) -> None:
        super().__init__()
        check_shape("A", A, (prior.m, len(names)))
        if not step_var >= 0:
            raise ShapeError(f"step_var: expected >= 0, got {step_var}")
        self.prior = prior
        self.n, self.m, self.names, self.fps = prior.n, len(names), tuple(names), prior.fps
        self.step_var = float(step_var)
        self.unconstrained, self.marginalised = tuple(unconstrained), tuple(marginalised)
        A64 = A.to(torch.float64)
        # null(A): the right singular vectors beyond A's rank
        _, sv, Vh = torch.linalg.svd(A64, full_matrices=True)
        rank = int((sv > 1e-9 * max(float(sv.max()) if sv.numel() else 0.0, 1.0)).sum())
        self.register_buffer("A", A.to(prior.mu.dtype))
        self.register_buffer("N", Vh[rank:].to(prior.mu.dtype))

    @property
    def walks(self) -> bool:
        """Whether the null-space random walk applies (a step variance, a history, a null space)."""
        return self.step_var > 0 and self.n >= 1 and self.N.shape[0] > 0

    def shorter(self, k: int) -> MappedWindowPrior:
        """The exact marginal over the last k+1 frames, mapped the same way."""
        if k == self.n:
            return self
        return MappedWindowPrior(
            self.prior.shorter(k), self.A, self.names, self.step_var, self.unconstrained, self.marginalised
        )

    def to_prior(self, x: Tensor) -> Tensor:
        """(..., m) rig weights -> (..., p) the prior's shapes."""
        # a[..., i] = sum_j A[i, j] x[..., j]
        return x @ self.A.to(x.dtype).T

    def _check(self, x: Tensor, history: Tensor) -> None:
        check_shape("x", x, (None, self.m))
        check_shape("history", history, (x.shape[0], self.n, self.m))

    def _walk(self, x: Tensor, history: Tensor) -> tuple[Tensor, Tensor]:
        """Null-space coordinates of this frame's step, scaled: (B, r) ``N (x - x_prev) / sqrt(s2)``,
        and the walk's -log density (B,)."""
        N = self.N.to(x.dtype)
        z = (x - history[:, -1]) @ N.T / math.sqrt(self.step_var)
        r = N.shape[0]
        return z, 0.5 * z.square().sum(-1) + 0.5 * r * math.log(2 * math.pi * self.step_var)

    def neg_log_prior(self, x: Tensor, history: Tensor) -> Tensor:
        """Exact -log of p(A [history; x]) times the walk's density. x: (B, m), history: (B, n, m)."""
        self._check(x, history)
        value = self.prior.neg_log_prior(self.to_prior(x), self.to_prior(history))
        return value + self._walk(x, history)[1] if self.walks else value

    def gauss_newton_terms(self, x: Tensor, history: Tensor) -> GaussNewtonTerms:
        """The prior's majorizer through A, ``H = A^T H_a A``, ``g = A^T g_a``, plus the walk's
        exact quadratic ``N^T N / s2`` and ``N^T z / sqrt(s2)``."""
        self._check(x, history)
        Ha, ga, value = self.prior.gauss_newton_terms(self.to_prior(x), self.to_prior(history))
        A = self.A.to(Ha.dtype)
        # H[b, i, j] = sum_pq A[p, i] Ha[b, p, q] A[q, j]; g[b, i] = sum_p ga[b, p] A[p, i]
        H = torch.einsum("pi,bpq,qj->bij", A, Ha, A)
        g = ga @ A
        if self.walks:
            N = self.N.to(Ha.dtype)
            z, v = self._walk(x.to(Ha.dtype), history.to(Ha.dtype))
            H = H + (N.T @ N / self.step_var)[None]
            g = g + z @ N / math.sqrt(self.step_var)
            value = value + v
        return GaussNewtonTerms(0.5 * (H + H.mT), g, value)

    def residual_terms(self, x: Tensor, history: Tensor) -> ResidualTerms:
        """Square-root form: ``L = [L_a A; N / sqrt(s2)]`` is (B, p (+ r), m), not square nor
        triangular; ``L^T L = H``, ``L^T r = g``."""
        self._check(x, history)
        La, r, value = self.prior.residual_terms(self.to_prior(x), self.to_prior(history))
        L = La @ self.A.to(La.dtype)
        if self.walks:
            z, v = self._walk(x.to(La.dtype), history.to(La.dtype))
            Lw = (self.N.to(La.dtype) / math.sqrt(self.step_var)).expand(x.shape[0], -1, -1)
            L, r, value = torch.cat((L, Lw), dim=1), torch.cat((r, z), dim=-1), value + v
        return ResidualTerms(L, r, value)


def step_variance(prior: WindowPrior) -> float:
    """The median over the prior's shapes of the variance of one frame's step ``x_t - x_{t-1}``
    under the mixture (0 for a prior without history, n = 0)."""
    if prior.n < 1:
        return 0.0
    p, m, n = prior.params, prior.m, prior.n
    cur, prev = slice(n * m, (n + 1) * m), slice((n - 1) * m, n * m)
    dW = p.W[:, cur] - p.W[:, prev]  # (K, m, q)
    dmu = p.mu[:, cur] - p.mu[:, prev]  # (K, m)
    # per component: Var = |dW_i|^2 + 2 sigma2 (the isotropic part of both frames); mixed by pi
    var_k = dW.square().sum(-1) + 2 * p.sigma2[:, None]
    mean = (p.pi[:, None] * dmu).sum(0)
    var = (p.pi[:, None] * (var_k + dmu.square())).sum(0) - mean.square()
    return float(var.median())


def prior_for_rig(
    prior: WindowPrior | MappedWindowPrior, rig_names: Sequence[str]
) -> WindowPrior | MappedWindowPrior:
    """``prior`` as a prior on the weights of a rig with shapes ``rig_names`` (module docstring).

    The prior itself when its names are the rig's, in order; otherwise a ``MappedWindowPrior``
    through ``retarget_map(rig_names, prior.names)``, with the prior's shapes the rig cannot
    drive marginalised out. Raises ``PriorNamesError`` when no shape of the prior maps.
    """
    from torchface.models.retarget import RetargetError, retarget_map

    rig = tuple(str(n) for n in rig_names)
    if tuple(prior.names) == rig:
        return prior
    if isinstance(prior, MappedWindowPrior):
        raise PriorNamesError(
            f"the prior was mapped onto a rig of {prior.m} other shapes; map the prior itself onto this rig"
        )
    try:
        rt = retarget_map(rig, prior.names)
    except RetargetError as e:
        raise PriorNamesError(
            f"the prior's {prior.m} shapes do not map onto the rig's {len(rig)} (neither by name nor "
            f"through ARKit 52): {e}"
        ) from None
    p = prior.m
    keep = [i for i, rule in enumerate(rt.rules) if rule != "missing"]
    # the kept shapes' coordinates in every frame of the window (y[j * p + i]: frame j, shape i)
    dims = [j * p + i for j in range(prior.n + 1) for i in keep]
    kept = WindowPrior(
        prior.params.marginal(dims), prior.n, [prior.names[i] for i in keep], prior.fps, dtype=prior.mu.dtype
    )
    A = torch.from_numpy(rt.matrix[keep])
    mapped = MappedWindowPrior(kept, A, rig, step_variance(kept), rt.unmatched_source, rt.missing_target)
    log.info(
        "prior: %d of its %d shapes carried onto the rig's %d (%d by name, %d through ARKit); "
        "marginalised (not in the rig): %s; rig shapes without a prior term: %s",
        len(keep), p, len(rig), rt.rules.count("exact"), rt.rules.count("arkit"),
        list(rt.missing_target) or "none", list(rt.unmatched_source) or "none",
    )  # fmt: skip
    return mapped
