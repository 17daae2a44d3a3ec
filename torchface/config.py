"""Typed configurations: dataclasses filled from YAML by their annotations, with dotted overrides.

``load(cls, path, overrides)`` starts from the dataclass defaults, applies the YAML file's keys,
then the overrides (``"a.b=value"`` strings, values parsed as YAML, or a mapping of dotted keys
to values), and checks every key and value against the annotations of ``cls``:

- ``bool``, ``int``, ``float`` (an int is accepted and converted; finite only), ``str``, ``Path``
  (from a string), ``None`` in unions (``str | None``), other unions (first arm that fits),
  ``Literal`` choices, ``list[T]``, ``tuple[T, ...]`` and fixed ``tuple[A, B]`` (from a YAML
  list), ``dict[str, T]``, ``Any``, and nested dataclasses (a section: a mapping, or null for
  its defaults).
- A section given in part keeps its parent's default for the rest (a field whose default
  factory returns a non-default instance keeps that instance's values).
- Every numeric field declares its range in its metadata (``x: int = ranged(8, 1, 1000)``, or
  ``ranged_items`` for a list or mapping of numbers, each item in range); the loader checks it
  and the message gives the range. Checks across fields live in the dataclasses'
  ``__post_init__``; a ``TorchfaceError`` raised there becomes a ``ConfigError`` naming the file
  and the section.
- Input is bounded before it is walked: a file or override value of at most ``MAX_BYTES``, at
  most ``MAX_VALUES`` values once YAML aliases are expanded (a 440-byte alias bomb expands to
  billions) and ``MAX_DEPTH`` levels of nesting. A value in a message is abbreviated
  (``abbrev``), so every message stays a line or two.

Every error is a ``ConfigError`` (or the subclass passed as ``error``) whose message names the
file (when there is one), the full dotted key (``rigid.icp.normals``, ``expressions[2].name``)
and what is allowed; an unknown key lists the allowed ones. Nothing falls back to a default
silently.

>>> from torchface.registration.icp import IcpOptions
>>> load(IcpOptions, None, ["max_iterations=5", "huber_m=0"]).huber_m
0.0
>>> load(IcpOptions, None, ["normals=mesh"])
Traceback (most recent call last):
...
torchface.config.ConfigError: normals: expected one of ['model', 'data'], got 'mesh'
>>> load(IcpOptions, None, ["max_iterations=100000000"])
Traceback (most recent call last):
...
torchface.config.ConfigError: max_iterations: expected an integer in [1, 1000], got 100000000
>>> as_dict(fill(IcpOptions, {"stencil_px": 3}))["stencil_px"]
3
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import os
import re
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml
import yaml.composer
import yaml.constructor
import yaml.parser
import yaml.reader
import yaml.resolver
import yaml.scanner

from torchface.errors import TorchfaceError, abbrev

T = TypeVar("T")

Overrides = Iterable[str] | Mapping[str, Any]

__all__ = [
    "MAX_BYTES",
    "MAX_DEPTH",
    "MAX_VALUES",
    "ConfigError",
    "Range",
    "abbrev",
    "apply_overrides",
    "as_dict",
    "fill",
    "load",
    "parse_override",
    "ranged",
    "ranged_items",
    "read_yaml",
]

# Bounds on what is read before any of it is walked. The shipped configs are a few KiB with a
# few hundred values and 4 levels; a config a person writes has no reason to come near these.
MAX_BYTES = 1 << 20  # a config file or an override value
MAX_VALUES = 100_000  # scalars, lists and mappings, counting every use of a YAML alias
MAX_DEPTH = 32  # nested lists / mappings


class ConfigError(TorchfaceError):
    """A config file is unreadable, or a key is unknown or its value not allowed; the message
    names the file, the dotted key and what is allowed."""


# ------------------------------------------------------------------------------ ranges and messages
@dataclasses.dataclass(frozen=True)
class Range:
    """The allowed values of a numeric setting: ``[lo, hi]``, either end open (``(0, 1]``)."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def __contains__(self, v: object) -> bool:
        if not isinstance(v, int | float) or isinstance(v, bool):
            return False
        above = v > self.lo if self.lo_open else v >= self.lo
        below = v < self.hi if self.hi_open else v <= self.hi
        return bool(above and below)

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{_num(self.lo)}, {_num(self.hi)}{')' if self.hi_open else ']'}"


def _num(x: float) -> str:
    """A range end as written in the configs' comments: 200000, 0.5, 1e-9, 1e6, 4294967295."""
    if float(x).is_integer():
        n = int(x)
        digits = str(abs(n))
        if abs(n) >= 10**6 and digits.rstrip("0") == "1":  # a round power of ten
            return f"{'-' if n < 0 else ''}1e{len(digits) - 1}"
        return str(n)
    return f"{x:g}".replace("e+0", "e").replace("e+", "e").replace("e-0", "e-")


def ranged(default: T, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> T:
    """A dataclass field whose value must lie in the range (checked by the loader), e.g.
    ``outer_iterations: int = ranged(2, 1, 100)``; ``lo_open``/``hi_open`` exclude an end."""
    return dataclasses.field(default=default, metadata={"range": Range(lo, hi, lo_open, hi_open)})


def ranged_items(
    factory: Callable[[], T],
    lo: float,
    hi: float,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    max_items: int | None = None,
) -> T:
    """A list or mapping field (default from ``factory``) whose every number lies in the range,
    with at most ``max_items`` items (None: only ``MAX_VALUES`` bounds it)."""
    meta: dict[str, Any] = {"range": Range(lo, hi, lo_open, hi_open)}
    if max_items is not None:
        meta["max_items"] = max_items
    return dataclasses.field(default_factory=factory, metadata=meta)


def _key(k: Any) -> str:
    """A key as shown in a dotted path (a long key cut short)."""
    s = str(k)
    return s if len(s) <= 40 else s[:37] + "..."


def _clip(msg: str, limit: int = 400) -> str:
    return msg if len(msg) <= limit else msg[: limit - 3] + "..."


# ------------------------------------------------------------------------------ files and overrides
def load(
    cls: type[T],
    path: str | os.PathLike[str] | None = None,
    overrides: Overrides = (),
    *,
    error: type[ConfigError] = ConfigError,
) -> T:
    """``cls`` from its defaults, then the YAML file at ``path`` (if any), then ``overrides``.

    overrides: ``"section.key=value"`` strings (value parsed as YAML) or a mapping of dotted keys
    to values. error: the ``ConfigError`` subclass raised. An error the file alone has names the
    file; one the overrides bring in names ``"FILE + overrides"``.
    """
    if path is None:
        return fill(cls, apply_overrides({}, overrides, error=error), error=error)
    if not isinstance(overrides, Mapping | str):
        overrides = list(overrides)  # an iterator would be spent by the first use
    data = read_yaml(path, error=error)
    merged = apply_overrides(data, overrides, error=error)
    try:
        return fill(cls, merged, source=str(path), error=error)
    except ConfigError:
        if not overrides:
            raise
    # not merged == data: 1500.0 == 1500 would blame the file for an override's float
    fill(cls, data, source=str(path), error=error)  # the file alone: its errors name the file
    return fill(cls, merged, source=f"{path} + overrides", error=error)  # else an override is wrong


def read_yaml(path: str | os.PathLike[str], *, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The YAML file's top-level mapping (an empty file is ``{}``); errors name the file.

    A file over ``MAX_BYTES``, aliases expanding beyond ``MAX_VALUES`` values and nesting deeper
    than ``MAX_DEPTH`` are refused before the data is built.
    """
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except OSError as e:
        raise error(f"{p}: cannot read the file ({e.strerror or e})") from None
    if len(raw) > MAX_BYTES:
        raise error(f"{p}: larger than {MAX_BYTES} bytes; a config is a few KiB")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        loaded = _safe_load(text)
    except _LimitError as e:
        raise error(f"{p}: {e.where()}{e.problem}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = _clip(str(getattr(e, "problem", None) or e), 200)
        raise error(f"{p}: not valid YAML{where}: {problem}") from None
    except ValueError as e:  # a scalar YAML resolves but Python cannot build (an int of 5000 digits)
        raise error(f"{p}: a value cannot be read: {_clip(str(e), 200)}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise error(f"{p}: expected a mapping of keys at the top, got {type(loaded).__name__}")
    return loaded


class _LimitError(yaml.MarkedYAMLError):
    """The YAML is well-formed but too big or too deep to be a config."""

    def where(self) -> str:
        m = self.problem_mark
        return f"line {m.line + 1}, column {m.column + 1}: " if m is not None else ""


class _BoundedComposer(yaml.composer.Composer):
    """PyYAML's composer, refusing nesting beyond ``MAX_DEPTH`` (it recurses per level: thousands
    of ``[`` are a RecursionError) and aliases whose expansion brings the document beyond
    ``MAX_VALUES`` values (each ``*a`` costs the values it stands for), while the nodes are
    composed, before anything is built or walked."""

    def __init__(self) -> None:
        super().__init__()
        self._depth = 0
        self._values = 0
        self._sizes: dict[int, tuple[int, int]] = {}  # id(node) -> (values expanded, levels)

    def _limit(self, problem: str) -> _LimitError:
        return _LimitError(problem=problem, problem_mark=self.peek_event().start_mark)

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            anchor = self.peek_event().anchor
            node = self.anchors.get(anchor)
            if node is not None:  # undefined: PyYAML's own error
                if id(node) not in self._sizes:  # still being composed: the alias is inside it
                    raise self._limit(f"alias *{_key(anchor)} inside the value it names (a cycle)")
                values, levels = self._sizes[id(node)]
                self._values += values
                if self._values > MAX_VALUES:
                    raise self._limit(f"aliases expand to more than {MAX_VALUES} values")
                if self._depth + levels > MAX_DEPTH:
                    raise self._limit(f"nested deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        self._depth += 1
        self._values += 1
        if self._depth > MAX_DEPTH:
            raise self._limit(f"nested deeper than {MAX_DEPTH} levels")
        if self._values > MAX_VALUES:
            raise self._limit(f"more than {MAX_VALUES} values")
        before = self._values - 1
        node = super().compose_node(parent, index)
        self._depth -= 1
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [c for kv in node.value for c in kv]
        else:
            children = []
        levels = 1 + max((self._sizes[id(c)][1] for c in children), default=0)
        self._sizes[id(node)] = (self._values - before, levels)
        return node


class _PyLoader(_BoundedComposer, yaml.reader.Reader, yaml.scanner.Scanner, yaml.parser.Parser,
               yaml.constructor.SafeConstructor, yaml.resolver.Resolver):  # fmt: skip
    def __init__(self, stream: str) -> None:
        yaml.reader.Reader.__init__(self, stream)
        yaml.scanner.Scanner.__init__(self)
        yaml.parser.Parser.__init__(self)
        _BoundedComposer.__init__(self)
        yaml.constructor.SafeConstructor.__init__(self)
        yaml.resolver.Resolver.__init__(self)


_CParser: Any = getattr(getattr(yaml, "_yaml", None), "CParser", None)


def _loader(text: str) -> Any:
    """The bounded loader; its events from libyaml's parser where PyYAML has it (7x faster than
    the Python one: 3.7 vs 25 ms for configs/capture.yaml; it does not recurse either)."""
    if _CParser is None:
        return _PyLoader(text)
    loader = _CLoader.__new__(_CLoader)
    _CParser.__init__(loader, text)
    _BoundedComposer.__init__(loader)
    yaml.constructor.SafeConstructor.__init__(loader)
    yaml.resolver.Resolver.__init__(loader)
    return loader


if _CParser is not None:

    class _CLoader(_BoundedComposer, _CParser, yaml.constructor.SafeConstructor, yaml.resolver.Resolver):
        pass


def _safe_load(text: str) -> Any:
    loader = _loader(text)
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def parse_override(text: str, *, error: type[ConfigError] = ConfigError) -> tuple[str, Any]:
    """``"a.b=value"`` -> ``("a.b", value)``, the value parsed as YAML (unparseable: the text).

    >>> parse_override("filter.window=7"), parse_override("x.names=[a, b]"), parse_override("x.s=[a")
    (('filter.window', 7), ('x.names', ['a', 'b']), ('x.s', '[a'))
    """
    key, eq, raw = text.partition("=")
    if not eq or not key.strip():
        raise error(f"override {abbrev(text)}: expected KEY=VALUE, e.g. filter.window=7")
    if len(text) > MAX_BYTES:
        raise error(f"override {abbrev(key)}: longer than {MAX_BYTES} characters")
    try:
        value = _safe_load(raw) if raw.strip() else ""
    except _LimitError as e:
        raise error(f"override {abbrev(key.strip())}: {e.problem}") from None
    except (yaml.YAMLError, ValueError):  # not YAML: the text itself (a string setting)
        value = raw
    return key.strip(), value


def apply_overrides(
    data: Mapping[str, Any], overrides: Overrides, *, error: type[ConfigError] = ConfigError
) -> dict[str, Any]:
    """A copy of ``data`` with each dotted key set (missing sections are created)."""
    out = copy.deepcopy(dict(data))
    if isinstance(overrides, Mapping):
        items: Iterable[tuple[str, Any]] = overrides.items()
    else:  # a lone string is one override, not a sequence of characters
        texts = [overrides] if isinstance(overrides, str) else overrides
        items = (parse_override(o, error=error) for o in texts)
    for key, value in items:
        parts = str(key).split(".")
        if not all(p.strip() for p in parts):
            raise error(f"override {abbrev(key)}: expected a dotted key, e.g. filter.window")
        if len(parts) > MAX_DEPTH:
            raise error(f"override {abbrev(key)}: more than {MAX_DEPTH} dotted parts")
        d = out
        for i, p in enumerate(parts[:-1]):
            nxt = d.get(p)
            if nxt is None:
                nxt = d[p] = {}
            elif isinstance(nxt, Mapping):
                nxt = d[p] = dict(nxt)
            else:
                raise error(
                    f"{_key('.'.join(parts[: i + 1]))}: a value, not a section (override {abbrev(key)})"
                )
            d = nxt
        d[parts[-1]] = value
    return out


# ------------------------------------------------------------------------------ filling
@dataclasses.dataclass(frozen=True)
class _Ctx:
    source: str | None
    error: type[ConfigError]

    def fail(self, where: str, msg: str) -> ConfigError:
        return self.error(": ".join(p for p in (self.source, where, msg) if p))


def fill(
    cls: type[T],
    data: Any,
    *,
    source: str | None = None,
    where: str = "",
    base: T | None = None,
    error: type[ConfigError] = ConfigError,
) -> T:
    """A dataclass ``cls`` from a mapping, every key and value checked against the annotations.

    source: the file named in errors; where: the dotted key of ``data`` (for messages); base: an
    instance whose values stand for the keys absent from ``data`` (default: the field defaults).
    """
    ctx = _Ctx(source, error)
    _check_bounds(data, where, ctx)
    return _fill(cls, data, where, base, ctx)


def _check_bounds(data: Any, where: str, ctx: _Ctx) -> None:
    """Refuse data of more than ``MAX_VALUES`` values or ``MAX_DEPTH`` levels before walking it
    (overrides given as Python objects may be deep, shared or cyclic, which YAML cannot be once
    read by ``read_yaml``). Iterative: a cycle ends at the depth bound, sharing at the count."""
    stack = [(data, 1)]
    count = 0
    while stack:
        x, depth = stack.pop()
        count += 1
        if count > MAX_VALUES:
            raise ctx.fail(where, f"more than {MAX_VALUES} values")
        if depth > MAX_DEPTH:
            raise ctx.fail(where, f"nested deeper than {MAX_DEPTH} levels")
        if isinstance(x, Mapping):
            stack.extend((v, depth + 1) for kv in x.items() for v in kv)
        elif isinstance(x, list | tuple | set | frozenset):
            stack.extend((v, depth + 1) for v in x)


def _fill(cls: Any, data: Any, where: str, base: Any, ctx: _Ctx) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    if not isinstance(data, Mapping):
        raise ctx.fail(where, f"expected a section (a mapping of {list(fields)}), got {abbrev(data)}")
    hints = _hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        sub = f"{where}.{_key(key)}" if where else _key(key)
        if key not in fields:
            raise ctx.fail(sub, f"unknown key; allowed here: {list(fields)}")
        default = getattr(base, key) if base is not None else _field_default(fields[key])
        kwargs[key] = _coerce(hints[key], value, sub, default, ctx, fields[key].metadata)
    if base is None:
        for name, f in fields.items():
            if name not in kwargs and _field_default(f) is dataclasses.MISSING:
                raise ctx.fail(f"{where}.{name}" if where else name, "missing")
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except TorchfaceError as e:  # a check across fields; clipped: it may quote a long value
        raise ctx.fail(_in_section(where, _clip(str(e))), "") from None


@functools.lru_cache(maxsize=256)
def _hints(cls: Any) -> dict[str, Any]:
    """The resolved annotations of a dataclass (resolving them compiles every string anew)."""
    return typing.get_type_hints(cls)


def _in_section(where: str, msg: str) -> str:
    """``msg`` (from ``__post_init__``, starting with a field name) prefixed by the section."""
    head, _, last = where.rpartition(".")
    if not where or msg.startswith(f"{where}."):
        return msg
    if msg.startswith(f"{last}."):  # the section named itself: add its parents
        return f"{head}.{msg}" if head else msg
    return f"{where}.{msg}"


def _field_default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _coerce(tp: Any, value: Any, where: str, default: Any, ctx: _Ctx, meta: Mapping[str, Any] = {}) -> Any:
    """``value`` checked (and converted: int -> float, list -> tuple, str -> Path) against ``tp``
    and the field's metadata: ``range`` for its numbers (the items of a list or mapping),
    ``max_items`` for a list or mapping."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    got = f"got {abbrev(value)}"
    if tp is Any or tp is object:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        base = default if isinstance(default, tp) else None
        return _fill(tp, {} if value is None else value, where, base, ctx)
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise ctx.fail(where, f"expected one of {list(args)}, {got}")
        return value
    if origin in (types.UnionType, typing.Union):
        arms = [a for a in args if a is not type(None)]
        if value is None and len(arms) < len(args):
            return None
        first: ConfigError | None = None
        for a in arms:
            try:
                return _coerce(a, value, where, default, ctx, meta)
            except ConfigError as e:
                first = first or e
        if len(arms) == 1 and first is not None:
            raise first
        raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
    if origin in (list, tuple, dict):
        kind = dict if origin is dict else list | tuple
        if not isinstance(value, kind):
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        most = meta.get("max_items")
        if most is not None and len(value) > most:
            raise ctx.fail(where, f"expected at most {most} items, got {len(value)}")
        # the items carry the field's range down, not its item count (a list of lists)
        meta = {k: v for k, v in meta.items() if k != "max_items"}
    if origin in (list, tuple):
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
            return tuple(
                _coerce(a, v, f"{where}[{i}]", None, ctx, meta) for i, (a, v) in enumerate(zip(args, value))
            )
        item = args[0] if args else Any
        items = [_coerce(item, v, f"{where}[{i}]", None, ctx, meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        kt, vt = args or (Any, Any)
        return {
            (str(k) if kt is str else _coerce(kt, k, f"{where} key {abbrev(k)}", None, ctx)): _coerce(
                vt, v, f"{where}.{_key(k)}", None, ctx, meta
            )
            for k, v in value.items()
        }
    rng: Range | None = meta.get("range")
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.fail(where, f"expected true or false, {got}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        if rng is not None and value not in rng:
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            # only a plain decimal number: float() would also take " 1", "1_0", "nan", "infinity"
            if not _DECIMAL.fullmatch(value):
                raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
            value = float(value)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        if isinstance(value, int) and rng is not None and value not in rng:  # before float(): 10**400
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        try:
            value = float(value)
        except OverflowError:
            raise ctx.fail(where, f"expected a finite number, {got}") from None
        if not math.isfinite(value):
            raise ctx.fail(where, f"expected a finite number, {got}")
        if rng is not None and value not in rng:
            raise ctx.fail(where, f"expected {_describe(tp, meta)}, {got}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ctx.fail(where, f"expected a string, {got}")
        return value
    if tp is Path:
        if not isinstance(value, str | os.PathLike) or not str(value):
            raise ctx.fail(where, f"expected a path (a string), {got}")
        return Path(value)
    if tp is type(None):
        if value is not None:
            raise ctx.fail(where, f"expected null, {got}")
        return None
    raise TypeError(f"{where}: torchface.config cannot fill a field annotated {tp!r}")


_DECIMAL = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")

_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings", Path: "paths"}


def _describe(tp: Any, meta: Mapping[str, Any] = {}) -> str:
    """What a value of ``tp`` looks like in YAML (with the field's range), for messages."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    rng = meta.get("range")
    within = f" in {rng}" if rng is not None else ""
    if origin is Literal:
        return f"one of {list(args)}"
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a, meta) for a in args)
    if origin in (list, tuple):
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            return f"a list of {len(args)} items ({', '.join(_describe(a, meta) for a in args)})"
        item = args[0] if args else Any
        if item in _PLURAL:
            return f"a list of {_PLURAL[item]}{within if item in (int, float) else ''}"
        return f"a list (each item {_describe(item, meta)})"
    if origin is dict:
        return f"a mapping of name: {_describe(args[1], meta) if args else 'value'}"
    if dataclasses.is_dataclass(tp):
        return "a section (a mapping)"
    if tp in (int, float):
        return ("an integer" if tp is int else "a number") + within
    return {
        bool: "true or false",
        str: "a string",
        Path: "a path (a string)",
        type(None): "null",
    }.get(tp, repr(tp))


# ------------------------------------------------------------------------------ back to plain data
def as_dict(cfg: Any) -> dict[str, Any]:
    """A dataclass as plain YAML/JSON data: sections as dicts, tuples as lists, paths as strings.

    ``fill(type(cfg), as_dict(cfg)) == cfg`` for the configs this module fills.
    """
    if not (dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)):
        raise TypeError(f"as_dict: expected a dataclass instance, got {type(cfg).__name__}")
    out: dict[str, Any] = _plain(cfg)
    return out


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x) if f.init}
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return x
