"""Settings of the expression fit (``torchface.registration.expression``) and its error type.

The energy each setting weighs or gates is in the module docstrings of the terms
(``torchface.registration.terms``); configs/track.yaml gives the defaults and their ranges.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

from torchface.config import ranged, ranged_items
from torchface.errors import TorchfaceError


class ExpressionError(TorchfaceError):
    """Bad expression-fitting settings or inputs."""


RobustLoss = Literal["geman_mcclure", "huber", "none"]
"""How a landmark's weight falls with its reprojection error (``LandmarkOptions.robust``)."""
ROBUST_LOSSES: tuple[RobustLoss, ...] = get_args(RobustLoss)
IrisUse = Literal["auto", "on", "off"]
"""Whether the iris landmarks take part (``LandmarkOptions.irises``)."""
IRIS_USES: tuple[IrisUse, ...] = get_args(IrisUse)

GeometryNormals = Literal["data", "model", "auto"]
"""The geometry term's point-to-plane direction (``ExpressionOptions.geometry_normals``)."""
GEOMETRY_NORMALS: tuple[GeometryNormals, ...] = get_args(GeometryNormals)


def _default_groups() -> dict[str, float]:
    # measured on renders of the default and ICT rigs (our landmarker against the embedding's
    # points projected at the truth): lids, lips, corners 0.6-1.3 px median; ``unstable``
    # (points whose place differed between the embedding's views) 2.2-2.9 px, so a quarter of
    # the weight (1 / error^2); ``contour`` 3.4-4.2 px, and silhouette points slide along the
    # surface as the head turns: no fixed place on the rig
    return {"contour": 0.0, "unstable": 0.25}


@dataclass(frozen=True)
class LandmarkOptions:
    """The landmark reprojection term (``terms.landmarks``): 2D landmarks of the colour image
    against the projections of their places on the rig. They travel with the fit's landmark
    target (``terms.landmarks.LandmarkTarget``), not in ``ExpressionOptions``: the tracker's
    config has them as ``expression.landmarks``.

    enabled: use the term when the frame has landmarks and the rig a landmark embedding
    sigma_px: the landmarks' noise scale (pixels of the colour image)
    robust, robust_scale_px: iteratively reweighted per landmark from its reprojection error
        e, recomputed every round: ``geman_mcclure`` ``(c^2 / (c^2 + e^2))^2``, ``huber``
        ``min(1, c / e)``, ``none``; c = ``robust_scale_px``
    outlier_px: a landmark whose reprojection error exceeds this is left out of the round
    min_presence: the landmarker's face score below which a frame's landmarks are not used
    min_confidence: a landmark of lower confidence is left out (above it, its confidence
        multiplies its weight)
    back_facing: also use landmarks whose place on the rig faces away from the camera (the
        landmarker guesses those)
    groups: the embedding's group name -> weight in [0, 1] (0 leaves the group out); a
        landmark's weight is the product of the weights of the listed groups it is in (1 in
        none), so a quality group (``unstable``) scales whatever else the point is; groups the
        embedding lacks are skipped; ``other`` names the face-mesh points in none of
        MediaPipe's named groups (cheeks, forehead, chin: ``terms.landmarks.OTHER_GROUP``)
    irises: the iris landmarks (ids from 468 on): ``auto`` uses them when some shape of the rig
        moves them (the rig's eyes turn), ``on``, ``off``
    offset_px: the colour image's registration to the depth is approximate (a Kinect v1's by
        1-3 px): every frame's landmarks share an unknown 2D offset, a Gaussian of this std in
        pixels, eliminated from the term's normal equations (0: no offset); wide, so that it
        only keeps the offset determined when few landmarks are kept
    """

    enabled: bool = True
    sigma_px: float = ranged(2.0, 0, 1000, lo_open=True)
    robust: RobustLoss = "geman_mcclure"
    robust_scale_px: float = ranged(5.0, 0, 1000, lo_open=True)
    outlier_px: float = ranged(25.0, 0, 10000, lo_open=True)
    min_presence: float = ranged(0.5, 0, 1)
    min_confidence: float = ranged(0.0, 0, 1)
    back_facing: bool = False
    groups: dict[str, float] = ranged_items(_default_groups, 0, 1)
    irises: IrisUse = "auto"
    offset_px: float = ranged(10.0, 0, 1000)

    def __post_init__(self) -> None:
        for name in ("sigma_px", "robust_scale_px", "outlier_px"):
            if not getattr(self, name) > 0:
                raise ExpressionError(f"landmarks.{name}: expected > 0, got {getattr(self, name)}")
        if not self.offset_px >= 0:
            raise ExpressionError(f"landmarks.offset_px: expected >= 0, got {self.offset_px}")
        for name in ("min_presence", "min_confidence"):
            if not 0 <= getattr(self, name) <= 1:
                raise ExpressionError(f"landmarks.{name}: expected in [0, 1], got {getattr(self, name)}")
        if self.robust not in ROBUST_LOSSES:
            allowed = list(ROBUST_LOSSES)
            raise ExpressionError(f"landmarks.robust: expected one of {allowed}, got {self.robust!r}")
        if self.irises not in IRIS_USES:
            raise ExpressionError(f"landmarks.irises: expected one of {list(IRIS_USES)}, got {self.irises!r}")
        for k, v in self.groups.items():
            if not (isinstance(v, int | float) and 0 <= v <= 1):
                raise ExpressionError(f"landmarks.groups.{k}: expected a weight in [0, 1], got {v!r}")


@dataclass(frozen=True)
class ExpressionOptions:
    """Weights and limits of the expression fit (the terms' docstrings give the energy)."""

    sigma_geo_m: float = ranged(1e-3, 0, 1, lo_open=True)
    # chosen on a validation take, not the benchmark's (see configs/track.yaml)
    sigma_im: float = ranged(0.05, 0, 10, lo_open=True)
    prior_weight: float = ranged(1.0, 0, 1e6)
    use_texture: bool = True
    use_prior: bool = True
    outer_iterations: int = ranged(2, 1, 100)  # re-association / re-linearisation rounds
    inner_iterations: int = ranged(4, 1, 100)  # solver iterations per round
    max_distance_m: float = ranged(0.01, 0, 1, lo_open=True)  # correspondence gate
    max_normal_angle_deg: float = ranged(60.0, 0, 90, lo_open=True)  # model vs data normal
    # the point-to-plane direction (``terms.geometry``): ``data`` the depth's normal (a 3 x 3
    # stencil: noisy on Kinect depth), ``model`` the model's at the round's weights (its neutral
    # normals plus each shape's change of them, blended, ``ExpressionModel.normal_deltas``);
    # ``auto`` is ``model`` here, and the tracker's ``data`` for a track's first fit and while it
    # fits a rig to another face (``torchface.tracking.expression``): the model's normals are a
    # good direction only where the model is the person's surface, near the answer (from a start
    # far from it the model's normals are another expression's: the depth's converge faster)
    geometry_normals: GeometryNormals = "data"
    # depth discontinuity: neighbour differs by more than this x depth
    edge_rel: float = ranged(0.02, 0, 10, lo_open=True)
    # intensity residual beyond which texture weights fall off (Huber)
    # the rig regions where texture matters most (depth sees little of lids and brows sliding
    # along the surface); regions a rig lacks are skipped
    texture_huber: float = ranged(0.02, 0, 10, lo_open=True)
    texture_regions: tuple[str, ...] = ("mouth", "eye_left", "eye_right", "brow_left", "brow_right")
    texture_region_gain: float = ranged(3.0, 0, 1000)  # texture weight in ``texture_regions`` vs elsewhere
    texture_regions_only: bool = True  # texture rows only in ``texture_regions`` (faster)
    # texture rows also where the depth sees through the vertex (an eyelid the model closes too
    # far over an eye the data shows open): only a nearer surface hides a vertex
    texture_free_space: bool = True
    # the rig's texture is filtered to what one camera pixel sees: a Gaussian of this std in
    # pixels (pixel footprint and lens blur; measured on our renders: 0.65)
    texture_footprint_px: float = ranged(0.65, 0, 100)
    max_vertices: int = ranged(4000, 1, 1_000_000)  # subsample the face for speed (every k-th vertex)
    # a first frame (no previous solution near it): more rounds, the gate shrinking from wide
    init_outer_iterations: int = ranged(8, 1, 200)
    init_distance_m: float = ranged(0.04, 0, 1, lo_open=True)
    # ... and several starts solved as one batch: x0, and x0 with each of the ``init_starts``
    # shapes that move the face most set to ``init_start_weight``; the start whose solution
    # explains the depth best (truncated point-to-plane) wins. Expressions far from the neutral
    # (a wide-open jaw slides the chin along itself) have no local path from x0.
    init_starts: int = ranged(3, 0, 100)
    init_start_weight: float = ranged(0.6, 0, 1)
    # joint refinement: the start pose (ICP, then the temporal filter) is a Gaussian prior on
    # the refined pose, so the refinement moves it only as far as the data insist and the
    # filter's smoothing survives; 0 = no pose prior
    joint_pose_sigma_deg: float = ranged(0.3, 0, 180)
    joint_pose_sigma_m: float = ranged(0.0005, 0, 1)

    def __post_init__(self) -> None:
        for name in ("sigma_geo_m", "sigma_im", "max_distance_m", "edge_rel", "texture_huber"):
            if not getattr(self, name) > 0:
                raise ExpressionError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.prior_weight < 0:
            raise ExpressionError(f"prior_weight: expected >= 0, got {self.prior_weight}")
        if self.outer_iterations < 1 or self.inner_iterations < 1:
            raise ExpressionError("outer_iterations and inner_iterations must be >= 1")
        if not 0 < self.max_normal_angle_deg <= 90:
            raise ExpressionError(
                f"max_normal_angle_deg: expected in (0, 90], got {self.max_normal_angle_deg}"
            )
        for name in (
            "texture_footprint_px",
            "joint_pose_sigma_deg",
            "joint_pose_sigma_m",
            "init_start_weight",
        ):
            if not getattr(self, name) >= 0:
                raise ExpressionError(f"{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("max_vertices", "init_outer_iterations"):
            if not getattr(self, name) >= 1:
                raise ExpressionError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.init_starts < 0:
            raise ExpressionError(f"init_starts: expected >= 0, got {self.init_starts}")
        if not self.init_distance_m > 0:
            raise ExpressionError(f"init_distance_m: expected > 0, got {self.init_distance_m}")
        if self.geometry_normals not in GEOMETRY_NORMALS:
            raise ExpressionError(
                f"geometry_normals: expected one of {list(GEOMETRY_NORMALS)}, got {self.geometry_normals!r}"
            )
        if self.texture_regions_only and not self.texture_region_gain > 1:
            raise ExpressionError(
                f"texture_region_gain: expected > 1 with texture_regions_only (the rows are the "
                f"vertices with a gain above 1), got {self.texture_region_gain}"
            )
