"""The geometry term: point-to-plane distances from the posed model to the depth map.

``E_geo(x) = sum_v w_v (n_v . (v(x) - q_v))^2 / (2 sigma_geo^2)`` over the subsample's vertices
``v(x) = R (neutral_v + sum_k x_k delta_kv) + t``, each paired with the depth pixel it projects
to (``q_v``, back-projected, with the data normal ``n_v``: ``torchface.geometry.projective``).
For fixed pairs the residual is linear in x: ``r = A x - b`` with ``A[v, k] = (R^T n_v) .
delta_kv`` and ``b_v = -n_v . (R neutral_v + t - q_v)``. With ``geometry_normals: model`` (or ``auto``) n_v is
the model's normal at the round's weights instead (``ExpressionModel.blended_normals``), held
for the round: the data normal of a 3 x 3 stencil on Kinect depth turns by tens of degrees from
pixel to pixel, and each row carries that noise. A pair is rejected on a hole or a depth
edge in the stencil, a distance over the round's gate, data and model normals more than
``max_normal_angle_deg`` apart, or a model normal facing away from the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from torchface.geometry.projective import lookup
from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel
from torchface.registration.images import FrameImages
from torchface.registration.options import ExpressionOptions
from torchface.registration.terms.base import FitState, Rows, RowTerm
from torchface.registration.view import View


@dataclass(frozen=True)
class Correspondences:
    """Projective correspondences of the model vertices in a depth map.

    points: (B, N, 3) camera frame, the pixel centre back-projected at its depth
    normals: (B, N, 3) unit data normals facing the camera
    valid: (B, N) bool, false where rejected
    """

    points: Tensor
    normals: Tensor
    valid: Tensor


def associate(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    view: View | None = None,
) -> Correspondences:
    """Each vertex takes the depth pixel it projects to (module docstring for the rejections).
    ``view``: ``View.of(model, pose, x, images.K)`` if the caller has it already."""
    view = view or View.of(model, pose, x, images.K)
    X, n_cam = view.X, view.n_cam
    d = lookup(images.depth, images.K, view.u, view.v, stencil_px=1, edge_rel=options.edge_rel)
    q, nd = d.points, d.normals
    ok = d.valid & ((nd * n_cam).sum(-1) > math.cos(math.radians(options.max_normal_angle_deg)))
    ok &= (X * n_cam).sum(-1) < 0  # the model normal faces the camera
    gap = X - q
    ok &= (gap * gap).sum(-1) < options.max_distance_m**2
    return Correspondences(q, nd, ok)


def geometry_rows(
    corr: Correspondences, view: View, options: ExpressionOptions, normals: Tensor | None = None
) -> Rows:
    """Point-to-plane rows for fixed correspondences at the view's x: ``r(x') = n . (X(x') - q)
    = A x' - b`` exactly (linear in x'), ``b = -n . (X - moved - q)`` (``X - moved``: the posed
    neutral). ``n``: the data normals, or ``normals`` (B, N, 3) camera frame (the model's:
    ``geometry_normals: model``), held for the round."""
    n, q, ok = (corr.normals if normals is None else normals), corr.points, corr.valid
    b = torch.where(ok, -((view.X - view.moved - q) * n).sum(-1), 0.0)
    return Rows(b, ok.to(b.dtype) / options.sigma_geo_m**2, n, view.X)


class GeometryTerm(RowTerm):
    """``E_geo`` (module docstring), re-associated every round at the round's gate."""

    name = "geometry"

    def rows(self, state: FitState) -> Rows:
        corr = associate(state.model, state.pose, state.x, state.images, state.options, state.view)
        normals = None
        # model (or auto: the tracker decides), from the frame's second round on: the first
        # round's weights are the previous frame's, whose normals are another expression's
        if state.options.geometry_normals != "data" and not state.first:
            normals = state.model.blended_normals(state.x) @ state.pose.rotation.mT
        return geometry_rows(corr, state.view, state.options, normals)
