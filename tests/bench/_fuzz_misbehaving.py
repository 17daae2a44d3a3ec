"""A fuzz target that misbehaves on purpose, for tests/bench/test_fuzz.py (a spawned worker imports it)."""

from __future__ import annotations

import os
import time
from typing import Any


def fuzz_misbehaving(n: int, seed: int) -> dict[str, Any]:
    if seed == 1:
        time.sleep(60)  # a hang
    if seed == 2:
        os._exit(3)  # the worker dies (as a segfault would)
    if seed == 3:
        raise RuntimeError("the target itself broke")
    if seed == 4:
        return {"clean_error": 0, "handled": 0, "failure": 1, "failures": ["silently wrong"]}
    return {"clean_error": n, "handled": 0, "failure": 0}
