"""The model as the camera sees it at one (weights, pose): what every term of a round shares."""

from __future__ import annotations

from dataclasses import dataclass, fields

from torch import Tensor

from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel


@dataclass(frozen=True)
class View:
    """The model seen by the camera at one (weights, pose).

    X: (B, N, 3) posed vertices, camera frame; n_cam: (B, N, 3) their (neutral) normals;
    u, v: (B, N) subpixel projections; iz: (B, N) 1 / depth; moved: (B, N, 3) the expression's
    displacement of each vertex, camera axes: ``R sum_k x_k delta_kv`` (so that ``X - moved`` is
    the posed neutral)
    """

    X: Tensor
    n_cam: Tensor
    u: Tensor
    v: Tensor
    iz: Tensor
    moved: Tensor

    @classmethod
    def of(cls, model: ExpressionModel, pose: Rigid, x: Tensor, K: Tensor) -> View:
        """pose: ``cam_from_head`` (B,); x: (B, m) weights; K: (B, 3, 3)."""
        R, t = pose.rotation, pose.translation
        # moved[b, n, :] = R[b] sum_k x[b, k] deltas[k, n, :]
        moved = (x @ model.deltas.reshape(model.deltas.shape[0], -1)).view(x.shape[0], -1, 3) @ R.mT
        # the neutral and its normals rotated in one product (``ExpressionModel.rest``)
        X0, n_cam = (model.rest @ R.mT).split(model.neutral.shape[0], dim=1)
        X = X0 + t.unsqueeze(1) + moved
        p = project(X, K)
        return cls(X, n_cam, p.u, p.v, p.iz, moved)

    def rows(self, index: Tensor | None) -> View:
        """The view of the vertices ``index`` only (None: all)."""
        if index is None:
            return self
        # index_select: several times cheaper than advanced indexing at these sizes
        return View(*(getattr(self, f.name).index_select(1, index) for f in fields(self)))


def sample_of(t: Tensor, i: int) -> Tensor:
    """``t[i]`` in memory of its own: BLAS results can depend on where an operand starts in
    memory, and a batch's sample i > 0 starts mid-buffer; a copy starts where a lone sample's
    array does, so that a batch gives the per-sample results bit for bit (no copy for B = 1)."""
    return t[0] if t.shape[0] == 1 else t[i].clone()
