"""Fuzz target of the config loader (``torchface.config`` through the four ``load_config``s).

An input is one config kind (track, prior, rig, capture protocol), a YAML text (or none: the
defaults) and ``--set``-style overrides. Texts: the shipped config with keys set to odd values
(huge, NaN, wrong types, nested), deleted or added; with a nasty fragment spliced in as a value
(alias bombs, nesting thousands deep, recursive aliases, tags, 6000-digit ints, sexagesimal
numbers); with characters flipped; deep block nesting; random YAML-ish text. Overrides: real
and broken dotted keys with the same values. The loader must return a config (``handled``) or
raise a ``TorchfaceError`` whose message is short (``clean_error``); anything else, or a
message of more than ``MESSAGE_LIMIT`` characters besides the file name, is a ``failure``.

One generator serves two drivers: ``fuzz_config(n, seed)`` draws from ``random.Random(seed)``
(bench/fuzz.py's long run), the tests draw through Hypothesis (``HypothesisDraw``), which
shrinks a failing input.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import random
import tempfile
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import yaml

from torchface.config import abbrev, parse_override, read_yaml
from torchface.errors import TorchfaceError

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
KINDS = ("track", "prior", "rig", "capture")
MESSAGE_LIMIT = 600  # characters of a message besides the file's name: a line or two
_SLOT = "FUZZ_SLOT_7F3A"  # a dumped value replaced by a fragment of YAML text
_DUMPER: Any = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # libyaml's: 10x faster

T = TypeVar("T")


# ------------------------------------------------------------------------------ drawing
class Draw(Protocol):
    """Where the generator's choices come from."""

    def integer(self, lo: int, hi: int) -> int: ...
    def choice(self, items: Sequence[T]) -> T: ...
    def number(self) -> float: ...
    def text(self, alphabet: str, max_size: int) -> str: ...


class RandomDraw:
    """Choices from a seeded ``random.Random`` (reproducible per seed)."""

    def __init__(self, seed: int) -> None:
        self.r = random.Random(seed)

    def integer(self, lo: int, hi: int) -> int:
        return self.r.randint(lo, hi)

    def choice(self, items: Sequence[T]) -> T:
        return items[self.r.randrange(len(items))]

    def number(self) -> float:
        k = self.r.randrange(4)
        if k == 0:
            return self.choice([0.0, -0.0, math.nan, math.inf, -math.inf, 5e-324, 1.7e308, 1e12, -1.0])
        if k == 1:
            return self.r.uniform(-2.0, 2.0)
        return math.copysign(10 ** self.r.uniform(-320, 308), self.r.uniform(-1, 3))

    def text(self, alphabet: str, max_size: int) -> str:
        return "".join(self.r.choice(alphabet) for _ in range(self.r.randint(0, max_size)))


class HypothesisDraw:
    """Choices drawn through Hypothesis (``st.data()``), so that a failure shrinks."""

    def __init__(self, data: Any) -> None:
        from hypothesis import strategies as st

        self.data, self.st = data, st

    def integer(self, lo: int, hi: int) -> int:
        v: int = self.data.draw(self.st.integers(lo, hi))
        return v

    def choice(self, items: Sequence[T]) -> T:
        return items[self.integer(0, len(items) - 1)]

    def number(self) -> float:
        v: float = self.data.draw(self.st.floats(allow_nan=True, allow_infinity=True))
        return v

    def text(self, alphabet: str, max_size: int) -> str:
        v: str = self.data.draw(self.st.text(alphabet=alphabet, max_size=max_size))
        return v


# ------------------------------------------------------------------------------ inputs
@dataclass(frozen=True)
class Case:
    kind: str
    text: str | None  # None: no file (the defaults)
    overrides: tuple[str, ...]

    def describe(self) -> str:
        text = "no file" if self.text is None else abbrev(self.text, 300)
        return f"{self.kind}: {text}; overrides {abbrev(list(self.overrides), 200)}"


_WORDS = ["auto", "rig", "model", "data", "error", "zero", "normal", "free", "haar", "depth", "first",
          "previous", "jawOpen", "neutral", "local", "", " ", "~", "null", "yes", "no", "on", "1e-3",
          "0x10", "NaN", "-.inf"]  # fmt: skip
_TAGGED = ["!!python/object:os.system ls", "!!binary AAAA", "!!binary ???", "!!set {a, b}",
           "!!omap [a: 1, b: 2]", "!!pairs [a: 1]", "!!float abc", "!!int x", "!!str 3", "!custom 1",
           "!!null x", "!!timestamp 2001-02-30", "2001-02-30", "2001-12-14"]  # fmt: skip
_ALPHABET = "ab_01.-+e:,[]{}&*!|>'\"#%@`? \n\t\\"


def _value(d: Draw, depth: int = 0) -> Any:
    k = d.integer(0, 9 if depth < 3 else 6)
    if k == 0:
        return d.integer(-10, 10)
    if k == 1:
        return d.choice([-1, 1]) * 10 ** d.integer(1, 40) + d.integer(-1, 1)
    if k == 2:
        return d.number()
    if k == 3:
        return d.choice([True, False, None])
    if k == 4:
        return d.choice(_WORDS)
    if k == 5:
        return d.text(_ALPHABET, 12)
    if k == 6:
        return d.choice([0, 1, 2, 6, 8, 50, 60, 100, 1000, 4096, 2**31, 2**32, 1e6, 0.5, 1.0 + 1e-9])
    if k in (7, 8):
        return [_value(d, depth + 1) for _ in range(d.integer(0, 4))]
    keys = ["a", "jawOpen", "K", "name", "hold_s", "x"]
    return {d.choice(keys): _value(d, depth + 1) for _ in range(d.integer(0, 3))}


def _fragment(d: Draw) -> str:
    """One line of YAML that stands as a value: mostly things a loader must refuse cleanly."""
    k = d.integer(0, 11)
    if k == 0:  # alias bomb: width ** levels values from a few dozen characters
        levels, width = d.integer(2, 12), d.integer(2, 10)
        parts = ["&b0 [x, x]"] + [f"&b{i} [{', '.join([f'*b{i - 1}'] * width)}]" for i in range(1, levels)]
        return "[" + ", ".join(parts) + "]"
    if k == 1:
        n = d.integer(1, 3000)
        return "[" * n + "]" * n
    if k == 2:
        n = d.integer(1, 3000)
        return "{a: " * n + "1" + "}" * n
    if k == 3:
        return d.choice(["&r [*r]", "&r {a: *r}", "*undefined", "[&m {a: 1}, {<<: *m, b: 2}]", "{<<: [1]}"])
    if k == 4:
        return d.choice(_TAGGED)
    if k == 5:
        return "9" * d.integer(1, 6000)
    if k == 6:
        return d.choice(["1e999", "-1e999", ".nan", ".inf", "-.inf", "0x1F", "0o17", "1_000", "190:20:30",
                         "0b101", "+1", "-0", "1.0e+12", "1e12", "~", "''", '""', "-"])  # fmt: skip
    if k == 7:  # long: names pass the character check at any length
        return d.choice(["x", "a b", "\u00e9"]) * d.integer(100, 5000)
    if k == 8:
        return "[" + ", ".join(str(d.integer(-5, 5000)) for _ in range(d.integer(0, 40))) + "]"
    if k == 9:
        return "{" + ", ".join(f"k{i}: {d.number()!r}" for i in range(d.integer(0, 10))) + "}"
    if k == 10:
        return "'" + d.text(_ALPHABET.replace("'", ""), 30) + "'"
    return d.text(_ALPHABET, 30).replace("\n", " ")


def _paths(x: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    out: list[tuple[Any, ...]] = [prefix] if prefix else []
    if isinstance(x, dict):
        for key, v in x.items():
            out += _paths(v, (*prefix, key))
    elif isinstance(x, list):
        for i, v in enumerate(x):
            out += _paths(v, (*prefix, i))
    return out


def _mutate(d: Draw, data: dict[str, Any]) -> None:
    """Set, delete or add a key (or list item) of ``data`` in place."""
    paths = _paths(data)
    path = d.choice(paths) if paths else ("extra",)
    parent: Any = data
    for p in path[:-1]:
        parent = parent[p]
    last = path[-1]
    action = d.integer(0, 5)
    if action <= 2:
        parent[last] = _value(d) if action < 2 else _SLOT
    elif action == 3:
        del parent[last]
    elif isinstance(parent, dict):
        parent[d.choice(["extra", "Max_points", "weights", "K", str(d.integer(0, 9))])] = _value(d)
    else:
        parent.append(_value(d))


def _shipped(kind: str) -> dict[str, Any]:
    if kind not in _SHIPPED:
        _SHIPPED[kind] = read_yaml(CONFIGS / f"{kind}.yaml")
    return copy.deepcopy(_SHIPPED[kind])


_SHIPPED: dict[str, dict[str, Any]] = {}


def _text(d: Draw, kind: str) -> str | None:
    how = d.integer(0, 9)
    if how == 0:
        return None
    if how == 1:  # random YAML-ish text
        return d.text(_ALPHABET, 200)
    if how == 2:  # block nesting: a mapping or "- - - 1" thousands deep
        n = d.integer(1, 400)
        if d.integer(0, 1):
            return "".join("  " * i + "a:\n" for i in range(n)) + "  " * n + "1\n"
        return "key: " + "- " * (n * 10) + "1\n"
    data = _shipped(kind)
    for _ in range(d.integer(0, 4)):  # 0: the shipped config, the overrides alone may break it
        _mutate(d, data)
    text = yaml.dump(data, Dumper=_DUMPER, sort_keys=False, allow_unicode=True)
    while _SLOT in text:
        text = text.replace(_SLOT, _fragment(d), 1)
    if how == 9:  # flip, drop or insert characters
        for _ in range(d.integer(1, 5)):
            i = d.integer(0, len(text))
            text = text[:i] + d.choice(["", *_ALPHABET]) + text[i + d.integer(0, 1) :]
    return text


def _dotted_keys(cls: Any, prefix: str = "") -> list[str]:
    """Every dotted key of a config (sections and their keys), e.g. ``rigid.icp.huber_m``."""
    if (cls, prefix) in _KEYS:
        return _KEYS[cls, prefix]
    out: list[str] = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        out.append(key)
        tp = hints[f.name]
        if typing.get_origin(tp) in (types.UnionType, typing.Union):
            tp = next((a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)), tp)
        if dataclasses.is_dataclass(tp):
            out += _dotted_keys(tp, key + ".")
    _KEYS[cls, prefix] = out
    return out


_KEYS: dict[tuple[Any, str], list[str]] = {}


def _override(d: Draw, keys: list[str]) -> str:
    k = d.integer(0, 9)
    if k == 0:
        return d.text(_ALPHABET, 40)
    key = d.choice(keys) if k > 2 else d.choice(["", ".", "a..b", "x" * 200, "rigid.icp", "a." * 50 + "b"])
    v = d.integer(0, 3)
    if v == 0:
        value = _fragment(d)
    else:
        value = yaml.dump(_value(d), Dumper=_DUMPER, default_flow_style=True, width=10**9).strip()
        value = value.removesuffix("...").strip()
    return f"{key}={value}"


def make_case(d: Draw) -> Case:
    """One input: a kind, a YAML text (or None) and overrides (none for the capture protocol)."""
    kind = d.choice(KINDS)
    text = _text(d, kind)
    overrides: tuple[str, ...] = ()
    if kind != "capture":
        keys = _dotted_keys(_roots()[kind])
        overrides = tuple(_override(d, keys) for _ in range(d.integer(0, 3)))
    return Case(kind, text, overrides)


# ------------------------------------------------------------------------------ running
def _roots() -> dict[str, type[Any]]:
    from torchface.tracking.config import TrackConfig
    from train.prior import PriorConfig
    from train.rig import RigConfig

    return {"track": TrackConfig, "prior": PriorConfig, "rig": RigConfig}


def _loader(kind: str) -> Callable[[Path | None, tuple[str, ...]], Any]:
    if kind == "track":
        from torchface.tracking.config import load_config as track

        return lambda p, o: track(p, list(o))
    if kind == "capture":
        from torchface.calibration.protocol import load_protocol

        return lambda p, o: load_protocol(p)
    from train.prior import load_config as prior
    from train.rig import load_config as rig

    load = prior if kind == "prior" else rig
    # their CLIs hand typed values; a --set string parses as a command line would
    return lambda p, o: load(p, dict(parse_override(s) for s in o))


def run_case(case: Case, workdir: Path) -> tuple[str, str]:
    """(``handled`` | ``clean_error`` | ``failure``, what happened) of one input."""
    path: Path | None = None
    if case.text is not None:
        path = workdir / f"{case.kind}.yaml"
        path.write_text(case.text, encoding="utf-8")
    try:
        cfg = _loader(case.kind)(path, case.overrides)
    except TorchfaceError as e:
        msg = str(e)
        body = len(msg.replace(str(path), "")) if path is not None else len(msg)
        if body > MESSAGE_LIMIT:
            return "failure", f"a message of {body} characters: {abbrev(msg, 200)} <- {case.describe()}"
        if not msg.strip():
            return "failure", f"an empty message <- {case.describe()}"
        return "clean_error", msg
    except BaseException as e:  # RecursionError, MemoryError, TypeError, KeyboardInterrupt...
        if isinstance(e, KeyboardInterrupt):
            raise
        return "failure", f"{type(e).__name__}: {abbrev(str(e), 200)} <- {case.describe()}"
    if not dataclasses.is_dataclass(cfg):
        return "failure", f"returned a {type(cfg).__name__} <- {case.describe()}"
    wrong = _out_of_range(cfg)
    if wrong is not None:  # loaded, but a setting outside its documented range: silently wrong
        return "failure", f"{wrong} <- {case.describe()}"
    return "handled", type(cfg).__name__


def _out_of_range(cfg: Any, where: str = "") -> str | None:
    """The first setting of a loaded config outside its field's range (or not finite), else None."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = f"{where}{f.name}"
        if dataclasses.is_dataclass(value):
            found = _out_of_range(value, key + ".")
            if found is not None:
                return found
            continue
        if isinstance(value, list | tuple) and value and all(dataclasses.is_dataclass(v) for v in value):
            for i, v in enumerate(value):
                found = _out_of_range(v, f"{key}[{i}].")
                if found is not None:
                    return found
            continue
        items = (
            value.values()
            if isinstance(value, dict)
            else value
            if isinstance(value, list | tuple)
            else [value]
        )
        rng = f.metadata.get("range")
        for v in items:
            if isinstance(v, float) and not math.isfinite(v):
                return f"{key} = {v!r} loaded"
            if rng is not None and isinstance(v, int | float) and v not in rng:
                return f"{key} = {abbrev(v)} loaded, outside {rng}"
    return None


def fuzz_config(n: int, seed: int) -> dict[str, Any]:
    """``n`` inputs from ``seed``: counts of ``clean_error``, ``handled``, ``failure`` and the
    ``failures``' descriptions."""
    counts: dict[str, Any] = {"clean_error": 0, "handled": 0, "failure": 0, "failures": []}
    d = RandomDraw(seed)
    with tempfile.TemporaryDirectory(prefix="fuzz-config-") as tmp:
        for _ in range(n):
            outcome, what = run_case(make_case(d), Path(tmp))
            counts[outcome] += 1
            if outcome == "failure":
                counts["failures"].append(what)
    return counts
