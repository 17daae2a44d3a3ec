"""One TFLite model run by LiteRT (``ai-edge-litert``, the ``[landmarks]`` extra).

Only this module imports the runtime, so a machine without it gets one clear error
(``LandmarkRuntimeMissing``) at ``open_landmarker`` and nowhere else.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from torchface.errors import MissingExtraError, TorchfaceError

log = logging.getLogger(__name__)

__all__ = ["LandmarkRuntimeMissing", "TfliteModel", "load_interpreter_class"]


class LandmarkRuntimeMissing(MissingExtraError, TorchfaceError):  # type: ignore[misc]
    """``ai-edge-litert`` is not installed. An ImportError (what it is) and a TorchfaceError (so a
    command-line user gets the message, not a traceback)."""

    def __init__(self) -> None:
        MissingExtraError.__init__(
            self, "ai_edge_litert", "landmarks", "The landmark model (MediaPipe Face Landmarker)"
        )
        self.args = (self.args[0] + " (or run scripts/setup.sh, which installs it)",)

    __str__ = TorchfaceError.__str__


def load_interpreter_class() -> Any:
    try:
        from ai_edge_litert.interpreter import Interpreter
    except ImportError as e:
        raise LandmarkRuntimeMissing() from e
    return Interpreter


class TfliteModel:
    """A TFLite model with one float32 input and float32 outputs, on ``threads`` CPU threads.

    Not thread-safe: one caller at a time (each ``Landmarker`` owns its own models).
    """

    def __init__(self, content: bytes, name: str, threads: int = 1) -> None:
        if not isinstance(threads, int) or threads < 1:
            raise TorchfaceError(f"threads: expected an integer >= 1, got {threads!r}")
        interpreter_class = load_interpreter_class()
        self.name = name
        try:
            self._it = interpreter_class(model_content=content, num_threads=threads)
            self._it.allocate_tensors()
        except (ValueError, RuntimeError) as e:
            raise TorchfaceError(f"{name}: LiteRT cannot load this model: {e}") from e
        (inp,) = self._it.get_input_details()
        self._input = inp["index"]
        self.input_shape = tuple(int(s) for s in inp["shape"])
        # outputs by name, so the order LiteRT lists them in does not matter
        self._outputs = {d["name"]: d["index"] for d in self._it.get_output_details()}
        self.output_shapes = {
            d["name"]: tuple(int(s) for s in d["shape"]) for d in self._it.get_output_details()
        }

    def __call__(self, x: np.ndarray) -> dict[str, np.ndarray]:
        if x.shape != self.input_shape:
            raise TorchfaceError(f"{self.name}: input shape {x.shape}, the model takes {self.input_shape}")
        self._it.set_tensor(self._input, np.ascontiguousarray(x, dtype=np.float32))
        self._it.invoke()
        return {name: self._it.get_tensor(i).copy() for name, i in self._outputs.items()}
