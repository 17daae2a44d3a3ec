"""The rig record a result keeps: one hash for one rig, whatever its dtype or shape order."""

from __future__ import annotations

from dataclasses import replace

import torch

from tests._faces import make_face_rig
from track.rig_record import rig_hash


def test_the_same_rig_in_another_dtype_or_shape_order_has_the_same_hash() -> None:
    rig = make_face_rig(subdivisions=3)
    h = rig_hash(rig)
    assert rig_hash(replace(rig, neutral=rig.neutral.double(), deltas=rig.deltas.double())) == h
    order = list(reversed(range(rig.num_shapes)))
    reordered = replace(rig, deltas=rig.deltas[order], names=tuple(rig.names[k] for k in order))
    assert rig_hash(reordered) == h


def test_another_face_or_other_names_change_the_hash() -> None:
    rig = make_face_rig(subdivisions=3)
    h = rig_hash(rig)
    moved = rig.neutral.clone()
    moved[0, 0] += 1e-4
    assert rig_hash(replace(rig, neutral=moved)) != h
    two = torch.cat([rig.deltas[:1], rig.deltas[:1]])
    a = replace(rig, deltas=two, names=("a\nb", "c"))
    b = replace(rig, deltas=two, names=("a", "b\nc"))
    assert rig_hash(a) != rig_hash(b)  # names joined by a newline would collide here
    assert rig_hash(replace(rig, deltas=torch.zeros_like(rig.deltas))) != h
