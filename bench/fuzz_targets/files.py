"""Fuzz targets of the file readers: rigs, priors and corpus takes (CSV, NPZ, JSON).

Every input is a mutation of a real file (``base_files``): the default rig cut to its first 400
vertices (real shapes, names, UVs, texture, regions, identity), a prior fitted by EM on a real
Live Link Face take (the shared ``arkit-takes`` when present, else a synthetic take), and that
take as CSV, NPZ and JSON. Mutations:

- bytes: flips (often near the ZIP/.npy headers, where a flip is not caught by a CRC),
  truncations, inserted bytes;
- NPZ members replaced by crafted ``.npy`` members (``npy_member``): huge claimed shapes (with
  and without forged ZIP sizes), object/structured/complex/wrong dtypes, wrong shapes, NaN, inf,
  out-of-range values, broken or deeply nested JSON strings, broken headers, dropped or
  duplicated members, Fortran order and byte swaps (legitimate: must load the same values);
- CSV lines and JSON fields replaced by damaged ones (a 200 KiB field, NUL bytes, deep nesting,
  wrong types, NaN, fps 0).

Outcomes (``bench.fuzz_targets``): ``clean_error`` = a ``TorchfaceError`` naming the file;
``handled`` = accepted and the result passes ``sane_*``; ``failure`` = anything else, including a
call whose Python/numpy allocations peak above ``MAX_ALLOC_BYTES`` (tracemalloc), so a run stays
far below 2 GB. ``failures`` lists each failure's mutation and what happened (also logged).
"""

from __future__ import annotations

import atexit
import functools
import io
import json
import logging
import math
import pickle
import resource
import shutil
import struct
import tempfile
import tracemalloc
import warnings
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.lib.format as npy_format
import torch

from torchface.errors import TorchfaceError

log = logging.getLogger(__name__)

MAX_ALLOC_BYTES = 256 << 20
"""A reader call on these small files that allocates more than this counts as a failure."""

MAX_RSS_BYTES = 2 << 30
"""A run whose process peak RSS passes this counts the call that did it as a failure."""

SHARED_TAKES = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "arkit-takes"
TAKE_ROWS = 90  # rows of the real take used as the base (keeps each call a few ms)

Outcome = str  # "clean_error" | "handled" | "failure"


# ------------------------------------------------------------------------------ crafting helpers
def npy_member(
    shape: tuple[int, ...] | Any,
    descr: str | Any,
    payload: bytes = b"",
    fortran: bool = False,
    version: tuple[int, int] = (1, 0),
    header: str | None = None,
) -> bytes:
    """The bytes of a ``.npy`` member whose header says anything at all (the payload follows).

    ``header`` replaces the header dict text entirely; the header is padded as numpy pads it.
    """
    text = header if header is not None else repr({"descr": descr, "fortran_order": fortran, "shape": shape})
    body = text.encode("latin1")
    pre = 6 + 2 + (2 if version == (1, 0) else 4)
    pad = -(pre + len(body) + 1) % 64
    body = body + b" " * pad + b"\n"
    size = struct.pack("<H", len(body)) if version == (1, 0) else struct.pack("<I", len(body))
    return b"\x93NUMPY" + bytes(version) + size + body + payload


def npy_of(arr: np.ndarray) -> bytes:
    """A genuine ``.npy`` member of ``arr`` (numpy's own writer)."""
    buf = io.BytesIO()
    npy_format.write_array(buf, np.asanyarray(arr), allow_pickle=False)
    return buf.getvalue()


def npz_members(data: bytes) -> dict[str, bytes]:
    """The raw ``.npy`` bytes of every member of a (trusted) archive, by name without ``.npy``."""
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {i.filename[:-4]: z.read(i) for i in z.infolist()}


def npz_bytes(members: dict[str, bytes] | list[tuple[str, bytes]], deflate: bool = False) -> bytes:
    """An archive of ``members`` (name without ``.npy`` -> raw bytes); a list may repeat names."""
    items = list(members.items()) if isinstance(members, dict) else members
    buf = io.BytesIO()
    method = zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED
    with zipfile.ZipFile(buf, "w", method) as z, warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a duplicate name is the point
        for name, raw in items:
            z.writestr(name + ".npy", raw)
    return buf.getvalue()


def replace_member(data: bytes, name: str, raw: bytes | None, deflate: bool = False) -> bytes:
    """``data`` with member ``name`` replaced by ``raw`` (None: removed); the CRCs are valid."""
    members = npz_members(data)
    if raw is None:
        members.pop(name, None)
    else:
        members[name] = raw
    return npz_bytes(members, deflate)


def forge_size(data: bytes, name: str, file_size: int) -> bytes:
    """``data`` with the uncompressed size of member ``name`` set to ``file_size`` in both the
    local and the central ZIP headers (a zip-bomb-like claim the data does not back)."""
    out = bytearray(data)
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        info = z.getinfo(name + ".npy")
    struct.pack_into("<I", out, info.header_offset + 22, file_size)
    fname = (name + ".npy").encode()
    pos = 0
    while True:
        pos = out.find(b"PK\x01\x02", pos)
        if pos < 0:
            break
        n = struct.unpack_from("<H", out, pos + 28)[0]
        if bytes(out[pos + 46 : pos + 46 + n]) == fname:
            struct.pack_into("<I", out, pos + 24, file_size)
        pos += 4
    return bytes(out)


def _array(raw: bytes) -> np.ndarray:
    return np.asarray(npy_format.read_array(io.BytesIO(raw), allow_pickle=False))


# ------------------------------------------------------------------------------ base files
@functools.cache
def _work() -> Path:
    """This process's scratch folder (base files, the current input); removed at exit."""
    path = Path(tempfile.mkdtemp(prefix="torchface-fuzz-files-"))
    atexit.register(shutil.rmtree, path, True)
    return path


@functools.cache
def base_take_csv() -> bytes:
    """The first ``TAKE_ROWS`` rows of a real Live Link Face take (synthetic if absent)."""
    src = SHARED_TAKES / "jmtechart_myslate_3.csv"
    if src.is_file():
        lines = src.read_text(encoding="utf-8").splitlines()
        return ("\n".join(lines[: TAKE_ROWS + 1]) + "\n").encode()
    from torchface.io.livelink import write_livelink_csv
    from torchface.models.names import ARKIT52

    t = np.arange(TAKE_ROWS) / 60.0
    w = 0.5 + 0.4 * np.sin(t[:, None] * (1 + np.arange(len(ARKIT52)))[None, :])
    path = _work() / "synthetic.csv"
    write_livelink_csv(path, t, w, ARKIT52)
    return path.read_bytes()


@functools.cache
def _base_take() -> Any:
    from torchface.io.livelink import read_livelink_csv

    path = _work() / "base.csv"
    path.write_bytes(base_take_csv())
    return read_livelink_csv(path)


@functools.cache
def base_take(suffix: str) -> bytes:
    """The base take as ``.csv``, ``.npz`` or ``.json``."""
    if suffix == ".csv":
        return base_take_csv()
    from torchface.io.livelink import write_weights

    take = _base_take()
    path = _work() / f"base{suffix}"
    write_weights(path, take.times, take.weights, take.names, take.fps)
    return path.read_bytes()


@functools.cache
def base_rig() -> bytes:
    """The default rig cut to its first 400 vertices, as a rig file."""
    from torchface.models.default_rig import default_rig
    from torchface.models.rig import Rig, save_rig

    rig = default_rig()
    keep = 400
    tris = rig.triangles[(rig.triangles < keep).all(dim=1)]
    small = Rig(
        neutral=rig.neutral[:keep].clone(),
        deltas=rig.deltas[:, :keep].clone(),
        triangles=tris.clone(),
        names=rig.names,
        regions={k: v[:keep].clone() for k, v in rig.regions.items()},
        landmarks={k: v for k, v in rig.landmarks.items() if v < keep},
        uvs=None if rig.uvs is None else rig.uvs[:keep].clone(),
        texture=None if rig.texture is None else rig.texture[:64, :64].clone(),
        identity=None if rig.identity is None else rig.identity[:, :keep].clone(),
        meta={"name": "default-cut", "units": "m"},
    )
    path = _work() / "rig.npz"
    save_rig(small, path)
    return path.read_bytes()


@functools.cache
def base_prior() -> bytes:
    """A prior fitted by EM (K=2, q=3, n=1) on the base take's windows."""
    from torchface.priors.mppca import fit_em
    from torchface.priors.prior_file import Prior, save_prior
    from train.corpus import load_take

    path = _work() / "take.csv"
    path.write_bytes(base_take_csv())
    take = load_take(path)
    Y = torch.from_numpy(take.windows(1))
    params, _ = fit_em(Y, 2, 3, max_iter=20, seed=0)
    out = _work() / "prior.npz"
    save_prior(out, Prior(params, 1, take_names(), 30.0, {"fitted_on": path.name}))
    return out.read_bytes()


def take_names() -> tuple[str, ...]:
    from torchface.models.names import ARKIT52

    return ARKIT52


# ------------------------------------------------------------------------------ mutations
def mutate_bytes(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """A byte-level mutation: flips, a truncation or inserted bytes."""
    kind = rng.integers(3)
    n = len(data)
    if kind == 0:
        out = bytearray(data)
        hot = _hot_offsets(data)
        flips = int(rng.integers(1, 9))
        where = []
        for _ in range(flips):
            # half near headers (ZIP local/central headers, .npy headers, CSV header line)
            if hot and rng.random() < 0.5:
                p = int(hot[rng.integers(len(hot))] + rng.integers(0, 160))
            else:
                p = int(rng.integers(n))
            p = min(max(p, 0), n - 1)
            out[p] ^= int(rng.integers(1, 256))
            where.append(p)
        return f"flip bytes at {where}", bytes(out)
    if kind == 1:
        cut = int(rng.integers(0, n))
        return f"truncate at {cut} of {n}", data[:cut]
    p = int(rng.integers(0, n + 1))
    ins = rng.integers(0, 256, size=int(rng.integers(1, 64)), dtype=np.uint8).tobytes()
    if rng.random() < 0.3:
        ins = bytes([int(rng.integers(256))]) * int(rng.integers(1, 5000))
    return f"insert {len(ins)} bytes at {p}", data[:p] + ins + data[p:]


def _hot_offsets(data: bytes) -> list[int]:
    out = [0]
    for sig in (b"PK\x03\x04", b"PK\x01\x02", b"PK\x05\x06", b"\x93NUMPY"):
        pos = data.find(sig)
        while pos >= 0 and len(out) < 400:
            out.append(pos)
            pos = data.find(sig, pos + 1)
    return out


def _crafted(name: str, raw: bytes, rng: np.random.Generator) -> tuple[str, bytes | None]:
    """A crafted replacement for member ``name`` whose genuine bytes are ``raw``."""
    arr = _array(raw)
    shape, descr = arr.shape, arr.dtype.str
    payload = raw[len(npy_of(arr)) - arr.nbytes :]
    choices: list[Callable[[], tuple[str, bytes | None]]] = [
        lambda: ("huge claimed shape", npy_member((20000, 20000, 3), descr, payload)),
        lambda: (
            "claimed shape x1000",
            npy_member(tuple(d * 1000 + 1 for d in shape) or (10**6,), descr, payload),
        ),
        lambda: ("object dtype + pickle", npy_member(shape, "|O", pickle.dumps(arr.tolist()))),
        lambda: ("structured dtype", npy_member(shape, [("a", "<f4")], payload)),
        lambda: (
            "complex dtype",
            npy_of(arr.astype(np.complex128)) if arr.dtype.kind in "iuf" else npy_of(np.zeros(3, complex)),
        ),
        lambda: ("void dtype", npy_member(shape, f"|V{max(arr.dtype.itemsize, 1)}", payload)),
        lambda: ("negative dim", npy_member((-1,) + tuple(shape), descr, payload)),
        lambda: ("shape not a tuple", npy_member(list(shape), descr, payload)),
        lambda: ("header not a dict", npy_member(shape, descr, payload, header="[1, 2, 3]")),
        lambda: ("header lacks keys", npy_member(shape, descr, payload, header="{'descr': '<f4'}")),
        lambda: ("header syntax", npy_member(shape, descr, payload, header="{'descr': '<f4', 'shape': (((")),
        lambda: ("bad magic", b"\x93NUMPX" + raw[6:]),
        lambda: ("npy version 3.0", npy_member(shape, descr, payload, version=(3, 0))),
        lambda: ("npy version 9.9", b"\x93NUMPY\x09\x09" + raw[8:]),
        lambda: ("empty member", b""),
        lambda: ("dropped member", None),
        lambda: ("as string", npy_of(np.array("x" * 10))),
        lambda: ("as float scalar", npy_of(np.array(1.5))),
        lambda: ("as int vector", npy_of(np.arange(5))),
        lambda: ("bool bytes of 2", npy_member(shape, "|b1", bytes([2]) * int(np.prod(shape)))),
        lambda: ("big-endian copy (legit)", npy_of(arr.astype(arr.dtype.newbyteorder(">")))),
        lambda: ("fortran order (legit)", npy_of(np.asfortranarray(arr))),
        lambda: ("zero-length first dim", npy_of(arr[:0]) if arr.ndim else npy_of(np.zeros(0))),
        lambda: ("extra dim", npy_of(arr[None])),
        lambda: ("dropped last dim", npy_of(arr.reshape(-1)) if arr.ndim > 1 else npy_of(arr.reshape(1, -1))),
        lambda: (
            "float16",
            npy_of(arr.astype(np.float16)) if arr.dtype.kind in "iuf" else npy_of(np.zeros(3, np.float16)),
        ),
    ]
    if arr.dtype.kind == "f" and arr.size:
        for v in (math.nan, math.inf, -math.inf, 1e300, -1.0, 0.0, -1e-30):

            def put(v: float = v) -> tuple[str, bytes]:
                b = arr.astype(np.float64 if abs(v) > 1e38 else arr.dtype).copy()
                b.reshape(-1)[rng.integers(b.size)] = v
                return f"value {v} in {name}", npy_of(b)

            choices.append(put)
        choices.append(lambda: (f"{name} scaled x1000", npy_of(arr * 1000)))
        choices.append(lambda: (f"{name} all zero", npy_of(np.zeros_like(arr))))
    if arr.dtype.kind in "iu":
        for v in (-1, 2**31, 2**62, 0, 10**6):

            def puti(v: int = v) -> tuple[str, bytes]:
                b = arr.astype(np.int64).copy()
                if b.size:
                    b.reshape(-1)[rng.integers(b.size)] = v
                return f"int value {v} in {name}", npy_of(b)

            choices.append(puti)
        choices.append(lambda: ("int as string", npy_of(np.array("1"))))
        choices.append(lambda: ("int as float", npy_of(arr.astype(np.float64) + 0.5)))
        choices.append(lambda: ("int as array", npy_of(np.atleast_1d(arr).repeat(2))))
    if arr.dtype.kind == "U":
        for text in (
            "",
            "{",
            "[" * 100000 + "]" * 100000,
            "[" * 500 + "]" * 500,
            '{"a": ' * 60 + "1" + "}" * 60,
            "null",
            "12",
            '"str"',
            '["a", "a"]',
            "[1, 2]",
            '{"nose_tip": 1e999}',
            '{"nose_tip": true}',
            '{"nose_tip": -5}',
            "NaN",
            "\ud800",
        ):

            def put_text(text: str = text) -> tuple[str, bytes]:
                return f"string {text[:24]!r}...", npy_of(np.array(text))

            choices.append(put_text)
        choices.append(lambda: ("unicode out of range", npy_member((), "<U1", struct.pack("<I", 0x110000))))
        choices.append(lambda: ("huge string claim", npy_member((), "<U1000000000", payload)))
    return choices[int(rng.integers(len(choices)))]()


def mutate_npz(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """A member-level mutation of an archive (one member crafted, forged sizes, duplicates)."""
    members = npz_members(data)
    name = list(members)[int(rng.integers(len(members)))]
    r = rng.random()
    if r < 0.06:
        return f"duplicate member {name}", npz_bytes([*members.items(), (name, members[name])])
    if r < 0.12:
        forged = forge_size(
            npz_bytes(members, deflate=True), name, int(rng.choice([2**31, 2**32 - 1, 10**9]))
        )
        return f"forged deflated size of {name}", forged
    if r < 0.16:
        return "deflated copy (legit)", npz_bytes(members, deflate=True)
    if r < 0.20:
        return "non-npy member", npz_bytes([*members.items(), ("readme.txt"[:-4], b"hello")]).replace(
            b"readme.npy", b"readme.txt"
        )
    desc, raw = _crafted(name, members[name], rng)
    return f"{name}: {desc}", replace_member(data, name, raw, deflate=bool(rng.random() < 0.2))


def mutate_csv(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """A line-level mutation of a CSV take."""
    lines = data.decode("utf-8").split("\n")
    i = int(rng.integers(0, len(lines) - 1))
    cells = lines[i].split(",")
    j = int(rng.integers(len(cells)))
    options = [
        ("200 KiB field", "9" * (200 << 10)),
        ("NUL byte", "0.1\x00"),
        ("nan", "nan"),
        ("inf", "inf"),
        ("1e400", "1e400"),
        ("quote", '"0.5'),
        ("empty", ""),
        ("timecode 400-digit hour", "9" * 400 + ":00:00:00.000"),
        ("timecode frame 10^9", "00:00:00:1000000000.0"),
        ("duplicate column", "EyeBlinkLeft"),
        ("negative", "-5"),
    ]
    desc, val = options[int(rng.integers(len(options)))]
    cells[j] = val
    if rng.random() < 0.2:
        cells = cells[: int(rng.integers(len(cells)))]
    lines[i] = ",".join(cells)
    if rng.random() < 0.1:
        lines.insert(i, "," * int(rng.integers(1, 20000)))
    return f"line {i + 1} cell {j}: {desc}", "\n".join(lines).encode("utf-8")


def mutate_json(data: bytes, rng: np.random.Generator) -> tuple[str, bytes]:
    """A field-level mutation of a JSON take."""
    d = json.loads(data)
    key = ["names", "times", "weights", "fps", None][int(rng.integers(5))]
    values: list[Any] = [
        None,
        "x",
        0,
        -30.0,
        math.nan,
        [],
        {},
        [[1, 2], [3]],
        [["a"] * 3],
        [1e308 * 10],
        True,
    ]
    if key is None:
        k = int(rng.choice([40, 2000, 100000]))
        text = json.dumps(d)[:-1] + ', "extra": ' + "[" * k + "0" + "]" * k + "}"
        return "deep nesting", text.encode()
    v = values[int(rng.integers(len(values)))]
    if key == "weights" and isinstance(d["weights"], list) and d["weights"] and rng.random() < 0.4:
        w = d["weights"]
        w[int(rng.integers(len(w)))][0] = v
        return f"weights cell = {v!r}", json.dumps(d).encode()
    d[key] = v
    return f"{key} = {v!r}", json.dumps(d).encode()


# ------------------------------------------------------------------------------ sanity checks
def sane_rig(rig: Any) -> str | None:
    """Why a loaded rig is silently wrong, or None."""
    if not bool(torch.isfinite(rig.neutral).all() and torch.isfinite(rig.deltas).all()):
        return "non-finite vertices accepted"
    if rig.triangles.shape[0] == 0:
        return "no triangles accepted"
    V = rig.num_vertices
    if int(rig.triangles.min()) < 0 or int(rig.triangles.max()) >= V:
        return "triangle index out of range accepted"
    ext = float((rig.neutral.max(0).values - rig.neutral.min(0).values).max())
    if not 1e-3 <= ext <= 2.0:
        return f"rig {ext} m across accepted"
    if float(rig.deltas.abs().max()) > ext:
        return "shapes larger than the head accepted"
    if rig.texture is not None and rig.texture.dtype != torch.uint8:
        return "non-uint8 texture accepted"
    if any(m.dtype != torch.bool or m.shape != (V,) for m in rig.regions.values()):
        return "bad region mask accepted"
    if any(not 0 <= int(i) < V for i in rig.landmarks.values()):
        return "landmark out of range accepted"
    rig.evaluate(torch.full((rig.num_shapes,), 0.5))
    json.dumps(rig.summary(), default=str)
    return None


def sane_prior(prior: Any) -> str | None:
    """Why a loaded prior is silently wrong, or None."""
    p = prior.params
    for k in ("pi", "mu", "W", "sigma2"):
        if not bool(torch.isfinite(getattr(p, k)).all()):
            return f"non-finite {k} accepted"
    if not bool((p.sigma2 > 0).all()):
        return "sigma2 <= 0 accepted"
    if bool((p.pi < 0).any()) or abs(float(p.pi.sum()) - 1) > 1e-6:
        return "pi not a distribution accepted"
    if not (math.isfinite(prior.fps) and prior.fps > 0) or prior.n < 0:
        return "bad fps or n accepted"
    if (prior.n + 1) * len(prior.names) != p.D:
        return "D inconsistent with n and names"
    from torchface.priors.mppca import log_density

    ll = log_density(p, torch.zeros(1, p.D, dtype=p.mu.dtype))
    if not bool(torch.isfinite(ll).all()):
        return "log-density of the zero window is not finite"
    json.dumps(prior.summary, default=str)
    return None


def sane_take(take: Any) -> str | None:
    """Why a loaded corpus take (``train.corpus.CorpusTake``) is silently wrong, or None."""
    if take.frames < 1 or not take.segments:
        return "empty take accepted"
    for s in take.segments:
        if not np.all(np.isfinite(s)):
            return "non-finite weights accepted"
        if s.min() < 0 or s.max() > 1:
            return "weights outside [0, 1] accepted"
    if not (math.isfinite(take.source_fps) and take.source_fps > 0):
        return f"source fps {take.source_fps} accepted"
    return None


# ------------------------------------------------------------------------------ driver
def classify(
    read: Callable[[Path], Any], path: Path, sane: Callable[[Any], str | None], desc: str, trace: bool = True
) -> tuple[Outcome, str]:
    """Run ``read(path)``: its outcome (module docstring) and, for a failure, what happened.

    trace: measure the call's peak allocation with tracemalloc (slows pure-Python readers ~10x,
    so the text readers skip it); the process's peak RSS is checked against ``MAX_RSS_BYTES``.
    """
    if trace:
        tracemalloc.start()
    try:
        result = read(path)
        problem = sane(result)
    except TorchfaceError as e:
        problem = None if str(path) in str(e) else f"error does not name the file: {e}"
        result = e
    except Exception as e:  # the failures this fuzzer exists to find
        problem = f"{type(e).__name__}: {str(e)[:200]}"
        result = e
    finally:
        peak = 0
        if trace:
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
    if problem is None and peak > MAX_ALLOC_BYTES:
        problem = f"allocated {peak >> 20} MiB"
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux
    if problem is None and rss > MAX_RSS_BYTES:
        problem = f"process peak RSS {rss >> 20} MiB"
    if problem is not None:
        log.warning("fuzz failure (%s) on %s: %s", desc, path.name, problem)
        return "failure", f"{desc}: {problem}"
    return ("clean_error" if isinstance(result, TorchfaceError) else "handled"), ""


def _run(
    n: int,
    seed: int,
    base: Callable[[], bytes],
    suffix: str,
    mutators: list[Callable[[bytes, np.random.Generator], tuple[str, bytes]]],
    read: Callable[[Path], Any],
    sane: Callable[[Any], str | None],
    trace: bool = True,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    data = base()
    counts: dict[str, Any] = {"clean_error": 0, "handled": 0, "failure": 0, "failures": []}
    path = _work() / f"fuzz-{seed}{suffix}"
    threads = torch.get_num_threads()
    # one thread: on small arrays torch's thread pool costs more than the work (60 ms vs 0.02 ms
    # per isfinite on a busy 2-core machine), and a fuzzer runs one input at a time anyway
    torch.set_num_threads(1)
    try:
        for _ in range(n):
            mutate = mutators[int(rng.integers(len(mutators)))]
            desc, mutated = mutate(data, rng)
            path.write_bytes(mutated)
            outcome, what = classify(read, path, sane, desc, trace)
            counts[outcome] += 1
            if what:
                counts["failures"].append(what)
    finally:
        torch.set_num_threads(threads)
        path.unlink(missing_ok=True)
    return counts


def _read_rig(path: Path) -> Any:
    from torchface.models.rig import load_rig

    return load_rig(path)


def _read_prior(path: Path) -> Any:
    from torchface.priors.prior_file import load_prior

    return load_prior(path, rig_names=take_names())


def _read_take(path: Path) -> Any:
    from train.corpus import load_take

    return load_take(path, missing="zero")


def fuzz_rig(n: int, seed: int) -> dict[str, Any]:
    """Mutated rig files through ``torchface.models.rig.load_rig``."""
    return _run(n, seed, base_rig, ".npz", [mutate_bytes, mutate_npz, mutate_npz], _read_rig, sane_rig)


def fuzz_prior(n: int, seed: int) -> dict[str, Any]:
    """Mutated prior files through ``torchface.priors.prior_file.load_prior``."""
    return _run(n, seed, base_prior, ".npz", [mutate_bytes, mutate_npz, mutate_npz], _read_prior, sane_prior)


def fuzz_corpus_csv(n: int, seed: int) -> dict[str, Any]:
    """Mutated Live Link Face CSV takes through ``train.corpus.load_take``."""
    return _run(
        n, seed, base_take_csv, ".csv", [mutate_bytes, mutate_csv, mutate_csv], _read_take, sane_take, False
    )


def fuzz_corpus_npz(n: int, seed: int) -> dict[str, Any]:
    """Mutated NPZ takes through ``train.corpus.load_take``."""
    return _run(
        n,
        seed,
        lambda: base_take(".npz"),
        ".npz",
        [mutate_bytes, mutate_npz, mutate_npz],
        _read_take,
        sane_take,
    )


def fuzz_corpus_json(n: int, seed: int) -> dict[str, Any]:
    """Mutated JSON takes through ``train.corpus.load_take``."""
    return _run(
        n,
        seed,
        lambda: base_take(".json"),
        ".json",
        [mutate_bytes, mutate_json, mutate_json],
        _read_take,
        sane_take,
        False,
    )


TARGETS: dict[str, Callable[[int, int], dict[str, Any]]] = {
    "rig": fuzz_rig,
    "prior": fuzz_prior,
    "corpus_csv": fuzz_corpus_csv,
    "corpus_npz": fuzz_corpus_npz,
    "corpus_json": fuzz_corpus_json,
}
"""The targets of this module by reader name."""
