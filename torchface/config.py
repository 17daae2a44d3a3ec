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
- Range checks live in the dataclasses' ``__post_init__``; a ``TorchfaceError`` raised there
  becomes a ``ConfigError`` naming the file and the section.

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
>>> as_dict(fill(IcpOptions, {"stencil_px": 3}))["stencil_px"]
3
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar

import yaml

from torchface.errors import TorchfaceError

T = TypeVar("T")

Overrides = Iterable[str] | Mapping[str, Any]

__all__ = ["ConfigError", "apply_overrides", "as_dict", "fill", "load", "parse_override", "read_yaml"]


class ConfigError(TorchfaceError):
    """A config file is unreadable, or a key is unknown or its value not allowed; the message
    names the file, the dotted key and what is allowed."""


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
    data = read_yaml(path, error=error)
    merged = apply_overrides(data, overrides, error=error)
    try:
        return fill(cls, merged, source=str(path), error=error)
    except ConfigError:
        if merged == data:
            raise
    fill(cls, data, source=str(path), error=error)  # the file alone: its errors name the file
    return fill(cls, merged, source=f"{path} + overrides", error=error)  # else an override is wrong


def read_yaml(path: str | os.PathLike[str], *, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The YAML file's top-level mapping (an empty file is ``{}``); errors name the file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise error(f"{p}: cannot read the file ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise error(f"{p}: not UTF-8 text ({e.reason} at byte {e.start})") from None
    try:
        loaded = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise error(f"{p}: not valid YAML{where}: {getattr(e, 'problem', None) or e}") from None
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise error(f"{p}: expected a mapping of keys at the top, got {type(loaded).__name__}")
    return loaded


def parse_override(text: str, *, error: type[ConfigError] = ConfigError) -> tuple[str, Any]:
    """``"a.b=value"`` -> ``("a.b", value)``, the value parsed as YAML (unparseable: the text).

    >>> parse_override("filter.window=7"), parse_override("x.names=[a, b]"), parse_override("x.s=[a")
    (('filter.window', 7), ('x.names', ['a', 'b']), ('x.s', '[a'))
    """
    key, eq, raw = text.partition("=")
    if not eq or not key.strip():
        raise error(f"override {text!r}: expected KEY=VALUE, e.g. filter.window=7")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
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
            raise error(f"override {key!r}: expected a dotted key, e.g. filter.window")
        d = out
        for i, p in enumerate(parts[:-1]):
            nxt = d.get(p)
            if nxt is None:
                nxt = d[p] = {}
            elif isinstance(nxt, Mapping):
                nxt = d[p] = dict(nxt)
            else:
                raise error(f"{'.'.join(parts[: i + 1])}: a value, not a section (override {key!r})")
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
    return _fill(cls, data, where, base, _Ctx(source, error))


def _fill(cls: Any, data: Any, where: str, base: Any, ctx: _Ctx) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    if not isinstance(data, Mapping):
        raise ctx.fail(where, f"expected a section (a mapping of {list(fields)}), got {data!r}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        sub = f"{where}.{key}" if where else str(key)
        if key not in fields:
            raise ctx.fail(sub, f"unknown key; allowed here: {list(fields)}")
        default = getattr(base, key) if base is not None else _field_default(fields[key])
        kwargs[key] = _coerce(hints[key], value, sub, default, ctx)
    if base is None:
        for name, f in fields.items():
            if name not in kwargs and _field_default(f) is dataclasses.MISSING:
                raise ctx.fail(f"{where}.{name}" if where else name, "missing")
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except TorchfaceError as e:
        raise ctx.fail(_in_section(where, str(e)), "") from None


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


def _coerce(tp: Any, value: Any, where: str, default: Any, ctx: _Ctx) -> Any:
    """``value`` checked (and converted: int -> float, list -> tuple, str -> Path) against ``tp``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any or tp is object:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        base = default if isinstance(default, tp) else None
        return _fill(tp, {} if value is None else value, where, base, ctx)
    if origin is Literal:
        if not any(value == a and type(value) is type(a) for a in args):
            raise ctx.fail(where, f"expected one of {list(args)}, got {value!r}")
        return value
    if origin in (types.UnionType, typing.Union):
        arms = [a for a in args if a is not type(None)]
        if value is None and len(arms) < len(args):
            return None
        first: ConfigError | None = None
        for a in arms:
            try:
                return _coerce(a, value, where, default, ctx)
            except ConfigError as e:
                first = first or e
        if len(arms) == 1 and first is not None:
            raise first
        raise ctx.fail(where, f"expected {_describe(tp)}, got {value!r}")
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ctx.fail(where, f"expected {_describe(tp)}, got {value!r}")
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise ctx.fail(where, f"expected {_describe(tp)}, got {value!r}")
            return tuple(
                _coerce(a, v, f"{where}[{i}]", None, ctx) for i, (a, v) in enumerate(zip(args, value))
            )
        item = args[0] if args else Any
        items = [_coerce(item, v, f"{where}[{i}]", None, ctx) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ctx.fail(where, f"expected {_describe(tp)}, got {value!r}")
        kt, vt = args or (Any, Any)
        return {
            (str(k) if kt is str else _coerce(kt, k, f"{where} key {k!r}", None, ctx)): _coerce(
                vt, v, f"{where}.{k}", None, ctx
            )
            for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ctx.fail(where, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ctx.fail(where, f"expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads 1e-3 (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise ctx.fail(where, f"expected a number, got {value!r}") from None
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ctx.fail(where, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ctx.fail(where, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ctx.fail(where, f"expected a string, got {value!r}")
        return value
    if tp is Path:
        if not isinstance(value, str | os.PathLike) or not str(value):
            raise ctx.fail(where, f"expected a path (a string), got {value!r}")
        return Path(value)
    if tp is type(None):
        if value is not None:
            raise ctx.fail(where, f"expected null, got {value!r}")
        return None
    raise TypeError(f"{where}: torchface.config cannot fill a field annotated {tp!r}")


_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings", Path: "paths"}


def _describe(tp: Any) -> str:
    """What a value of ``tp`` looks like in YAML, for messages."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return f"one of {list(args)}"
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(a) for a in args)
    if origin in (list, tuple):
        if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
            return f"a list of {len(args)} items ({', '.join(_describe(a) for a in args)})"
        item = args[0] if args else Any
        return f"a list of {_PLURAL[item]}" if item in _PLURAL else f"a list (each item {_describe(item)})"
    if origin is dict:
        return f"a mapping of name: {_describe(args[1]) if args else 'value'}"
    if dataclasses.is_dataclass(tp):
        return "a section (a mapping)"
    return {
        bool: "true or false",
        int: "an integer",
        float: "a number",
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
