"""The model as the camera sees it at one (weights, pose): what every term of a round shares."""

from __future__ import annotations

from dataclasses import dataclass

from torch import Tensor

from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid
from torchface.registration.face_model import ExpressionModel


@dataclass(frozen=True)
class View:
    """The model seen by the camera at one (weights, pose).

    X: (B, N, 3) posed vertices, camera frame; n_cam: (B, N, 3) their (neutral) normals;
    u, v: (B, N) subpixel projections; iz: (B, N) 1 / depth
    """

    X: Tensor
    n_cam: Tensor
    u: Tensor
    v: Tensor
    iz: Tensor

    @classmethod
    def of(cls, model: ExpressionModel, pose: Rigid, x: Tensor, K: Tensor) -> View:
        """pose: ``cam_from_head`` (B,); x: (B, m) weights; K: (B, 3, 3)."""
        R, t = pose.rotation, pose.translation
        X = model.vertices(x) @ R.mT + t.unsqueeze(1)
        p = project(X, K)
        return cls(X, model.neutral_normals @ R.mT, p.u, p.v, p.iz)

    def rows(self, index: Tensor | None) -> View:
        """The view of the vertices ``index`` only (None: all)."""
        if index is None:
            return self
        return View(
            self.X[:, index], self.n_cam[:, index], self.u[:, index], self.v[:, index], self.iz[:, index]
        )
