"""The person's albedo, learnt from tracked frames: a texture for a rig that has none (the ICT
kit ships none) or whose texture is not the person's, so that the texture term aims at the
person's own skin, lips and brows (``texture_reference: rig``) instead of the previous frame.

A tracked frame f at its pose and weights shows vertex v at pixel p_fv with colour C_fv (RGB in
[0, 1]). The image is the albedo times a shading, ``I ~= a_v s_f(n_fv)`` with the texture term's
shading (``torchface.registration.shading``: first-order spherical harmonics of the camera-frame
normal, one per frame), so each seen vertex gives one sample of its albedo,
``alpha_fv = C_fv / s_f(n_fv)``, weighted by ``w_fv = cos(view, normal)`` where the vertex is on
the measured surface (the texture term's visibility test: facing the camera, not hidden by the
model, the depth agrees), 0 elsewhere: a grazing vertex samples a blur of the face and what is
behind it.

Per vertex the samples are combined robustly: the weighted median of their grey values, then a
few rounds of Huber-reweighted means about it (``combine_samples``), so that what is not the
skin in a minority of the frames (a hand, hair, a specular highlight, a lid the tracking misplaced)
does not enter the albedo. Shading and albedo are alternated (``rounds``): the first shading is
fitted to a uniform albedo, the next ones to the albedo of the previous round; the albedo's scale
is free (the shading takes it) and is fixed so that its light end fits the texture's 8 bits.

The per-vertex albedo is baked into the rig's UV layout (``UVRaster``, made once per layout:
each texel of a triangle whose vertices were all seen interpolates their albedo; the other
texels, those of vertices no frame saw (under the chin, behind the ears) and those outside the
UV islands, are filled from the nearest seen ones by pull-push, so that the albedo's blur
levels never mix in a black background). The rig then carries it as ``texture`` and the texture
term's albedo path (``ExpressionModel``) reads it as it reads an artist's texture. A rig without
UVs has nowhere to put a texture: it is not learnt (``AlbedoLearner.supported``), and the
texture term keeps its fallback (the previous frame).

``AlbedoLearner`` is what the tracker's adaptation stage drives: ``offer`` keeps a tracked frame
(a crop of its colour and depth around the face, every ``every`` tracked frames, up to
``frames``), ``due`` says a fit would use new frames, ``update`` fits and bakes (tens of
milliseconds: between frames, or a background step in live mode) and ``texture`` is the result.
After ``frames`` frames the texture is final for the take.

Frames and units: model frame and OpenCV camera frame, metres; colours in [0, 1]; UV origin
bottom-left, texel row 0 at v = 1 (``torchface.models.rig``).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.adaptation.keyframes import crop_keyframe
from torchface.config import ranged
from torchface.errors import TorchfaceError
from torchface.geometry.mesh import vertex_normals
from torchface.geometry.projective import project
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.registration.images import LUMA, FrameImages, sample_bilinear
from torchface.registration.shading import shading_fit
from torchface.registration.view import View
from torchface.registration.visibility import visibility


class AlbedoError(TorchfaceError):
    """The albedo cannot be learnt from what was given (shapes, a rig without UVs)."""


@dataclass(frozen=True)
class AlbedoOptions:
    """enabled: learn the person's albedo when the rig has no texture (with ``adapt.enabled``;
    off by default: measured on synthetic ICT people, bench/albedo.py, the learnt texture is
    ~0.75 correlated with the person's and tracks slightly worse than the previous frame's,
    where the true one tracks much better);
    replace: learn it even when the rig has a texture (that texture is not the person's);
    frames: tracked frames learnt from (then the texture is final); every: tracked frames between
    two kept ones (spread over the head's motion and expressions); min_frames: frames before the
    first texture; refit: new frames that make a refit due; rounds: shading/albedo alternations;
    min_cos: the cosine of view and normal under which a vertex gives no sample; huber: the
    robust combination's scale, relative to the albedo (a sample this far off the median gets a
    falling weight); max_distance_m: the visibility's depth gate; start: the first frame index
    kept (the first frames are tracked with the template's identity, further off); refresh:
    once ``frames`` are in, each new kept frame replaces the oldest and the texture keeps being
    refitted (every ``refit`` frames: from frames tracked with the current rig and texture);
    texture_px: the learnt texture's side (the ICT face's UVs: 256 texels make ~1.2 mm a texel,
    its vertices lie ~3 mm apart); margin_px: colour kept around the face's projected box."""

    enabled: bool = False
    replace: bool = False
    frames: int = ranged(16, 1, 1000)
    every: int = ranged(3, 1, 10000)
    min_frames: int = ranged(4, 1, 1000)
    refit: int = ranged(4, 1, 1000)
    rounds: int = ranged(3, 1, 20)
    min_cos: float = ranged(0.3, 0.0, 1.0)
    huber: float = ranged(0.1, 0.0, 10.0, lo_open=True)
    max_distance_m: float = ranged(0.008, 0.0, 1.0, lo_open=True)
    start: int = ranged(60, 0, 1_000_000)
    refresh: bool = False
    texture_px: int = ranged(256, 8, 4096)
    margin_px: int = ranged(8, 0, 1000)


@dataclass(frozen=True)
class AlbedoFrame:
    """One tracked frame kept to learn from: color (h, w, 3) uint8 and depth (h, w) metres (0 =
    missing) of a crop, K (3, 3) of the crop, cam_from_head (1,), weights (m,) as tracked."""

    color: Tensor
    depth: Tensor
    K: Tensor
    cam_from_head: Rigid
    weights: Tensor
    index: int


@dataclass(frozen=True)
class AlbedoFit:
    """colors (V, 3) albedo in [0, 1] per rig vertex (0 where unseen); grey (V,) its luma;
    confidence (V,) the summed weight of the samples kept (0: never seen, filled);
    shading (F, 4) each frame's shading coefficients at the last round; seen: vertices seen."""

    colors: Tensor
    grey: Tensor
    confidence: Tensor
    shading: Tensor
    seen: int


# ------------------------------------------------------------------------------ samples
def crop_frame(
    color: Tensor | np.ndarray,
    depth: Tensor,
    K: Tensor,
    box: tuple[int, int, int, int],
    cam_from_head: Rigid,
    weights: Tensor,
    index: int,
) -> AlbedoFrame:
    """An ``AlbedoFrame`` of the frame's colour (H, W, 3) uint8 and depth (H, W) inside ``box``
    (u0, v0, u1, v1), clipped to the image."""
    H, W = depth.shape[-2:]
    if tuple(color.shape) != (H, W, 3):
        raise AlbedoError(f"color: expected ({H}, {W}, 3) beside the depth, got {tuple(color.shape)}")
    u0, v0 = max(0, box[0]), max(0, box[1])
    u1, v1 = max(u0 + 1, min(W, box[2])), max(v0 + 1, min(H, box[3]))
    c = color[v0:v1, u0:u1]
    crop = torch.from_numpy(np.ascontiguousarray(c)) if isinstance(c, np.ndarray) else c.contiguous().clone()
    kf = crop_keyframe(depth, K, (u0, v0, u1, v1), cam_from_head, weights, index, version=0)  # the same crop
    return AlbedoFrame(crop.to(torch.uint8), kf.depth, kf.K, kf.cam_from_head, kf.weights, index)


def frame_samples(
    rig: Rig, frame: AlbedoFrame, options: AlbedoOptions | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """What one frame shows of every rig vertex: colour (V, 3) in [0, 1] at its projection,
    weight (V,) (``cos(view, normal)`` where on the measured surface and facing the camera by
    more than ``min_cos``, else 0) and the shading basis (V, 4) (1, camera-frame normal)."""
    opt = options or AlbedoOptions()
    R, t = frame.cam_from_head.rotation.float(), frame.cam_from_head.translation.float()
    verts = rig.evaluate(frame.weights.to(rig.neutral.dtype)).float()  # (V, 3) model frame
    normals = vertex_normals(verts, rig.triangles)  # the expression's own normals
    X = (verts @ R[0].T + t[0])[None]  # (1, V, 3) camera frame
    n_cam = (normals @ R[0].T)[None]
    p = project(X, frame.K[None])
    view = View(X, n_cam, p.u, p.v, p.iz, torch.zeros_like(X))
    images = FrameImages(frame.depth[None], X.new_zeros(1, 3, 1, 1), (0, 0), frame.K[None])
    vis = visibility(view, images, opt.max_distance_m).on_surface[0]
    cos = -(X[0] * n_cam[0]).sum(-1) / X[0].norm(dim=-1)
    w = torch.where(vis & (cos > opt.min_cos), cos, torch.zeros_like(cos))
    img = frame.color.permute(2, 0, 1)[None].float() / 255.0
    color = sample_bilinear(img, p.u, p.v)[0].T  # (V, 3)
    basis = torch.cat((torch.ones_like(cos)[:, None], n_cam[0]), -1)
    return color, w, basis


# ------------------------------------------------------------------------- combination
def weighted_median(values: Tensor, weights: Tensor) -> Tensor:
    """Per column, the weighted median of values (F, V) with weights (F, V) >= 0: the smallest
    value at which the cumulated weight reaches half the column's total (0 for a column of zero
    weight)."""
    order = values.argsort(0)
    v = values.gather(0, order)
    w = weights.gather(0, order)
    cum = w.cumsum(0)
    half = 0.5 * cum[-1:]
    at = (cum < half).sum(0, keepdim=True).clamp(max=values.shape[0] - 1)
    out = v.gather(0, at)[0]
    return torch.where(cum[-1] > 0, out, torch.zeros_like(out))


def combine_samples(
    samples: Tensor, weights: Tensor, huber: float, iterations: int = 3
) -> tuple[Tensor, Tensor, Tensor]:
    """The robust per-vertex albedo of samples (F, V, C) (channel 0 decides: grey, or the only
    channel) with weights (F, V): the weighted median of channel 0, then ``iterations`` Huber-
    reweighted means about the current estimate (scale ``huber``); every channel is the mean
    with channel 0's final weights. Returns (albedo (V, C), confidence (V,): the summed final
    weights, robust (F, V): those weights)."""
    g = samples[..., 0]
    a = weighted_median(g, weights)
    h = weights
    for _ in range(iterations):
        r = (g - a).abs()
        h = weights * (huber / r.clamp_min(1e-12)).clamp(max=1.0)
        total = h.sum(0)
        a = torch.where(total > 0, (h * g).sum(0) / total.clamp_min(1e-12), a)
    total = h.sum(0)
    # out[v, c] = sum_f h[f, v] samples[f, v, c] / sum_f h[f, v]
    out = (h[..., None] * samples).sum(0) / total.clamp_min(1e-12)[:, None]
    return torch.where(total[:, None] > 0, out, torch.zeros_like(out)), total, h


def fit_albedo(rig: Rig, frames: list[AlbedoFrame], options: AlbedoOptions | None = None) -> AlbedoFit:
    """The per-vertex albedo of ``rig``'s vertices from ``frames`` (module docstring)."""
    opt = options or AlbedoOptions()
    return fit_samples([frame_samples(rig, f, opt) for f in frames], opt)


def fit_samples(got: list[tuple[Tensor, Tensor, Tensor]], options: AlbedoOptions | None = None) -> AlbedoFit:
    """``fit_albedo`` from each frame's ``frame_samples`` (colour, weight, shading basis)."""
    opt = options or AlbedoOptions()
    if not got:
        raise AlbedoError("fit_albedo: no frames to learn from")
    C = torch.stack([c for c, _, _ in got])  # (F, V, 3)
    W = torch.stack([w for _, w, _ in got])  # (F, V)
    Bs = torch.stack([b for _, _, b in got])  # (F, V, 4)
    luma = torch.tensor(LUMA, dtype=C.dtype)
    grey_img = C @ luma  # (F, V)
    seen = W > 0
    if not bool(seen.any()):
        raise AlbedoError("fit_albedo: no vertex was seen on the measured surface in any frame")
    # the shading fit's robust scale in intensity: the albedo's relative one at the typical intensity
    shading_huber = opt.huber * float(grey_img[seen].median())
    V = C.shape[1]
    a = torch.ones(V, dtype=C.dtype)
    coeffs = C.new_zeros(len(got), 4)
    albedo = C.new_zeros(V, 3)
    conf = C.new_zeros(V)
    for _ in range(opt.rounds):
        # the shading of each frame against the current albedo: I ~= (a * basis) @ c
        coeffs = shading_fit(Bs * a[None, :, None], grey_img, seen, shading_huber)
        s = (Bs * coeffs[:, None, :]).sum(-1)  # (F, V)
        ok = seen & (s > 1e-3)
        alpha = C / s.clamp_min(1e-3)[..., None]
        # grey first: it decides the robust weights
        samples = torch.cat(((alpha @ luma)[..., None], alpha), -1)
        comb, conf, _ = combine_samples(samples, torch.where(ok, W, torch.zeros_like(W)), opt.huber)
        known = conf > 0
        if not bool(known.any()):
            raise AlbedoError("fit_albedo: no vertex was seen on the measured surface in any frame")
        # the albedo's scale is the shading's: the typical (weighted median) seen albedo is 1
        mid = float(weighted_median(comb[known, 0][:, None], conf[known][:, None])[0])
        scale = mid if mid > 0 else 1.0
        a = torch.where(known, comb[:, 0] / scale, torch.ones_like(comb[:, 0]))
        albedo = comb[:, 1:] / scale
    known = conf > 0
    # the free scale: the light end of the seen albedo at 0.9 of the texture's range
    top = float(torch.quantile(albedo[known].max(-1).values, 0.995))
    colors = torch.where(known[:, None], albedo * (0.9 / max(top, 1e-6)), torch.zeros_like(albedo))
    colors = colors.clamp(0.0, 1.0)
    return AlbedoFit(colors, colors @ luma, conf, coeffs, int(known.sum()))


# ---------------------------------------------------------------------------- texture
@dataclass(frozen=True)
class UVRaster:
    """Which triangle covers each texel of a (size x size) texture in a UV layout, and where:
    cells (M,) texel indices (row * size + column), vertices (M, 3) the covering triangle's
    vertices, bary (M, 3) the texel centre's barycentric coordinates in it. Texel (row j,
    column i) lies at u = i / (size - 1), v = 1 - j / (size - 1), as the texture term samples it
    (``torchface.registration.face_model``). Made once per layout (``of``); a bake is a gather."""

    size: int
    cells: Tensor
    vertices: Tensor
    bary: Tensor

    @classmethod
    def of(cls, uvs: Tensor, triangles: Tensor, size: int) -> UVRaster:
        """The raster of uvs (V, 2) (origin bottom-left) and triangles (T, 3) at ``size``."""
        n = size - 1
        P = torch.stack((uvs[:, 0] * n, (1 - uvs[:, 1]) * n), -1).double()[triangles]  # (T, 3, 2)
        lo = P.min(1).values.ceil().long()
        hi = P.max(1).values.floor().long()
        extent = (hi - lo + 1).clamp_min(0).max(-1).values
        # triangles by the size of their texel box, one padded grid per group: a stretched
        # triangle would otherwise make every triangle's grid as large as its box
        caps = [4]
        largest = int(extent.max()) if len(extent) else 0
        while caps[-1] < largest:
            caps.append(caps[-1] * 2)
        cells, verts, bary = [], [], []
        prev = 0
        for cap in caps:
            idx = ((extent > prev) & (extent <= cap)).nonzero().squeeze(-1)
            prev = cap
            if idx.numel() == 0:
                continue
            g = torch.arange(cap, dtype=torch.long)
            x = (lo[idx, 0, None, None] + g[None, None, :]).expand(-1, cap, cap)  # (T, cap, cap) columns
            y = (lo[idx, 1, None, None] + g[None, :, None]).expand(-1, cap, cap)  # rows
            p = P[idx]
            d1, d2 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
            det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
            ok = det.abs() > 1e-12  # a triangle of no UV area covers no texel
            inv = (1.0 / torch.where(ok, det, torch.ones_like(det)))[:, None, None]
            qx = x.double() - p[:, 0, 0, None, None]
            qy = y.double() - p[:, 0, 1, None, None]
            b1 = (qx * d2[:, 1, None, None] - qy * d2[:, 0, None, None]) * inv
            b2 = (qy * d1[:, 0, None, None] - qx * d1[:, 1, None, None]) * inv
            b0 = 1 - b1 - b2
            eps = 1e-9  # a texel on a shared edge belongs to either triangle: the same value
            inside = (b0 >= -eps) & (b1 >= -eps) & (b2 >= -eps) & ok[:, None, None]
            inside &= (x <= hi[idx, 0, None, None]) & (y <= hi[idx, 1, None, None])
            inside &= (x >= 0) & (x <= n) & (y >= 0) & (y <= n)
            t = idx[:, None, None].expand_as(x)[inside]
            cells.append((y * size + x)[inside])
            verts.append(triangles[t])
            bary.append(torch.stack((b0, b1, b2), -1)[inside].clamp(0.0, 1.0).float())
        if not cells:
            raise AlbedoError(f"the UV layout covers no texel of a {size} x {size} texture")
        return cls(size, torch.cat(cells), torch.cat(verts), torch.cat(bary))

    def bake(self, colors: Tensor, known: Tensor | None = None) -> Tensor:
        """A (size, size, 3) uint8 texture of per-vertex colours (V, 3) in [0, 1]: every texel
        of a triangle whose vertices are all ``known`` (V,) bool (None: all) interpolates their
        colours; the other texels are filled from those (``pull_push``): the texture term blurs
        the albedo, so no texel it may read is left black."""
        # value[m, c] = sum_k bary[m, k] colors[vertices[m, k], c]
        val = (self.bary[..., None] * colors.float()[self.vertices]).sum(1)
        ok = torch.ones(len(self.cells), dtype=torch.bool)
        if known is not None:
            ok = known[self.vertices].all(-1)
        S = self.size
        img = torch.zeros(S * S, 3)
        mask = torch.zeros(S * S)
        img[self.cells[ok]] = val[ok]
        mask[self.cells[ok]] = 1.0
        if not bool(ok.any()):
            raise AlbedoError("bake: no triangle has all its vertices known")
        filled = pull_push(img.T.reshape(1, 3, S, S), mask.view(1, 1, S, S))
        return (filled[0].permute(1, 2, 0) * 255.0).round().clamp(0, 255).to(torch.uint8)


def bake_texture(
    uvs: Tensor, triangles: Tensor, colors: Tensor, size: int, known: Tensor | None = None
) -> Tensor:
    """``UVRaster.of(uvs, triangles, size).bake(colors, known)``: a (size, size, 3) uint8 texture
    of per-vertex colours (V, 3) in [0, 1] in the UV layout uvs (V, 2)."""
    if uvs.shape[0] != colors.shape[0]:
        raise AlbedoError(f"bake_texture: {uvs.shape[0]} uvs for {colors.shape[0]} vertex colours")
    return UVRaster.of(uvs, triangles, size).bake(colors, known)


def pull_push(img: Tensor, mask: Tensor) -> Tensor:
    """img (1, C, H, W) with the texels where mask (1, 1, H, W) is 0 filled from the others:
    means over ever coarser 2 x 2 blocks of the known texels (pull), each level's gaps then taken
    from the next coarser one (push)."""
    levels = [(img * mask, mask)]
    while min(levels[-1][1].shape[-2:]) > 1:
        v, m = levels[-1]
        h, w = v.shape[-2:]
        pad = (0, w % 2, 0, h % 2)
        v, m = F.pad(v, pad), F.pad(m, pad)
        levels.append((F.avg_pool2d(v, 2) * 4, F.avg_pool2d(m, 2) * 4))
    v, m = levels[-1]
    cur = v / m.clamp_min(1e-12)
    for v, m in reversed(levels[:-1]):
        up = F.interpolate(cur, scale_factor=2, mode="nearest")[..., : v.shape[-2], : v.shape[-1]]
        cur = torch.where(m > 0, v / m.clamp_min(1e-12), up)
    return torch.where(mask > 0, img, cur)


def texture_colors(rig: Rig) -> Tensor:
    """(V, 3) the rig's texture in [0, 1] at its vertices' UVs (bilinear, the texture term's
    texel convention): for comparing a learnt texture with a known one."""
    if rig.texture is None or rig.uvs is None:
        raise AlbedoError("the rig has no texture (uvs and texture)")
    tex = rig.texture.permute(2, 0, 1)[None].float() / 255.0
    Ht, Wt = tex.shape[-2:]
    u = (rig.uvs[:, 0].float() * (Wt - 1))[None]
    v = ((1 - rig.uvs[:, 1].float()) * (Ht - 1))[None]
    return sample_bilinear(tex, u, v)[0].T


# ------------------------------------------------------------------------------ online
class AlbedoLearner:
    """The person's texture, learnt from the first tracked frames (module docstring).

    rig: the rig tracked (its UVs are the texture's layout); ``set_geometry`` gives it the
    adapted neutral when the identity changes."""

    def __init__(self, rig: Rig, options: AlbedoOptions | None = None) -> None:
        self.options = options or AlbedoOptions()
        self.rig = rig
        self.frames: list[AlbedoFrame] = []
        self.texture: Tensor | None = None
        self.updates: list[dict[str, Any]] = []
        self.version = 0
        self._new = 0
        self._last_kept = -(1 << 30)
        self._samples: list[tuple[Tensor, Tensor, Tensor]] = []  # of the frames fitted so far
        self._raster: UVRaster | None = None  # made at the first bake
        # the box's vertices: an even stride over the rig (a few hundred bound the face well)
        self._box_index = torch.arange(0, rig.num_vertices, max(1, rig.num_vertices // 500))

    @staticmethod
    def supported(rig: Rig) -> bool:
        """Whether a texture can be learnt for ``rig`` (it needs UVs)."""
        return rig.uvs is not None

    @property
    def done(self) -> bool:
        """All the frames are in and the texture is fitted to them: nothing more to learn (never
        with ``refresh``)."""
        opt = self.options
        return (
            len(self.frames) >= opt.frames and self._new == 0 and self.texture is not None and not opt.refresh
        )

    def set_geometry(self, rig: Rig) -> None:
        """Fit on ``rig``'s geometry from now on (an adapted rig: same topology and UVs)."""
        self.rig = rig

    def wants(self, index: int) -> bool:
        """Whether ``offer`` would keep tracked frame ``index``."""
        opt = self.options
        room = len(self.frames) < opt.frames or opt.refresh
        return room and index >= opt.start and index - self._last_kept >= opt.every

    def offer(
        self,
        index: int,
        color: Tensor | np.ndarray,
        depth: Tensor,
        K: Tensor,
        cam_from_head: Rigid,
        weights: Tensor,
    ) -> bool:
        """A tracked frame: color (H, W, 3) uint8, depth (H, W) metres, K (3, 3), its pose and
        weights (m,). True if kept."""
        if not self.wants(index):
            return False
        R = cam_from_head.rotation.float().reshape(3, 3)
        t = cam_from_head.translation.float().reshape(3)
        i = self._box_index
        w = weights.float().to(self.rig.neutral.dtype)
        # v[n, c] = neutral[i_n, c] + sum_k w[k] deltas[k, i_n, c]
        verts = self.rig.neutral[i].float() + torch.einsum(
            "k,knc->nc", w.float(), self.rig.deltas[:, i].float()
        )
        p = project((verts @ R.T + t)[None], K.float())
        m = self.options.margin_px
        box = (
            int(math.floor(float(p.u.min()))) - m,
            int(math.floor(float(p.v.min()))) - m,
            int(math.ceil(float(p.u.max()))) + m + 1,
            int(math.ceil(float(p.v.max()))) + m + 1,
        )
        if len(self.frames) >= self.options.frames:  # refresh: the oldest frame goes
            del self.frames[0]
            del self._samples[:1]
        self.frames.append(crop_frame(color, depth, K, box, cam_from_head, weights, index))
        self._last_kept = index
        self._new += 1
        return True

    def due(self) -> bool:
        """Whether ``update`` would learn from frames it has not seen."""
        opt = self.options
        n = len(self.frames)
        if self._new == 0 or n < opt.min_frames:
            return False
        return self.texture is None or self._new >= opt.refit or (n >= opt.frames and not opt.refresh)

    def update(self, index: int) -> dict[str, Any]:
        """Fit the albedo over the kept frames and bake it (``texture``); the update's record."""
        t0 = time.perf_counter()
        # each frame is sampled once, on the geometry of the update that first sees it (a later
        # identity moves the face by a fraction of a pixel)
        for f in self.frames[len(self._samples) :]:
            self._samples.append(frame_samples(self.rig, f, self.options))
        fit = fit_samples(self._samples, self.options)
        if self._raster is None:
            if self.rig.uvs is None:
                raise AlbedoError("the rig has no UVs: nowhere to put a texture")
            self._raster = UVRaster.of(self.rig.uvs, self.rig.triangles, self.options.texture_px)
        self.texture = self._raster.bake(fit.colors, fit.confidence > 0)
        self._new = 0
        self.version += 1
        record = {
            "frame": index,
            "version": self.version,
            "frames": [f.index for f in self.frames],
            "seen_vertices": fit.seen,
            "vertices": self.rig.num_vertices,
            "ms": round((time.perf_counter() - t0) * 1e3, 2),
        }
        self.updates.append(record)
        return record

    def textured(self, rig: Rig) -> Rig:
        """``rig`` carrying the learnt texture (``rig`` itself before the first update);
        ``meta['albedo']`` says how it was made."""
        if self.texture is None:
            return rig
        meta = dict(rig.meta)
        meta["albedo"] = {"learnt": True, "frames": [f.index for f in self.frames], "updates": self.version}
        return replace(rig, texture=self.texture, meta=meta)
