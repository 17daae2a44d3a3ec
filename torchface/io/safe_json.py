"""JSON from files torchface did not write itself, with bounds on size and nesting.

``json.loads`` on hostile text fails in ways a user cannot act on: deep nesting raises
``RecursionError`` (and a structure that parses a few levels below the limit can still overflow
later, in ``json.dumps`` or in any recursive walk), and a huge document is read whole. Here the
text is at most ``max_bytes`` long and nested at most ``max_depth`` deep; every problem raises
the caller's ``TorchfaceError`` subclass naming ``what`` (the file, and the field) and the line
and column of a syntax error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from torchface.errors import TorchfaceError

MAX_JSON_BYTES = 64 << 20
"""Default bound on a JSON document (a field of a rig or prior file, a config)."""


def loads_bounded(
    text: str | bytes,
    what: str,
    error: type[TorchfaceError] = TorchfaceError,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = 32,
) -> Any:
    """Parse ``text``; ``error`` naming ``what`` if it is too long, too deep or not JSON."""
    if len(text) > max_bytes:
        raise error(f"{what}: JSON of {len(text)} bytes, more than the {max_bytes} allowed")
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{what}: not valid JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    except RecursionError:
        raise error(f"{what}: JSON nested too deeply (more than {max_depth} levels)") from None
    except (ValueError, TypeError) as e:  # bytes that are not UTF-8, numbers too long to convert
        raise error(f"{what}: not valid JSON ({e})") from None
    depth = nesting_depth(value, max_depth)
    if depth > max_depth:
        raise error(f"{what}: JSON nested too deeply (more than {max_depth} levels)")
    return value


def read_json_file(
    path: str | os.PathLike[str],
    error: type[TorchfaceError] = TorchfaceError,
    max_bytes: int = MAX_JSON_BYTES,
    max_depth: int = 32,
) -> Any:
    """The JSON document in ``path`` (UTF-8), bounded as ``loads_bounded``."""
    p = Path(path)
    try:
        size = p.stat().st_size
        if size > max_bytes:
            raise error(f"{path}: JSON file of {size} bytes, more than the {max_bytes} allowed")
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read: {e}") from None
    return loads_bounded(text, str(path), error, max_bytes, max_depth)


def nesting_depth(value: Any, limit: int) -> int:
    """Depth of lists/dicts in ``value`` (a scalar is 0), counted up to ``limit + 1``.

    Iterative, so it cannot overflow the stack; it stops descending past the limit.

    >>> nesting_depth({"a": [1, [2]]}, 10)
    3
    """
    deepest = 0
    stack: list[tuple[Any, int]] = [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            children: Any = v.values()
        elif isinstance(v, list):
            children = v
        else:
            continue
        d += 1
        deepest = max(deepest, d)
        if deepest > limit:
            return deepest
        stack.extend((c, d) for c in children if isinstance(c, (list, dict)))
    return deepest
