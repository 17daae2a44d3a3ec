"""Adaptive temporal filter of head poses: a constant-velocity fit over an adaptive sliding window.

From the paper (Weise et al. 2011, sec. 5): the filtered pose of frame i is computed from the
last ``window`` raw poses with weights ``w_j = exp(-j * s_i)`` for the pose j frames back, where
``s_i`` is the largest per-frame speed inside the window, in units of the configured scales,
divided by ``strength``:
``speed_k = max(|t_k - t_(k-1)| / translation_scale_m, angle(R_k, R_(k-1)) / rotation_scale_deg)``.
(The window maximum, not the newest speed alone, so that a head that stops after a turn is not
pulled towards the poses of the turn still in the window.) A still head gives nearly uniform
weights over the whole window; a fast turn gives weights that vanish beyond the newest pose, so
the output is the raw pose.

Not from the paper: the paper takes the weighted *mean* of the window, which trails a moving head
by ``sum_j j w_j / sum_j w_j`` frames (measured with window 5 and 1 deg per unit of speed: about
one frame at 0.5 deg/frame, three times the error of its input pose). Here the same weights go
into a weighted least-squares fit of a constant-velocity model ``x_j = a - b j`` to the window,
evaluated at the newest frame (j = 0): the output is the intercept ``a = sum_j h_j x_j`` with
``h_j = w_j (S2 - S1 j) / (S0 S2 - S1^2)``, ``S_k = sum_j w_j j^k``, so ``sum_j h_j = 1`` and
``sum_j h_j j = 0``: a constant-velocity motion passes through unchanged (no lag), and noise is
still averaged over the window (white noise is scaled by ``sqrt(sum_j h_j^2)``, ``last_gain``).
Only a change of velocity inside the window (a start or stop) leaves an error, and the paper's
adaptive weights shrink the window exactly when the head moves fast. Translations are fitted
in the camera frame; rotations in the tangent space of the newest pose,
``x_j = log(R_0^T R_j)`` (exact for a constant angular velocity), and the output is
``R_0 exp(a)``. Poses are ``cam_from_head`` as ``Rigid`` with rotation (3, 3), translation (3,);
float64 inside.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from torchface.config import ranged
from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid, rodrigues


@dataclass(frozen=True)
class FilterOptions:
    """window: poses fitted (1 = off; 2 passes the newest pose through);
    strength: > 1 smooths more, < 1 less (divides the speed);
    translation_scale_m, rotation_scale_deg: per-frame motion that counts as one unit of speed
    (older poses' weights fall by a factor e per frame back at one unit)."""

    window: int = ranged(8, 1, 60)
    strength: float = ranged(1.0, 0, 1000, lo_open=True)
    translation_scale_m: float = ranged(0.00875, 0, 1, lo_open=True)
    rotation_scale_deg: float = ranged(3.5, 0, 180, lo_open=True)

    def __post_init__(self) -> None:
        if not (isinstance(self.window, int) and 1 <= self.window <= 60):
            raise TorchfaceError(f"window: expected an int in [1, 60], got {self.window!r}")
        for name in ("strength", "translation_scale_m", "rotation_scale_deg"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and v > 0 and math.isfinite(v)):
                raise TorchfaceError(f"{name}: expected a positive number, got {v!r}")


def rotation_angle_deg(Ra: Tensor, Rb: Tensor) -> Tensor:
    """Geodesic angle between rotations (..., 3, 3) in degrees."""
    c = ((Ra.transpose(-1, -2) @ Rb).diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    return torch.rad2deg(torch.arccos(c.clamp(-1.0, 1.0)))  # clamp: acos has infinite slope at +-1


def window_weights(speed: float, n: int) -> Tensor:
    """(n,) weights of the poses 0..n-1 frames back (newest first) at a speed ``speed`` >= 0."""
    return torch.from_numpy(_window_weights(speed, n))


def _window_weights(speed: float, n: int) -> np.ndarray:
    return np.exp(-np.arange(n, dtype=np.float64) * speed)


def constant_velocity_coefficients(weights: Tensor) -> Tensor:
    """(n,) coefficients h of the weighted least-squares line through samples 0..n-1 frames back,
    evaluated at 0 (the newest): intercept = sum_j h_j x_j. weights: (n,) >= 0, newest first.

    sum h = 1 and sum h_j j = 0. When the weights leave no line to fit (n = 1, or
    ``det = S0 S2 - S1^2 <= 1e-12`` with the weights relative to the heaviest) h picks the
    heaviest sample."""
    if weights.ndim != 1 or weights.numel() == 0 or bool((weights < 0).any()) or not float(weights.max()) > 0:
        raise TorchfaceError(
            f"weights: expected (n,) >= 0, n >= 1, with a positive one, got {weights.tolist()}"
        )
    return torch.from_numpy(_coefficients(weights.detach().to(torch.float64).cpu().numpy()))


def _coefficients(weights: np.ndarray) -> np.ndarray:
    """``constant_velocity_coefficients`` of checked float64 weights, in numpy: the filter runs
    once per frame on a handful of numbers, where torch's per-operation cost dominates."""
    w = weights / weights.max()
    j = np.arange(len(w), dtype=np.float64)
    s0, s1, s2 = w.sum(), (w * j).sum(), (w * j * j).sum()
    det = s0 * s2 - s1 * s1  # = sum_{k<l} w_k w_l (l - k)^2 >= the weight besides the largest (1)
    if len(w) < 2 or float(det) <= 1e-12:
        h = np.zeros_like(w)
        h[int(np.argmax(w))] = 1.0
        return h
    return w * (s2 - s1 * j) / det


def fit_constant_velocity(rotations: Tensor, translations: Tensor, weights: Tensor) -> Rigid:
    """The constant-velocity pose at the newest sample. rotations: (n, 3, 3); translations: (n, 3);
    weights: (n,), all newest first -> one pose (float64). Rotations are fitted as
    log(R_0^T R_j) in the tangent space of the newest, R_0."""
    h = constant_velocity_coefficients(weights).numpy()
    R, t = _fit_constant_velocity(
        rotations.detach().to(torch.float64).numpy(), translations.detach().to(torch.float64).numpy(), h
    )
    return Rigid(torch.from_numpy(R), torch.from_numpy(t))


def _fit_constant_velocity(R: np.ndarray, t: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial.transform import Rotation

    tangent = Rotation.from_matrix(R[0].T @ R).as_rotvec()  # (n, 3); exactly zero for the newest
    return R[0] @ rodrigues(h @ tangent), h @ t


def _angle_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (float(np.trace(Ra.T @ Rb)) - 1) / 2
    return math.degrees(math.acos(min(max(c, -1.0), 1.0)))  # clamp: acos has infinite slope at +-1


class PoseFilter:
    """Streams poses through the adaptive filter; ``reset`` after a loss of tracking.

    After each ``update``: ``last_speed`` is the speed s of the weights, ``last_gain`` the factor
    by which white noise of the raw poses is scaled, ``sqrt(sum_j h_j^2)`` (1 = no smoothing)."""

    def __init__(self, options: FilterOptions | None = None) -> None:
        self.options = options or FilterOptions()
        self._R: deque[np.ndarray] = deque(maxlen=self.options.window)  # float64, newest first
        self._t: deque[np.ndarray] = deque(maxlen=self.options.window)
        self._speeds: deque[float] = deque(maxlen=max(1, self.options.window - 1))
        self.last_speed = 0.0
        self.last_gain = 1.0

    def reset(self) -> None:
        self._R.clear()
        self._t.clear()
        self._speeds.clear()
        self.last_speed = 0.0
        self.last_gain = 1.0

    def __len__(self) -> int:
        return len(self._R)

    def update(self, pose: Rigid) -> Rigid:
        """Add the newest raw pose (rotation (3, 3), translation (3,)); return the filtered one."""
        R = pose.rotation.detach().to(torch.float64).cpu().numpy()
        t = pose.translation.detach().to(torch.float64).cpu().numpy()
        o = self.options
        if self._R:
            dt = float(np.linalg.norm(t - self._t[0]))
            dr = _angle_deg(R, self._R[0])
            self._speeds.append(max(dt / o.translation_scale_m, dr / o.rotation_scale_deg))
            self.last_speed = max(self._speeds) / o.strength
        self._R.appendleft(R)
        self._t.appendleft(t)
        if len(self._R) <= 2:  # a line through two poses is the newest pose
            self.last_gain = 1.0
            Rf, tf = R, t
        else:
            h = _coefficients(_window_weights(self.last_speed, len(self._R)))
            self.last_gain = float(np.linalg.norm(h))
            Rf, tf = _fit_constant_velocity(np.stack(self._R), np.stack(self._t), h)
        like_R, like_t = pose.rotation, pose.translation
        return Rigid(
            torch.from_numpy(Rf).to(device=like_R.device, dtype=like_R.dtype),
            torch.from_numpy(tf).to(device=like_t.device, dtype=like_t.dtype),
        )
