"""The part of a rig the expression fit uses: a subsample of its face vertices, their blendshape
deltas laid out for the Jacobian rows, the texture-term weights and the rig's albedo.

Built once per rig (``ExpressionModel.from_rig``); every term of the fit reads it, none writes it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from functools import cached_property
from typing import Any

import kornia.filters as kf
import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.geometry.projective import bounding_box, project
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig
from torchface.registration.images import LUMA, sample_bilinear
from torchface.registration.options import ExpressionError, ExpressionOptions

FACE_BOX_MARGIN_PX = 12
"""Margin around the face's projected box where the texture term's images are prepared: the
frame's motion since the box's pose (the previous frame's) plus the Sobel stencil."""


@dataclass(frozen=True)
class ExpressionModel:
    """The part of a rig the data terms use: a subsample of face vertices and their weights.

    index: (N,) vertex indices into the rig; neutral (N, 3); deltas (m, N, 3) (model frame)
    deltas_cnk: (3, N, m) the same deltas laid out for building Jacobian rows
    neutral_normals: (N, 3) unit normals of the neutral: to reject correspondences and hidden
        vertices, and as the shading's normals (a lid or the jaw turns its normals by some tens
        of degrees: a fraction of a per-frame shading the fit spreads over the whole face)
    texture_gain: (N,) texture-term weight per vertex (higher around mouth and eyes)
    texture_rows: (Nt,) positions in the subsample that carry texture rows, or None for all
    albedo: (L, N) grey albedo of the subsample from the rig's texture, low-passed at each of
        ``albedo_sigma`` (L,) texels (std); None when the rig has no texture. ``texels_per_m``
        (N,): the texture's resolution around each vertex (texels per metre of surface)
    normal_deltas: (m, N, 3) each shape's change of the vertex normals at full weight (the
        normals of ``neutral + delta_k`` less the neutral's), made by ``from_rig`` for
        ``geometry_normals`` other than ``data`` (``blended_normals``), else None
    """

    index: Tensor
    neutral: Tensor
    deltas: Tensor
    deltas_cnk: Tensor
    neutral_normals: Tensor
    texture_gain: Tensor
    texture_rows: Tensor | None = None
    albedo: Tensor | None = None
    albedo_sigma: Tensor | None = None
    texels_per_m: Tensor | None = None
    normal_deltas: Tensor | None = None

    def __post_init__(self) -> None:
        # every round flattens the deltas to (m, 3N) for the blend (``View.of``): on a layout
        # that is not contiguous (a point model built by einsum, say) that reshape copied them,
        # twice per frame (measured: 0.6 ms a copy for the landmarks' 468 points)
        if not self.deltas.is_contiguous():
            object.__setattr__(self, "deltas", self.deltas.contiguous())
        # neutral and its normals stacked (2N, 3): posing both is one product per view
        object.__setattr__(self, "_rest", torch.cat((self.neutral, self.neutral_normals)))

    @property
    def rest(self) -> Tensor:
        """(2N, 3) the neutral's vertices, then their normals (model frame): ``View.of`` rotates
        both in one product."""
        rest: Tensor = self._rest  # type: ignore[attr-defined]
        return rest

    @classmethod
    def from_rig(cls, rig: Rig, options: ExpressionOptions | None = None) -> ExpressionModel:
        opt = options or ExpressionOptions()
        mask = torch.ones(rig.num_vertices, dtype=torch.bool)
        for hidden in ("tongue",):  # inside the mouth: seen by neither sensor stream
            if hidden in rig.regions:
                mask &= ~rig.regions[hidden]
        idx = mask.nonzero().squeeze(-1)
        stride = max(1, math.ceil(len(idx) / opt.max_vertices))
        idx = idx[::stride]
        gain = torch.ones(len(idx))
        for region in opt.texture_regions:
            if region in rig.regions:
                gain = torch.where(rig.regions[region][idx], torch.tensor(opt.texture_region_gain), gain)
        deltas = rig.deltas[:, idx].float()
        rows = (gain > 1).nonzero().squeeze(-1) if opt.texture_regions_only else None
        return cls(
            index=idx,
            neutral=rig.neutral[idx].float(),
            deltas=deltas,
            deltas_cnk=deltas.permute(2, 1, 0).contiguous(),
            neutral_normals=rig.normals(rig.neutral)[idx].float(),
            texture_gain=gain,
            texture_rows=rows,
            **_albedo_fields(rig, idx),
            normal_deltas=_normal_deltas(rig, idx) if opt.geometry_normals != "data" else None,
        )

    def reshaped(self, rig: Rig) -> ExpressionModel:
        """This model for ``rig``, a rig of the same topology, regions and texture with other
        geometry (one adapted to a person): the subsample, texture weights and albedo are kept
        (they depend on the regions and the texture, and rebuilding the albedo costs ~0.1 s),
        the neutral, its normals and the deltas are ``rig``'s (the shapes' normal changes are
        kept too: an identity moves them little, and remaking them costs a normal computation
        per shape)."""
        i = self.index
        deltas = rig.deltas[:, i].to(self.deltas.dtype)
        return replace(
            self,
            neutral=rig.neutral[i].to(self.neutral.dtype),
            deltas=deltas,
            deltas_cnk=deltas.permute(2, 1, 0).contiguous(),
            neutral_normals=rig.normals(rig.neutral)[i].to(self.neutral.dtype),
        )

    @cached_property
    def texture_model(self) -> ExpressionModel:
        """The ``texture_rows`` vertices as a model of their own (this model when every vertex
        has a row): what is seen only through the texture term is posed on them alone."""
        sel = self.texture_rows
        if sel is None:
            return self
        deltas = self.deltas[:, sel].contiguous()
        return ExpressionModel(
            index=self.index[sel],
            neutral=self.neutral[sel],
            deltas=deltas,
            deltas_cnk=deltas.permute(2, 1, 0).contiguous(),
            neutral_normals=self.neutral_normals[sel],
            texture_gain=self.texture_gain[sel],
        )

    def retextured(self, rig: Rig) -> ExpressionModel:
        """This model with the albedo of ``rig``'s texture (the same topology and UVs, another
        texture or none: one learnt while tracking, ``torchface.adaptation.albedo``); the rest
        is kept."""
        none: dict[str, Any] = {"albedo": None, "albedo_sigma": None, "texels_per_m": None}
        return replace(self, **(_albedo_fields(rig, self.index) or none))

    def to(self, dtype: torch.dtype) -> ExpressionModel:
        """A copy with the floating-point arrays in ``dtype`` (e.g. float64 for checks)."""

        def cast(t: Any) -> Any:
            return t.to(dtype) if isinstance(t, Tensor) and t.is_floating_point() else t

        return ExpressionModel(**{f.name: cast(getattr(self, f.name)) for f in fields(self)})  # type: ignore[arg-type]

    def vertices(self, x: Tensor) -> Tensor:
        """Model-frame vertices of the subsample for weights x (B, m): (B, N, 3)."""
        # v[b, n, c] = neutral[n, c] + sum_k x[b, k] deltas[k, n, c]
        return self.neutral + (x @ self.deltas.reshape(self.deltas.shape[0], -1)).reshape(
            x.shape[0], *self.neutral.shape
        )

    def blended_normals(self, x: Tensor) -> Tensor:
        """(B, N, 3) unit model-frame normals at weights x (B, m): the neutral's plus the
        shapes' changes, blended (``normal_deltas``, which the model must have)."""
        if self.normal_deltas is None:
            raise ExpressionError(
                "blended normals need the model's normal_deltas (ExpressionModel.from_rig with "
                "geometry_normals other than data)"
            )
        # n[b, v, c] = n0[v, c] + sum_k x[b, k] dn[k, v, c]
        dn = (x @ self.normal_deltas.reshape(self.normal_deltas.shape[0], -1)).view(x.shape[0], -1, 3)
        n = self.neutral_normals + dn
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)

    def rows(self, directions: Tensor, vertices: Tensor | None = None) -> Tensor:
        """Jacobian rows ``A[n, k] = directions[n] . deltas[k, vertices[n]]``: (K, 3) -> (K, m);
        ``vertices`` (K,): the rows' positions in the subsample (None: row n is vertex n)."""
        D = self.deltas_cnk if vertices is None else self.deltas_cnk.index_select(1, vertices)
        # three fused multiply-adds over (K, m) in place: several times faster than an einsum
        A = directions[..., 0:1] * D[0]
        A.addcmul_(directions[..., 1:2], D[1])
        return A.addcmul_(directions[..., 2:3], D[2])


# texel stds of the albedo's low-pass levels: camera pixels from 0.3 mm (a close-up of a
# detailed texture) to several mm on the face are covered by interpolating between them
_ALBEDO_SIGMAS = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)


def _normal_deltas(rig: Rig, index: Tensor) -> Tensor:
    """(m, N, 3) float32: the vertex normals of ``neutral + delta_k`` less the neutral's, at the
    subsample ``index``."""
    n0 = rig.normals(rig.neutral)
    out = [rig.normals(rig.neutral + d)[index] - n0[index] for d in rig.deltas]
    return torch.stack(out).float() if out else n0.new_zeros(0, index.shape[0], 3).float()


def _albedo_fields(rig: Rig, index: Tensor) -> dict[str, Any]:
    """``albedo``, ``albedo_sigma``, ``texels_per_m`` of ``ExpressionModel`` for the rig's
    vertices ``index``: {} when the rig has no texture."""
    if rig.texture is None or rig.uvs is None:
        return {}
    tex = (rig.texture.float() @ torch.tensor(LUMA, device=rig.texture.device) / 255.0)[None, None]
    Ht, Wt = tex.shape[-2:]
    uv = rig.uvs[index].float()
    # UV origin bottom-left: row 0 of the image is v = 1
    u, v = (uv[:, 0] * (Wt - 1))[None], ((1 - uv[:, 1]) * (Ht - 1))[None]
    # successive blurs (each adds the missing variance) on an image halved whenever the blur
    # allows it: the coarse levels cost little; ``scale`` texels per pixel of ``img``
    levels, img, scale, done = [], tex, 1.0, 0.0
    for sigma in _ALBEDO_SIGMAS:
        add = math.sqrt(max(sigma**2 - done**2, 0.0)) / scale
        if add > 0:
            k = 2 * math.ceil(3 * add) + 1
            img = kf.gaussian_blur2d(img, (k, k), (add, add), border_type="replicate")
        done = sigma
        levels.append(sample_bilinear(img, (u + 0.5) / scale - 0.5, (v + 0.5) / scale - 0.5)[0, 0])
        if sigma / scale >= 4 and min(img.shape[-2:]) >= 8:  # 2x2 means: + 0.5 px std, negligible
            img, scale = F.avg_pool2d(img, 2), scale * 2
    # resolution per vertex: sqrt(texture area / surface area) of the triangles around it (an
    # eye's iris may be drawn at several times the texels per mm of the cheek)
    t = rig.triangles
    P = rig.neutral.double()[t]
    Q = rig.uvs.double()[t] * torch.tensor([Wt, Ht], dtype=torch.float64)
    area3 = 0.5 * torch.linalg.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]).norm(dim=-1)
    e1, e2 = Q[:, 1] - Q[:, 0], Q[:, 2] - Q[:, 0]
    area_uv = 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).abs()
    V = rig.num_vertices
    sum3 = torch.zeros(V, dtype=torch.float64).index_add_(0, t.reshape(-1), area3.repeat_interleave(3))
    sum_uv = torch.zeros(V, dtype=torch.float64).index_add_(0, t.reshape(-1), area_uv.repeat_interleave(3))
    return {
        "albedo": torch.stack(levels),
        "albedo_sigma": torch.tensor(_ALBEDO_SIGMAS),
        "texels_per_m": (sum_uv / sum3.clamp_min(1e-12)).sqrt()[index].float(),
    }


def face_box(
    model: ExpressionModel, pose: Rigid, x: Tensor, K: Tensor, margin_px: int = FACE_BOX_MARGIN_PX
) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1): the projected bounding box of the subsample at ``pose`` (1,) and
    weights x (1, m), with a margin (the ``roi`` of ``FrameImages.prepare``)."""
    X = model.vertices(x) @ pose.rotation.mT + pose.translation.unsqueeze(1)
    p = project(X, K)
    return bounding_box(p.u, p.v, margin_px=margin_px)
