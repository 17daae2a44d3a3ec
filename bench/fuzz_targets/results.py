"""Fuzz target of the tracking result reader (``track.result.load_result``: export, qa, evaluate).

The base inputs are real: a short synthetic take of the default rig tracked by ``track.batch``
(a finished result), and the same result as a killed run leaves it (``incomplete.json`` and
the ``.partial`` streams, cut after a few frames). Each input mutates one or two of its files:
byte flips, truncation at any offset, inserted junk or lines, numbers replaced by NaN, huge or
not numbers, JSON fields given the wrong type, a file removed. A read that succeeds must be
self-consistent (one time, index and status per frame, a rotation and weights in [0, 1] where
there is a pose, NaN where there is none); anything else is a silent wrong result.
"""

from __future__ import annotations

import json
import logging
import random
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError

_BASE: dict[str, Path] = {}


def _make_bases() -> dict[str, Path]:
    if _BASE:
        return _BASE
    import subprocess
    import sys

    from torchface.models import open_rig
    from track.batch import BatchConfig, run
    from track.outputs import PARTIAL_DIAGNOSTICS, ResultWriter

    root = Path(tempfile.mkdtemp(prefix="torchface-fuzz-results-"))
    take = root / "take"
    cmd = [sys.executable, "-m", "torchface.cli", "synth", "--rig", "default", "--out", str(take)]
    subprocess.run([*cmd, "--format", "tum", "--frames", "6"], check=True, capture_output=True)
    complete = root / "complete"
    cfg = BatchConfig(source=f"tum:{take}", rig="default", out=complete)
    frames = run(cfg).results
    # an incomplete result as a kill leaves it: the writer's streams after 3 frames, the
    # diagnostics stream's last line torn
    incomplete = root / "incomplete"
    writer = ResultWriter(incomplete, list(open_rig("default").names), cfg.source, "default", None, cfg.track)
    for r in frames[:3]:
        writer.write(r)
    writer.close()
    with open(incomplete / PARTIAL_DIAGNOSTICS, "a") as f:
        f.write(json.dumps(frames[3].as_dict())[:25])
    _BASE.update({"complete": complete, "incomplete": incomplete, "root": root})
    return _BASE


_JUNK = [b"nan", b"inf", b"-1", b"1e309", b"2.5", b"", b",", b"\n", b"\x00", b"\xff", b"{", b"}", b"[]",
         b'"x"', b"null", b"true", b"99999999999999999999"]  # fmt: skip


def _mutate_bytes(data: bytes, rng: random.Random) -> bytes:
    b = bytearray(data)
    for _ in range(rng.randint(1, 3)):
        pos = rng.randrange(len(b) + 1) if b else 0
        kind = rng.randrange(5)
        if kind == 0 and b:
            b[min(pos, len(b) - 1)] ^= 1 << rng.randrange(8)
        elif kind == 1:
            del b[pos:]
        elif kind == 2:
            b[pos:pos] = rng.choice(_JUNK)
        elif kind == 3:  # replace a number-like token
            text = bytes(b)
            starts = [
                i for i in range(1, len(text)) if text[i : i + 1].isdigit() and not text[i - 1 : i].isdigit()
            ]
            if starts:
                i = rng.choice(starts)
                j = i
                while j < len(text) and (text[j : j + 1].isdigit() or text[j : j + 1] in b".e-"):
                    j += 1
                b[i:j] = rng.choice(_JUNK)
        else:  # duplicate or drop a line
            lines = bytes(b).split(b"\n")
            k = rng.randrange(len(lines))
            if rng.random() < 0.5:
                lines.insert(k, lines[k])
            else:
                del lines[k]
            b = bytearray(b"\n".join(lines))
    return bytes(b)


def _mutate_json(data: bytes, rng: random.Random) -> bytes:
    """A JSON document with one field given another type or value (structure-aware)."""
    try:
        doc = json.loads(data)
    except ValueError:
        return _mutate_bytes(data, rng)
    values: list[Any] = [None, -1, 0, 1e308, float("nan"), "x", [], {}, True, [1, 2], "../../etc"]
    targets: list[tuple[Any, Any]] = []

    def walk(node: Any) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                targets.append((node, k))
                walk(v)
        elif isinstance(node, list):
            for i, v in enumerate(node[:8]):
                targets.append((node, i))
                walk(v)

    walk(doc)
    if targets:
        parent, key = rng.choice(targets)
        if isinstance(parent, dict) and rng.random() < 0.2:
            del parent[key]
        else:
            parent[key] = rng.choice(values)
    return json.dumps(doc).encode()


def _check(res: Any) -> str:
    """'' when the result read is self-consistent, else what is wrong."""
    T = len(res.times)
    if len(res.indices) != T or len(res.status) != T or len(res.per_frame) != T:
        return "per-frame arrays of different lengths"
    if res.has_pose.shape != (T,) or res.cam_from_head.shape != (T, 4, 4):
        return "pose arrays of the wrong shape"
    if res.weights.shape != (T, len(res.names)):
        return "weights of the wrong shape"
    if not np.isfinite(res.times).all():
        return "a non-finite frame time"
    P, W = res.cam_from_head[res.has_pose], res.weights[res.has_pose]
    if not np.isfinite(P).all() or not np.isfinite(W).all():
        return "a frame with a pose has non-finite pose or weights"
    R = P[:, :3, :3]
    if len(R) and np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() > 1e-3:
        return "a pose that is not a rotation"
    if len(W) and (W.min() < -1e-6 or W.max() > 1 + 1e-6):
        return "weights outside [0, 1]"
    if not np.isnan(res.cam_from_head[~res.has_pose]).all():
        return "a frame without a pose has one"
    if not np.isfinite(res.fps) or res.fps <= 0:
        return f"frame rate {res.fps}"
    return ""


def fuzz_results(n: int, seed: int) -> dict[str, Any]:
    """``n`` damaged result folders through ``load_result``; counts by outcome."""
    from track.result import load_result

    rng = random.Random(seed)
    bases = _make_bases()
    logging.getLogger("track.result").setLevel(logging.ERROR)  # every incomplete read warns
    counts: dict[str, Any] = {"clean_error": 0, "handled": 0, "failure": 0, "failures": []}
    with tempfile.TemporaryDirectory(prefix="torchface-fuzz-result-") as tmp:
        for i in range(n):
            kind = rng.choice(["complete", "incomplete"])
            d = Path(tmp) / f"r{i}"
            shutil.copytree(bases[kind], d)
            files = sorted(p for p in d.iterdir() if p.is_file())
            what = []
            for _ in range(rng.randint(1, 2)):
                f = rng.choice(files)
                if not f.exists():
                    continue
                if rng.random() < 0.05:
                    f.unlink()
                    what.append(f"{f.name} removed")
                    continue
                data = f.read_bytes()
                if f.suffix == ".json" and rng.random() < 0.6:
                    f.write_bytes(_mutate_json(data, rng))
                    what.append(f"{f.name} field")
                else:
                    f.write_bytes(_mutate_bytes(data, rng))
                    what.append(f"{f.name} bytes")
            try:
                res = load_result(d)
            except TorchfaceError as e:
                if str(d) not in str(e):
                    counts["failure"] += 1
                    counts["failures"].append(
                        f"input {i} ({kind}: {', '.join(what)}): error names no file: {e}"
                    )
                else:
                    counts["clean_error"] += 1
                continue
            except Exception as e:
                counts["failure"] += 1
                counts["failures"].append(
                    f"input {i} ({kind}: {', '.join(what)}): {type(e).__name__}: {e}"[:300]
                )
                continue
            wrong = _check(res)
            if wrong:
                counts["failure"] += 1
                counts["failures"].append(f"input {i} ({kind}: {', '.join(what)}): {wrong}")
            else:
                counts["handled"] += 1
            shutil.rmtree(d, ignore_errors=True)
    return counts
