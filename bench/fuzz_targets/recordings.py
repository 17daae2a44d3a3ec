"""Fuzz target: recordings made by torchface's synth, mutated, read through the public reader.

Seeds: one 3-frame take rendered by ``torchface synth`` (default rig, Kinect noise) in the TUM
layout, written again by the project's writers in each format: ``fakenect`` at VGA (the only
size fakenect replays), ``tum`` and ``rec`` at a quarter of VGA (160x120) so that a case decodes
fast. They are built once and cached in ``$TORCHFACE_CACHE_DIR`` (default ``~/.cache/torchface``).

A case: a copy of one seed (hard links: a mutation replaces a file, never writes into one) and
one or two mutations from ``MUTATIONS``, drawn by the case's own RNG (``(seed, i)``, so a case
replays alone with ``run_case``). Then the reads a user makes: ``source_info`` dumped as
``recording info --json`` dumps it, and ``open_source`` with every frame iterated, as ``batch``
reads them. Outcomes:

- ``clean_error``: a ``TorchfaceError`` whose message names the recording's folder;
- ``handled``: every frame yielded is valid (below); the damage, if any, left in ``skipped``;
- ``failure``: any other exception; a hang (no result within ``CASE_TIMEOUT_S``); an error that
  names no file; a silently wrong result; the contents of a file outside the recording (a
  planted secret, a marker image) anywhere in messages, skip reasons, logs or frames.

Valid, checked here independently of the readers' own checks: ``info`` is JSON without NaN or
infinities; at least one frame; each frame's timestamp finite and not before the previous one;
a TUM frame's ground truth, if any, a finite rigid transform;
colour ``(H, W, 3)`` uint8 and depth ``(H, W)`` float32 of the intrinsics' size; depth finite or
NaN, never negative; fx, fy finite in (0, 1e6], cx, cy finite; no frame that is a marker image
planted outside the recording (uniform colour, or uniform non-zero depth: synth's Kinect noise
never makes either). Mutations that break a recording's metadata (intrinsics, depth scale, the
header) must end in ``clean_error``: accepting them is a failure.

``python bench/fuzz_targets/recordings.py [--cases N] [--seed S]`` prints the outcomes per
mutation and writes ``bench/results/fuzz_recordings.json``.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import math
import os
import shutil
import signal
import struct
import tempfile
import threading
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMATS = ("tum", "fakenect", "rec")
SEED_VERSION = 2  # 2: the planted folders are cached beside the seeds
SEED_FRAMES = 3
CASE_TIMEOUT_S = 60.0  # a guard against hangs only: a case takes tens of milliseconds
SECRET = "TFZSECRET-5f3a9c0d"  # planted outside the recording; must never be read back
SECRET_PROBE = "TFZSEC"  # its first bytes: an error quoting a header would show them
MARKER_RGB = (7, 77, 177)
MARKER_DEPTH_UNITS = {"png": 4242, "pgm": 700}  # TUM/rec 16-bit units; fakenect disparity

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# seeds


def _cache_root() -> Path:
    return Path(os.environ.get("TORCHFACE_CACHE_DIR") or Path.home() / ".cache" / "torchface")


def _quarter(color: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """VGA -> 160x120: colour block means; depth sampled every 4th pixel (fuzz input only, so
    no care about the half-pixel shift against ``Intrinsics.scaled``)."""
    h, w = color.shape[0] // 4, color.shape[1] // 4
    c = color[: h * 4, : w * 4].reshape(h, 4, w, 4, 3).mean(axis=(1, 3))
    return np.rint(c).astype(np.uint8), np.ascontiguousarray(depth[::4, ::4])


def _build_seeds(out: Path) -> None:
    from torchface.geometry.camera import Intrinsics
    from torchface.models import open_rig
    from torchface.sensors.fakenect import FakenectWriter
    from torchface.sensors.recording import RecordingWriter
    from torchface.sensors.tum import TumSource, TumWriter
    from torchface.synth.sequence import SynthConfig, synthesize

    vga = out / "vga"
    synthesize(open_rig("default"), vga, SynthConfig(frames=SEED_FRAMES, format="tum", seed=0))
    with TumSource(vga) as src:
        frames = list(src)
    with FakenectWriter(out / "fakenect", frames[0].intrinsics) as fw:
        for f in frames:
            fw.write(f)
    shutil.copy(vga / "groundtruth.txt", out / "fakenect" / "groundtruth.txt")
    small = Intrinsics.kinect_v1().scaled(0.25)
    with (
        TumWriter(out / "tum", small) as tw,
        RecordingWriter(out / "rec", small, sensor="torchface synth (fuzz seed)", fsync=False) as rw,
    ):
        for i, f in enumerate(frames):
            color, depth = _quarter(f.color, f.depth)
            gt = f.extra.get("groundtruth")
            tw.write((color, depth), timestamp=f.timestamp, groundtruth=gt)
            rw.write((color, depth), timestamp=f.timestamp, segment="neutral" if i < 2 else None,
                     extra={"groundtruth": gt, "i": i})  # fmt: skip
    shutil.rmtree(vga)


def seed_recordings() -> dict[str, Path]:
    """{format: folder} of the seed recordings, built on first use (a few seconds); beside each,
    ``outside-<format>`` holds its planted marker images and secrets."""
    root = _cache_root() / f"fuzz-recordings-v{SEED_VERSION}"
    if not (root / "COMPLETE").is_file():
        root.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".fuzz-recordings-", dir=root.parent))
        try:
            _build_seeds(tmp)
            for fmt in FORMATS:
                _make_outside(tmp / fmt, fmt, tmp / f"outside-{fmt}")
            (tmp / "COMPLETE").write_text(f"fuzz seeds v{SEED_VERSION}\n")
            if root.exists():
                shutil.rmtree(root, ignore_errors=True)  # a half-built one
            try:
                os.replace(tmp, root)
            except OSError:  # another process got there first
                if not (root / "COMPLETE").is_file():
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return {fmt: root / fmt for fmt in FORMATS}


def outside_folders(seeds: dict[str, Path]) -> dict[str, Path]:
    """{format: the planted folder of that format's seed}."""
    return {fmt: path.parent / f"outside-{fmt}" for fmt, path in seeds.items()}


# ----------------------------------------------------------------------------------------------
# a case's files


@dataclass
class Ctx:
    """One case: its recording folder, the planted outside folder beside it, its RNG."""

    root: Path
    outside: Path
    fmt: str
    rng: np.random.Generator
    open_path: Path | None = None  # open through another path (a link to the folder)
    expect_error: bool = False  # the mutation broke metadata: only a clean error is right
    notes: list[str] = field(default_factory=list)

    def pick(self, seq: list[Any] | tuple[Any, ...]) -> Any:
        return seq[int(self.rng.integers(len(seq)))]


def _remove(p: Path) -> None:
    if p.is_symlink() or p.is_file() or (p.exists() and not p.is_dir()):
        p.unlink()
    elif p.is_dir():
        shutil.rmtree(p)


def _put(p: Path, data: bytes) -> None:
    """Replace ``p`` by a new file (unlinked first: the case's files are the seed's hard links)."""
    _remove(p)
    p.write_bytes(data)


def _index_files(ctx: Ctx) -> list[str]:
    if ctx.fmt == "tum":
        return ["associations.txt"] if (ctx.root / "associations.txt").exists() else ["rgb.txt", "depth.txt"]
    return ["INDEX.txt"] if ctx.fmt == "fakenect" else ["frames.jsonl"]


def _meta_files(ctx: Ctx) -> list[str]:
    if ctx.fmt == "tum":
        names = ["intrinsics.json", "camera.txt", "groundtruth.txt"]
        return [n for n in names if (ctx.root / n).exists()]
    return ["intrinsics.json"] if ctx.fmt == "fakenect" else ["recording.json"]


def _frame_files(ctx: Ctx) -> list[str]:
    pats = {"tum": ("rgb/*.png", "depth/*.png"), "rec": ("color/*.png", "depth/*.png"),
            "fakenect": ("d-*.pgm", "r-*.ppm")}  # fmt: skip
    return sorted(str(p.relative_to(ctx.root)) for pat in pats[ctx.fmt] for p in ctx.root.glob(pat))


def _is_depth(name: str) -> bool:
    return name.startswith(("depth/", "d-"))


def _own_bytes(p: Path) -> bytes:
    """A file of the case's own to edit; a link (out of the folder, say) is not: editing it
    would copy the outside file's contents into the recording, where echoing them is fair."""
    if p.is_symlink() or not p.is_file():
        raise ValueError(f"{p.name} is not a regular file of the recording")
    return p.read_bytes()


def _lines(p: Path) -> list[bytes]:
    return _own_bytes(p).split(b"\n")


def _frame_line_numbers(lines: list[bytes]) -> list[int]:
    return [i for i, b in enumerate(lines) if b.strip() and not b.startswith(b"#")]


def _marker_image(name: str, like: bytes) -> bytes:
    """A marker image of the same kind and size as the seed file ``like`` (named ``name``)."""
    from torchface.sensors._images import png_bytes, pnm_bytes, read_pnm, sniff

    if sniff(like) == "png":
        from PIL import Image

        w, h = Image.open(io.BytesIO(like)).size
        if _is_depth(name):
            return png_bytes(np.full((h, w), MARKER_DEPTH_UNITS["png"], np.uint16))
        return png_bytes(np.full((h, w, 3), MARKER_RGB, np.uint8))
    arr = read_pnm("seed", sniff(like), "<", data=like)
    if arr.ndim == 2:
        return pnm_bytes(np.full(arr.shape, MARKER_DEPTH_UNITS["pgm"], np.uint16), byteorder="<")
    return pnm_bytes(np.full(arr.shape, MARKER_RGB, np.uint8))


def _make_outside(seed: Path, fmt: str, out: Path) -> None:
    """The planted folder: the seed's image names holding marker images, and secret files."""
    out.mkdir(parents=True)
    ctx = Ctx(seed, out, fmt, np.random.default_rng(0))
    for name in _frame_files(ctx):
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(_marker_image(name, (seed / name).read_bytes()))
    (out / "secret.txt").write_text(f"{SECRET}\n{SECRET} 1 2 3\n0.0 {SECRET}.png 0.0 {SECRET}.png\n")
    (out / "secret.png").write_text(SECRET)  # text under an image's name


def _copy_case(seed: Path, outside_seed: Path, case: Path, fmt: str, rng: np.random.Generator) -> Ctx:
    root, outside = case / "rec", case / "outside"
    shutil.copytree(seed, root, copy_function=os.link)
    shutil.copytree(outside_seed, outside, copy_function=os.link)
    return Ctx(root, outside, fmt, rng)


# ----------------------------------------------------------------------------------------------
# mutations: each edits ctx.root and returns what it did


BAD_NUMBERS: tuple[Any, ...] = (0, 0.0, -1.0, math.nan, math.inf, -math.inf, 1e30, -1e30, "525", None, True)


def _json_dump(value: Any) -> bytes:
    return json.dumps(value, indent=1).encode()  # allow_nan: NaN/Infinity literals, as a bug would write


def m_text_flip(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    data = bytearray(_own_bytes(ctx.root / name))
    k = int(ctx.rng.integers(1, 4))
    for _ in range(k):
        if data:
            data[int(ctx.rng.integers(len(data)))] ^= int(ctx.rng.integers(1, 256))
    _put(ctx.root / name, bytes(data))
    return f"{name}: {k} byte(s) flipped"


def m_text_truncate(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    data = _own_bytes(ctx.root / name)
    cut = int(ctx.rng.integers(len(data) + 1))
    _put(ctx.root / name, data[:cut])
    return f"{name}: truncated to {cut} of {len(data)} bytes"


def _garbage_line(ctx: Ctx, lines: list[bytes]) -> tuple[str, bytes]:
    frame = _frame_line_numbers(lines)
    choices: list[tuple[str, bytes]] = [
        (
            "printable garbage",
            bytes(ctx.rng.integers(32, 127, int(ctx.rng.integers(1, 80))).astype(np.uint8)),
        ),
        ("random bytes", bytes(ctx.rng.integers(0, 256, int(ctx.rng.integers(1, 80))).astype(np.uint8))),
        ("a NUL", b"0.5 rgb/\x00x.png 0.5 depth/\x00x.png"),
        ("latin-1", "0.5 rgb/caf\xe9.png".encode("latin-1")),
        ("a comment", b"# a comment"),
        ("whitespace", b" \t \x0b\x0c "),
        ("a lone CR", b"\r"),
        ("JSON null", b"null"),
        ("JSON list", b"[1, 2, 3]"),
    ]
    if frame:
        choices.append(("a duplicated frame line", lines[ctx.pick(frame)]))
    return ctx.pick(choices)


def m_text_insert(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    lines = _lines(ctx.root / name)
    what, line = _garbage_line(ctx, lines)
    at = int(ctx.rng.integers(len(lines) + 1))
    lines.insert(at, line)
    _put(ctx.root / name, b"\n".join(lines))
    return f"{name}: {what} inserted as line {at + 1}"


def m_text_huge_line(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    lines = _lines(ctx.root / name)
    n = int(ctx.rng.integers(100_000, 2_100_000))
    kind, unit = ctx.pick([("digits", b"9"), ("letters", b"a"), ("brackets", b"["), ("braces", b'{"a":'),
                           ("spaces", b" "), ("bytes", b"\xff")])  # fmt: skip
    at = int(ctx.rng.integers(len(lines) + 1))
    lines.insert(at, (unit * (n // len(unit) + 1))[:n])
    _put(ctx.root / name, b"\n".join(lines))
    return f"{name}: a line of {n} {kind} inserted as line {at + 1}"


def m_text_delete_line(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    lines = _lines(ctx.root / name)
    at = int(ctx.rng.integers(len(lines)))
    del lines[at]
    _put(ctx.root / name, b"\n".join(lines))
    return f"{name}: line {at + 1} deleted"


def m_text_swap_lines(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx))
    lines = _lines(ctx.root / name)
    frame = _frame_line_numbers(lines)
    a, b = (int(x) for x in ctx.rng.choice(frame, 2, replace=False))
    lines[a], lines[b] = lines[b], lines[a]
    _put(ctx.root / name, b"\n".join(lines))
    return f"{name}: lines {a + 1} and {b + 1} swapped"


def m_text_encoding(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    data = _own_bytes(ctx.root / name)
    how = ctx.pick(["bom", "crlf", "utf16", "empty"])
    new = {"bom": b"\xef\xbb\xbf" + data, "crlf": data.replace(b"\n", b"\r\n"),
           "utf16": data.decode("utf-8").encode("utf-16"), "empty": b""}[how]  # fmt: skip
    _put(ctx.root / name, new)
    return f"{name}: {how}"


def m_index_order(ctx: Ctx) -> str:
    name = ctx.pick(_index_files(ctx))
    lines = _lines(ctx.root / name)
    frame = _frame_line_numbers(lines)
    how = ctx.pick(["reverse", "shuffle", "duplicate all", "repeat one"])
    body = [lines[i] for i in frame]
    if how == "reverse":
        body = body[::-1]
    elif how == "shuffle":
        body = [body[int(i)] for i in ctx.rng.permutation(len(body))]
    elif how == "duplicate all":
        body = body + body
    else:
        body = body + [ctx.pick(body)] * int(ctx.rng.integers(1, 4))
    rest = [b for i, b in enumerate(lines) if i not in set(frame)]
    _put(ctx.root / name, b"\n".join(rest + body) + b"\n")
    return f"{name}: frame lines {how}"


# -- metadata


def _intrinsics_json(ctx: Ctx) -> tuple[Path, dict[str, Any], dict[str, Any]]:
    """(file, whole JSON, the intrinsics object inside it) of the format's intrinsics."""
    p = ctx.root / ("recording.json" if ctx.fmt == "rec" else "intrinsics.json")
    doc = json.loads(_own_bytes(p))
    return p, doc, doc["intrinsics"] if ctx.fmt == "rec" else doc


def m_intrinsics_value(ctx: Ctx) -> str:
    key = ctx.pick(["fx", "fy", "cx", "cy", "width", "height"])
    bad = list(BAD_NUMBERS)
    if key in ("cx", "cy"):  # 0 and -1 are legal principal points
        bad = [b for b in bad if b not in (0, 0.0, -1.0)]
    if key in ("width", "height"):
        bad += [1.5, 10**400]
    camera_txt = ctx.fmt == "tum" and ctx.rng.random() < 0.4  # "fx fy cx cy width height"
    if camera_txt:  # a text file: the string "525" is the number 525 there, not a wrong type
        bad = [b for b in bad if not isinstance(b, str)]
    value = ctx.pick(bad)
    ctx.expect_error = True
    if camera_txt:
        p, doc, K = _intrinsics_json(ctx)
        K = {**K, key: value}
        _remove(p)
        text = " ".join(str(K[k]) for k in ("fx", "fy", "cx", "cy", "width", "height"))
        _put(ctx.root / "camera.txt", f"# fx fy cx cy width height\n{text}\n".encode())
        return f"camera.txt: {key} = {value!r}"
    p, doc, K = _intrinsics_json(ctx)
    if value is None and ctx.rng.random() < 0.5:
        del K[key]
        _put(p, _json_dump(doc))
        return f"{p.name}: intrinsics {key} removed"
    K[key] = value
    _put(p, _json_dump(doc))
    return f"{p.name}: intrinsics {key} = {value!r:.40}"


def m_depth_scale(ctx: Ctx) -> str:
    p = ctx.root / ("recording.json" if ctx.fmt == "rec" else "intrinsics.json")
    key = "depth_scale_mm" if ctx.fmt == "rec" else "depth_scale"
    doc = json.loads(_own_bytes(p))
    value = ctx.pick(list(BAD_NUMBERS))
    ctx.expect_error = True
    doc[key] = value
    _put(p, _json_dump(doc))
    return f"{p.name}: {key} = {value!r}"


def m_header(ctx: Ctx) -> str:
    p = ctx.root / "recording.json"
    doc = json.loads(_own_bytes(p))
    key, value, breaks = ctx.pick([
        ("version", 2, True), ("version", "1", True), ("version", None, True), ("version", True, True),
        ("version", 10**30, True), ("format", "other", True), ("format", ["x" * 1000], True),
        ("intrinsics", None, True), ("intrinsics", [525, 525], True),
        ("sensor", math.nan, False), ("created", {"a": math.inf}, False), ("color_format", 7, False),
        ("meta", [math.nan], False),
    ])  # fmt: skip
    doc[key] = value
    ctx.expect_error = breaks
    _put(p, _json_dump(doc))
    return f"recording.json: {key} = {value!r:.40}"


# -- timestamps and index fields


def _edit_frame_line(ctx: Ctx, edit: Callable[[bytes], bytes]) -> str:
    name = ctx.pick(_index_files(ctx))
    lines = _lines(ctx.root / name)
    at = ctx.pick(_frame_line_numbers(lines))
    lines[at] = edit(lines[at])
    _put(ctx.root / name, b"\n".join(lines))
    return f"{name}:{at + 1}"


def m_timestamp(ctx: Ctx) -> str:
    value = ctx.pick(["nan", "inf", "-inf", "1e300", "-1e300", "9" * 400, "9" * 20, "1e309", "-1", "abc"])
    if ctx.fmt == "fakenect":
        # the time is in the file's name: rename the file and its index line together
        lines = _lines(ctx.root / "INDEX.txt")
        at = ctx.pick(_frame_line_numbers(lines))
        old = lines[at].decode()
        kind, _, rest = old.partition("-")
        t, _, tail = rest.partition("-")
        new = f"{kind}-{value}-{tail}"
        os.rename(ctx.root / old, ctx.root / new)
        lines[at] = new.encode()
        _put(ctx.root / "INDEX.txt", b"\n".join(lines))
        return f"INDEX.txt:{at + 1}: time {t} -> {value[:20]}"
    if ctx.fmt == "rec":

        def edit(b: bytes) -> bytes:
            d = json.loads(b)
            d["timestamp"] = "__T__"
            text = json.dumps(d).replace('"__T__"', {"nan": "NaN", "inf": "Infinity", "-inf": "-Infinity",
                                                     "abc": '"abc"'}.get(value, value))  # fmt: skip
            return text.encode()

    else:

        def edit(b: bytes) -> bytes:
            parts = b.split(b" ")
            parts[ctx.pick([0, 2] if len(parts) >= 4 else [0])] = value.encode()
            return b" ".join(parts)

    return f"{_edit_frame_line(ctx, edit)}: timestamp -> {value[:20]}"


def m_rec_fields(ctx: Ctx) -> str:
    nd = "__ndarray__"
    key, value = ctx.pick(
        [
            ("extra", []),
            ("extra", "x"),
            ("extra", 5),
            ("extra", {"k": {nd: "abc"}}),
            ("extra", {"k": {nd: [[1], [1, 2]]}}),
            ("extra", {"k": {nd: [1], "dtype": "bogus"}}),
            ("extra", {"k": {nd: [1], "dtype": "object"}}),
            ("extra", {"k": {nd: [1], "dtype": 5}}),
            ("extra", {"k": {nd: [10**30], "dtype": "int64"}}),
            ("extra", {"k": {nd: ["a"]}}),
            ("extra", {"k": {nd: [1.0, math.nan]}}),
            ("extra", {"k": {nd: None}}),
            ("extra", "DEEP"),
            ("segment", [1]),
            ("segment", {"a": 1}),
            ("segment", 5),
            ("segment", True),
            ("index", "x"),
            ("index", 1.5),
            ("index", [0]),
            ("depth", 5),
            ("color", ["a"]),
            ("depth", None),
            ("timestamp", None),
            ("timestamp", True),
            ("timestamp", [0.1]),
            ("timestamp", 10**400),
            ("LINE", "[1, 2]"),
            ("LINE", "7"),
            ("LINE", '"text"'),
            ("LINE", "DEEP"),
        ]
    )
    deep = "[" * 100_000 + "]" * 100_000

    def edit(b: bytes) -> bytes:
        if key == "LINE":
            return (deep if value == "DEEP" else value).encode()
        d = json.loads(b)
        d[key] = "__V__"
        return json.dumps(d).replace('"__V__"', deep if value == "DEEP" else json.dumps(value)).encode()

    return f"{_edit_frame_line(ctx, edit)}: {key} = {value!r:.40}"


# -- paths and links


def _outside_targets(ctx: Ctx, name: str) -> list[str]:
    rel_up = f"../outside/{name}"
    return [
        "/etc/hostname",
        "/dev/zero",
        "/proc/self/environ",
        str(ctx.outside / "secret.txt"),
        str(ctx.outside / "secret.png"),
        str(ctx.outside / name),
        rel_up,
        f"{os.path.dirname(name) or '.'}/../{rel_up}",
        "../outside/secret.txt",
    ]


def m_index_path(ctx: Ctx) -> str:
    """Point one index entry at something that is not a file of the recording."""
    frame_name = ctx.pick(_frame_files(ctx))
    target = ctx.pick(_outside_targets(ctx, frame_name) + ["", ".", "rgb", "x\x00y.png", "a" * 5000,
                                                           "rgb/" + "b" * 300 + ".png"])  # fmt: skip
    if ctx.fmt == "rec":
        key = "depth" if _is_depth(frame_name) else "color"

        def edit(b: bytes) -> bytes:
            d = json.loads(b)
            d[key] = target
            return json.dumps(d).encode()

    elif ctx.fmt == "tum":

        def edit(b: bytes) -> bytes:
            parts = b.split(b" ")
            i = ctx.pick([1, 3] if len(parts) >= 4 else [1])
            parts[i] = target.encode()
            return b" ".join(parts)

    else:

        def edit(b: bytes) -> bytes:
            return target.encode()

    return f"{_edit_frame_line(ctx, edit)}: path -> {target[:60]!r}"


def m_symlink_frame(ctx: Ctx) -> str:
    """Replace one frame file by a symbolic link (out, in, dangling, a loop) or a FIFO."""
    name = ctx.pick(_frame_files(ctx))
    p = ctx.root / name
    same_kind = [n for n in _frame_files(ctx) if n != name and _is_depth(n) == _is_depth(name)]
    how = ctx.pick(
        ["out-marker", "out-secret", "out-etc", "out-dev", "in", "dangling", "loop", "fifo", "dir"]
    )
    _remove(p)
    if how == "out-marker":
        os.symlink(ctx.outside / name, p)
    elif how == "out-secret":
        os.symlink(os.path.relpath(ctx.outside / "secret.txt", p.parent), p)
    elif how == "out-etc":
        os.symlink("/etc/hostname", p)
    elif how == "out-dev":
        os.symlink("/dev/zero", p)
    elif how == "in":
        os.symlink(os.path.relpath(ctx.root / ctx.pick(same_kind), p.parent), p)
    elif how == "dangling":
        os.symlink("nowhere.png", p)
    elif how == "loop":
        os.symlink(p.name + ".b", p)
        os.symlink(p.name, p.with_name(p.name + ".b"))
    elif how == "fifo":
        os.mkfifo(p)
    else:
        p.mkdir()
    return f"{name}: {how}"


def m_symlink_dir(ctx: Ctx) -> str:
    """Replace an image folder by a link to the planted folder's marker images."""
    sub = ctx.pick(["rgb", "depth"] if ctx.fmt == "tum" else ["color", "depth"])
    _remove(ctx.root / sub)
    os.symlink(ctx.outside / sub, ctx.root / sub)
    return f"{sub}/: a link to the planted folder"


def m_symlink_meta(ctx: Ctx) -> str:
    """Replace an index or metadata file by a link out, a FIFO or a folder."""
    name = ctx.pick(_index_files(ctx) + _meta_files(ctx))
    how = ctx.pick(["out-secret", "out-etc", "fifo", "dir", "dangling"])
    p = ctx.root / name
    _remove(p)
    if how == "out-secret":
        os.symlink(ctx.outside / "secret.txt", p)
    elif how == "out-etc":
        os.symlink("/etc/hostname", p)
    elif how == "fifo":
        os.mkfifo(p)
    elif how == "dir":
        p.mkdir()
    else:
        os.symlink("nowhere.txt", p)
    ctx.expect_error = name != "groundtruth.txt"  # ground truth is the one optional file
    return f"{name}: {how}"


def m_open_through_link(ctx: Ctx) -> str:
    """Open the recording through a link to its folder (legal: only what it indexes is confined)."""
    link = ctx.root.parent / "link"
    os.symlink(ctx.root, link)
    ctx.open_path = link
    return "opened through a link to the folder"


# -- images


def _encode_like(color: np.ndarray, depth: np.ndarray) -> dict[str, bytes]:
    from torchface.sensors._images import jpeg_bytes, png_bytes, pnm_bytes

    return {
        "png-rgb": png_bytes(color),
        "png-depth": png_bytes(depth),
        "jpeg": jpeg_bytes(color),
        "ppm": pnm_bytes(color),
        "pgm": pnm_bytes(depth),
        "pgm-8bit": pnm_bytes(depth.astype(np.uint8)),
    }


def _png_with_ihdr(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` (correct CRCs) with one tiny data chunk."""

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def m_image(ctx: Ctx) -> str:
    from PIL import Image

    name = ctx.pick(_frame_files(ctx))
    p = ctx.root / name
    data = _own_bytes(p)
    how = ctx.pick(["truncate", "empty", "random", "flip", "other-format", "half-size", "double-size",
                    "mode", "huge-header", "header-only"])  # fmt: skip
    rng = ctx.rng
    h, w = (120, 160) if ctx.fmt != "fakenect" else (480, 640)
    color = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    depth = rng.integers(300, 2000, (h, w)).astype(np.uint16)
    enc = _encode_like(color, depth)
    if how == "truncate":
        new = data[: int(rng.integers(len(data)))]
    elif how == "empty":
        new = b""
    elif how == "random":
        new = bytes(rng.integers(0, 256, len(data)).astype(np.uint8))
    elif how == "flip":
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 9))):
            b[int(rng.integers(20, len(b)))] ^= int(rng.integers(1, 256))
        new = bytes(b)
    elif how == "other-format":
        how = ctx.pick(sorted(enc))
        new = enc[how]
    elif how in ("half-size", "double-size"):
        f = 0.5 if how == "half-size" else 2.0
        hh, ww = int(h * f), int(w * f)
        c2 = rng.integers(0, 256, (hh, ww, 3)).astype(np.uint8)
        d2 = rng.integers(300, 2000, (hh, ww)).astype(np.uint16)
        e2 = _encode_like(c2, d2)
        key = ("pgm" if _is_depth(name) else "ppm") if ctx.fmt == "fakenect" else (
            "png-depth" if _is_depth(name) else "png-rgb")  # fmt: skip
        new = e2[key]
    elif how == "mode":
        mode, arr = ctx.pick([("L", color[..., 0]), ("RGBA", np.dstack([color, color[..., :1]])),
                              ("P", color), ("I", depth.astype(np.int32) * 1000), ("1", color[..., 0] > 128),
                              ("LA", np.dstack([color[..., 0], color[..., 1]]))])  # fmt: skip
        buf = io.BytesIO()
        img = Image.fromarray(arr).convert(mode) if mode in ("P", "1") else Image.fromarray(arr)
        img.save(buf, format="PNG")
        new = buf.getvalue()
        how = f"mode {mode}"
    elif how == "huge-header":
        new = _png_with_ihdr(60000, 60000) if ctx.fmt != "fakenect" else b"P5 60000 60000 65535\n" + bytes(99)
    else:
        new = data[:33] if ctx.fmt != "fakenect" else data[: data.index(b"\n") + 1]
    _put(p, new)
    return f"{name}: {how}"


MUTATIONS: dict[str, tuple[tuple[str, ...], Callable[[Ctx], str]]] = {
    "text.flip": (FORMATS, m_text_flip),
    "text.truncate": (FORMATS, m_text_truncate),
    "text.insert": (FORMATS, m_text_insert),
    "text.huge_line": (FORMATS, m_text_huge_line),
    "text.delete_line": (FORMATS, m_text_delete_line),
    "text.swap_lines": (FORMATS, m_text_swap_lines),
    "text.encoding": (FORMATS, m_text_encoding),
    "index.order": (FORMATS, m_index_order),
    "intrinsics.value": (FORMATS, m_intrinsics_value),
    "depth_scale.value": (("tum", "rec"), m_depth_scale),
    "header.field": (("rec",), m_header),
    "timestamp.value": (FORMATS, m_timestamp),
    "rec.fields": (("rec",), m_rec_fields),
    "path.outside": (FORMATS, m_index_path),
    "symlink.frame": (FORMATS, m_symlink_frame),
    "symlink.dir": (("tum", "rec"), m_symlink_dir),
    "symlink.meta": (FORMATS, m_symlink_meta),
    "symlink.root": (FORMATS, m_open_through_link),
    "image": (FORMATS, m_image),
}


# ----------------------------------------------------------------------------------------------
# reading a case and judging it


class _Hang(BaseException):
    """Raised by the alarm: BaseException, so that no reader's ``except Exception`` eats it."""


class _Invalid(Exception):
    """A result that should not have been accepted."""


@contextlib.contextmanager
def _deadline(seconds: float) -> Iterator[None]:
    """Raise ``_Hang`` in the main thread after ``seconds`` (elsewhere: no guard)."""
    if threading.current_thread() is not threading.main_thread() or not hasattr(signal, "setitimer"):
        yield
        return

    def on_alarm(signum: int, frame: object) -> None:
        raise _Hang()

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


def _info_problem(info: dict[str, Any]) -> str | None:
    try:
        json.dumps(info, allow_nan=False, default=str)
    except ValueError as e:
        return f"info is not valid JSON ({e})"
    K = info.get("intrinsics") or {}
    if not isinstance(info.get("frames"), int) or info["frames"] < 1:
        return f"info frames = {info.get('frames')!r}"
    for k in ("fps", "duration_s"):
        v = info.get(k)
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            return f"info {k} = {v!r}"
    return _intrinsics_problem(K)


def _intrinsics_problem(K: dict[str, Any]) -> str | None:
    try:
        fx, fy, cx, cy = (float(K[k]) for k in ("fx", "fy", "cx", "cy"))
        w, h = int(K["width"]), int(K["height"])
    except (KeyError, TypeError, ValueError) as e:
        return f"intrinsics unusable ({e})"
    if not all(math.isfinite(v) and 0 < v <= 1e6 for v in (fx, fy)):
        return f"focal lengths fx={fx}, fy={fy} accepted"
    if not (math.isfinite(cx) and math.isfinite(cy)) or w < 1 or h < 1:
        return f"principal point ({cx}, {cy}) or size {w}x{h} accepted"
    return None


def _frame_problem(f: Any, prev_t: float) -> str | None:
    K = f.intrinsics
    bad = _intrinsics_problem(K.as_dict())
    if bad:
        return f"frame {f.index}: {bad}"
    if not (isinstance(f.timestamp, float) and math.isfinite(f.timestamp)) or f.timestamp < prev_t:
        return f"frame {f.index}: timestamp {f.timestamp!r} after {prev_t!r}"
    c, d = f.color, f.depth
    if c.shape != (K.height, K.width, 3) or c.dtype != np.uint8:
        return f"frame {f.index}: colour {c.shape} {c.dtype} for {K.width}x{K.height}"
    if d.shape != (K.height, K.width) or d.dtype != np.float32:
        return f"frame {f.index}: depth {d.shape} {d.dtype} for {K.width}x{K.height}"
    finite = d[~np.isnan(d)]
    if not np.isfinite(finite).all() or (finite < 0).any():
        return f"frame {f.index}: depth holds infinities or negatives"
    if (c == np.array(MARKER_RGB, np.uint8)).all():
        return f"frame {f.index}: colour is the marker image planted outside the recording"
    if finite.size == d.size and finite.size and finite[0] > 0 and (finite == finite[0]).all():
        return f"frame {f.index}: depth is the marker image planted outside the recording"
    return None


def _pose_problem(pose: Any) -> str | None:
    """Why a TUM frame's ground-truth pose is not a finite rigid transform, or None."""
    if pose is None:
        return None
    g = np.asarray(pose, dtype=np.float64)
    if g.shape != (4, 4) or not np.isfinite(g).all():
        return f"ground truth of shape {g.shape} or not finite"
    R = g[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or not np.allclose(g[3], [0, 0, 0, 1]):
        return "ground truth is not a rigid transform"
    return None


@dataclass(frozen=True)
class Outcome:
    kind: str  # clean_error | handled | failure
    fmt: str
    mutations: tuple[str, ...]
    detail: str

    def describe(self) -> str:
        return f"{self.fmt} {'+'.join(self.mutations)}: {self.detail}"


def _judge(ctx: Ctx) -> tuple[str, str]:
    from torchface.errors import TorchfaceError
    from torchface.sensors.sources import open_source, source_info

    path = ctx.open_path or ctx.root
    uri = f"{ctx.fmt}:{path}" if ctx.rng.random() < 0.5 else str(path)
    texts: list[str] = []
    collect = _Collect()
    logger = logging.getLogger("torchface")
    logger.addHandler(collect)
    old_level = logger.level
    logger.setLevel(logging.DEBUG)
    try:
        with _deadline(CASE_TIMEOUT_S):
            try:
                info = source_info(uri)
                texts.append(json.dumps(info, default=str))
                bad = _info_problem(info)
                if bad:
                    raise _Invalid(f"recording info: {bad}")
                src = open_source(uri)
                n, prev_t = 0, -math.inf
                try:
                    for f in src:
                        bad = _frame_problem(f, prev_t)
                        if bad is None and ctx.fmt == "tum":  # the reader builds these from groundtruth.txt
                            bad = _pose_problem(f.extra.get("groundtruth"))
                        if bad:
                            raise _Invalid(bad)
                        prev_t, n = f.timestamp, n + 1
                finally:
                    src.close()
                texts += [str(s) for s in src.skipped]
                if n == 0:
                    raise _Invalid("no frame and no error")
                outcome = ("handled", f"{n} frames, {len(src.skipped)} skipped")
            except TorchfaceError as e:
                msg = str(e)
                texts.append(msg)
                if str(path) not in msg:
                    outcome = (
                        "failure",
                        f"error naming no file of the recording: {type(e).__name__}: {msg[:300]}",
                    )
                else:
                    outcome = ("clean_error", f"{type(e).__name__}: {msg[:300]}")
            except _Invalid as e:
                outcome = ("failure", f"silently wrong: {e}")
            except Exception as e:
                outcome = ("failure", f"{type(e).__name__}: {str(e)[:300]}")
    except _Hang:
        outcome = ("failure", f"no result within {CASE_TIMEOUT_S} s (hang)")
    finally:
        logger.removeHandler(collect)
        logger.setLevel(old_level)
    texts += collect.messages
    leaked = [t for t in texts if SECRET_PROBE in t]
    if leaked:
        return "failure", f"outside file contents echoed: {leaked[0][:200]}"
    if outcome[0] == "handled" and ctx.expect_error:
        return "failure", f"broken metadata accepted ({outcome[1]})"
    return outcome


def run_case(seeds: dict[str, Path], outside: dict[str, Path], work: Path, seed: int, i: int,
             fmt: str | None = None, mutations: tuple[str, ...] | None = None) -> Outcome:  # fmt: skip
    """Case ``i`` of run ``seed`` (its format and mutations drawn from ``(seed, i)`` unless given)."""
    rng = np.random.default_rng([seed, i])
    if fmt is None:
        fmt = FORMATS[int(rng.integers(len(FORMATS)))]
    if mutations is None:
        names = [m for m, (fmts, _) in MUTATIONS.items() if fmt in fmts]
        k = 2 if rng.random() < 0.2 else 1
        mutations = tuple(str(m) for m in rng.choice(names, k, replace=False))
    case = work / f"case{i}"
    ctx = _copy_case(seeds[fmt], outside[fmt], case, fmt, rng)
    try:
        if fmt == "tum" and rng.random() < 0.4:
            _remove(ctx.root / "associations.txt")  # read rgb.txt + depth.txt instead
            ctx.notes.append("associations.txt removed")
        for m in mutations:
            try:
                ctx.notes.append(MUTATIONS[m][1](ctx))
            except Exception as e:  # an earlier mutation left nothing to edit; no reader runs here
                ctx.notes.append(f"{m}: not applicable ({type(e).__name__})")
        kind, detail = _judge(ctx)
    finally:
        shutil.rmtree(case, ignore_errors=True)
    return Outcome(kind, fmt, mutations, f"{'; '.join(ctx.notes)} -> {detail}")


def run_cases(n: int, seed: int) -> list[Outcome]:
    """``n`` mutated recordings read and judged (see the module docstring)."""
    seeds = seed_recordings()
    outside = outside_folders(seeds)
    with tempfile.TemporaryDirectory(prefix="fuzz-recordings-") as tmp:
        out = [run_case(seeds, outside, Path(tmp), seed, i) for i in range(n)]
    for o in out:
        if o.kind == "failure":
            log.warning("recordings fuzz failure: %s", o.describe())
    return out


def fuzz_recordings(n: int, seed: int) -> dict[str, Any]:
    """``{clean_error, handled, failure}`` counts of ``n`` mutated recordings (module docstring),
    and ``failures``: each failure's format, mutations and what happened."""
    counts: dict[str, Any] = {"clean_error": 0, "handled": 0, "failure": 0, "failures": []}
    for o in run_cases(n, seed):
        counts[o.kind] += 1
        if o.kind == "failure":
            counts["failures"].append(o.describe())
    return counts


def main(argv: list[str] | None = None) -> int:
    import argparse
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
    from bench._common import report

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    outcomes = run_cases(args.cases, args.seed)
    rows: dict[str, dict[str, Any]] = {}
    for o in outcomes:
        for m in o.mutations:
            r = rows.setdefault(m, {"mutation": m, "clean_error": 0, "handled": 0, "failure": 0})
            r[o.kind] += 1
    failures = [vars(o) for o in outcomes if o.kind == "failure"]
    totals = {k: sum(o.kind == k for o in outcomes) for k in ("clean_error", "handled", "failure")}
    report("fuzz_recordings", ["mutation", "clean_error", "handled", "failure"],
           sorted(rows.values(), key=lambda r: r["mutation"]),
           {"cases": args.cases, "seed": args.seed, "totals": totals, "failures": failures})  # fmt: skip
    print(f"totals over {args.cases} cases: {totals}")
    for f in failures:
        print(f"FAILURE {f['fmt']} {','.join(f['mutations'])}: {f['detail']}")
    return 1 if failures else 0


if __name__ == "__main__":
    raise SystemExit(main())
