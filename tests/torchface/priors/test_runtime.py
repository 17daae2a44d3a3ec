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


# ------------------------------------------------------------- a prior in ARKit names on a rig
PRIOR_NAMES = ["jawOpen", "browInnerUp", "tongueOut", "eyeBlinkLeft"]  # M = 4 ARKit shapes
RIG_NAMES = ["eyeBlink_L", "browInnerUp_L", "browInnerUp_R", "jawOpen", "cheekRaiser_L"]
# written out by hand (not by the mapping code): rows = the prior's shapes the rig reaches
KEPT = [0, 1, 3]  # tongueOut: not in the rig, marginalised out
A_REF = torch.tensor(
    [
        [0.0, 0.0, 0.0, 1.0, 0.0],  # jawOpen
        [0.0, 0.5, 0.5, 0.0, 0.0],  # browInnerUp = mean of ICT's halves
        [1.0, 0.0, 0.0, 0.0, 0.0],  # eyeBlinkLeft
    ],
    dtype=F64,
)


# null(A_REF), by hand: cheekRaiser_L alone, and the difference of the two brow halves
N_REF = torch.tensor([[0.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.5**0.5, -(0.5**0.5), 0.0, 0.0]], dtype=F64)


def dense_step_variance(prior: WindowPrior) -> float:
    """Median over the kept shapes of Var(a_t - a_{t-1}) under the mixture, from the dense
    covariances of the marginal over the kept shapes (reference of ``step_variance``)."""
    n = prior.n
    dims = [j * M + i for j in range(n + 1) for i in KEPT]
    C = dense_covariances(prior.params)[:, dims][:, :, dims]
    mu, pi, p = prior.params.mu[:, dims], prior.params.pi, len(KEPT)
    out = []
    for i in range(p):
        t, s = n * p + i, (n - 1) * p + i
        var_k = C[:, t, t] + C[:, s, s] - 2 * C[:, t, s]
        mean_k = mu[:, t] - mu[:, s]
        out.append(float((pi * (var_k + mean_k**2)).sum() - (pi * mean_k).sum() ** 2))
    return float(torch.tensor(out, dtype=F64).median())


def arkit_prior(n: int, seed: int = 0) -> WindowPrior:
    p = make_prior(n, seed=seed)
    return WindowPrior(p.params, n, PRIOR_NAMES, fps=30.0)


def dense_mapped_neg_log(prior: WindowPrior, x: torch.Tensor, h: torch.Tensor, k: int) -> torch.Tensor:
    """-log of the mixture density of A [h_last_k; x] with dense marginal Gaussians (reference)."""
    n = prior.n
    frames = torch.cat([h[:, n - k :], x[:, None]], dim=1) @ A_REF.T  # (B, k+1, 3)
    y = frames.reshape(x.shape[0], -1)
    dims = [j * M + i for j in range(n - k, n + 1) for i in KEPT]
    C = dense_covariances(prior.params)[:, dims][:, :, dims]
    comps = [
        torch.distributions.MultivariateNormal(prior.params.mu[c, dims], C[c]).log_prob(y)
        + prior.params.pi[c].log()
        for c in range(prior.K)
    ]
    value = -torch.logsumexp(torch.stack(comps, dim=-1), dim=-1)
    if k >= 1:  # the random walk along null(A): N (x_t - x_{t-1}) ~ N(0, s2 I)
        s2 = dense_step_variance(prior)
        sd = torch.tensor(s2, dtype=F64).sqrt()
        walk = (
            torch.distributions.Normal(torch.zeros((), dtype=F64), sd)
            .log_prob((x - h[:, -1]) @ N_REF.T)
            .sum(-1)
        )
        value = value - walk
    return value


@pytest.mark.parametrize(("n", "k"), [(0, 0), (2, 2), (2, 1), (3, 0)])
def test_mapped_prior_is_the_dense_density_of_the_mapped_weights(n, k) -> None:
    """A prior in ARKit names on a rig with split, aliased, unmatched and missing shapes: value
    and gradient against the dense mixture density of A x times the random walk along null(A)
    (autograd), the Hessian against the gamma-weighted dense x-block carried through A plus the
    walk's N^T N / s2."""
    from torchface.priors.runtime import MappedWindowPrior, prior_for_rig

    prior = arkit_prior(n, seed=n + k)
    mapped = prior_for_rig(prior, RIG_NAMES)
    assert isinstance(mapped, MappedWindowPrior)
    assert mapped.marginalised == ("tongueOut",) and mapped.unconstrained == ("cheekRaiser_L",)
    torch.testing.assert_close(mapped.A, A_REF)
    short = mapped.shorter(k)
    g = torch.Generator().manual_seed(5)
    x = torch.rand(6, len(RIG_NAMES), generator=g, dtype=F64)
    h = torch.rand(6, n, len(RIG_NAMES), generator=g, dtype=F64)
    hk = h[:, n - k :]
    xr = x.clone().requires_grad_(True)
    ref = dense_mapped_neg_log(prior, xr, h, k)
    (gref,) = torch.autograd.grad(ref.sum(), xr)
    H, grad, value = short.gauss_newton_terms(x, hk)
    torch.testing.assert_close(value, ref.detach(), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(short.neg_log_prior(x, hk), ref.detach(), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(grad, gref, rtol=1e-8, atol=1e-10)
    # majorizer Hessian: sum_c gamma_c A^T (C_c^-1)_xx A, gamma at the current point
    dims = [j * M + i for j in range(n - k, n + 1) for i in KEPT]
    C = dense_covariances(prior.params)[:, dims][:, :, dims]
    y = (torch.cat([hk, x[:, None]], dim=1) @ A_REF.T).reshape(6, -1)
    lp = torch.stack(
        [
            torch.distributions.MultivariateNormal(prior.params.mu[c, dims], C[c]).log_prob(y)
            + prior.params.pi[c].log()
            for c in range(prior.K)
        ],
        dim=-1,
    )
    Cxx = torch.linalg.inv(C)[:, k * len(KEPT) :, k * len(KEPT) :]
    Href = torch.einsum("bc,pi,cpq,qj->bij", torch.softmax(lp, -1), A_REF, Cxx, A_REF)
    if k >= 1:
        Href = Href + N_REF.T @ N_REF / dense_step_variance(prior)
    torch.testing.assert_close(H, Href, rtol=1e-9, atol=1e-9)
    L, r, _ = short.residual_terms(x, hk)
    torch.testing.assert_close(L.mT @ L, H, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close((L.mT @ r[..., None])[..., 0], grad, rtol=1e-9, atol=1e-9)


def test_rig_weights_the_map_does_not_see_get_only_a_random_walk() -> None:
    """An unmatched rig shape and the difference of two split halves: no prior on their values
    (the same offset in every frame of the window changes nothing), a step along them costs
    |step|^2 / (2 s2), and a track's first frame has no term on them at all."""
    from torchface.priors.runtime import prior_for_rig

    mapped = prior_for_rig(arkit_prior(2), RIG_NAMES)
    s2 = dense_step_variance(arkit_prior(2))
    assert mapped.step_var == pytest.approx(s2, rel=1e-9)
    x = torch.full((1, 5), 0.3, dtype=F64)
    h = torch.rand(1, 2, 5, generator=torch.Generator().manual_seed(3), dtype=F64)
    h[:, -1] = x
    shift = 0.2 * N_REF[0] + 0.1 * N_REF[1]  # cheekRaiser_L up, the brows apart
    base = mapped.gauss_newton_terms(x, h)
    moved = mapped.gauss_newton_terms(x + shift, h + shift)
    torch.testing.assert_close(moved.value, base.value, rtol=0, atol=1e-12)
    torch.testing.assert_close(moved.g, base.g, rtol=0, atol=1e-12)
    torch.testing.assert_close(base.g @ N_REF.T, torch.zeros(1, 2, dtype=F64), rtol=0, atol=1e-12)
    stepped = mapped.neg_log_prior(x + shift, h)
    assert float(stepped - base.value) == pytest.approx(0.5 * float(shift @ shift) / s2, rel=1e-9)
    first = mapped.shorter(0).gauss_newton_terms(x, h[:, :0])
    torch.testing.assert_close(first.H @ N_REF.T, torch.zeros(1, 5, 2, dtype=F64), rtol=0, atol=1e-12)
    assert (torch.linalg.eigvalsh(base.H) > 1e-6).all()  # every direction curved once there is history


def test_prior_for_rig_keeps_a_rig_prior_and_maps_other_spellings() -> None:
    from torchface.priors.runtime import PriorNamesError, prior_for_rig

    prior = arkit_prior(1)
    assert prior_for_rig(prior, PRIOR_NAMES) is prior  # a prior in the rig's own names
    pascal = ["EyeBlinkLeft", "TongueOut", "JawOpen", "BrowInnerUp"]  # Live Link spelling, reordered
    mapped = prior_for_rig(prior, pascal)
    perm = torch.zeros(4, 4, dtype=F64)
    for i, j in ((0, 2), (1, 3), (2, 1), (3, 0)):  # prior shape i <- rig shape j
        perm[i, j] = 1.0
    torch.testing.assert_close(mapped.A, perm)
    x, h = inputs(make_prior(1), 4)
    torch.testing.assert_close(
        mapped.neg_log_prior(x, h), prior.neg_log_prior(x @ perm.T, h @ perm.T), rtol=1e-12, atol=0
    )
    with pytest.raises(PriorNamesError, match="do not map"):
        prior_for_rig(prior, ["cheekRaiser_L", "lipCornerPuller"])
