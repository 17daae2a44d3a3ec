"""The texture term: model-based optical flow against a target texture.

``E_tex(x) = sum_v w_v rho(I(p_v(x)) - T_v) / (2 sigma_im^2)``: ``p_v`` is the vertex's
projection, ``I`` the frame's grey image, ``T_v`` the target intensity (the rig's albedo shaded
as this frame shows it, ``texture="rig"``, or what a tracked frame showed, ``capture_texture``),
``rho`` a Huber loss (iteratively reweighted) and ``w_v`` a gain that favours the regions where
texture matters most (depth sees little of lids and brows sliding along the surface).

Linearised at the round's x, the residual is linear: ``r(x') ~= I(p(x)) - T + grad I(p(x)) .
J_pi (R D (x' - x))`` = ``A x' - b`` with ``A[v, k] = (R^T J_pi(v)^T grad I(p_v)) . delta_kv``
(``J_pi`` the 2 x 3 Jacobian of the pinhole projection). Rows exist for the ``texture_rows``
vertices (all when None); they are gated by the visibility decided in the frame's first round
(a frame's rounds move the face by a fraction of a pixel), or in every round from a first
frame's start.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionOptions
from torchface.registration.shading import shade
from torchface.registration.terms.base import FitState, Rows, RowTerm
from torchface.registration.view import View
from torchface.registration.visibility import visibility

TextureTarget = tuple[Tensor, Tensor] | Literal["rig"]
"""(T (B, N) or (N,), valid (B, N)) target intensities, or "rig": the rig's albedo, shaded."""


def texture_rows(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    texture: Tensor,
    texture_valid: Tensor,
    visible: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    view: View | None = None,
) -> Rows:
    """Linearised photometric rows at x of the ``model.texture_rows`` vertices (all N when
    None). texture: (B, N) or (N,) target intensities; texture_valid, visible: (B, N) bool."""
    view = (view or View.of(model, pose, x, images.K)).rows(model.texture_rows)
    X, u, v, iz = view.X, view.u, view.v, view.iz
    sel = model.texture_rows
    gain = model.texture_gain
    if sel is not None:
        # index_select: several times cheaper than advanced indexing at these sizes
        gain = gain.index_select(0, sel)
        texture, texture_valid, visible = (t.index_select(-1, sel) for t in (texture, texture_valid, visible))
    K = images.K
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    H, W = images.depth.shape[-2:]
    inside = (u >= 1) & (u <= W - 2) & (v >= 1) & (v <= H - 2)
    s = images.sample(u, v)  # (B, 3, N): grey, d/du, d/dv
    I, gu, gv = s[:, 0], s[:, 1], s[:, 2]
    # J_pi^T grad: d(u, v)/dX = [[fx/z, 0, -fx X/z^2], [0, fy/z, -fy Y/z^2]]
    gfu, gfv = gu * fx * iz, gv * fy * iz
    jz = -(gfu * X[..., 0] + gfv * X[..., 1]) * iz
    jcam = torch.stack((gfu, gfv, jz), dim=-1)  # (B, N, 3) d I / d X_cam
    resid = I - texture
    # r(x') ~= resid + jcam . (X(x') - X) = A x' - b with A x = jcam . moved (module docstring)
    b = (jcam * view.moved).sum(-1) - resid
    ok = inside & texture_valid & visible
    robust = (options.texture_huber / resid.abs().clamp_min(1e-12)).clamp(max=1.0)
    w = ok.to(x.dtype) * robust * gain / options.sigma_im**2
    return Rows(b, w, jcam, X, sel)


class TextureTerm(RowTerm):
    """``E_tex`` (module docstring) aiming at ``target``."""

    name = "texture"

    def __init__(self, target: TextureTarget) -> None:
        super().__init__()
        self.target = target
        self._aim: tuple[Tensor, Tensor] | None = None  # (T, valid) of the frame
        self._visible: Tensor | None = None
        self.on_surface: Tensor | None = None  # (B, N) of the last decision (capture_texture)

    def rows(self, state: FitState) -> Rows:
        opt = state.options
        if state.first or state.initial or self._visible is None:
            vis = visibility(state.view, state.images, opt.max_distance_m)
            self._visible, self.on_surface = vis.gate(opt.texture_free_space), vis.on_surface
            if isinstance(self.target, str):
                # the shading is fitted where the model sits on the data; the rig's albedo is
                # known everywhere, so the rows are gated by the visibility alone
                T, fitted = shade(state.model, state.view, vis.on_surface, state.images, opt)
                self._aim = (T, fitted.any(-1, keepdim=True).expand_as(T))
            else:
                self._aim = self.target
        assert self._aim is not None
        T, valid = self._aim
        return texture_rows(
            state.model, state.pose, state.x, T, valid, self._visible, state.images, opt, state.view
        )
