"""The tracker's typed configuration, filled from YAML (``configs/track.yaml``) with overrides.

``TrackConfig`` has one section per stage: ``rigid`` (ICP), ``filter`` (the temporal pose
filter), ``detect`` (detection on a loss), ``loss`` (when a frame counts as lost),
``expression`` (the non-rigid fit) and ``adapt`` (online adaptation of the rig to the person).
``load_config(path, overrides)`` starts from the dataclass defaults, applies the YAML file's
sections, then ``key.sub=value`` overrides (values parsed as YAML scalars), by
``torchface.config.load``. An unknown key, a value of the wrong type, out of range or not one of
a setting's choices (``detect.method``, ``rigid.icp.normals``, ``expression.texture_reference``,
``expression.landmarks.robust``) is a ``ConfigError`` naming the key and what is allowed;
nothing falls back to a default silently.

>>> from torchface.config import ConfigError
>>> try:
...     load_config(None, ["expression.texture_reference=last"])
... except ConfigError as e:
...     print(e)
expression.texture_reference: expected one of ['rig', 'previous', 'first'], got 'last'
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

from torchface.adaptation.online import AdaptOptions
from torchface.config import load, ranged, ranged_items
from torchface.errors import TorchfaceError
from torchface.registration.detect import DetectOptions
from torchface.registration.filter import FilterOptions
from torchface.registration.icp import IcpOptions, RegionWeights
from torchface.registration.options import ExpressionOptions, LandmarkOptions

TextureReference = Literal["rig", "previous", "first"]
"""Where the texture term's target intensities come from (``ExpressionConfig``)."""
TEXTURE_REFERENCES: tuple[TextureReference, ...] = get_args(TextureReference)


@dataclass(frozen=True)
class LossOptions:
    """When a tracked frame counts as lost.

    min_inlier_ratio: kept ICP pairs / camera-facing model points below this
    max_rmse_m: point-to-plane RMS residual above this
    max_jump_deg, max_jump_m: pose change from the previous frame above this (implausible)
    """

    min_inlier_ratio: float = ranged(0.3, 0, 1)
    max_rmse_m: float = ranged(0.004, 0, 1, lo_open=True)
    max_jump_deg: float = ranged(15.0, 0, 180, lo_open=True)
    max_jump_m: float = ranged(0.04, 0, 10, lo_open=True)

    def __post_init__(self) -> None:
        if not 0 <= self.min_inlier_ratio <= 1:
            raise TorchfaceError(
                f"min_inlier_ratio: expected a ratio in [0, 1], got {self.min_inlier_ratio!r}"
            )
        for name in ("max_rmse_m", "max_jump_deg", "max_jump_m"):
            v = getattr(self, name)
            if not v > 0:
                raise TorchfaceError(f"{name}: expected > 0, got {v!r}")


def _track_icp() -> IcpOptions:
    # from the previous frame's pose, a 30 Hz frame apart, the head has moved a few millimetres
    # and degrees: two steps with a gate that shrinks fast, stopping early below 1 mrad / 0.2 mm;
    # with ``expression.joint`` the expression fit refines the pose after
    return IcpOptions(
        max_iterations=2, gate_decay=0.4, converge_rotation_rad=1e-3, converge_translation_m=2e-4
    )


def _init_icp() -> IcpOptions:
    # from a detection the head may be 2-3 cm and ~20 degrees off: a wide gate that shrinks slowly
    return IcpOptions(max_iterations=30, initial_distance_m=0.06, gate_decay=0.8)


@dataclass(frozen=True)
class RigidConfig:
    """The rigid stage.

    max_points: model vertices used by ICP (evenly strided over the weighted ones)
    icp: ICP while tracking (started from the previous frame's pose)
    init_icp: ICP after a detection (start and recovery)
    weights: per-region vertex weights
    """

    max_points: int = ranged(1500, 50, 200_000)
    icp: IcpOptions = field(default_factory=_track_icp)
    init_icp: IcpOptions = field(default_factory=_init_icp)
    weights: RegionWeights = field(default_factory=RegionWeights)

    def __post_init__(self) -> None:
        if not (isinstance(self.max_points, int) and 50 <= self.max_points <= 200_000):
            raise TorchfaceError(f"max_points: expected an int in [50, 200000], got {self.max_points!r}")


@dataclass(frozen=True)
class ExpressionConfig:
    """The expression stage: the MAP fit of the weights with the pose fixed (``fit``), or a
    fixed expression. ``weights`` (shape name -> value in [0, 1]) is the fixed expression, or
    the first frame's start when fitting. ``texture_reference``: where the texture term's
    target intensities come from — ``rig`` (the rig's own texture, shaded as each frame shows
    it: no drift; a rig without a texture falls back to ``previous``), ``previous`` (the last
    tracked frame at its solution: model-based optical flow between consecutive frames) or
    ``first`` (the first tracked frame, kept; shading changes with pose and expression bias
    it). ``joint``: after the rigid stage, refine the head pose (6 unbounded unknowns) together
    with the weights in the same solve, instead of fitting the weights with the filtered pose
    fixed. ``landmarks``: the landmark term (``torchface.registration.terms.landmarks``), used on
    the frames that carry landmarks when the rig has a landmark embedding."""

    fit: bool = True
    weights: dict[str, float] = ranged_items(dict, 0, 1)
    texture_reference: TextureReference = "rig"
    joint: bool = True
    # the tracker's fit directs its depth rows along the model's normals where the rig is the
    # person's (``geometry_normals: auto``: ``tracking.expression``); the bare fit's default
    # keeps the depth's, whose start may be far from the answer
    solver: ExpressionOptions = field(default_factory=lambda: ExpressionOptions(geometry_normals="auto"))
    landmarks: LandmarkOptions = field(default_factory=LandmarkOptions)

    def __post_init__(self) -> None:
        ref = self.texture_reference
        if ref not in TEXTURE_REFERENCES:
            allowed = list(TEXTURE_REFERENCES)
            raise TorchfaceError(f"texture_reference: expected one of {allowed}, got {ref!r}")
        for k, v in self.weights.items():
            if not (isinstance(v, int | float) and 0 <= v <= 1):
                raise TorchfaceError(f"weights.{k}: expected a weight in [0, 1], got {v!r}")


@dataclass(frozen=True)
class TrackConfig:
    """The tracker's settings, one section per stage (module docstring)."""

    rigid: RigidConfig = field(default_factory=RigidConfig)
    filter: FilterOptions = field(default_factory=FilterOptions)
    detect: DetectOptions = field(default_factory=DetectOptions)
    loss: LossOptions = field(default_factory=LossOptions)
    expression: ExpressionConfig = field(default_factory=ExpressionConfig)
    adapt: AdaptOptions = field(default_factory=AdaptOptions)


DEFAULT_CONFIG = Path(__file__).resolve().parents[2] / "configs" / "track.yaml"


# ------------------------------------------------------------------------------ loading
def load_config(
    path: str | os.PathLike[str] | None = None, overrides: Iterable[str] | Mapping[str, Any] = ()
) -> TrackConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``overrides``.

    overrides: ``"rigid.icp.max_iterations=4"`` strings or a flat mapping of dotted keys
    """
    return load(TrackConfig, path, overrides)
