"""Fuzz target of the OBJ reader (``torchface.io.obj.read_obj``, what the ICT import reads).

Inputs are mutations of a small, valid OBJ that uses what real exports use: vertices with
colours, UVs, triangles and quads, ``v/vt`` and ``v/vt/vn`` corners, negative indices,
``usemtl`` and ``mtllib``, comments and groups. Mutations: byte flips, truncation, inserted
junk, duplicated or dropped lines, indices out of range, numbers made huge, NaN or not numbers,
a very long line. A read that succeeds must be self-consistent (indices in range, sizes >= 3,
offsets matching); otherwise it is a silent wrong result. The fast reader is also checked
against the per-line reference reader: both must agree on every input.
"""

from __future__ import annotations

import random
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from torchface.errors import TorchfaceError
from torchface.io.obj import ObjMesh, read_obj, read_obj_reference


def base_obj() -> str:
    """A valid OBJ text: a 4 x 4 grid of vertices, quads and triangles, UVs, two materials."""
    lines = ["# torchface fuzz base", "mtllib face.mtl", "o grid", "g face"]
    for j in range(4):
        for i in range(4):
            lines.append(f"v {i * 0.01:.4f} {j * 0.01:.4f} {0.001 * i * j:.4f} 0.5 0.5 0.5")
    for j in range(4):
        for i in range(4):
            lines.append(f"vt {i / 3:.4f} {j / 3:.4f}")
    lines.append("vn 0 0 1")
    lines.append("usemtl skin")
    for j in range(3):
        for i in range(2):
            a = j * 4 + i + 1
            lines.append(f"f {a}/{a} {a + 1}/{a + 1} {a + 5}/{a + 5} {a + 4}/{a + 4}")
    lines.append("usemtl lips")
    lines.append("s 1")
    for j in range(3):
        a = j * 4 + 3
        lines.append(f"f {a}/{a}/1 {a + 1}/{a + 1}/1 {a + 5}/{a + 5}/1")
        lines.append("f -1 -2 -5")
    return "\n".join(lines) + "\n"


_JUNK = [b"nan", b"inf", b"-inf", b"1e309", b"0x1f", b"", b"/", b"//", b"\\", b"\x00", b"\xff\xfe",
         b"99999999999999999999", b"-0", b"f", b"v", b"vt", b"1/2/3/4", b"\r", b"\t", b" "]  # fmt: skip


def mutate(text: bytes, rng: random.Random) -> bytes:
    data = bytearray(text)
    for _ in range(rng.randint(1, 4)):
        kind = rng.randrange(8)
        pos = rng.randrange(len(data) + 1) if data else 0
        if kind == 0 and data:  # flip a byte
            data[min(pos, len(data) - 1)] ^= 1 << rng.randrange(8)
        elif kind == 1:  # truncate
            del data[pos:]
        elif kind == 2:  # insert junk
            data[pos:pos] = rng.choice(_JUNK)
        elif kind == 3:  # replace a token with junk
            lines = bytes(data).split(b"\n")
            k = rng.randrange(len(lines))
            toks = lines[k].split(b" ")
            toks[rng.randrange(len(toks))] = rng.choice(_JUNK)
            lines[k] = b" ".join(toks)
            data = bytearray(b"\n".join(lines))
        elif kind == 4:  # duplicate or drop a line
            lines = bytes(data).split(b"\n")
            k = rng.randrange(len(lines))
            if rng.random() < 0.5:
                lines.insert(k, lines[k])
            else:
                del lines[k]
            data = bytearray(b"\n".join(lines))
        elif kind == 5:  # an index out of range or zero
            data[pos:pos] = rng.choice(
                [b"\nf 1 2 999\n", b"\nf 0 1 2\n", b"\nf -99 1 2\n", b"\nf 1/99 2/1 3/1\n"]
            )
        elif kind == 6:  # a very long line
            data[pos:pos] = b"\nv " + b"1.0 " * rng.randint(1000, 50000) + b"\n"
        else:  # a face with too few corners, or a lone statement
            data[pos:pos] = rng.choice([b"\nf 1 2\n", b"\nf\n", b"\nv 1 2\n", b"\nvt\n", b"\nusemtl\n"])
    return bytes(data)


def _consistent(mesh: ObjMesh) -> str:
    """'' when the mesh is self-consistent, else what is wrong."""
    v = mesh.num_vertices
    if mesh.vertices.ndim != 2 or mesh.vertices.shape[1] != 3:
        return f"vertices shape {mesh.vertices.shape}"
    if (mesh.face_sizes < 3).any():
        return "a face with fewer than 3 corners"
    if mesh.face_offsets[-1] != mesh.face_vertices.shape[0]:
        return "face offsets do not match the corners"
    if mesh.face_vertices.size and (mesh.face_vertices.min() < 0 or mesh.face_vertices.max() >= v):
        return "a face vertex index out of range"
    if mesh.face_texcoords is not None and mesh.texcoords is not None:
        ft = mesh.face_texcoords
        if ft.size and (ft.min() < -1 or ft.max() >= mesh.texcoords.shape[0]):
            return "a texture index out of range"
    return ""


def _same(a: ObjMesh, b: ObjMesh) -> bool:
    def eq(x: Any, y: Any) -> bool:
        if x is None or y is None:
            return x is None and y is None
        return bool(np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True))

    return (
        eq(a.vertices, b.vertices)
        and eq(a.face_sizes, b.face_sizes)
        and eq(a.face_vertices, b.face_vertices)
        and eq(a.texcoords, b.texcoords)
        and eq(a.face_texcoords, b.face_texcoords)
        and a.materials == b.materials
    )


def fuzz_obj(n: int, seed: int) -> dict[str, Any]:
    """``n`` mutated OBJ files through ``read_obj`` and the reference reader; counts by outcome."""
    rng = random.Random(seed)
    base = base_obj().encode()
    counts: dict[str, Any] = {"clean_error": 0, "handled": 0, "failure": 0, "failures": []}
    with tempfile.TemporaryDirectory(prefix="torchface-fuzz-obj-") as tmp:
        path = Path(tmp) / "face.obj"
        for i in range(n):
            path.write_bytes(mutate(base, rng))
            outcome: list[Any] = []
            for reader in (read_obj, read_obj_reference):
                try:
                    outcome.append(reader(path))
                except TorchfaceError as e:
                    if str(path) not in str(e):
                        counts["failure"] += 1
                        counts["failures"].append(f"input {i}: error does not name the file: {e}")
                        break
                    outcome.append(e)
                except Exception as e:  # any other exception is a traceback for the user
                    counts["failure"] += 1
                    counts["failures"].append(f"input {i}: {reader.__name__}: {type(e).__name__}: {e}"[:300])
                    break
            else:
                fast, ref = outcome
                if isinstance(fast, ObjMesh) and isinstance(ref, ObjMesh):
                    wrong = _consistent(fast)
                    if wrong or not _same(fast, ref):
                        counts["failure"] += 1
                        counts["failures"].append(
                            f"input {i}: {wrong or 'fast and reference readers differ'}"
                        )
                    else:
                        counts["handled"] += 1
                elif isinstance(fast, ObjMesh) != isinstance(ref, ObjMesh):
                    counts["failure"] += 1
                    counts["failures"].append(f"input {i}: one reader accepts what the other refuses")
                else:
                    counts["clean_error"] += 1
    return counts
