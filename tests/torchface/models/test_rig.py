from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from tests.conftest import TOLERANCE, make_tiny_rig
from torchface.errors import RigError, ShapeError
from torchface.models.rig import RIG_VERSION, Rig, load_rig, save_rig


def test_evaluate_batched_matches_per_sample_loop(dtype: torch.dtype) -> None:
    rig = make_tiny_rig(dtype)
    w = torch.rand(4, 5, rig.num_shapes, dtype=dtype)
    batched = rig.evaluate(w)
    assert batched.shape == (4, 5, rig.num_vertices, 3)
    for i in range(4):
        for j in range(5):
            naive = rig.neutral.clone()
            for k in range(rig.num_shapes):
                naive = naive + w[i, j, k] * rig.deltas[k]
            rtol, atol = TOLERANCE[dtype]
            torch.testing.assert_close(batched[i, j], naive, rtol=rtol, atol=atol)


def test_evaluate_with_identity(dtype: torch.dtype) -> None:
    rig = make_tiny_rig(dtype)
    w = torch.rand(rig.num_shapes, dtype=dtype)
    c = torch.randn(2, dtype=dtype)
    expect = rig.evaluate(w) + c[0] * rig.identity[0] + c[1] * rig.identity[1]  # type: ignore[index]
    rtol, atol = TOLERANCE[dtype]
    torch.testing.assert_close(rig.evaluate(w, c), expect, rtol=rtol, atol=atol)
    torch.testing.assert_close(rig.with_identity(c).evaluate(w), expect, rtol=rtol, atol=atol)


def test_evaluate_rejects_wrong_width(tiny_rig: Rig) -> None:
    with pytest.raises(ShapeError, match=r"expected shape \(\.\.\., 3\)"):
        tiny_rig.evaluate(torch.zeros(2, 4))


def test_normals_of_flat_patch_face_plus_z(tiny_rig: Rig) -> None:
    n = tiny_rig.normals(tiny_rig.neutral)
    torch.testing.assert_close(n, torch.tensor([0.0, 0.0, 1.0]).expand_as(n))


def test_save_load_round_trip(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    back = load_rig(path)
    for f in ("neutral", "deltas", "triangles", "uvs", "texture", "identity"):
        assert torch.equal(getattr(back, f), getattr(tiny_rig, f)), f
    assert back.names == tiny_rig.names
    assert back.landmarks == tiny_rig.landmarks
    assert set(back.regions) == set(tiny_rig.regions)
    assert all(torch.equal(back.regions[k], v) for k, v in tiny_rig.regions.items())
    assert back.meta["name"] == "tiny"
    assert list(tmp_path.iterdir()) == [path], "no temporary files left behind"


def _rewrite(path, **changes) -> None:
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data.update(changes)
    np.savez(path, **data)


def test_unknown_version_is_refused(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    _rewrite(path, version=np.array(RIG_VERSION + 1))
    with pytest.raises(RigError, match=rf"r\.npz: rig file version {RIG_VERSION + 1} is not supported"):
        load_rig(path)


def test_other_format_is_refused(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    _rewrite(path, format=np.array("something-else"))
    with pytest.raises(RigError, match="not a torchface rig file"):
        load_rig(path)


def test_truncated_file_is_refused(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(RigError, match="r.npz: not a readable rig file"):
        load_rig(path)


def test_inconsistent_shapes_in_file_are_refused(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    _rewrite(path, deltas=np.zeros((3, 8, 3), np.float32))
    with pytest.raises(
        RigError, match=r"r.npz: member .deltas.: expected shape \(3, 9, 3\), got \(3, 8, 3\)"
    ):
        load_rig(path)


def test_missing_field_is_named(tmp_path, tiny_rig: Rig) -> None:
    path = save_rig(tiny_rig, tmp_path / "r.npz")
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files if k != "triangles"}
    np.savez(path, **data)
    with pytest.raises(RigError, match="lacks the field 'triangles'"):
        load_rig(path)


@pytest.mark.parametrize(
    "change, message",
    [
        (
            lambda r: {"neutral": r.neutral.clone().index_fill_(0, torch.tensor([2]), float("nan"))},
            "neutral has 3 NaN",
        ),
        (lambda r: {"deltas": r.deltas[:, :5]}, "deltas must be"),
        (lambda r: {"names": ("a", "a", "b")}, "duplicate shape names"),
        (lambda r: {"triangles": r.triangles + 9}, "triangle indices must lie in"),
        (lambda r: {"uvs": r.uvs[:4]}, "uvs must be"),
        (lambda r: {"regions": {"mouth": torch.ones(9)}}, "region 'mouth' must be a"),
        (lambda r: {"landmarks": {"chin": 12}}, "landmark 'chin' index 12"),
        (lambda r: {"uvs": None}, "texture given without uvs"),
    ],
)
def test_inconsistent_rig_is_refused(tiny_rig: Rig, change, message) -> None:
    with pytest.raises(RigError, match=message):
        dataclasses.replace(tiny_rig, **change(tiny_rig))


def test_summary_fields(tiny_rig: Rig) -> None:
    s = tiny_rig.summary()
    for key in ("vertices", "triangles", "shapes", "names", "bbox_m", "has_texture", "regions", "landmarks"):
        assert key in s
    assert s["vertices"] == 9 and s["shapes"] == 3
    assert s["bbox_m"] == pytest.approx([0.1, 0.1, 0.0])


# ------------------------------------------------------------------ damaged and hostile rig files
def _saved(tmp_path, rig: Rig | None = None) -> bytes:
    return save_rig(rig if rig is not None else make_tiny_rig(), tmp_path / "src.npz").read_bytes()


def _member(arr) -> bytes:
    from bench.fuzz_targets.files import npy_of

    return npy_of(np.asarray(arr))


def _with(tmp_path, data: bytes):
    path = tmp_path / "bad.npz"
    path.write_bytes(data)
    return path


def _refused(path, match: str) -> RigError:
    with pytest.raises(RigError, match=match) as e:
        load_rig(path)
    assert str(path) in str(e.value), "the error names the file"
    return e.value


@pytest.mark.parametrize("frac", [0.0, 0.05, 0.3, 0.6, 0.9, 0.999])
def test_truncated_rig_at_any_offset(tmp_path, frac) -> None:
    data = _saved(tmp_path)
    _refused(_with(tmp_path, data[: int(len(data) * frac)]), "bad.npz: ")


def test_bad_crc_in_rig(tmp_path) -> None:
    data = bytearray(_saved(tmp_path))
    at = data.find(make_tiny_rig().deltas.numpy().tobytes()[:16])
    data[at + 3] ^= 0x40
    _refused(_with(tmp_path, bytes(data)), "member 'deltas': .*Bad CRC-32")


def test_huge_texture_claim_is_refused_before_allocating(tmp_path) -> None:
    """The issue's case: a small file whose texture header claims 20000 x 20000."""
    from bench.fuzz_targets.files import forge_size, npy_member, replace_member

    data = _saved(tmp_path)
    stored = replace_member(data, "texture", npy_member((20000, 20000, 3), "|u1", b"\x80" * 192))
    _refused(_with(tmp_path, stored), "member 'texture': shape \\(20000, 20000, 3\\)")
    small = replace_member(data, "texture", npy_member((6000, 6000, 3), "|u1", b"\x80" * 192))
    _refused(_with(tmp_path, small), "member 'texture': header claims shape \\(6000, 6000, 3\\)")
    # deflated, with the ZIP sizes forged to match the claim: refused from the header alone
    big = npy_member((10000, 10000, 3), "|u1", b"\x80" * 192)
    forged = forge_size(replace_member(data, "texture", big, deflate=True), "texture", 300_000_128)
    _refused(_with(tmp_path, forged), "member 'texture'")


@pytest.mark.parametrize(
    ("member", "value", "match"),
    [
        ("neutral", np.array(["a", "b"]), r"member 'neutral': expected a integer or float array"),
        ("triangles", np.zeros((8, 3), np.float32), r"member 'triangles': expected a integer array"),
        ("texture", np.zeros((8, 8, 3), np.float32), "member 'texture': expected a integer array"),
        ("texture", np.zeros((8, 8, 3), np.uint16), "member 'texture': expected uint8 texels"),
        ("deltas", np.zeros((3, 9), np.float32), r"member 'deltas': expected 3 dimension"),
        ("region/mouth", np.zeros(9, np.uint8), r"member 'region/mouth': expected a bool array"),
        ("version", np.array("1"), r"member 'version': expected a integer array, got <U1"),
        ("version", np.array([1, 1]), r"member 'version': expected shape \(\), got \(2,\)"),
        ("version", np.array(1.0), r"member 'version': expected a integer array"),
        ("names", np.array("not json ["), r"member 'names': not valid JSON \(line 1"),
        ("names", np.array('{"a": 1}'), r"member 'names': expected a JSON list, got dict"),
        ("names", np.array("[1, 2, 3]"), r"member 'names': expected a JSON list of non-empty strings"),
        ("names", np.array("[" * 5000 + "]" * 5000), "member 'names': JSON nested too deeply"),
        ("names", np.array(["a", "b", "c"]), "member 'names': expected a JSON string"),
        ("meta", np.array("[]"), "member 'meta': expected a JSON object, got list"),
        ("meta", np.array('{"a": ' * 40 + "1" + "}" * 40), "member 'meta': JSON nested too deeply"),
        ("landmarks", np.array('{"nose_tip": "4"}'), "member 'landmarks': landmark 'nose_tip' is '4'"),
        ("landmarks", np.array('{"nose_tip": true}'), "member 'landmarks': landmark 'nose_tip' is True"),
        ("landmarks", np.array('{"nose_tip": 99}'), "landmark 'nose_tip' index 99 outside"),
        ("region_names", np.array('["mouth", "nope"]'), "lacks the field 'region/nope'"),
        ("region_names", np.array("{"), "member 'region_names': not valid JSON"),
        ("neutral", np.full((9, 3), np.nan, np.float32), "member 'neutral': 27 NaN or infinite"),
        ("identity", np.full((2, 9, 3), np.inf, np.float32), "member 'identity': 54 NaN or infinite"),
        ("deltas", np.full((3, 9, 3), 1e300), "deltas has 81 NaN or infinite"),  # inf once float32
        ("triangles", np.array([[0, 1, 9]]), r"triangle indices must lie in \[0, 9\)"),
        ("triangles", np.array([[0, -1, 2]]), r"triangle indices must lie in \[0, 9\)"),
        ("triangles", np.zeros((0, 3), np.int64), "the rig has no triangles"),
    ],
)
def test_bad_fields_are_refused_naming_them(tmp_path, member, value, match) -> None:
    from bench.fuzz_targets.files import replace_member

    _refused(_with(tmp_path, replace_member(_saved(tmp_path), member, _member(value))), match)


@pytest.mark.parametrize("member", ["neutral", "deltas", "names", "format"])
def test_object_arrays_are_never_unpickled(tmp_path, member) -> None:
    import pickle

    from bench.fuzz_targets.files import npy_member, replace_member

    obj = npy_member((3,), "|O", pickle.dumps(["x", "y", "z"]))
    _refused(_with(tmp_path, replace_member(_saved(tmp_path), member, obj)), "Python objects")


@pytest.mark.parametrize(("scale", "unit"), [(1000.0, "millimetres: scale by 0.001"), (100.0, "centimetres")])
def test_rig_in_other_units_is_refused_with_the_fix(tmp_path, scale, unit) -> None:
    rig = make_tiny_rig()
    big = dataclasses.replace(rig, neutral=rig.neutral * scale, deltas=rig.deltas * scale)
    path = save_rig(big, tmp_path / "mm.npz")
    err = _refused(path, f"looks like {unit}")
    assert "torchface rigs are in metres" in str(err)


@pytest.mark.parametrize("field", ["deltas", "identity"])
def test_shapes_in_other_units_than_the_neutral_are_refused(tmp_path, field) -> None:
    rig = make_tiny_rig()
    path = save_rig(dataclasses.replace(rig, **{field: getattr(rig, field) * 1000}), tmp_path / "u.npz")
    _refused(path, f"member '{field}' moves a vertex by .* more than the neutral's 0.1 m extent")


def test_degenerate_rig_is_refused(tmp_path) -> None:
    rig = make_tiny_rig()
    path = save_rig(dataclasses.replace(rig, neutral=rig.neutral * 1e-3), tmp_path / "dot.npz")
    _refused(path, "only 0.0001 m across")


def test_legitimate_variants_still_load(tmp_path) -> None:
    """Deflated (np.savez_compressed), float64 arrays, int32 triangles, extra members."""
    from bench.fuzz_targets.files import npz_bytes, npz_members

    rig = make_tiny_rig()
    members = npz_members(_saved(tmp_path, rig))
    members["neutral"] = _member(rig.neutral.double().numpy())
    members["triangles"] = _member(rig.triangles.int().numpy())
    members["future_field"] = _member(np.zeros(3))
    back = load_rig(_with(tmp_path, npz_bytes(members, deflate=True)))
    torch.testing.assert_close(back.neutral, rig.neutral)
    assert torch.equal(back.triangles, rig.triangles) and back.triangles.dtype == torch.int64
    assert back.names == rig.names and back.landmarks == rig.landmarks


def test_default_rig_file_loads(tmp_path) -> None:
    """The real default rig, written and read back through the checked reader."""
    from torchface.models.default_rig import default_rig

    rig = default_rig()
    back = load_rig(save_rig(rig, tmp_path / "default.npz"))
    assert back.num_vertices == rig.num_vertices and back.names == rig.names
    assert torch.equal(back.triangles, rig.triangles) and torch.equal(back.deltas, rig.deltas)
    assert back.texture is not None and back.texture.shape == rig.texture.shape  # type: ignore[union-attr]


def test_model_info_on_a_millimetre_rig_is_a_one_line_error(tmp_path, capsys) -> None:
    from torchface.cli import main

    rig = make_tiny_rig()
    path = save_rig(
        dataclasses.replace(rig, neutral=rig.neutral * 1000, deltas=rig.deltas * 1000), tmp_path / "mm.npz"
    )
    assert main(["model", "info", str(path)]) == 2
    err = capsys.readouterr().err
    assert "mm.npz: " in err and "looks like millimetres: scale by 0.001" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("name", "closest"),
    [("jawOpn", ["jawOpen"]), ("JAWOPEN", ["jawOpen"]), ("eyeBlinkLeft_L", ["eyeBlinkLeft"]), ("zzz", [])],
)
def test_index_of_a_missing_shape_names_it_and_the_closest(name: str, closest: list[str]) -> None:
    from torchface.errors import ShapeNameError, TorchfaceError
    from torchface.models import open_rig

    rig = open_rig("default")
    assert rig.index("jawOpen") == rig.names.index("jawOpen")
    with pytest.raises(ShapeNameError) as e:
        rig.index(name)
    assert isinstance(e.value, TorchfaceError) and isinstance(e.value, KeyError)  # old callers catch KeyError
    msg = str(e.value)
    assert msg.startswith(f"rig has no shape '{name}'; ")
    for c in closest:
        assert f"'{c}'" in msg.split("; ", 1)[1]
    if not closest:  # nothing close: the first names, and how many there are
        assert f"its {rig.num_shapes} shape names: '{rig.names[0]}'" in msg
