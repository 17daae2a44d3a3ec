"""The tracker's view of the prior: exact -log p, and Gauss-Newton terms checked against autograd."""

from __future__ import annotations

import pytest
import torch

from tests.torchface.priors.test_mppca import random_params
from torchface.errors import ShapeError
from torchface.priors.mppca import dense_covariances, log_density
from torchface.priors.runtime import WindowPrior

F64 = torch.float64
M = 4  # shapes per frame


def make_prior(n: int, K: int = 3, q: int = 2, seed: int = 0) -> WindowPrior:
    params = random_params(K, (n + 1) * M, q, seed=seed)
    # weights live near [0, 1]: scale the means into that range
    params = type(params)(params.pi, params.mu * 0.1 + 0.5, params.W * 0.2, params.sigma2 * 0.1)
    return WindowPrior(params, n, [f"s{i}" for i in range(M)], fps=30.0)


def inputs(prior: WindowPrior, B: int, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, prior.m, generator=g, dtype=F64)
    h = torch.rand(B, prior.n, prior.m, generator=g, dtype=F64)
    return x, h


@pytest.mark.parametrize("n", [0, 1, 2])
def test_neg_log_prior_is_minus_log_density_of_the_window(n) -> None:
    prior = make_prior(n)
    x, h = inputs(prior, 7)
    y = torch.cat([h.reshape(7, -1), x], dim=-1)  # oldest first, current last
    torch.testing.assert_close(prior.neg_log_prior(x, h), -log_density(prior.params, y), rtol=1e-10, atol=0)


@pytest.mark.parametrize("n", [0, 1, 3])
def test_gradient_equals_autograd(n) -> None:
    prior = make_prior(n, seed=n)
    x, h = inputs(prior, 5)
    xr = x.clone().requires_grad_(True)
    (ref,) = torch.autograd.grad(prior.neg_log_prior(xr, h).sum(), xr)
    H, g, value = prior.gauss_newton_terms(x, h)
    torch.testing.assert_close(g, ref, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(value, prior.neg_log_prior(x, h), rtol=1e-12, atol=0)


def test_gradcheck_of_neg_log_prior() -> None:
    prior = make_prior(2)
    x, h = inputs(prior, 2)
    assert torch.autograd.gradcheck(lambda x: prior.neg_log_prior(x, h), (x.requires_grad_(True),))


@pytest.mark.parametrize("n", [0, 2])
def test_hessian_is_gamma_weighted_dense_x_block(n) -> None:
    prior = make_prior(n)
    x, h = inputs(prior, 4)
    H, _, _ = prior.gauss_newton_terms(x, h)
    y = torch.cat([h.reshape(4, -1), x], dim=-1)
    gamma = torch.softmax(
        torch.stack(
            [
                torch.distributions.MultivariateNormal(prior.params.mu[k], C).log_prob(y)
                + prior.params.pi[k].log()
                for k, C in enumerate(dense_covariances(prior.params))
            ],
            dim=-1,
        ),
        dim=-1,
    )
    Cinv = torch.linalg.inv(dense_covariances(prior.params))[:, n * M :, n * M :]
    ref = torch.einsum("bk,kij->bij", gamma, Cinv)
    torch.testing.assert_close(H, ref, rtol=1e-9, atol=1e-9)
    assert (torch.linalg.eigvalsh(H) > 0).all()


def test_residual_form_reproduces_h_and_g() -> None:
    prior = make_prior(2)
    x, h = inputs(prior, 6)
    H, g, value = prior.gauss_newton_terms(x, h)
    L, r, v2 = prior.residual_terms(x, h)
    torch.testing.assert_close(L.transpose(-1, -2) @ L, H, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close((L.transpose(-1, -2) @ r[..., None])[..., 0], g, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(v2, value)


def test_batched_equals_per_sample_loop() -> None:
    prior = make_prior(2)
    x, h = inputs(prior, 5)
    H, g, v = prior.gauss_newton_terms(x, h)
    for b in range(5):
        Hb, gb, vb = prior.gauss_newton_terms(x[b : b + 1], h[b : b + 1])
        torch.testing.assert_close(Hb[0], H[b], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(gb[0], g[b], rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(vb[0], v[b], rtol=1e-12, atol=1e-12)


def test_float32_copy_agrees() -> None:
    prior = make_prior(2)
    p32 = WindowPrior(prior.params, prior.n, prior.names, prior.fps, dtype=torch.float32)
    x, h = inputs(prior, 3)
    v64 = prior.neg_log_prior(x, h)
    v32 = p32.neg_log_prior(x.float(), h.float())
    assert v32.dtype == torch.float32
    torch.testing.assert_close(v32.double(), v64, rtol=1e-4, atol=1e-3)


def test_shapes_are_checked() -> None:
    prior = make_prior(2)
    with pytest.raises(ShapeError, match="history"):
        prior.neg_log_prior(torch.zeros(2, M, dtype=F64), torch.zeros(2, 1, M, dtype=F64))
    with pytest.raises(ShapeError, match="D ="):
        WindowPrior(prior.params, 1, prior.names, 30.0)


def test_sample_is_bounded_and_shaped() -> None:
    prior = make_prior(2)
    out = prior.sample(20, torch.full((2, M), 0.5, dtype=F64), torch.Generator().manual_seed(0))
    assert out.shape == (20, M) and out.min() >= 0 and out.max() <= 1


@pytest.mark.parametrize("k", [0, 1, 2])
def test_shorter_window_is_the_dense_marginal(k) -> None:
    """A track's first frames: the prior over the last k+1 frames is the mixture's exact marginal
    (checked against the dense covariances' marginal Gaussians)."""
    prior = make_prior(3, seed=k)
    short = prior.shorter(k)
    assert (short.n, short.m, short.D) == (k, M, (k + 1) * M)
    x, h = inputs(prior, 6)
    hk = h[:, prior.n - k :]  # the k newest previous frames
    y = torch.cat([hk.reshape(6, -1), x], dim=-1)
    keep = slice((prior.n - k) * M, None)
    C = dense_covariances(prior.params)[:, keep, keep]
    ref = -torch.logsumexp(
        torch.stack(
            [
                torch.distributions.MultivariateNormal(prior.params.mu[j, keep], C[j]).log_prob(y)
                + prior.params.pi[j].log()
                for j in range(prior.K)
            ],
            dim=-1,
        ),
        dim=-1,
    )
    torch.testing.assert_close(short.neg_log_prior(x, hk), ref, rtol=1e-10, atol=1e-10)
    assert prior.shorter(3) is prior
    with pytest.raises(ShapeError, match="k = 4"):
        prior.shorter(4)
