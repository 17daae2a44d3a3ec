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
    with pytest.raises(RigError, match=r"r.npz: member .deltas.: expected shape \(3, 9, 3\), got \(3, 8, 3\)"):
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
