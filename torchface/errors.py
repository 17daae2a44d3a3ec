"""Errors raised at the library's boundaries.

Every error is a ``ValueError`` subclass whose message names the file, frame, line or field and
what was wrong with it, so that a command-line user can act on it without a traceback.
"""

from __future__ import annotations

import math
import reprlib
from typing import Any


class TorchfaceError(ValueError):
    """Base class of every error torchface raises for bad input."""


class ShapeError(TorchfaceError):
    """A tensor has the wrong shape or dtype; the message gives expected and actual."""


class RigError(TorchfaceError):
    """A rig (in memory or on disk) is inconsistent, or its file cannot be read."""


class ShapeNameError(RigError, KeyError):
    """A rig has no shape of that name; the message names it and the rig's closest names.

    Also a ``KeyError`` (a name looked up in a rig is a key), so code that catches a missing
    key keeps working; its message reads as written, not quoted as a ``KeyError``'s is.
    """

    __str__ = TorchfaceError.__str__


class ImportKitError(TorchfaceError):
    """A third-party model kit (e.g. ICT-FaceKit) is missing files or is inconsistent."""


class MissingExtraError(ImportError):
    """An optional dependency is absent; the message says which extra to install."""

    def __init__(self, module: str, extra: str, purpose: str) -> None:
        super().__init__(
            f"{purpose} needs the Python module '{module}', which is not installed: "
            f"pip install 'torchface[{extra}]'"
        )


def check_shape(name: str, value: object, shape: tuple[int | None, ...]) -> None:
    """Raise ``ShapeError`` unless ``value.shape`` matches ``shape`` (None = any size).

    A leading ``...`` is not supported: pass the trailing dims only via ``check_trailing``.
    """
    actual = tuple(getattr(value, "shape", ()))
    ok = len(actual) == len(shape) and all(e is None or e == a for e, a in zip(shape, actual))
    if not ok:
        want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {actual}")


def check_trailing(name: str, value: object, trailing: tuple[int | None, ...]) -> None:
    """Raise ``ShapeError`` unless the last dims of ``value.shape`` match ``trailing``."""
    actual = tuple(getattr(value, "shape", ()))
    tail = actual[len(actual) - len(trailing) :] if len(actual) >= len(trailing) else None
    if tail is None or not all(e is None or e == a for e, a in zip(trailing, tail)):
        want = "(..., " + ", ".join("*" if e is None else str(e) for e in trailing) + ")"
        raise ShapeError(f"{name}: expected shape {want}, got {actual}")


# ------------------------------------------------------------------------ message helpers
class _Short(reprlib.Repr):
    def __init__(self) -> None:
        super().__init__()
        self.maxlevel, self.maxstring, self.maxother, self.maxlong = 2, 40, 40, 24
        self.maxlist = self.maxtuple = self.maxdict = self.maxset = self.maxfrozenset = 4

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 256:  # repr() refuses ints beyond 4300 digits
            return f"<an integer of about {int(x.bit_length() * math.log10(2)) + 1} digits>"
        return super().repr_int(x, level)


_SHORT = _Short()


def abbrev(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to about ``limit`` characters (nested and long values shortened with
    ``...``), for error messages: a bad value of a megabyte must not make a megabyte message.

    >>> abbrev(list(range(100))), abbrev("x" * 100)
    ('[0, 1, 2, 3, ...]', "'xxxxxxxxxxxxxxxxx...xxxxxxxxxxxxxxxxxx'")
    """
    try:
        text = _SHORT.repr(value)
    except Exception:  # a value whose repr fails is still named by its type
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."
