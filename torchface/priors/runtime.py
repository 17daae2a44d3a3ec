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
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor, nn

from torchface.errors import ShapeError, check_shape
from torchface.priors.mppca import MPPCAParams, component_log_prob, dense_covariances, factors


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
