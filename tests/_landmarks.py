"""A synthetic surface with known landmark points for the landmark-embedding tests: a smooth dome
rig, points on it, and a detector that projects them in the view an image names."""

from __future__ import annotations

import numpy as np
import torch

from torchface.geometry.camera import Intrinsics
from torchface.landmarks import embedding as E
from torchface.landmarks.types import LANDMARK_COUNT, Landmarks
from torchface.models.rig import Rig

K = Intrinsics.kinect_v1()
VIEWS = (E.View(0.0), E.View(-12.0), E.View(12.0), E.View(0.0, 8.0))


def dome_rig(n: int = 24, hole: bool = False) -> Rig:
    """A smooth dome facing +z (model frame), 0.16 x 0.20 m, every vertex in ``face``."""
    xs, ys = np.meshgrid(np.linspace(-0.08, 0.08, n), np.linspace(-0.10, 0.10, n), indexing="xy")
    z = 0.03 * np.exp(-(xs**2 / 0.006 + ys**2 / 0.01))
    V = np.stack([xs.ravel(), ys.ravel(), z.ravel()], axis=1)
    tris = []
    for r in range(n - 1):
        if hole and r == n // 2:
            continue  # a slit across the middle: a closed mouth's opening
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            tris += [(a, b, e), (a, e, d)]  # counter-clockwise seen from +z
    Vn = len(V)
    face = torch.ones(Vn, dtype=torch.bool)
    none = torch.zeros(Vn, dtype=torch.bool)
    return Rig(
        neutral=torch.from_numpy(V),
        deltas=torch.zeros(0, Vn, 3, dtype=torch.float64),
        triangles=torch.tensor(tris),
        names=(),
        regions={"face": face, "mouth": none, "eye_left": none, "eye_right": none, "rigid": face},
        meta={"name": "dome"},
    )


def random_surface_points(rig: Rig, count: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(count,) triangle positions and (count, 3) interior barycentrics, away from the border."""
    rng = np.random.default_rng(seed)
    F = rig.triangles.numpy()
    V = rig.neutral.numpy()
    centre = V[F].mean(axis=1)
    inner = np.flatnonzero((np.abs(centre[:, 0]) < 0.06) & (np.abs(centre[:, 1]) < 0.08))
    tri = rng.choice(inner, size=count)
    b = rng.uniform(0.1, 1.0, size=(count, 3))
    return tri, b / b.sum(axis=1, keepdims=True)


class ProjectingDetector:
    """Injected detector: projects known model-frame points with the pose of the view whose
    index the image carries (pixel [0, 0, 0])."""

    def __init__(self, rig: Rig, points: np.ndarray, views: tuple[E.View, ...]) -> None:
        self.points, self.views = points, views
        self.centre = E.face_centre(rig)
        self.calls = 0

    def __call__(self, rgb: np.ndarray) -> Landmarks | None:
        self.calls += 1
        R, t = E.view_pose(self.views[int(rgb[0, 0, 0])], self.centre)
        cam = self.points @ R.T + t
        uv = cam[:, :2] / cam[:, 2:3] * [K.fx, K.fy] + [K.cx, K.cy]
        return Landmarks(uv, np.ones(LANDMARK_COUNT), 1.0)


def view_images(n: int) -> list[np.ndarray]:
    return [np.full((4, 4, 3), i, dtype=np.uint8) for i in range(n)]
