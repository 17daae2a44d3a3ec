"""The adaptive constant-velocity pose filter: no lag on constant motion, less jitter on a still
head, the raw pose on a fast turn, a clean restart after a reset."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from tests._faces import head_pose, rotation_error_deg
from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix
from torchface.registration.filter import (
    FilterOptions,
    PoseFilter,
    constant_velocity_coefficients,
    fit_constant_velocity,
    window_weights,
)


def _jittered(n: int, seed: int, rot_deg: float = 0.08, trans_m: float = 0.0001) -> list[Rigid]:
    g = torch.Generator().manual_seed(seed)
    base = head_pose(5.0, -3.0, 0.0)
    out = []
    for _ in range(n):
        aa = torch.randn(3, generator=g, dtype=torch.float64) * math.radians(rot_deg)
        dt = torch.randn(3, generator=g, dtype=torch.float64) * trans_m
        out.append(Rigid(axis_angle_to_matrix(aa) @ base.rotation, base.translation + dt))
    return out


def _jitter(poses: list[Rigid]) -> tuple[float, float]:
    R = torch.stack([p.rotation for p in poses])
    t = torch.stack([p.translation for p in poses])
    return float(rotation_error_deg(R[1:], R[:-1]).mean()), float((t[1:] - t[:-1]).norm(dim=-1).mean())


def _constant_velocity(n: int) -> list[Rigid]:
    """A head turning at a constant 0.7 deg/frame about a tilted axis, moving 1.5 mm/frame."""
    base = head_pose(-20.0, 5.0, 2.0)
    omega = torch.tensor([0.3, 0.9, -0.2], dtype=torch.float64)
    omega = omega / omega.norm() * math.radians(0.7)
    v = torch.tensor([0.0015, -0.0004, 0.0007], dtype=torch.float64)
    return [
        Rigid(base.rotation @ axis_angle_to_matrix(i * omega), base.translation + i * v) for i in range(n)
    ]


def _reference_fit(poses: list[Rigid], weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Naive reference: scipy rotation logs, numpy weighted least squares of [1, -j] per coordinate."""
    n = len(poses)  # newest first
    R0 = Rotation.from_matrix(poses[0].rotation.numpy())
    x = np.concatenate(
        [
            np.stack([(R0.inv() * Rotation.from_matrix(p.rotation.numpy())).as_rotvec() for p in poses]),
            np.stack([p.translation.numpy() for p in poses]),
        ],
        axis=1,
    )  # (n, 6)
    A = np.stack([np.ones(n), -np.arange(n, dtype=np.float64)], axis=1)
    sw = np.sqrt(weights)[:, None]
    coef, *_ = np.linalg.lstsq(A * sw, x * sw, rcond=None)
    a = coef[0]
    return (R0 * Rotation.from_rotvec(a[:3])).as_matrix(), a[3:]


def test_fit_matches_naive_weighted_least_squares() -> None:
    g = torch.Generator().manual_seed(4)
    poses = []
    for i in range(7):  # a curved path with noise: the line does not fit exactly
        aa = torch.randn(3, generator=g, dtype=torch.float64) * 0.02
        poses.append(
            Rigid(
                head_pose(3.0 * i - 0.2 * i * i, 1.0 * i, 0.0).rotation @ axis_angle_to_matrix(aa),
                torch.tensor([0.001 * i * i, -0.002 * i, 0.75], dtype=torch.float64)
                + torch.randn(3, generator=g, dtype=torch.float64) * 1e-3,
            )
        )
    poses = poses[::-1]
    for w in (np.ones(7), np.exp(-0.6 * np.arange(7)), np.array([1.0, 0.2, 3.0, 0.0, 0.5, 1.0, 0.1])):
        out = fit_constant_velocity(
            torch.stack([p.rotation for p in poses]),
            torch.stack([p.translation for p in poses]),
            torch.from_numpy(w),
        )
        R_ref, t_ref = _reference_fit(poses, w)
        np.testing.assert_allclose(out.rotation.numpy(), R_ref, atol=1e-12)
        np.testing.assert_allclose(out.translation.numpy(), t_ref, atol=1e-12)


def test_stream_matches_naive_windows() -> None:
    # the whole update (speeds, window maximum, weights, fit) against a per-frame numpy recomputation
    o = FilterOptions(window=6, strength=1.3)
    g = torch.Generator().manual_seed(9)
    raw = []
    for i in range(25):
        aa = torch.randn(3, generator=g, dtype=torch.float64) * math.radians(0.3)
        yaw = 20.0 * math.sin(i / 4.0)
        t = torch.tensor([0.004 * i, 0.0, 0.75], dtype=torch.float64)
        raw.append(Rigid(head_pose(yaw, 0.0, 0.0).rotation @ axis_angle_to_matrix(aa), t))
    f = PoseFilter(o)
    for i, p in enumerate(raw):
        q = f.update(p)
        win = raw[max(0, i - o.window + 1) : i + 1][::-1]  # newest first
        if len(win) <= 2:
            R_ref, t_ref = win[0].rotation.numpy(), win[0].translation.numpy()
        else:
            speeds = []
            for a, b in zip(win[:-1], win[1:]):
                rel = Rotation.from_matrix(b.rotation.numpy().T @ a.rotation.numpy())
                ang = np.degrees(np.linalg.norm(rel.as_rotvec()))
                dist = np.linalg.norm(a.translation.numpy() - b.translation.numpy())
                speeds.append(max(dist / o.translation_scale_m, ang / o.rotation_scale_deg))
            s = max(speeds) / o.strength
            R_ref, t_ref = _reference_fit(win, np.exp(-s * np.arange(len(win))))
        np.testing.assert_allclose(q.rotation.numpy(), R_ref, atol=1e-12, err_msg=str(i))
        np.testing.assert_allclose(q.translation.numpy(), t_ref, atol=1e-12, err_msg=str(i))


def test_coefficients_preserve_lines() -> None:
    for w in (window_weights(0.0, 8), window_weights(0.4, 8), window_weights(3.0, 5)):
        h = constant_velocity_coefficients(w)
        j = torch.arange(len(h), dtype=torch.float64)
        assert abs(float(h.sum()) - 1) < 1e-12 and abs(float((h * j).sum())) < 1e-12
    # uniform weights over n: the textbook endpoint of a straight-line fit, (4n - 2 - 6j) / (n (n + 1))
    n = 6
    ref = (4 * n - 2 - 6 * torch.arange(n, dtype=torch.float64)) / (n * (n + 1))
    torch.testing.assert_close(constant_velocity_coefficients(torch.ones(n, dtype=torch.float64)), ref)
    # all the weight on the newest pose (the weights of the rest underflow): the newest pose
    h = constant_velocity_coefficients(window_weights(800.0, 4))
    assert torch.equal(h, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64))


def test_constant_velocity_has_no_lag() -> None:
    raw = _constant_velocity(40)
    for options in (FilterOptions(), FilterOptions(window=20, strength=50.0)):  # the second: uniform-ish
        f = PoseFilter(options)
        for i, p in enumerate(raw):
            q = f.update(p)
            # matrix entries: the geodesic angle by arccos resolves only ~1e-8 rad
            assert float((q.rotation - p.rotation).abs().max()) < 1e-9, i
            assert float((q.translation - p.translation).norm()) < 1e-12, i
        assert f.last_gain < 0.8  # smoothing was on, not bypassed


@pytest.mark.parametrize("seed", [0, 1])
def test_still_head_jitter_halved(seed: int) -> None:
    raw = _jittered(120, seed)
    f = PoseFilter()
    out = [f.update(p) for p in raw]
    (r0, t0), (r1, t1) = _jitter(raw[10:]), _jitter(out[10:])
    assert r1 < 0.5 * r0 and t1 < 0.5 * t0, (r0, r1, t0, t1)
    # and the still pose itself is estimated better than by one raw frame
    truth = head_pose(5.0, -3.0, 0.0)
    e_raw = rotation_error_deg(torch.stack([p.rotation for p in raw[10:]]), truth.rotation).mean()
    e_out = rotation_error_deg(torch.stack([p.rotation for p in out[10:]]), truth.rotation).mean()
    assert float(e_out) < 0.8 * float(e_raw)


def test_fast_turn_follows_and_settles() -> None:
    # 3 degrees and 3 mm per frame, then a sudden stop
    raw = [head_pose(-30.0 + 3.0 * min(i, 20), 0.0, 0.0, (0.003 * min(i, 20), 0.0, 0.75)) for i in range(30)]
    f = PoseFilter()
    out, gains = [], []
    for p in raw:
        out.append(f.update(p))
        gains.append(f.last_gain)
    err = [float(rotation_error_deg(q.rotation, p.rotation)) for q, p in zip(out, raw)]
    err_m = [float((q.translation - p.translation).norm()) for q, p in zip(out, raw)]
    # while turning at constant speed: exact (the paper's mean trails by 0.16 deg here)
    assert max(float((q.rotation - p.rotation).abs().max()) for q, p in zip(out[:21], raw[:21])) < 1e-9
    assert max(err_m[:21]) < 1e-12
    # the instant stop is the worst case of a constant-velocity model: an overshoot, under a fifth
    # of a frame's motion, that dies out as the turn leaves the window
    assert max(err[21:]) < 0.6 and max(err_m[21:]) < 0.0006, (err, err_m)
    assert all(b <= a + 1e-9 for a, b in zip(err[21:], err[22:])), err
    assert float((out[-1].rotation - raw[-1].rotation).abs().max()) < 1e-9
    assert min(gains[2:21]) > 0.8  # a fast head: little smoothing (a still head: about 0.4)


def test_window_one_is_identity_and_reset() -> None:
    raw = _jittered(5, 3)
    f = PoseFilter(FilterOptions(window=1))
    for p in raw:
        q = f.update(p)
        torch.testing.assert_close(q.rotation, p.rotation)
    g = PoseFilter()
    for p in raw:
        g.update(p)
    assert len(g) == 5 and g.last_gain < 1.0
    g.reset()
    assert len(g) == 0 and g.last_speed == 0.0
    # after a reset: the first two poses pass through, nothing of the old window is used
    far = [
        Rigid(p.rotation, p.translation + torch.tensor([0.05, 0.0, 0.0], dtype=torch.float64)) for p in raw
    ]
    for p in far[:2]:
        q = g.update(p)
        torch.testing.assert_close(q.translation, p.translation, atol=0, rtol=0)
    q = g.update(far[2])
    assert float((q.translation - far[2].translation).norm()) < 0.001  # jitter scale, not 5 cm


def test_float32_poses_come_back_float32() -> None:
    raw = _constant_velocity(6)
    f = PoseFilter()
    for p in raw:
        q = f.update(Rigid(p.rotation.float(), p.translation.float()))
    assert q.rotation.dtype == torch.float32 and q.translation.dtype == torch.float32
    torch.testing.assert_close(q.rotation.double(), raw[-1].rotation, atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "bad",
    [
        {"window": 0},
        {"window": 61},
        {"window": 2.5},
        {"strength": -1.0},
        {"translation_scale_m": 0.0},
        {"rotation_scale_deg": float("nan")},
    ],
)
def test_options_are_checked(bad: dict[str, float]) -> None:
    with pytest.raises(TorchfaceError, match=next(iter(bad))):
        FilterOptions(**bad)  # type: ignore[arg-type]


def test_coefficients_reject_weights_without_a_line() -> None:
    for bad in (torch.zeros(3), torch.tensor([]), torch.tensor([1.0, -1.0, 0.5]), torch.ones(2, 2)):
        with pytest.raises(TorchfaceError, match="weights"):
            constant_velocity_coefficients(bad)
