"""Wavefront OBJ reading for large meshes (tens of thousands of vertices, dozens of files).

Supported statements: ``v x y z [w | r g b]`` (extra values ignored), ``vt u v [w]``, ``f`` with
corners ``v``, ``v/vt``, ``v/vt/vn`` or ``v//vn`` (1-based, negative = relative to the elements
defined so far), ``usemtl`` and ``mtllib``. Every other statement (``vn``, ``g``, ``o``, ``s``,
``l``, ...) is skipped. Line continuations (a trailing backslash) are not supported and give an
error. Arrays come back as numpy, indices 0-based:

- ``vertices``: (V, 3) float64, in the file's units and frame;
- ``face_sizes``: (F,) int64 polygon sizes (3 for triangles, 4 for quads, ...);
- ``face_vertices``: (C,) int64 vertex index of every face corner, faces concatenated in file
  order (C = face_sizes.sum()); ``face_offsets`` (F + 1,) delimits them;
- ``texcoords``: (T, 2) float64 or None; ``face_texcoords``: (C,) int64 per corner or None, -1
  where a corner has no texture coordinate;
- ``materials``: names in order of first ``usemtl``; ``face_material``: (F,) int64 into it, -1
  before any ``usemtl``.

Speed: the records of one kind sit in long runs of consecutive lines, so the reader finds each
run with ``bytes.find`` and one anchored regular-expression match, parses it with numpy's C
parsers (``np.loadtxt`` for ``v``/``vt``, ``np.fromstring`` for face indices) and validates with
vectorised checks: on this machine the ICT neutral (26,719 vertices, 26,384 polygons, UVs)
reads in about 0.07 s, its vertices alone (``read_obj_vertices``) in about 0.02 s. When the fast
path meets something it does not handle in bulk (mixed corner formats in one run, a malformed
number, a backslash anywhere), the plain per-line reader ``read_obj_reference`` (about 0.6 s for
that mesh) takes over: it is the reference the fast path is tested against, and it names the
file and line of the first bad record.
"""

from __future__ import annotations

import io
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import NoReturn

import numpy as np

from torchface.errors import TorchfaceError

__all__ = ["ObjError", "ObjMesh", "read_obj", "read_obj_reference", "read_obj_vertices"]


class ObjError(TorchfaceError):
    """An OBJ file is missing, empty or malformed; the message names the file and line."""


@dataclass(frozen=True, eq=False)
class ObjMesh:
    """Polygon mesh read from an OBJ file (fields in the module docstring)."""

    vertices: np.ndarray
    face_sizes: np.ndarray
    face_vertices: np.ndarray
    texcoords: np.ndarray | None = None
    face_texcoords: np.ndarray | None = None
    materials: tuple[str, ...] = ()
    face_material: np.ndarray | None = None
    mtllibs: tuple[str, ...] = ()
    path: Path | None = None
    face_offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        offsets = np.zeros(len(self.face_sizes) + 1, dtype=np.int64)
        np.cumsum(self.face_sizes, out=offsets[1:])
        object.__setattr__(self, "face_offsets", offsets)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.face_sizes.shape[0])

    def faces(self) -> list[np.ndarray]:
        """The polygons as a list of (n_f,) vertex index arrays."""
        return np.split(self.face_vertices, self.face_offsets[1:-1])

    def triangle_corners(self, face_mask: np.ndarray | None = None) -> np.ndarray:
        """Fan triangulation as corner indices (F', 3) into ``face_vertices``/``face_texcoords``.

        Polygon (c0, c1, ..., c_{n-1}) becomes (c0, c_k, c_{k+1}) for k = 1..n-2: the polygon's
        winding (hence its normal's side) is kept. ``face_mask``: (F,) bool selects polygons.
        """
        sizes = self.face_sizes
        starts = self.face_offsets[:-1]
        if face_mask is not None:
            sizes, starts = sizes[face_mask], starts[face_mask]
        n_tri = np.maximum(sizes - 2, 0)
        first = np.repeat(starts, n_tri)
        # k runs 1..n-2 inside each polygon: position within its group + 1
        group_start = np.repeat(np.cumsum(n_tri) - n_tri, n_tri)
        k = np.arange(first.shape[0], dtype=np.int64) - group_start + 1
        return np.stack([first, first + k, first + k + 1], axis=1)

    def triangles(self, face_mask: np.ndarray | None = None) -> np.ndarray:
        """Fan triangulation (F', 3) int64 vertex indices, winding of each polygon kept."""
        return self.face_vertices[self.triangle_corners(face_mask)]


# ---------------------------------------------------------------------------- helpers
def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ObjError(f"{path}: no such OBJ file") from None
    except IsADirectoryError:
        raise ObjError(f"{path}: is a directory, not an OBJ file") from None
    except OSError as e:
        raise ObjError(f"{path}: cannot read OBJ file ({e.strerror or e})") from None
    if not data.strip():
        raise ObjError(f"{path}: empty OBJ file")
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if b"\t" in data:
        data = data.replace(b"\t", b" ")
    return data


def _next_line_with(data: bytes, prefix: bytes, pos: int) -> int:
    """Offset of the first line at or after ``pos`` (a line start) beginning with ``prefix``, or -1."""
    if data.startswith(prefix, pos):
        return pos
    i = data.find(b"\n" + prefix, pos)
    return i + 1 if i >= 0 else -1


def _runs(data: bytes, keyword: bytes) -> list[tuple[int, int, bytes, int]]:
    """Maximal runs of consecutive ``keyword`` lines: (first line (1-based), rows, text, byte offset).

    Found with ``bytes.find`` and one anchored match per run, so the cost is a C-speed scan.
    """
    run = re.compile(rb"(?:" + re.escape(keyword) + rb" [^\n]*(?:\n|\Z))+")
    out: list[tuple[int, int, bytes, int]] = []
    line, counted = 1, 0
    pos = 0
    while True:
        start = _next_line_with(data, keyword + b" ", pos)
        if start < 0:
            return out
        m = run.match(data, start)
        assert m is not None  # a line beginning with the keyword always matches
        line += data.count(b"\n", counted, start)
        counted = start
        text = m.group(0)
        rows = text.count(b"\n") + (0 if text.endswith(b"\n") else 1)
        out.append((line, rows, text, start))
        pos = m.end()
        if pos >= len(data):
            return out


def _statements(data: bytes, keyword: bytes) -> list[tuple[int, str]]:
    """(byte offset, argument) of every ``keyword`` statement (``usemtl``, ``mtllib``)."""
    out: list[tuple[int, str]] = []
    pos = 0
    while (start := _next_line_with(data, keyword + b" ", pos)) >= 0:
        end = data.find(b"\n", start)
        end = len(data) if end < 0 else end
        arg = data[start + len(keyword) : end].split(b"#", 1)[0].strip()
        out.append((start, arg.decode("utf-8", "replace")))
        pos = end + 1
    return out


class _Fallback(Exception):
    """The fast path cannot handle this file in bulk; use the per-line reader."""


# a statement keyword with nothing after it: the bulk scans look for "keyword " and would skip
# it, so the per-line reader must see the file and name the line
_BARE_STATEMENT = re.compile(rb"(?m)^(?:v|vt|f|usemtl|mtllib) *(?:#[^\n]*)?$")


def _loadtxt_run(run: tuple[int, int, bytes, int], ncols: int) -> np.ndarray:
    _, rows, text, _ = run
    if not text.isascii():  # loadtxt splits on more than bytes.split() does (e.g. a NO-BREAK SPACE)
        raise _Fallback
    try:
        arr = np.loadtxt(
            io.BytesIO(text), usecols=range(1, ncols + 1), comments="#", dtype=np.float64, ndmin=2
        )
    except ValueError:
        raise _Fallback from None
    if arr.shape[0] != rows or not np.isfinite(arr).all():
        raise _Fallback
    return arr


def _parse_face_run(text: bytes, rows: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(sizes (rows,), fields (C, k), k) of a run of ``f`` lines; k = integers per corner."""
    if b"#" in text or b"\\" in text:
        raise _Fallback
    # the keyword becomes a blank; an empty vt field ("v//vn") becomes 0, which OBJ's 1-based
    # indices never use, so 0 reads as "absent"
    body = text.replace(b"f", b" ").replace(b"//", b"/0/")
    b = np.frombuffer(body, dtype=np.uint8)
    nl = b == 10
    sep = nl | (b == 32)  # tabs were turned into blanks on reading
    start = ~sep
    start[1:] &= sep[:-1]
    end = ~sep
    end[:-1] &= sep[1:]
    starts, ends = np.flatnonzero(start), np.flatnonzero(end)
    line_id = np.cumsum(nl) - nl  # a newline belongs to the line it ends
    sizes = np.bincount(line_id[starts], minlength=rows)
    if sizes.shape[0] != rows or starts.shape[0] == 0:
        raise _Fallback
    # slashes inside each token: every corner of the run must have the same format
    slash_cum = np.cumsum(b == 47)
    per_token = slash_cum[ends] - slash_cum[starts] + (b[starts] == 47)
    k = int(per_token[0]) + 1
    if k > 3 or (per_token != k - 1).any():
        raise _Fallback
    try:
        ints = np.fromstring(body.replace(b"/", b" "), dtype=np.int64, sep=" ")
    except ValueError:
        raise _Fallback from None
    if ints.shape[0] != starts.shape[0] * k:
        raise _Fallback
    return sizes.astype(np.int64), ints.reshape(-1, k), k


def _resolve(idx: np.ndarray, defined_before: np.ndarray, total: int) -> np.ndarray:
    """1-based/negative OBJ indices -> 0-based; invalid ones (0, out of range) -> -1."""
    out = np.where(idx > 0, idx - 1, defined_before + idx)
    bad = (idx == 0) | (out < 0) | (out >= np.where(idx > 0, total, defined_before))
    return np.where(bad, -1, out)


# ------------------------------------------------------------------------- fast path
def read_obj_vertices(path: str | os.PathLike[str]) -> np.ndarray:
    """Only the vertex positions (V, 3) float64 of an OBJ file (the fastest read).

    Raises ``ObjError`` naming the file (and line) if it is missing, empty, has no vertices or a
    malformed ``v`` line.
    """
    path = Path(path)
    data = _read_bytes(path)
    runs = _runs(data, b"v")
    if not runs:
        raise ObjError(f"{path}: no vertices ('v' lines) in the OBJ file")
    if b"\\" in data or _BARE_STATEMENT.search(data):  # continuations, bare keywords: per line
        return read_obj_reference(path, vertices_only=True).vertices
    try:
        arrays = [_loadtxt_run(r, 3) for r in runs]
    except _Fallback:
        return read_obj_reference(path, vertices_only=True).vertices
    return np.concatenate(arrays) if len(arrays) > 1 else arrays[0]


def read_obj(path: str | os.PathLike[str]) -> ObjMesh:
    """Read an OBJ file into an ``ObjMesh`` (fields and conventions in the module docstring).

    Raises ``ObjError`` naming the file and line for a missing or empty file, a file without
    vertices, a malformed record, a face with fewer than 3 corners or an index out of range.
    """
    path = Path(path)
    data = _read_bytes(path)
    try:
        return _read_obj_fast(path, data)
    except _Fallback:
        return read_obj_reference(path)


def _read_obj_fast(path: Path, data: bytes) -> ObjMesh:
    if b"\\" in data:  # a possible line continuation: the per-line reader rejects those
        raise _Fallback
    if _BARE_STATEMENT.search(data):
        raise _Fallback
    v_runs = _runs(data, b"v")
    if not v_runs:
        raise ObjError(f"{path}: no vertices ('v' lines) in the OBJ file")
    vt_runs = _runs(data, b"vt")
    f_runs = _runs(data, b"f")
    vertices = np.concatenate([_loadtxt_run(r, 3) for r in v_runs])
    texcoords = np.concatenate([_loadtxt_run(r, 2) for r in vt_runs]) if vt_runs else None
    n_v, n_t = vertices.shape[0], 0 if texcoords is None else texcoords.shape[0]

    # materials: the usemtl in force at the start of each face run
    mtl_marks = _statements(data, b"usemtl")
    materials: list[str] = []
    for _, name in mtl_marks:
        if name not in materials:
            materials.append(name)
    mtl_pos = np.array([p for p, _ in mtl_marks], dtype=np.int64)
    mtl_id = np.array([materials.index(n) for _, n in mtl_marks], dtype=np.int64)

    v_lines = np.array([r[0] for r in v_runs])
    v_cum = np.cumsum([r[1] for r in v_runs])
    t_lines = np.array([r[0] for r in vt_runs])
    t_cum = np.cumsum([r[1] for r in vt_runs])

    sizes_l, fields_l, face_line_l, vdef_l, tdef_l, mat_l = [], [], [], [], [], []
    ks = set()
    for line, rows, text, start in f_runs:
        sizes, fields, k = _parse_face_run(text, rows)
        ks.add(k)
        # elements defined before this run (negative indices are relative to these)
        iv, it = int(np.searchsorted(v_lines, line)), int(np.searchsorted(t_lines, line))
        nv = int(v_cum[iv - 1]) if iv else 0
        nt = int(t_cum[it - 1]) if it else 0
        sizes_l.append(sizes)
        fields_l.append(fields)
        face_line_l.append(line + np.arange(rows))
        vdef_l.append(np.full(int(sizes.sum()), nv, dtype=np.int64))
        tdef_l.append(np.full(int(sizes.sum()), nt, dtype=np.int64))
        j = int(np.searchsorted(mtl_pos, start)) - 1
        mat_l.append(np.full(rows, mtl_id[j] if j >= 0 else -1, dtype=np.int64))
    if len(ks) > 1:
        raise _Fallback
    if not f_runs:
        empty = np.zeros(0, dtype=np.int64)
        return ObjMesh(vertices, empty, empty, texcoords, None, tuple(materials), empty, _mtllibs(data), path)
    k = ks.pop()
    sizes = np.concatenate(sizes_l)
    fields = np.concatenate(fields_l)
    face_line = np.concatenate(face_line_l)
    corner_face = np.repeat(np.arange(sizes.shape[0]), sizes)
    small = np.flatnonzero(sizes < 3)
    if small.size:
        f = small[0]
        raise ObjError(f"{path}:{face_line[f]}: face has {sizes[f]} corner(s), at least 3 are needed")
    fv = _resolve(fields[:, 0], np.concatenate(vdef_l), n_v)
    bad = np.flatnonzero(fv < 0)
    if bad.size:
        c = bad[0]
        raise ObjError(
            f"{path}:{face_line[corner_face[c]]}: face vertex index {fields[c, 0]} is out of range "
            f"({n_v} vertices)"
        )
    ft = None
    if k >= 2 and (fields[:, 1] != 0).any():
        if (fields[:, 1] == 0).any():
            raise _Fallback  # some corners without vt: let the reference reader sort it out
        ft = _resolve(fields[:, 1], np.concatenate(tdef_l), n_t)
        bad = np.flatnonzero(ft < 0)
        if bad.size:
            c = bad[0]
            raise ObjError(
                f"{path}:{face_line[corner_face[c]]}: face texture index {fields[c, 1]} is out of "
                f"range ({n_t} texture coordinates)"
            )
    return ObjMesh(
        vertices=vertices,
        face_sizes=sizes.astype(np.int64),
        face_vertices=fv,
        texcoords=texcoords,
        face_texcoords=ft,
        materials=tuple(materials),
        face_material=np.concatenate(mat_l),
        mtllibs=_mtllibs(data),
        path=path,
    )


def _mtllibs(data: bytes) -> tuple[str, ...]:
    return tuple(arg for _, arg in _statements(data, b"mtllib"))


# -------------------------------------------------------------------- reference path
def read_obj_reference(path: str | os.PathLike[str], vertices_only: bool = False) -> ObjMesh:
    """Plain per-line OBJ reader: the reference for ``read_obj`` and its error reporter.

    Same result and errors as ``read_obj``, about 20 times slower.
    """
    path = Path(path)
    data = _read_bytes(path)
    verts: list[list[float]] = []
    tex: list[list[float]] = []
    sizes: list[int] = []
    fv: list[int] = []
    ft: list[int] = []
    face_mat: list[int] = []
    materials: list[str] = []
    mtllibs: list[str] = []
    current = -1

    def fail(lineno: int, msg: str) -> NoReturn:
        raise ObjError(f"{path}:{lineno}: {msg}")

    def floats(tokens: list[bytes], n: int, lineno: int, what: str) -> list[float]:
        if len(tokens) < n + 1:
            fail(lineno, f"'{what}' needs {n} numbers, got {len(tokens) - 1}: {_show(tokens)}")
        try:
            out = [float(t) for t in tokens[1 : n + 1]]
        except ValueError:
            fail(lineno, f"malformed '{what}' record: {_show(tokens)}")
        if not all(np.isfinite(out)):
            fail(lineno, f"non-finite value in '{what}' record: {_show(tokens)}")
        return out  # values after the n-th (w, vertex colours) are ignored, as the fast path does

    def index(token: bytes, defined: int, lineno: int, what: str) -> int:
        try:
            i = int(token)
        except ValueError:
            fail(lineno, f"malformed face {what} index {token.decode('utf-8', 'replace')!r}")
        j = i - 1 if i > 0 else defined + i
        if i == 0 or not 0 <= j < defined:
            total = "vertices" if what == "vertex" else "texture coordinates"
            fail(lineno, f"face {what} index {i} is out of range ({defined} {total})")
        return j

    for lineno, raw in enumerate(data.split(b"\n"), start=1):
        line = raw.split(b"#", 1)[0]
        tokens = line.split()
        if not tokens:
            continue
        if raw.rstrip().endswith(b"\\"):
            fail(lineno, "line continuations ('\\' at the end of a line) are not supported")
        key = tokens[0]
        if key == b"v":
            verts.append(floats(tokens, 3, lineno, "v"))
        elif vertices_only:
            continue
        elif key == b"vt":
            # 'vt u' with v omitted is legal OBJ: v defaults to 0
            if len(tokens) == 2:
                tokens = [*tokens, b"0"]
            tex.append(floats(tokens, 2, lineno, "vt"))
        elif key == b"f":
            corners = tokens[1:]
            if len(corners) < 3:
                fail(lineno, f"face has {len(corners)} corner(s), at least 3 are needed")
            for c in corners:
                parts = c.split(b"/")
                if len(parts) > 3:
                    fail(lineno, f"malformed face corner {c.decode('utf-8', 'replace')!r}")
                fv.append(index(parts[0], len(verts), lineno, "vertex"))
                ft.append(index(parts[1], len(tex), lineno, "texture") if len(parts) > 1 and parts[1] else -1)
            sizes.append(len(corners))
            face_mat.append(current)
        elif key == b"usemtl":
            if len(tokens) < 2:
                fail(lineno, "'usemtl' needs a material name")
            name = b" ".join(tokens[1:]).decode("utf-8", "replace")
            if name not in materials:
                materials.append(name)
            current = materials.index(name)
        elif key == b"mtllib":
            if len(tokens) < 2:
                fail(lineno, "'mtllib' needs a file name")
            mtllibs.append(b" ".join(tokens[1:]).decode("utf-8", "replace"))
    if not verts:
        raise ObjError(f"{path}: no vertices ('v' lines) in the OBJ file")
    ft_arr = np.array(ft, dtype=np.int64)
    return ObjMesh(
        vertices=np.array(verts, dtype=np.float64).reshape(-1, 3),
        face_sizes=np.array(sizes, dtype=np.int64),
        face_vertices=np.array(fv, dtype=np.int64),
        texcoords=np.array(tex, dtype=np.float64).reshape(-1, 2) if tex else None,
        face_texcoords=ft_arr if (ft_arr >= 0).any() else None,
        materials=tuple(materials),
        face_material=np.array(face_mat, dtype=np.int64),
        mtllibs=tuple(mtllibs),
        path=path,
    )


def _show(tokens: list[bytes], limit: int = 80) -> str:
    text = b" ".join(tokens).decode("utf-8", "replace")
    return repr(text if len(text) <= limit else text[:limit] + "...")
