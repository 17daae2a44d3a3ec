"""A take with winks: a real take's weights with its blinks replaced by independent left and right
eyelid events, so that a tracker must keep the two eyes apart.

Real takes blink both eyes together nearly always; a tracker (and its prior) can score well on
them while moving both lids as one. ``with_winks`` keeps every other shape of the take and
writes ``eyeBlinkLeft`` / ``eyeBlinkRight`` from a schedule of events, one every 0.4-1.4 s:

- ``left`` / ``right``: a wink, one lid closing to 0.8-1.0 and held 0.15-0.6 s while the other
  stays near rest (at most 0.12, a sympathetic twitch);
- ``both``: an ordinary blink, both lids together (a few per cent and up to a frame apart);
- ``half``: one lid half closed (0.35-0.65), held 0.2-0.8 s (a squint-like narrowing).

Each event closes with a smoothstep ramp of 70-120 ms and opens more slowly (150-260 ms), as
lids do (``torchface.synth.animation``'s blink figures). Between events each lid rests at its own
slowly drifting level (0.02-0.10, as ARKit never reads exactly 0). Sides are the subject's own
(ARKit's ``Left``).

``write_wink_take(src, out, seed)`` writes the result as a Live Link Face CSV (ARKit 52 names,
the source's frame times) that ``SynthConfig(weights=...)`` reads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchface.errors import TorchfaceError
from torchface.models.names import ARKIT52

__all__ = ["WinkSchedule", "wink_curves", "with_winks", "write_wink_take"]

_LEFT = ARKIT52.index("eyeBlinkLeft")
_RIGHT = ARKIT52.index("eyeBlinkRight")
KINDS = ("left", "right", "both", "half")
KIND_P = (0.3, 0.3, 0.25, 0.15)


class WinkError(TorchfaceError):
    """Bad input to the wink take (times, weights or the source file)."""


@dataclass(frozen=True)
class WinkSchedule:
    """The events of a wink take: ``(kind, start_s, end_s)`` each, and the curves (T, 2) as
    (left, right) blink weights in [0, 1]."""

    events: list[tuple[str, float, float]]
    curves: np.ndarray


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _pulse(t: np.ndarray, t0: float, close: float, hold: float, open_: float) -> np.ndarray:
    """0 before t0, up to 1 over ``close`` s, held ``hold`` s, back to 0 over ``open_`` s."""
    up = _smoothstep((t - t0) / close)
    down = 1.0 - _smoothstep((t - (t0 + close + hold)) / open_)
    return np.minimum(up, down)


def wink_curves(times: np.ndarray, seed: int = 0) -> WinkSchedule:
    """Left and right blink curves (T, 2) over ``times`` (T,) seconds from a seeded schedule
    (module docstring)."""
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or len(t) < 2 or not np.all(np.diff(t) > 0):
        raise WinkError(f"times: expected increasing seconds of shape (T >= 2,), got shape {t.shape}")
    rng = np.random.default_rng(seed)
    # each lid's rest: a slow random drift between 0.02 and 0.10
    rest = np.empty((len(t), 2))
    for k in range(2):
        knots = np.arange(t[0], t[-1] + 3.0, 1.5)
        rest[:, k] = np.interp(t, knots, rng.uniform(0.02, 0.10, len(knots)))
    curves = rest.copy()
    events: list[tuple[str, float, float]] = []
    at = t[0] + rng.uniform(0.1, 0.6)
    while at < t[-1]:
        kind = str(rng.choice(KINDS, p=KIND_P))
        close, open_ = rng.uniform(0.07, 0.12), rng.uniform(0.15, 0.26)
        if kind == "both":
            hold = rng.uniform(0.0, 0.12)
            amp = rng.uniform(0.85, 1.0)
            lag = rng.uniform(0.0, 0.03)  # up to a frame between the lids
            for k, shift in ((0, 0.0), (1, lag)):
                p = _pulse(t, at + shift, close, hold, open_) * amp * rng.uniform(0.96, 1.0)
                curves[:, k] = np.maximum(curves[:, k], rest[:, k] + (1 - rest[:, k]) * p)
        else:
            k = {"left": 0, "right": 1}.get(kind, int(rng.integers(2)))
            hold = rng.uniform(0.15, 0.6) if kind != "half" else rng.uniform(0.2, 0.8)
            amp = rng.uniform(0.8, 1.0) if kind != "half" else rng.uniform(0.35, 0.65)
            p = _pulse(t, at, close, hold, open_)
            curves[:, k] = np.maximum(curves[:, k], rest[:, k] + (amp - rest[:, k]) * p)
            twitch = rng.uniform(0.0, 0.12) if kind != "half" else 0.0
            o = 1 - k
            curves[:, o] = np.maximum(curves[:, o], rest[:, o] + twitch * p)
            if kind == "half":
                kind = f"half-{'left' if k == 0 else 'right'}"
        end = at + close + hold + open_
        events.append((kind, float(at), float(end)))
        at = end + rng.uniform(0.4, 1.4)
    return WinkSchedule(events, np.clip(curves, 0.0, 1.0))


def with_winks(times: np.ndarray, arkit: np.ndarray, seed: int = 0) -> tuple[np.ndarray, WinkSchedule]:
    """``arkit`` (T, 52) with eyeBlinkLeft/Right replaced by ``wink_curves(times, seed)``; the
    other 50 shapes are kept as they are. Returns (weights (T, 52), schedule)."""
    w = np.array(arkit, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != len(ARKIT52):
        raise WinkError(f"arkit: expected (T, {len(ARKIT52)}) weights, got shape {w.shape}")
    if len(times) != len(w):
        raise WinkError(f"times: {len(times)} entries for {len(w)} frames of weights")
    sched = wink_curves(times, seed)
    w[:, _LEFT] = sched.curves[:, 0]
    w[:, _RIGHT] = sched.curves[:, 1]
    return w, sched


def write_wink_take(src: str | os.PathLike[str], out: str | os.PathLike[str], seed: int = 0) -> WinkSchedule:
    """Read the take ``src`` (Live Link CSV, NPZ, JSON), replace its blinks with winks and write
    a Live Link Face CSV to ``out`` (atomically), at the source's frame times."""
    from torchface.io.livelink import read_weights, write_livelink_csv

    take = read_weights(src)  # ARKit 52 columns, whatever the file's spelling
    times = np.asarray(take.times, dtype=np.float64)
    if len(times) < 2 or not np.all(np.diff(times) > 0):
        raise WinkError(f"{src}: frame times must increase (found {len(times)} frames)")
    weights, sched = with_winks(times, np.clip(np.asarray(take.weights, np.float64), 0.0, 1.0), seed)
    write_livelink_csv(Path(out), times, weights, names=ARKIT52, fps=float(take.fps))
    return sched
