"""The person's albedo learnt from tracked frames (torchface.adaptation.albedo)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from torchface.adaptation.albedo import (
    AlbedoError,
    AlbedoLearner,
    AlbedoOptions,
    UVRaster,
    combine_samples,
    crop_frame,
    fit_albedo,
    texture_colors,
    weighted_median,
)
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix
from torchface.models import open_rig
from torchface.registration.images import LUMA


def _naive_combine(samples: np.ndarray, weights: np.ndarray, huber: float, iterations: int):
    """Per vertex, per frame: the weighted median of channel 0, then Huber-reweighted means."""
    F, V, C = samples.shape
    out = np.zeros((V, C))
    conf = np.zeros(V)
    for v in range(V):
        pairs = sorted((samples[f, v, 0], weights[f, v]) for f in range(F))
        total = sum(w for _, w in pairs)
        if total <= 0:
            continue
        run, med = 0.0, pairs[-1][0]
        for value, w in pairs:
            run += w
            if run >= total / 2:
                med = value
                break
        a = med
        h = [weights[f, v] for f in range(F)]
        for _ in range(iterations):
            h = [weights[f, v] * min(1.0, huber / max(abs(samples[f, v, 0] - a), 1e-12)) for f in range(F)]
            if sum(h) > 0:
                a = sum(h[f] * samples[f, v, 0] for f in range(F)) / sum(h)
        s = sum(h)
        conf[v] = s
        if s > 0:
            out[v] = [sum(h[f] * samples[f, v, c] for f in range(F)) / s for c in range(C)]
    return out, conf


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_combination_matches_a_per_vertex_loop(seed):
    g = torch.Generator().manual_seed(seed)
    F, V = 9, 40
    truth = torch.rand(V, 3, generator=g, dtype=torch.float64) * 0.8 + 0.1
    samples = truth[None] + 0.02 * torch.randn(F, V, 3, generator=g, dtype=torch.float64)
    # outliers in a minority of the frames (an occluder, a highlight), zero weights (unseen)
    bad = torch.rand(F, V, generator=g) < 0.25
    samples[bad] += 0.5
    weights = torch.rand(F, V, generator=g, dtype=torch.float64) * (torch.rand(F, V, generator=g) > 0.2)
    weights[:, :3] = 0.0  # never seen
    got, conf, _ = combine_samples(samples, weights, huber=0.05, iterations=3)
    ref, ref_conf = _naive_combine(samples.numpy(), weights.numpy(), 0.05, 3)
    np.testing.assert_allclose(got.numpy(), ref, atol=1e-10)
    np.testing.assert_allclose(conf.numpy(), ref_conf, atol=1e-10)
    assert torch.all(got[:3] == 0) and torch.all(conf[:3] == 0)
    # robust: the outliers moved few vertices' estimates (those with too many of them)
    err = (got[3:] - truth[3:]).abs().max(-1).values
    assert float(err.median()) < 0.03


def test_weighted_median_is_the_half_weight_point():
    values = torch.tensor([[3.0], [1.0], [2.0], [10.0]])
    weights = torch.tensor([[1.0], [1.0], [1.0], [0.5]])
    assert float(weighted_median(values, weights)[0]) == 2.0
    weights = torch.tensor([[1.0], [0.1], [0.1], [5.0]])
    assert float(weighted_median(values, weights)[0]) == 10.0


def test_bake_reproduces_a_linear_colour_field():
    # a square of 4 triangles around a centre vertex; a colour linear in (u, v) is
    # interpolated exactly by barycentrics
    uvs = torch.tensor([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9], [0.5, 0.5]])
    tris = torch.tensor([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])

    def field(uv):
        u, v = uv[:, 0], uv[:, 1]
        return torch.stack((0.2 + 0.6 * u, 0.8 - 0.5 * v, 0.3 + 0.2 * u + 0.3 * v), -1)

    size = 32
    raster = UVRaster.of(uvs, tris, size)
    tex = raster.bake(field(uvs)).float() / 255.0
    n = size - 1
    j, i = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    uv = torch.stack((i / n, 1 - j / n), -1).reshape(-1, 2)
    inside = ((uv >= 0.1 + 1e-6) & (uv <= 0.9 - 1e-6)).all(-1)
    want = field(uv)[inside]
    got = tex.reshape(-1, 3)[inside]
    assert int(inside.sum()) > 300
    assert float((got - want).abs().max()) <= 0.5 / 255 + 1e-6
    # outside the islands: filled from them, no black texel the blur levels would mix in
    assert float(tex.reshape(-1, 3)[~inside].min()) > 0.1
    # vertex 3 unknown: its two triangles are filled from the others, the other two still exact
    known = torch.tensor([True, True, True, False, True])
    tex2 = raster.bake(field(uvs), known).float().reshape(-1, 3) / 255
    below = inside & (uv[:, 1] < 0.5 - 1e-6) & (uv[:, 1] < uv[:, 0]) & (uv[:, 1] < 1 - uv[:, 0])
    assert int(below.sum()) > 50
    assert float((tex2[below] - field(uv)[below]).abs().max()) <= 0.5 / 255 + 1e-6
    assert float(tex2.min()) > 0.1
    with pytest.raises(AlbedoError):
        raster.bake(field(uvs), torch.zeros(5, dtype=torch.bool))


def _render_frames(rig, poses, weights):
    from torchface.render.offscreen import Renderer, import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    intr = Intrinsics.kinect_v1()
    K = intr.K(torch.float32)
    out = []
    with Renderer(intr) as r:
        for i, (pose, w) in enumerate(zip(poses, weights)):
            img = r.render_rig(rig, w, pose)
            out.append(crop_frame(img.color, torch.from_numpy(img.depth), K, (0, 0, 640, 480), pose, w, i))
    return out


def _poses(n):
    out = []
    for i in range(n):
        yaw = np.radians(-20 + 40 * i / max(n - 1, 1))
        R = axis_angle_to_matrix(torch.tensor([[0.1 * np.sin(i), yaw, 0.0]], dtype=torch.float32))[0]
        # the face (model +z, y up) towards the camera (OpenCV: looking along +z, y down)
        R = R @ torch.diag(torch.tensor([1.0, -1.0, -1.0]))
        out.append(Rigid(R, torch.tensor([0.01 * np.cos(i), 0.0, 0.7])))
    return out


def _pattern(rig):
    """(V, 3) a smooth albedo over the face (3-5 cm waves, coloured): a camera pixel of 1-2 mm
    resolves it, so what is learnt can be compared vertex by vertex."""
    p = rig.neutral.double()
    wave = torch.sin(2 * np.pi * p[:, 0] / 0.05) * torch.cos(2 * np.pi * p[:, 1] / 0.035)
    grey = 0.45 + 0.25 * wave
    return torch.stack((grey * 1.1, grey * 0.9, grey * 0.8), -1).clamp(0, 1).float()


@pytest.fixture(scope="module")
def textured():
    """The default rig wearing ``_pattern`` as its texture."""
    rig = open_rig("default").to(dtype=torch.float32)
    tex = UVRaster.of(rig.uvs, rig.triangles, 256).bake(_pattern(rig))
    return replace(rig, texture=tex)


@pytest.fixture(scope="module")
def renders(textured):
    poses = _poses(4)
    return _render_frames(textured, poses, [textured.zeros() for _ in poses])


def test_learnt_albedo_converges_to_the_rendered_texture(textured, renders):
    # the renderer's lights (two directional, clamped, plus ambient; sRGB output) are not the
    # first-order shading the albedo is divided by: what remains is smooth and ~0.05 (measured)
    rig, frames = textured, renders
    truth = _pattern(rig) @ torch.tensor(LUMA)
    bare = replace(rig, texture=None)

    def error(frames):
        fit = fit_albedo(bare, frames, AlbedoOptions())
        k = fit.confidence > 0
        g, t = fit.grey[k].double(), truth[k].double()
        gain = float((g * t).sum() / (g * g).sum())  # the albedo's scale is free
        return float(((gain * g - t) ** 2).mean().sqrt()), float(np.corrcoef(g, t)[0, 1]), int(k.sum())

    one, _, seen1 = error(frames[1:2])
    many, corr, seen = error(frames)
    assert corr > 0.9 and many < 0.06, (many, corr)
    assert many <= one * 1.05 and seen > seen1  # more views: as close, and more of the face
    # a uniform albedo (no learning) is far off: the figure means something
    assert float(((truth - truth.mean()) ** 2).mean().sqrt()) > 2 * many


def test_learner_bakes_into_the_rig_uv_texture(textured, renders):
    rig, frames = textured, renders
    bare = replace(rig, texture=None)
    opt = AlbedoOptions(frames=4, every=1, start=0, min_frames=4, texture_px=128)
    learner = AlbedoLearner(bare, opt)
    assert learner.textured(bare) is bare  # nothing learnt yet
    K = Intrinsics.kinect_v1().K(torch.float32)
    for f in frames:
        full_color = np.zeros((480, 640, 3), np.uint8)
        full_color[:] = f.color.numpy()
        assert learner.offer(f.index, full_color, f.depth, K, f.cam_from_head, f.weights)
    assert not learner.wants(99)  # all its frames are in
    assert learner.due()
    rec = learner.update(3)
    assert rec["seen_vertices"] > 1000 and learner.done and not learner.due()
    learnt = learner.textured(bare)
    assert learnt.texture is not None and tuple(learnt.texture.shape) == (128, 128, 3)
    assert learnt.meta["albedo"]["learnt"]
    # what the texture term reads at the vertices follows the person's texture
    got = texture_colors(learnt) @ torch.tensor(LUMA)
    want = _pattern(rig) @ torch.tensor(LUMA)
    fit = fit_albedo(bare, learner.frames, opt)
    k = fit.confidence > 0
    assert float(np.corrcoef(got[k], want[k])[0, 1]) > 0.9


def test_a_rig_without_uvs_is_not_supported(textured):
    assert AlbedoLearner.supported(textured)
    assert not AlbedoLearner.supported(replace(textured, texture=None, uvs=None))


@pytest.mark.parametrize("refresh", [False, True])
def test_learner_keeps_frames_from_start_every_and_refreshes(textured, refresh):
    rig = replace(textured, texture=None)
    opt = AlbedoOptions(frames=3, every=2, start=4, min_frames=2, refit=2, refresh=refresh)
    learner = AlbedoLearner(rig, opt)
    K = Intrinsics.kinect_v1().K(torch.float32)
    pose = _poses(1)[0]
    color, depth = np.zeros((480, 640, 3), np.uint8), torch.zeros(480, 640)
    kept = [i for i in range(13) if learner.offer(i, color, depth, K, pose, rig.zeros())]
    assert kept == ([4, 6, 8, 10, 12] if refresh else [4, 6, 8])
    assert [f.index for f in learner.frames] == ([8, 10, 12] if refresh else [4, 6, 8])
    assert learner.due()  # nothing fitted yet
    assert not learner.done
