"""What the texture term aims at: the rig's albedo shaded as the frame shows it, or the
intensities a tracked frame showed.

``shaded_albedo``: the albedo ``a_v`` times a shading fitted to the frame, ``I_v ~= a_v s(n_v)``
with ``s(n) = c0 + c . n`` (first-order spherical harmonics in the camera frame, n the vertex's
neutral normal), least squares over the vertices on the measured surface, then once reweighted
(Huber) so that vertices the model misplaces do not bend the fit. The albedo is the rig's
texture low-passed to what a camera pixel sees at the face's distance (``texture_footprint_px``),
so that sharp texture detail (lashes, brow hairs, the lip line) is compared with the image as the
camera blurs it.

``capture_texture``: the intensities at the vertices of a tracked frame (the previous or the
first one), valid where the vertex lay on the measured surface.
"""

from __future__ import annotations

import torch
from torch import Tensor

from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionError, ExpressionOptions
from torchface.registration.view import View, sample_of
from torchface.registration.visibility import visibility

MIN_SHADING_VERTICES = 50
"""Vertices on the surface a shading fit (4 unknowns) needs to be trusted; fewer: no target."""

_SHADING_RIDGE = 1e-6  # keeps the 4 x 4 normal equations invertible on a degenerate view


def capture_texture(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions | None = None,
    on_surface: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-vertex intensities seen in a tracked frame: the texture the texture term aims at.

    on_surface: (B, N) the vertices known to lie on the measured surface (the fit's own test);
        None: tested here at (pose, x)
    returns (T (B, N), valid (B, N)): valid where the vertex is on the measured surface. Given
    ``on_surface``, only the texture term's rows (``model.texture_rows``) are sampled, the only
    ones it reads: T is 0 and valid false at the other vertices.
    """
    opt = options or ExpressionOptions()
    if on_surface is None:
        view = View.of(model, pose, x, images.K)
        on_surface = visibility(view, images, opt.max_distance_m).on_surface
        return images.sample(view.u, view.v)[:, 0], on_surface
    sel = model.texture_rows
    rows = View.of(model.texture_model, pose, x, images.K)  # the rows' vertices alone
    I = images.sample(rows.u, rows.v)[:, 0]
    if sel is None:
        return I, on_surface
    T = I.new_zeros(on_surface.shape)
    T[:, sel] = I
    valid = torch.zeros_like(on_surface)
    valid[:, sel] = on_surface[:, sel]
    return T, valid


def shaded_albedo(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions | None = None,
) -> tuple[Tensor, Tensor]:
    """The rig's own texture as this frame should show it at (pose, x) (module docstring).

    returns (T (B, N), valid (B, N)) like ``capture_texture``.
    """
    opt = options or ExpressionOptions()
    view = View.of(model, pose, x, images.K)
    return shade(model, view, visibility(view, images, opt.max_distance_m).on_surface, images, opt)


def shade(
    model: ExpressionModel, view: View, on_surface: Tensor, images: FrameImages, opt: ExpressionOptions
) -> tuple[Tensor, Tensor]:
    """``shaded_albedo`` for a view and its vertices on the surface: (T (B, N), valid (B, N))."""
    if model.albedo is None or model.albedo_sigma is None or model.texels_per_m is None:
        raise ExpressionError("the rig has no texture (uvs and texture): no albedo to aim at")
    I = images.sample(view.u, view.v)[:, 0]
    # texels one pixel spans at the vertex's depth, times the footprint's std
    texels_per_px = model.texels_per_m.to(I.dtype) * view.X[..., 2] / images.K[:, 0, 0, None]  # (B, N)
    sigma = texels_per_px * opt.texture_footprint_px
    a = interpolate_levels(model.albedo.to(I.dtype), model.albedo_sigma.to(I.dtype), sigma)
    basis = shading_basis(view) * a.unsqueeze(-1)
    c = shading_fit(basis, I, on_surface, opt.texture_huber)
    valid = on_surface & (on_surface.sum(-1, keepdim=True) >= MIN_SHADING_VERTICES)
    # T[b, n] = sum_j basis[b, n, j] c[b, j]
    return (basis * c.unsqueeze(1)).sum(-1), valid


def shading_basis(view: View) -> Tensor:
    """(B, N, 4) first-order spherical harmonics (1, n) of the camera-frame normals."""
    return torch.cat((torch.ones_like(view.n_cam[..., :1]), view.n_cam), dim=-1)


def shading_fit(basis: Tensor, I: Tensor, visible: Tensor, huber: float, rounds: int = 2) -> Tensor:
    """(B, 4) coefficients c of ``I ~= basis @ c`` over the visible rows: least squares, then
    reweighted (Huber at twice ``huber``) so that what the model misplaces does not bend it."""
    cs = []
    eye = _SHADING_RIDGE * torch.eye(basis.shape[-1], dtype=basis.dtype, device=basis.device)
    for i in range(basis.shape[0]):  # per sample: the same kernels batched or not
        A, y, vis = sample_of(basis, i), sample_of(I, i), visible[i].to(I.dtype)
        w = vis
        for _ in range(rounds):
            Aw = A * w.unsqueeze(-1)
            c = torch.linalg.solve(Aw.mT @ A + eye, Aw.mT @ y)
            r = A @ c - y
            w = vis * (2 * huber / r.abs().clamp_min(1e-12)).clamp(max=1.0)
        cs.append(c)
    return torch.stack(cs)


def interpolate_levels(levels: Tensor, at: Tensor, sigma: Tensor) -> Tensor:
    """Linear interpolation between the (L, N) ``levels`` known at the increasing ``at`` (L,),
    per vertex at ``sigma`` (B, N) (clamped to the range): (B, N)."""
    s = sigma.clamp(float(at[0]), float(at[-1]))
    hi = torch.searchsorted(at, s.contiguous()).clamp(1, len(at) - 1)
    lo = hi - 1
    f = (s - at[lo]) / (at[hi] - at[lo])
    n = torch.arange(levels.shape[1], device=levels.device)
    return (1 - f) * levels[lo, n] + f * levels[hi, n]
