"""OBJ reader: against trimesh's loader, against the per-line reference, and on broken files."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from tests._shared import shared_data
from torchface.errors import TorchfaceError
from torchface.io.obj import ObjError, read_obj, read_obj_reference, read_obj_vertices

# quads, triangles, texcoords (with a UV seam at vertex 2), a comment, other statements, and
# negative indices; every v/vt comes before the first face, because trimesh resolves negative
# indices against the end of the file (the OBJ spec: against the elements defined so far)
TINY = """\
# tiny test mesh
mtllib tiny.mtl
o tiny
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
v 2 0 0.5
v 2 1 0.5
v 3 0.5 1
vt 0.5 0
vt 0.5 1
vt 0.75 0.5
vn 0 0 1
usemtl A
f 1/1 2/2 3/3 4/4
f 2/5 5/5 3/6
usemtl B
f -5/-5 -3/-3 -2/-2 -4/-4
s off
f 5/5 7/7 6/6
"""


def write(tmp_path: Path, text: str | bytes, name: str = "mesh.obj") -> Path:
    path = tmp_path / name
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def canonical_triangles(points: np.ndarray, uv: np.ndarray) -> list[tuple[float, ...]]:
    """Sorted list of triangles as (xyz, uv) per corner, each rotated to start at its smallest
    corner: equal lists mean the same triangles with the same winding, whatever the indexing."""
    out = []
    for p, t in zip(points, uv):
        corners = [tuple(np.round(np.concatenate([p[i], t[i]]), 9)) for i in range(3)]
        k = corners.index(min(corners))
        out.append(tuple(x for c in corners[k:] + corners[:k] for x in c))
    return sorted(out)


def test_tiny_matches_trimesh(tmp_path: Path) -> None:
    trimesh = pytest.importorskip("trimesh")
    path = write(tmp_path, TINY)
    mesh = read_obj(path)
    assert mesh.num_vertices == 7 and mesh.num_faces == 4
    assert mesh.face_sizes.tolist() == [4, 3, 4, 3]
    assert mesh.materials == ("A", "B") and mesh.face_material.tolist() == [0, 0, 1, 1]
    assert mesh.mtllibs == ("tiny.mtl",)
    # -5/-3/-2/-4 with 7 vertices and 7 texcoords defined
    assert mesh.faces()[2].tolist() == [2, 4, 5, 3]
    assert mesh.face_texcoords[mesh.face_offsets[2] : mesh.face_offsets[3]].tolist() == [2, 4, 5, 3]

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # trimesh warns about the absent tiny.mtl
        scene = trimesh.load(path, process=False)
    geoms = list(scene.geometry.values()) if isinstance(scene, trimesh.Scene) else [scene]
    ref_pts = np.concatenate([g.vertices[g.faces] for g in geoms])
    ref_uv = np.concatenate([g.visual.uv[g.faces] for g in geoms])

    corners = mesh.triangle_corners()
    ours_pts = mesh.vertices[mesh.face_vertices[corners]]
    ours_uv = mesh.texcoords[mesh.face_texcoords[corners]]
    assert corners.shape == (6, 3)
    assert canonical_triangles(ours_pts, ours_uv) == canonical_triangles(ref_pts, ref_uv)
    ref_vertices = {tuple(v) for g in geoms for v in np.asarray(g.vertices)}
    assert {tuple(v) for v in mesh.vertices} == ref_vertices
    np.testing.assert_array_equal(read_obj_vertices(path), mesh.vertices)


def test_tiny_matches_reference(tmp_path: Path) -> None:
    path = write(tmp_path, TINY)
    assert_same(read_obj(path), read_obj_reference(path))


def assert_same(a, b) -> None:
    for name in ("vertices", "face_sizes", "face_vertices", "texcoords", "face_texcoords", "face_material"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert a.materials == b.materials and a.mtllibs == b.mtllibs


def test_negative_indices_are_relative_to_the_current_position(tmp_path: Path) -> None:
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 0 0 1\nf -4 -3 -1\n")
    mesh = read_obj(path)
    assert [f.tolist() for f in mesh.faces()] == [[0, 1, 2], [0, 1, 3]]
    assert mesh.texcoords is None and mesh.face_texcoords is None
    assert_same(mesh, read_obj_reference(path))


@pytest.mark.parametrize(
    "text",
    [
        "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nvt 0 0\r\nf 1/1 2/1 3/1\r\n",  # CRLF
        "v\t0 0 0\nv 1\t0 0\nv 0 1 0\nf\t1 2 3\n",  # tabs
        "v 0 0 0 1\nv 1 0 0 0.5 0.5 0.5\nv 0 1 0\nf 1//1 2//1 3//1\n",  # w, colours, v//vn
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nf 1/1/1 2/1/1 3/1/1\nf 2 4 3\n",  # mixed corners
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nv 2 2 0\nf 1 2 4 5 3\n",  # pentagon
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3 # comment\nf 1 3 2",  # comment in a face, no final newline
        "v 0 0 0 # origin\nv 1 0 0\n# a comment between vertices\nv 0 1 0\nf 1 2 3\n",
        "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.5\nf 1/1 2/1 3/1\n",  # 'vt u': v defaults to 0
    ],
    ids=[
        "crlf",
        "tabs",
        "extra-values-vnormals",
        "mixed-corners",
        "pentagon",
        "face-comment",
        "vertex-comments",
        "vt-one-value",
    ],
)
def test_variants_match_reference(tmp_path: Path, text: str) -> None:
    path = write(tmp_path, text)
    mesh = read_obj(path)
    assert_same(mesh, read_obj_reference(path))
    np.testing.assert_array_equal(read_obj_vertices(path), mesh.vertices)


def test_mixed_corners_mark_absent_texcoords(tmp_path: Path) -> None:
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nf 1/1 2/1 3/1\nf 2 4 3\n")
    assert read_obj(path).face_texcoords.tolist() == [0, 0, 0, -1, -1, -1]


def test_fan_triangulation_keeps_winding(tmp_path: Path) -> None:
    # counter-clockwise seen from +z: every triangle's normal must point +z
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 1.5 1 0\nv 0.5 1.5 0\nv -0.5 1 0\nf 1 2 3 4 5\n")
    mesh = read_obj(path)
    tris = mesh.triangles()
    assert tris.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]
    v = mesh.vertices[tris]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (n[:, 2] > 0).all()


def test_face_mask_selects_polygons(tmp_path: Path) -> None:
    mesh = read_obj(write(tmp_path, TINY))
    assert mesh.triangles(np.array([False, True, False, True])).tolist() == [[1, 4, 2], [4, 6, 5]]


@pytest.mark.parametrize(
    ("text", "line", "what"),
    [
        ("v 0 0 0\nv 1 x 0\nv 0 1 0\nf 1 2 3\n", 2, "malformed 'v'"),
        ("v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n", 2, "needs 3 numbers"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 nan\nf 1 2 3\n", 3, "non-finite"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 zero\nf 1 2 3\n", 4, "malformed 'vt'"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 4\n", 5, "vertex index 4 is out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 -4 3\n", 5, "vertex index -4 is out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", 4, "vertex index 0 is out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/2 3/1\n", 5, "texture index 2 is out of range"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", 4, "at least 3"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.5\n", 4, "malformed face vertex index"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1/1/1 2 3\n", 4, "malformed face corner"),
        ("v 0 0 0\nv 1 0 0 \\\n 0\nv 0 1 0\n", 2, "continuations"),
        ("# header\n\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2 3\nf 3 2 1 9\n", 8, "index 9"),
        # found by bench/fuzz.py: statements the bulk scans skipped, a whitespace loadtxt splits on
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nv", 5, "needs 3 numbers"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf  # no corners\n", 4, "at least 3"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl\nf 1 2 3\n", 4, "needs a material name"),
        ("mtllib \nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", 1, "needs a file name"),
        ("v 0 0 0\nv 1\xa00 0\nv 0 1 0\nf 1 2 3\n", 2, "needs 3 numbers"),
    ],
    ids=[
        "bad-float",
        "short-v",
        "nan",
        "bad-vt",
        "index-too-big",
        "negative-too-far",
        "zero-index",
        "texcoord-out-of-range",
        "two-corners",
        "float-index",
        "four-fields",
        "continuation",
        "line-count-with-blanks",
        "bare-v-at-end",
        "bare-f",
        "usemtl-without-name",
        "mtllib-without-name",
        "no-break-space",
    ],
)
def test_malformed_names_file_and_line(tmp_path: Path, text: str, line: int, what: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ObjError) as e:
        read_obj(path)
    assert f"{path}:{line}:" in str(e.value) and what in str(e.value)
    assert isinstance(e.value, TorchfaceError)
    if what.startswith(("malformed 'v'", "needs 3", "non-finite")):
        with pytest.raises(ObjError, match=f":{line}:"):
            read_obj_vertices(path)


@pytest.mark.parametrize(
    ("text", "what"),
    [("", "empty OBJ file"), ("  \n\n", "empty OBJ file"), ("# only a comment\nvt 0 0\n", "no vertices")],
    ids=["empty", "blank", "no-vertices"],
)
def test_empty_files(tmp_path: Path, text: str, what: str) -> None:
    path = write(tmp_path, text)
    for reader in (read_obj, read_obj_vertices):
        with pytest.raises(ObjError, match=what) as e:
            reader(path)
        assert str(path) in str(e.value)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.obj"
    for reader in (read_obj, read_obj_vertices):
        with pytest.raises(ObjError, match="no such OBJ file") as e:
            reader(path)
        assert str(path) in str(e.value)


def test_ict_neutral_fast_equals_reference() -> None:
    path = shared_data("ict-facekit", "FaceXModel", "generic_neutral_mesh.obj")
    fast = read_obj(path)
    assert fast.num_vertices == 26719 and fast.num_faces == 26384
    assert np.bincount(fast.face_sizes).tolist() == [0, 0, 0, 548, 25836]
    assert fast.texcoords.shape == (28911, 2)
    assert fast.materials[0] == "M_Face" and (fast.face_material[:9230] == 0).all()
    assert_same(fast, read_obj_reference(path))
    np.testing.assert_array_equal(read_obj_vertices(path), fast.vertices)
