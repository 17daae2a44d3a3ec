"""The animation prior term: ``prior_weight * -log p([X_n; x])`` of a window prior.

The prior (``torchface.priors.runtime.WindowPrior``, an MPPCA over windows of n + 1 frames)
scores the frame's weights x after the n previous solutions X_n. Its Gauss-Newton majorizer at
the round's x (responsibilities fixed) is a quadratic in x: the term's normal equations, on the
weight columns only. Evaluated in float64 (the mixture's log-densities cancel in float32).
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import Tensor

from torchface.registration.terms.base import FitState, FitTerm
from torchface.solvers.terms import NormalEquations


class WindowPriorLike(Protocol):
    """What the fit needs of an animation prior (``torchface.priors.runtime.WindowPrior``)."""

    n: int

    def gauss_newton_terms(self, x: Tensor, history: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...


class PriorTerm(FitTerm):
    """history: (B, n, m) the previous n solutions, oldest first; weight: ``prior_weight``."""

    name = "prior"

    def __init__(self, prior: WindowPriorLike, history: Tensor, weight: float) -> None:
        self.prior = prior
        self.history = history.to(torch.float64)  # once per frame
        self.weight = weight

    def normal_equations(self, state: FitState) -> NormalEquations:
        H, g, value = self.prior.gauss_newton_terms(state.x.double(), self.history)
        dtype, s = state.x.dtype, self.weight
        ne = NormalEquations((s * H).to(dtype), (s * g).to(dtype), (s * value).to(dtype))
        return state.unknowns.pad(ne)
