"""The pose prior of joint refinement: the start pose (ICP, then the temporal filter) as a
Gaussian on the refined pose.

``E_pose = 1/2 sum_i (m_i + d_i)^2 / sigma_i^2`` over the six components of the pose increment,
``m`` the increments of the frame's earlier rounds (summed) and ``d`` this round's: the
refinement moves the pose only as far as the data insist, so the filter's smoothing survives.
Rotation in radians (``joint_pose_sigma_deg``), translation in metres (``joint_pose_sigma_m``);
a sigma of 0 leaves that component free.
"""

from __future__ import annotations

import math

import torch

from torchface.registration.terms.base import FitState, FitTerm
from torchface.solvers.terms import NormalEquations


class PosePriorTerm(FitTerm):
    name = "pose_prior"

    def __init__(self, sigma_deg: float, sigma_m: float) -> None:
        sig = [math.radians(sigma_deg)] * 3 + [sigma_m] * 3
        self.precision = [1.0 / s**2 if s > 0 else 0.0 for s in sig]

    def normal_equations(self, state: FitState) -> NormalEquations:
        p = state.moved.new_tensor(self.precision)
        moved = state.moved
        B = moved.shape[0]
        ne = NormalEquations(
            torch.diag_embed(p).expand(B, 6, 6), p * moved, 0.5 * (p * moved * moved).sum(-1)
        )
        return state.unknowns.pad(ne, first=state.unknowns.m)
