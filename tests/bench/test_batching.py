"""Smoke test of bench/batching.py's pieces on tiny synthetic sequences (no timing asserted)."""

from __future__ import annotations

import shutil

import pytest
import torch

from bench.batching import load_recording, measure_expression, prepare, stack, step_inputs
from tests._faces import make_face_rig, small_intrinsics
from torchface.errors import TorchfaceError
from torchface.registration.expression import ExpressionModel, ExpressionOptions, fit_expression
from torchface.synth.sequence import SynthConfig, synthesize


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    rig = make_face_rig(4)
    root = tmp_path_factory.mktemp("batching")
    seqs = []
    for k in range(2):
        out = root / f"seq{k}"
        synthesize(rig, out, SynthConfig(frames=4, seed=k, intrinsics=small_intrinsics(), overwrite=True))
        seqs.append(out)
    return rig, seqs, [load_recording(s, rig) for s in seqs]


def test_recording_reads_back_the_truth(recordings) -> None:
    rig, seqs, recs = recordings
    rec = recs[0]
    assert len(rec.frames) == 4 and rec.weights.shape == (4, rig.num_shapes)
    assert rec.pose.rotation.shape == (4, 3, 3)
    # the true pose puts the face in front of the camera, and the two takes differ
    assert bool((rec.pose.translation[:, 2] > 0.3).all())
    assert not torch.equal(recs[0].weights, recs[1].weights)


def test_missing_weight_column_is_named(recordings, tmp_path) -> None:
    rig, seqs, _ = recordings
    seq = tmp_path / "seq"
    shutil.copytree(seqs[0], seq)
    table = seq / "weights_gt_rig.csv"
    table.write_text(table.read_text().replace("jawOpen", "jawShut", 1))
    with pytest.raises(TorchfaceError, match="jawOpen"):
        load_recording(seq, rig)


def test_stacked_inputs_solve_like_the_singles(recordings) -> None:
    rig, _, recs = recordings
    opt = ExpressionOptions(max_vertices=600)
    model = ExpressionModel.from_rig(rig, opt)
    images = [[prepare(model, r, t, opt) for t in range(len(r.frames))] for r in recs]
    items = [step_inputs(model, r, 2, opt, None, im) for r, im in zip(recs, images)]
    batch = stack(items)
    assert batch.images.depth.shape[0] == 2 and batch.texture[0].shape[0] == 2
    assert torch.equal(batch.images.full()[1], items[1].images.full()[0])
    # an independent reference: fit_expression's own per-sample results on each input
    ref = [fit_expression(model, s.images, s.pose, s.x0, opt, texture=s.texture, joint=True) for s in items]
    got = fit_expression(model, batch.images, batch.pose, batch.x0, opt, texture=batch.texture, joint=True)
    assert torch.allclose(got.weights, torch.cat([r.weights for r in ref]), atol=1e-5)
    m = measure_expression(model, recs, opt, None, True, None, range(1, 3), warmup=1, repeat=1)
    assert m["steps"] == 1 and m["max_dw"] < 1e-5 and m["batched_ms"] > 0 and m["singles_ms"] > 0
