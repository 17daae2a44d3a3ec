"""The calibration capture protocol (``configs/capture.yaml``): what the person performs, and when.

A protocol is a list of expressions, ``neutral`` first, each with the instruction shown to the
person, its generic ARKit weights (names from ``torchface.models.names.ARKIT52``; a shape not
listed is 0) and how long it is held (``hold_s``) while the head slowly turns (``head_turn``).
Before each expression a countdown of ``countdown_s`` seconds runs; its frames are recorded
unlabelled.

Timing (``Protocol.schedule``), relative to the capture's start (the first countdown starts at
0): expression ``i`` is held from ``start_i = sum_{j<i} (countdown_s + hold_j) + countdown_s``
to ``start_i + hold_i``. A recording without segment labels is assigned to segments by this
schedule (``Protocol.assign``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.config import ConfigError, abbrev, as_dict, fill, ranged, ranged_items, read_yaml
from torchface.models.names import ARKIT52, mapping_for

DEFAULT_PROTOCOL = Path(__file__).resolve().parents[2] / "configs" / "capture.yaml"
NEUTRAL = "neutral"


class ProtocolError(ConfigError):
    """The protocol file is unreadable or a key/value in it is invalid (the message names it)."""


def _number(value: Any, where: str, lo: float, hi: float, lo_open: bool = False) -> float:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (value > lo if lo_open else value >= lo) and value <= hi
    if not ok:
        low = f"({lo}" if lo_open else f"[{lo}"
        raise ProtocolError(f"{where}: expected a number in {low}, {hi}], got {abbrev(value)}")
    return float(value)


def _short(name: str) -> str:
    """A name as part of a key in a message (a name of any length passes the character check)."""
    return name if len(name) <= 40 else name[:37] + "..."


def _text(value: Any, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ProtocolError(f"{where}: expected a non-empty string, got {abbrev(value)}")
    return value


@dataclass(frozen=True)
class HeadTurn:
    """How the head moves while an expression is held: the turn asked for of the person."""

    instruction: str = "Slowly turn your head left and right and a little up and down."
    yaw_deg: float = ranged(25.0, 0, 60)
    pitch_deg: float = ranged(10.0, 0, 45)
    period_s: float = ranged(4.0, 0, 120, lo_open=True)

    def __post_init__(self) -> None:
        _text(self.instruction, "instruction")
        _number(self.yaw_deg, "yaw_deg", 0.0, 60.0)
        _number(self.pitch_deg, "pitch_deg", 0.0, 45.0)
        _number(self.period_s, "period_s", 0.0, 120.0, lo_open=True)


@dataclass(frozen=True)
class ProtocolExpression:
    """One expression of the protocol.

    name: the segment label (unique, [A-Za-z0-9_-])
    instruction: shown to the person
    weights: generic ARKit weights (ARKit name -> value in [0, 1]); absent shapes are 0
    hold_s: seconds held (while turning the head)
    """

    name: str
    instruction: str
    weights: dict[str, float] = ranged_items(dict, 0, 1)
    hold_s: float = ranged(3.0, 0, 600, lo_open=True)

    def __post_init__(self) -> None:
        # text stripped, as a person writes YAML (``instruction: |`` ends in a newline)
        object.__setattr__(self, "name", _text(self.name, "name").strip())
        object.__setattr__(self, "instruction", _text(self.instruction, "instruction").strip())
        for k, v in self.weights.items():
            _number(v, f"weights.{k}", 0.0, 1.0)
        _number(self.hold_s, "hold_s", 0.0, 600.0, lo_open=True)


@dataclass(frozen=True)
class Segment:
    """A scheduled hold: ``name`` from ``start_s`` to ``end_s`` (seconds from the capture's start)."""

    name: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Protocol:
    expressions: tuple[ProtocolExpression, ...]
    countdown_s: float = 3.0
    head_turn: HeadTurn = field(default_factory=HeadTurn)
    source: str = ""  # the file it was read from

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.expressions)

    def __len__(self) -> int:
        return len(self.expressions)

    def expression(self, name: str) -> ProtocolExpression:
        for e in self.expressions:
            if e.name == name:
                return e
        raise KeyError(f"protocol has no expression {name!r}; it has {list(self.names)}")

    def arkit_weights(self) -> np.ndarray:
        """(E, 52) float64: each expression's generic weights in ARKit 52 order."""
        col = {n: j for j, n in enumerate(ARKIT52)}
        out = np.zeros((len(self.expressions), len(ARKIT52)))
        for i, e in enumerate(self.expressions):
            for k, v in e.weights.items():
                out[i, col[k]] = v
        return out

    def weights_for(self, template_names: Sequence[str]) -> np.ndarray:
        """(E, m) float64: the generic weights as the weights of a rig with shapes ``template_names``
        (``torchface.models.names.mapping_for``: split halves get the ARKit value, unmatched 0)."""
        mapping = mapping_for(list(template_names))
        return mapping.arkit_to_rig(torch.from_numpy(self.arkit_weights())).numpy()

    def schedule(self) -> list[Segment]:
        """Each expression's hold interval, seconds from the start of the capture (module docstring)."""
        out: list[Segment] = []
        t = 0.0
        for e in self.expressions:
            t += self.countdown_s
            out.append(Segment(e.name, t, t + e.hold_s))
            t += e.hold_s
        return out

    @property
    def duration_s(self) -> float:
        return sum(self.countdown_s + e.hold_s for e in self.expressions)

    def assign(self, times_s: np.ndarray | Sequence[float]) -> list[str | None]:
        """The segment label at each time (seconds from the capture's start); None in countdowns
        and after the end."""
        t = np.asarray(times_s, dtype=np.float64)
        labels: list[str | None] = [None] * t.size
        for seg in self.schedule():
            for j in np.flatnonzero((t >= seg.start_s) & (t < seg.end_s)):
                labels[int(j)] = seg.name
        return labels

    def as_dict(self) -> dict[str, Any]:
        """The protocol as the YAML's plain data (without ``source``)."""
        d = as_dict(self)
        return {k: d[k] for k in ("countdown_s", "head_turn", "expressions")}


# ------------------------------------------------------------------------------ loading
@dataclass(frozen=True)
class _ProtocolFile:
    """The keys of a protocol file (``Protocol`` adds the file it came from)."""

    expressions: list[ProtocolExpression]
    countdown_s: float = ranged(3.0, 0, 60)
    head_turn: HeadTurn = field(default_factory=HeadTurn)

    def __post_init__(self) -> None:
        _number(self.countdown_s, "countdown_s", 0.0, 60.0)
        if not self.expressions:
            raise ProtocolError("expressions: expected a non-empty list, got []")


def protocol_from_dict(data: Any, source: str = "protocol") -> Protocol:
    """A ``Protocol`` from plain data (the YAML's structure), every key and value checked."""
    if isinstance(data, Mapping) and isinstance(data.get("expressions"), list):
        # an empty ``weights:`` (YAML null) means no weights
        raw = [
            {**e, "weights": {}} if isinstance(e, Mapping) and "weights" in e and e["weights"] is None else e
            for e in data["expressions"]
        ]
        data = {**data, "expressions": raw}
    d: _ProtocolFile = fill(_ProtocolFile, data, source=source, error=ProtocolError)
    known = set(ARKIT52)
    seen: set[str] = set()
    for i, e in enumerate(d.expressions):
        where = f"{source}: expressions[{i}] ({_short(e.name)})"
        if not all(c.isalnum() or c in "_-" for c in e.name):
            raise ProtocolError(f"{where}.name: use letters, digits, '_' and '-' only, got {abbrev(e.name)}")
        if e.name in seen:
            raise ProtocolError(f"{where}.name: {abbrev(e.name)} appears twice")
        seen.add(e.name)
        for k in e.weights:
            if k not in known:
                raise ProtocolError(
                    f"{where}.weights.{_short(k)}: not an ARKit blendshape name (ARKit's 52, "
                    f"camelCase, e.g. jawOpen, mouthSmileLeft)"
                )
    exprs = d.expressions
    if exprs[0].name != NEUTRAL:
        raise ProtocolError(
            f"{source}: expressions[0].name: the first expression must be {NEUTRAL!r}, "
            f"got {abbrev(exprs[0].name)}"
        )
    if any(exprs[0].weights.values()):
        raise ProtocolError(f"{source}: expressions[0] (neutral).weights: neutral must have no weights")
    return Protocol(tuple(exprs), d.countdown_s, d.head_turn, source)


def load_protocol(path: str | os.PathLike[str] | None = None) -> Protocol:
    """Read a protocol YAML (default ``configs/capture.yaml``); ``ProtocolError`` names a bad key."""
    p = Path(path) if path is not None else DEFAULT_PROTOCOL
    return protocol_from_dict(read_yaml(p, error=ProtocolError), str(p))


def weights_for(protocol: Protocol, template_names: Sequence[str]) -> np.ndarray:
    """(E, m): ``protocol.weights_for(template_names)``."""
    return protocol.weights_for(template_names)


def script_for(protocol: Protocol, rig_names: Sequence[str], weights: np.ndarray | None = None) -> Any:
    """The protocol as a ``torchface.synth.capture.CaptureScript`` for a performer with shapes
    ``rig_names``: its own per-expression weights (E, m) if given, else the generic ones mapped."""
    from torchface.synth.capture import CaptureScript

    w = protocol.weights_for(rig_names) if weights is None else np.asarray(weights, dtype=np.float64)
    return CaptureScript(
        protocol.names, w, tuple(e.hold_s for e in protocol.expressions), protocol.countdown_s
    )
