"""Expression fitting: blendshape weights of one frame by a MAP fit with the head pose fixed.

The energy (the MAP objective of Weise, Bouaziz, Li and Pauly 2011) over weights x (B, m) in [0, 1]:

- geometry: ``sum_v w_v (n_v . (v(x) - q_v))^2 / sigma_geo^2``, point-to-plane from each posed
  model vertex ``v(x) = R (neutral_v + sum_k x_k delta_kv) + t`` to its projective
  correspondence ``q_v`` (the depth pixel it projects to) with the data normal ``n_v``;
- texture: ``sum_v w_v (I(p_v(x)) - T_v)^2 / sigma_im^2``, the linearised photometric residual of
  model-based optical flow: ``p_v`` is the vertex's projection, ``I`` the frame's grey image,
  ``T_v`` the vertex's intensity in the rig's own texture as this frame shades it
  (``shaded_albedo``; ``texture="rig"``) or as a tracked frame showed it (``capture_texture``);
- prior: ``prior_weight * -log p([X_n; x])`` of an animation prior (``torchface.priors``), through
  its Gauss-Newton majorizer at the current iterate.

Both data terms are linear in x once their correspondences (geometry) or linearisation point
(texture) are fixed: ``r = A x - b`` with hand-written rows

    geometry: A[v, k] = (R^T n_v) . delta_kv
    texture:  A[v, k] = (R^T J_pi(v)^T grad I(p_v)) . delta_kv

(``J_pi`` the 2x3 Jacobian of the pinhole projection), so each outer iteration re-associates,
re-linearises, folds the data rows into one ``QuadraticTerm`` (normal form) and hands it with
the prior's ``QuadraticTerm`` to the box-constrained
solver. Camera and frame conventions are those of ``torchface.geometry``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, Literal, Protocol

import kornia.filters as kf
import torch
import torch.nn.functional as F
from torch import Tensor

from torchface.config import ranged
from torchface.errors import TorchfaceError
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix
from torchface.models.rig import Rig
from torchface.solvers import QuadraticTerm, solve_box
from torchface.solvers.terms import Term

# ITU-R BT.601 luma: grey intensity in [0, 1] from RGB
_LUMA = (0.299, 0.587, 0.114)


class ExpressionError(TorchfaceError):
    """Bad expression-fitting settings or inputs."""


@dataclass(frozen=True)
class ExpressionOptions:
    """Weights and limits of the expression fit (see the module docstring for the energy)."""

    sigma_geo_m: float = ranged(1e-3, 0, 1, lo_open=True)
    # chosen on a validation take, not the benchmark's (see configs/track.yaml)
    sigma_im: float = ranged(0.05, 0, 10, lo_open=True)
    prior_weight: float = ranged(1.0, 0, 1e6)
    use_texture: bool = True
    use_prior: bool = True
    outer_iterations: int = ranged(2, 1, 100)  # re-association / re-linearisation rounds
    inner_iterations: int = ranged(4, 1, 100)  # solver iterations per round
    max_distance_m: float = ranged(0.01, 0, 1, lo_open=True)  # correspondence gate
    max_normal_angle_deg: float = ranged(60.0, 0, 90, lo_open=True)  # model vs data normal
    # depth discontinuity: neighbour differs by more than this x depth
    edge_rel: float = ranged(0.02, 0, 10, lo_open=True)
    # intensity residual beyond which texture weights fall off (Huber)
    # the rig regions where texture matters most (depth sees little of lids and brows sliding
    # along the surface); regions a rig lacks are skipped
    texture_huber: float = ranged(0.02, 0, 10, lo_open=True)
    texture_regions: tuple[str, ...] = ("mouth", "eye_left", "eye_right", "brow_left", "brow_right")
    texture_region_gain: float = ranged(3.0, 0, 1000)  # texture weight in ``texture_regions`` vs elsewhere
    texture_regions_only: bool = True  # texture rows only in ``texture_regions`` (faster)
    # texture rows also where the depth sees through the vertex (an eyelid the model closes too
    # far over an eye the data shows open): only a nearer surface hides a vertex
    texture_free_space: bool = True
    # the rig's texture is filtered to what one camera pixel sees: a Gaussian of this std in
    # pixels (pixel footprint and lens blur; measured on our renders: 0.65)
    texture_footprint_px: float = ranged(0.65, 0, 100)
    max_vertices: int = ranged(4000, 1, 1_000_000)  # subsample the face for speed (every k-th vertex)
    # a first frame (no previous solution near it): more rounds, the gate shrinking from wide
    init_outer_iterations: int = ranged(8, 1, 200)
    init_distance_m: float = ranged(0.04, 0, 1, lo_open=True)
    # ... and several starts solved as one batch: x0, and x0 with each of the ``init_starts``
    # shapes that move the face most set to ``init_start_weight``; the start whose solution
    # explains the depth best (truncated point-to-plane) wins. Expressions far from the neutral
    # (a wide-open jaw slides the chin along itself) have no local path from x0.
    init_starts: int = ranged(3, 0, 100)
    init_start_weight: float = ranged(0.6, 0, 1)
    # joint refinement: the start pose (ICP, then the temporal filter) is a Gaussian prior on
    # the refined pose, so the refinement moves it only as far as the data insist and the
    # filter's smoothing survives; 0 = no pose prior
    joint_pose_sigma_deg: float = ranged(0.3, 0, 180)
    joint_pose_sigma_m: float = ranged(0.0005, 0, 1)

    def __post_init__(self) -> None:
        for name in ("sigma_geo_m", "sigma_im", "max_distance_m", "edge_rel", "texture_huber"):
            if not getattr(self, name) > 0:
                raise ExpressionError(f"{name}: expected > 0, got {getattr(self, name)}")
        if self.prior_weight < 0:
            raise ExpressionError(f"prior_weight: expected >= 0, got {self.prior_weight}")
        if self.outer_iterations < 1 or self.inner_iterations < 1:
            raise ExpressionError("outer_iterations and inner_iterations must be >= 1")
        if not 0 < self.max_normal_angle_deg <= 90:
            raise ExpressionError(
                f"max_normal_angle_deg: expected in (0, 90], got {self.max_normal_angle_deg}"
            )
        for name in (
            "texture_footprint_px",
            "joint_pose_sigma_deg",
            "joint_pose_sigma_m",
            "init_start_weight",
        ):
            if not getattr(self, name) >= 0:
                raise ExpressionError(f"{name}: expected >= 0, got {getattr(self, name)}")
        for name in ("max_vertices", "init_outer_iterations"):
            if not getattr(self, name) >= 1:
                raise ExpressionError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.init_starts < 0:
            raise ExpressionError(f"init_starts: expected >= 0, got {self.init_starts}")
        if not self.init_distance_m > 0:
            raise ExpressionError(f"init_distance_m: expected > 0, got {self.init_distance_m}")
        if self.texture_regions_only and not self.texture_region_gain > 1:
            raise ExpressionError(
                f"texture_region_gain: expected > 1 with texture_regions_only (the rows are the "
                f"vertices with a gain above 1), got {self.texture_region_gain}"
            )


class WindowPriorLike(Protocol):
    """What the fit needs of an animation prior (``torchface.priors.runtime.WindowPrior``)."""

    n: int

    def gauss_newton_terms(self, x: Tensor, history: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...


@dataclass(frozen=True)
class FrameImages:
    """One batch of frames prepared for the data terms.

    depth: (B, H, W) metres, 0 = invalid (NaN replaced)
    grey: (B, H, W) intensity in [0, 1]
    grad: (B, 2, H, W) d grey / du, d grey / dv per pixel
    K: (B, 3, 3)
    """

    depth: Tensor
    grey: Tensor
    grad: Tensor
    K: Tensor

    @classmethod
    def prepare(
        cls,
        depth: Tensor,
        color: Tensor,
        K: Tensor,
        dtype: torch.dtype = torch.float32,
        roi: tuple[int, int, int, int] | None = None,
    ) -> FrameImages:
        """depth (B, H, W) metres; color (B, H, W, 3) uint8 RGB; K (3, 3) or (B, 3, 3).

        roi: (u0, v0, u1, v1) pixel box where the texture term will sample (e.g. the face's
        projected bounding box with a margin): grey and its gradient are computed there only,
        zero elsewhere. None: the whole image.
        """
        if depth.ndim == 2:
            depth, color = depth.unsqueeze(0), color.unsqueeze(0)
        B, H, W = depth.shape
        depth = torch.nan_to_num(depth.to(dtype), nan=0.0)
        luma = torch.tensor(_LUMA, dtype=dtype)
        u0, v0, u1, v1 = (0, 0, W, H) if roi is None else roi
        u0, v0, u1, v1 = max(0, u0), max(0, v0), min(W, u1), min(H, v1)
        if u1 - u0 < 3 or v1 - v0 < 3:
            u0, v0, u1, v1 = 0, 0, W, H
        crop = (color[:, v0:v1, u0:u1].to(dtype) @ luma) / 255.0
        # Sobel, normalised: derivatives in intensity per pixel (kornia's layout (B, C, 2, H, W));
        # inside a crop its replicated border only touches the margin
        g = kf.spatial_gradient(crop.unsqueeze(1), mode="sobel", normalized=True)[:, 0]
        if (u0, v0, u1, v1) == (0, 0, W, H):
            grey, grad = crop, g
        else:
            grey = depth.new_zeros(B, H, W)
            grad = depth.new_zeros(B, 2, H, W)
            grey[:, v0:v1, u0:u1] = crop
            grad[:, :, v0:v1, u0:u1] = g
        Kb = K.to(dtype).expand(B, 3, 3) if K.ndim == 2 else K.to(dtype)
        return cls(depth, grey, grad, Kb)


@dataclass(frozen=True)
class ExpressionResult:
    """Per sample: weights (B, m), solver cost (B,), converged (B,), geometry RMS residual (m),
    inlier ratio of the geometry correspondences, texture RMS residual (intensity), solver
    iterations, and with ``joint`` the jointly refined ``cam_from_head`` (B,)."""

    weights: Tensor
    cost: Tensor
    converged: Tensor
    geometry_rms_m: Tensor
    inlier_ratio: Tensor
    texture_rms: Tensor
    iterations: Tensor
    cam_from_head: Rigid | None = None  # the refined pose (joint refinement), else None


@dataclass(frozen=True)
class ExpressionModel:
    """The part of a rig the data terms use: a subsample of face vertices and their weights.

    index: (N,) vertex indices into the rig; neutral (N, 3); deltas (m, N, 3) (model frame)
    deltas_cnk: (3, N, m) the same deltas laid out for building Jacobian rows
    neutral_normals: (N, 3) unit normals of the neutral: to reject correspondences and hidden
        vertices, and as the shading's normals (a lid or the jaw turns its normals by some tens
        of degrees: a fraction of a per-frame shading the fit spreads over the whole face)
    texture_gain: (N,) texture-term weight per vertex (higher around mouth and eyes)
    texture_rows: (Nt,) positions in the subsample that carry texture rows, or None for all;
        texture_deltas_cnk (3, Nt, m) their deltas
    albedo: (L, N) grey albedo of the subsample from the rig's texture, low-passed at each of
        ``albedo_sigma`` (L,) texels (std); None when the rig has no texture. ``texels_per_m``
        (N,): the texture's resolution around each vertex (texels per metre of surface)
    """

    index: Tensor
    neutral: Tensor
    deltas: Tensor
    deltas_cnk: Tensor
    neutral_normals: Tensor
    texture_gain: Tensor
    texture_rows: Tensor | None = None
    texture_deltas_cnk: Tensor | None = None
    albedo: Tensor | None = None
    albedo_sigma: Tensor | None = None
    texels_per_m: Tensor | None = None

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
            texture_deltas_cnk=None if rows is None else deltas.permute(2, 1, 0)[:, rows].contiguous(),
            **_albedo_fields(rig, idx),
        )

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

    def rows(self, directions: Tensor, texture: bool = False) -> Tensor:
        """Jacobian rows ``A[b, n, k] = directions[b, n] . deltas[k, n]``: (B, N, 3) -> (B, N, m);
        ``texture``: the directions are of the ``texture_rows`` vertices only (B, Nt, 3)."""
        # three fused multiply-adds over (B, N, m): several times faster than the einsum here
        D = self.deltas_cnk if not texture or self.texture_deltas_cnk is None else self.texture_deltas_cnk
        return directions[..., 0:1] * D[0] + directions[..., 1:2] * D[1] + directions[..., 2:3] * D[2]


# texel stds of the albedo's low-pass levels: camera pixels from 0.3 mm (a close-up of a
# detailed texture) to several mm on the face are covered by interpolating between them
_ALBEDO_SIGMAS = (0.0, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)


def _albedo_fields(rig: Rig, index: Tensor) -> dict[str, Any]:
    """``albedo``, ``albedo_sigma``, ``texels_per_m`` of ``ExpressionModel`` for the rig's
    vertices ``index``: {} when the rig has no texture."""
    if rig.texture is None or rig.uvs is None:
        return {}
    tex = (rig.texture.float() @ torch.tensor(_LUMA, device=rig.texture.device) / 255.0)[None, None]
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
        levels.append(_sample(img, (u + 0.5) / scale - 0.5, (v + 0.5) / scale - 0.5)[0, 0])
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
    model: ExpressionModel, pose: Rigid, x: Tensor, K: Tensor, margin_px: int = 12
) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1): the projected bounding box of the subsample at ``pose`` (1,) and
    weights x (1, m), with a margin (the ``roi`` of ``FrameImages.prepare``)."""
    X = model.vertices(x)[0] @ pose.rotation[0].mT + pose.translation[0]
    u = K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2]
    v = K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]
    return (
        int(u.min()) - margin_px,
        int(v.min()) - margin_px,
        int(u.max()) + margin_px + 1,
        int(v.max()) + margin_px + 1,
    )


def _sample(img: Tensor, u: Tensor, v: Tensor) -> Tensor:
    """Bilinear samples of img (B, C, H, W) at pixel coordinates u, v (B, N): (B, C, N)."""
    H, W = img.shape[-2:]
    grid = torch.stack((2 * u / (W - 1) - 1, 2 * v / (H - 1) - 1), dim=-1).unsqueeze(1)
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="border", align_corners=True)[:, :, 0]


@dataclass(frozen=True)
class View:
    """The model seen by the camera at one (weights, pose): shared by the terms of a round.

    X: (B, N, 3) posed vertices, camera frame; n_cam: (B, N, 3) their (neutral) normals;
    u, v: (B, N) subpixel projections; iz: (B, N) 1 / depth
    """

    X: Tensor
    n_cam: Tensor
    u: Tensor
    v: Tensor
    iz: Tensor

    @classmethod
    def of(cls, model: ExpressionModel, pose: Rigid, x: Tensor, K: Tensor) -> View:
        R, t = pose.rotation, pose.translation
        X = model.vertices(x) @ R.mT + t.unsqueeze(1)
        fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
        iz = 1.0 / X[..., 2].clamp_min(1e-3)
        return cls(X, model.neutral_normals @ R.mT, fx * X[..., 0] * iz + cx, fy * X[..., 1] * iz + cy, iz)


@dataclass(frozen=True)
class Correspondences:
    """Projective correspondences of the model vertices in a depth map.

    points: (B, N, 3) camera frame, the pixel centre back-projected at its depth
    normals: (B, N, 3) unit data normals facing the camera
    valid: (B, N) bool, false where rejected
    """

    points: Tensor
    normals: Tensor
    valid: Tensor


def associate(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    view: View | None = None,
) -> Correspondences:
    """Each vertex takes the depth pixel it projects to, with the data normal from central
    differences; rejected on holes, depth edges, a distance over ``max_distance_m``, normals
    more than ``max_normal_angle_deg`` apart, or a model normal facing away from the camera.
    ``view``: ``View.of(model, pose, x, images.K)`` if the caller has it already."""
    B, H, W = images.depth.shape
    view = view or View.of(model, pose, x, images.K)
    X, n_cam = view.X, view.n_cam
    K = images.K
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    u = torch.round(view.u)
    v = torch.round(view.v)
    inside = (u >= 1) & (u <= W - 2) & (v >= 1) & (v <= H - 2)
    uc, vc = u.clamp(1, W - 2), v.clamp(1, H - 2)
    flat = (vc * W + uc).long()
    zmap = images.depth.reshape(B, H * W)
    offsets = torch.tensor([0, -1, 1, -W, W]).view(1, 5, 1)
    zz = torch.gather(zmap, 1, (flat.unsqueeze(1) + offsets).view(B, -1)).view(B, 5, -1)
    zc, zl, zr, zu, zd = zz.unbind(1)
    ok = inside & (zz.amin(1) > 0) & ((zz - zc.unsqueeze(1)).abs().amax(1) < options.edge_rel * zc)
    xc, yc = (uc - cx) / fx, (vc - cy) / fy
    q = torch.stack((xc * zc, yc * zc, zc), dim=-1)
    # data normal facing the camera: -(dP/du x dP/dv), scaled; P(u, v) = z(u, v) (xc, yc, 1)
    a = (zr - zl) * fx / 2
    b = (zd - zu) * fy / 2
    c = -(zc + xc * a + yc * b)
    nd = torch.stack((a, b, c), dim=-1)
    nd = nd / nd.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos_n = math.cos(math.radians(options.max_normal_angle_deg))
    ok &= (nd * n_cam).sum(-1) > cos_n
    ok &= (X * n_cam).sum(-1) < 0  # the model normal faces the camera
    d = X - q
    ok &= (d * d).sum(-1) < options.max_distance_m**2
    return Correspondences(q, nd, ok)


def geometry_rows(
    model: ExpressionModel, pose: Rigid, corr: Correspondences, options: ExpressionOptions
) -> tuple[Tensor, Tensor, Tensor]:
    """Point-to-plane rows for fixed correspondences: A (B, N, m), b (B, N), weight (B, N).

    ``r(x) = n . (R (neutral + D x) + t - q) = A x - b`` exactly (linear in x).
    """
    R, t = pose.rotation, pose.translation
    nd, q, ok = corr.normals, corr.points, corr.valid
    # r = sum_k x_k (R^T n) . delta_k + n . (R neutral + t - q)
    A = model.rows(nd @ R)  # nd @ R = R^T n as row vectors
    X0 = model.neutral @ R.mT + t.unsqueeze(1)
    b = -((X0 - q) * nd).sum(-1)
    w = ok.to(A.dtype) / options.sigma_geo_m**2
    return A, torch.where(ok, b, torch.zeros_like(b)), w


def geometry_system(
    model: ExpressionModel, pose: Rigid, x: Tensor, images: FrameImages, options: ExpressionOptions
) -> tuple[Tensor, Tensor, Tensor]:
    """``associate`` at x, then ``geometry_rows``."""
    return geometry_rows(model, pose, associate(model, pose, x, images, options), options)


def texture_system(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    texture: Tensor,
    texture_valid: Tensor,
    visible: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
) -> tuple[Tensor, Tensor, Tensor]:
    """Linearised photometric rows at x: A (B, N, m), b (B, N), weight (B, N).

    ``r(x') ~= I(p(x)) - T + grad I(p(x)) . J_pi (R D (x' - x))`` = ``A x' - b``.
    texture: (B, N) or (N,) captured intensities; texture_valid / visible: (B, N) bool.
    """
    A, b, w, _ = _texture_parts(model, pose, x, texture, texture_valid, visible, images, options)
    return A, b, w


def _texture_parts(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    texture: Tensor,
    texture_valid: Tensor,
    visible: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    view: View | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``texture_system`` and the rows' camera-frame directions d I / d X_cam (B, Nt, 3); the
    rows are those of ``model.texture_rows`` (all N when None)."""
    R = pose.rotation
    view = view or View.of(model, pose, x, images.K)
    X, u, v, iz = view.X, view.u, view.v, view.iz
    sel = model.texture_rows
    gain = model.texture_gain
    if sel is not None:
        X, u, v, iz, gain = X[:, sel], u[:, sel], v[:, sel], iz[:, sel], gain[sel]
        texture, texture_valid, visible = texture[..., sel], texture_valid[..., sel], visible[..., sel]
    K = images.K
    fx, fy = K[:, 0, 0, None], K[:, 1, 1, None]
    H, W = images.grey.shape[-2:]
    inside = (u >= 1) & (u <= W - 2) & (v >= 1) & (v <= H - 2)
    I = _sample(images.grey.unsqueeze(1), u, v)[:, 0]
    g = _sample(images.grad, u, v)  # (B, 2, N)
    gu, gv = g[:, 0], g[:, 1]
    # J_pi^T grad: d(u, v)/dX = [[fx/z, 0, -fx X/z^2], [0, fy/z, -fy Y/z^2]]
    jx = gu * fx * iz
    jy = gv * fy * iz
    jz = -(gu * fx * X[..., 0] + gv * fy * X[..., 1]) * iz * iz
    jcam = torch.stack((jx, jy, jz), dim=-1)  # (B, N, 3) d I / d X_cam
    jmodel = jcam @ R  # R^T j: d I / d X_model
    A = model.rows(jmodel, texture=True)
    resid = I - texture
    b = (A * x.unsqueeze(1)).sum(-1) - resid  # elementwise: the same per sample batched or not
    ok = inside & texture_valid & visible
    huber = options.texture_huber
    robust = (huber / resid.abs().clamp_min(1e-12)).clamp(max=1.0)
    w = ok.to(x.dtype) * robust * gain / options.sigma_im**2
    return A, b, w, jcam


def pose_columns(X: Tensor, center: Tensor, directions: Tensor) -> Tensor:
    """Jacobian columns of rows ``r = d . (exp([w]) (X - c) + c + tau - q)`` in the pose
    increment (w, tau) at 0: (B, N, 6) = ((X - c) x d, d).

    X: (B, N, 3) posed vertices, camera frame; center: (B, 3) the rotation's centre c (the
    face's centroid: keeps rotation and translation apart); directions: (B, N, 3) the rows'
    camera-frame directions d (data normals for point-to-plane, d I / d X for texture).
    """
    # d/dw of d . (w x a) = (a x d) . w
    return torch.cat((torch.cross(X - center.unsqueeze(1), directions, dim=-1), directions), dim=-1)


def capture_texture(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions | None = None,
) -> tuple[Tensor, Tensor]:
    """Per-vertex intensities seen in a tracked frame: the texture the texture term aims at.

    returns (T (B, N), valid (B, N)): valid where the vertex is visible and on a valid depth pixel.
    """
    opt = options or ExpressionOptions()
    view = View.of(model, pose, x, images.K)
    visible = _visible(model, pose, x, images, opt, view)
    return _sample(images.grey.unsqueeze(1), view.u, view.v)[:, 0], visible


def shaded_albedo(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions | None = None,
) -> tuple[Tensor, Tensor]:
    """The rig's own texture as this frame should show it: the texture term's target.

    The albedo ``a_v`` times a shading fitted to the frame: ``I_v ~= a_v s(n_v)`` with
    ``s(n) = c0 + c . n`` (first-order spherical harmonics in the camera frame, n the vertex's
    neutral normal), least squares over the visible vertices at (pose, x), then once reweighted
    (Huber) so that vertices the model misplaces do not bend the fit. The albedo is the rig's
    texture low-passed to what a camera pixel sees at the face's distance
    (``texture_footprint_px``), so that sharp texture detail (lashes, brow hairs, the lip line)
    is compared with the image as the camera blurs it.

    returns (T (B, N), valid (B, N)) like ``capture_texture``.
    """
    opt = options or ExpressionOptions()
    view = View.of(model, pose, x, images.K)
    return _shade(model, view, _visible(model, pose, x, images, opt, view), images, opt)


def _shade(
    model: ExpressionModel, view: View, visible: Tensor, images: FrameImages, opt: ExpressionOptions
) -> tuple[Tensor, Tensor]:
    """``shaded_albedo`` for a view and its visible vertices: (T (B, N), valid (B, N))."""
    if model.albedo is None or model.albedo_sigma is None or model.texels_per_m is None:
        raise ExpressionError("the rig has no texture (uvs and texture): no albedo to aim at")
    I = _sample(images.grey.unsqueeze(1), view.u, view.v)[:, 0]
    # texels one pixel spans at the vertex's depth, times the footprint's std
    texels_per_px = model.texels_per_m.to(I.dtype) * view.X[..., 2] / images.K[:, 0, 0, None]  # (B, N)
    sigma = texels_per_px * opt.texture_footprint_px
    a = _interpolate_levels(model.albedo.to(I.dtype), model.albedo_sigma.to(I.dtype), sigma)
    basis = _shading_basis(view) * a.unsqueeze(-1)
    c = _shading_fit(basis, I, visible, opt.texture_huber)
    # a sample with too few vertices on the data has no shading estimate: no target
    valid = visible & (visible.sum(-1, keepdim=True) >= _MIN_SHADING_VERTICES)
    return (basis * c.unsqueeze(1)).sum(-1), valid


_MIN_SHADING_VERTICES = 50  # visible vertices a shading fit (4 unknowns) needs to be trusted


def _shading_basis(view: View) -> Tensor:
    """(B, N, 4) first-order spherical harmonics (1, n) of the camera-frame normals."""
    return torch.cat((torch.ones_like(view.n_cam[..., :1]), view.n_cam), dim=-1)


def _shading_fit(basis: Tensor, I: Tensor, visible: Tensor, huber: float, rounds: int = 2) -> Tensor:
    """(B, 4) coefficients c of ``I ~= basis @ c`` over the visible rows: least squares, then
    reweighted (Huber at twice ``huber``) so that what the model misplaces does not bend it."""
    cs = []
    for i in range(basis.shape[0]):  # per sample: the same kernels batched or not
        A, y, w = basis[i], I[i], visible[i].to(I.dtype)
        for _ in range(rounds):
            Aw = A * w.unsqueeze(-1)
            H = Aw.mT @ A + 1e-6 * torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
            c = torch.linalg.solve(H, Aw.mT @ y)
            r = (A * c).sum(-1) - y
            w = visible[i].to(I.dtype) * (2 * huber / r.abs().clamp_min(1e-12)).clamp(max=1.0)
        cs.append(c)
    return torch.stack(cs)


def _interpolate_levels(levels: Tensor, at: Tensor, sigma: Tensor) -> Tensor:
    """Linear interpolation between the (L, N) ``levels`` known at the increasing ``at`` (L,),
    per vertex at ``sigma`` (B, N) (clamped to the range): (B, N)."""
    s = sigma.clamp(float(at[0]), float(at[-1]))
    hi = torch.searchsorted(at, s.contiguous()).clamp(1, len(at) - 1)
    lo = hi - 1
    f = (s - at[lo]) / (at[hi] - at[lo])
    n = torch.arange(levels.shape[1], device=levels.device)
    return (1 - f) * levels[lo, n] + f * levels[hi, n]


def _visible(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    opt: ExpressionOptions,
    view: View | None = None,
    free_space: bool = False,
) -> Tensor:
    """Vertices that face the camera, are not hidden by another part of the model (an eyeball
    under its lid: closer than the depth gate, so the depth alone cannot tell) and sit on the
    measured surface (not occluded).

    free_space: also those the depth sees through (measured depth behind the vertex, or none):
    the camera would see them if the model were right, so their intensity still constrains it."""
    seen, on_surface = _visibility(view or View.of(model, pose, x, images.K), images, opt)
    return seen if free_space else on_surface


def _visibility(view: View, images: FrameImages, opt: ExpressionOptions) -> tuple[Tensor, Tensor]:
    """(B, N) both tests of ``_visible``: (free-space visible, on the measured surface)."""
    X = view.X
    cos = -(X * view.n_cam).sum(-1) / X.norm(dim=-1)
    faces = cos > 0.2
    B, H, W = images.depth.shape
    u = torch.round(view.u)
    v = torch.round(view.v)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    flat = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).long()
    z = torch.gather(images.depth.reshape(B, -1), 1, flat)
    shown = faces & inside & ~_behind_the_model(view, faces & inside, cos, images.K)
    measured = z > 0
    seen = shown & ~(measured & (z < X[..., 2] - opt.max_distance_m))
    return seen, shown & measured & ((z - X[..., 2]).abs() < opt.max_distance_m)


def _behind_the_model(view: View, front: Tensor, cos: Tensor, K: Tensor, tol_m: float = 1.5e-3) -> Tensor:
    """(B, N) vertices more than ``tol_m`` behind the nearest ``front`` vertex within a pixel of
    theirs (a z-buffer of the vertices, each splatted over its 3x3 pixels: the subsample leaves
    gaps); the tolerance grows by a pixel and a half of the vertex's own slope, so that a steep
    surface does not hide itself."""
    u = view.u.round().long()
    v = view.v.round().long()
    big = torch.iinfo(torch.long).max
    u0 = int(torch.where(front, u, big).min()) - 1
    v0 = int(torch.where(front, v, big).min()) - 1
    if u0 > big // 2:  # nothing in front
        return torch.zeros_like(front)
    Wc = int(torch.where(front, u, -big).max()) + 2 - u0
    Hc = int(torch.where(front, v, -big).max()) + 2 - v0
    z = view.X[..., 2]
    u, v = (u - u0).clamp(0, Wc - 1), (v - v0).clamp(0, Hc - 1)
    zf = torch.where(front, z, math.inf)
    zbuf = z.new_full((z.shape[0], Hc * Wc), math.inf)
    for du in (-1, 0, 1):
        for dv in (-1, 0, 1):
            cell = (v + dv).clamp(0, Hc - 1) * Wc + (u + du).clamp(0, Wc - 1)
            zbuf.scatter_reduce_(1, cell, zf, "amin")
    c = cos.clamp(0.2, 1.0)
    tol = tol_m + 1.5 * z / K[:, 0, 0, None] * (1 - c * c).sqrt() / c
    return z > torch.gather(zbuf, 1, v * Wc + u) + tol


def fit_expression(
    model: ExpressionModel,
    images: FrameImages,
    pose: Rigid,
    x0: Tensor,
    options: ExpressionOptions | None = None,
    *,
    texture: tuple[Tensor, Tensor] | Literal["rig"] | None = None,
    prior: WindowPriorLike | None = None,
    history: Tensor | None = None,
    initial: bool = False,
    joint: bool = False,
) -> ExpressionResult:
    """Blendshape weights of a batch of frames with the head pose fixed (or refined: ``joint``).

    images: ``FrameImages`` of B frames; pose: ``cam_from_head`` (B,); x0: (B, m) start (the
    previous frame's weights); texture: target intensities, ``capture_texture`` output (a
    tracked frame's), ``"rig"`` (the rig's texture shaded as this frame shows it, as
    ``shaded_albedo`` at (pose, x0), fitted within the first round) or None (no texture term);
    prior + history (B, n, m): the previous n solutions, oldest first, or None (no prior term);
    initial: x0 is no previous solution (first frame, recovery): ``init_outer_iterations`` rounds
    with the correspondence gate shrinking from ``init_distance_m`` to ``max_distance_m``;
    joint: the head pose is 6 more (unbounded) unknowns of the same solve, an increment about the
    face's centroid per round (``pose_columns``); the refined pose is ``result.cam_from_head``.
    """
    opt = options or ExpressionOptions()
    if isinstance(texture, str):
        if texture != "rig":
            raise ExpressionError(f"texture: expected 'rig', a (T, valid) pair or None, got {texture!r}")
        if opt.use_texture and model.albedo is None:
            raise ExpressionError("texture='rig': the rig has no texture (uvs and texture) to aim at")
    x0 = x0.clamp(0.0, 1.0)
    if not (initial and opt.init_starts > 0):
        return _fit_rounds(model, images, pose, x0, opt, texture, prior, history, initial, joint)
    # multi-start: S starts per sample, solved as one batch of B * S problems
    B, m = x0.shape
    biggest = model.deltas.norm(dim=-1).amax(dim=-1).topk(min(opt.init_starts, m)).indices
    starts = [x0] + [x0.index_fill(1, k.view(1), opt.init_start_weight) for k in biggest]
    S = len(starts)
    xs = torch.stack(starts, dim=1).reshape(B * S, m)

    def rep(t: Tensor) -> Tensor:
        return t.repeat_interleave(S, dim=0)

    imgs = FrameImages(rep(images.depth), rep(images.grey), rep(images.grad), rep(images.K))
    poses = Rigid(rep(pose.rotation), rep(pose.translation))
    tex = texture if texture is None or isinstance(texture, str) else (rep(texture[0]), rep(texture[1]))
    hist = None if history is None else rep(history)
    res = _fit_rounds(model, imgs, poses, xs, opt, tex, prior, hist, initial, joint)
    if res.cam_from_head is not None:
        poses = res.cam_from_head
    score = start_scores(model, poses, res.weights, imgs, opt, group=S).view(B, S)
    pick = torch.arange(B) * S + score.argmin(dim=1)
    picked: list[Any] = [getattr(res, f.name) for f in fields(ExpressionResult)]
    return ExpressionResult(*[None if v is None else v[pick] for v in picked])  # type: ignore[arg-type]


def start_scores(
    model: ExpressionModel,
    pose: Rigid,
    x: Tensor,
    images: FrameImages,
    options: ExpressionOptions,
    group: int = 1,
) -> Tensor:
    """How badly the posed model at x (B, m) explains the depth map, both ways: (B,) in m^2.

    - model -> data: mean squared point-to-plane residual over the accepted projective
      correspondences (a sample with under 30 % accepted scores the gate ``max_distance_m``^2);
    - data -> model: every valid depth pixel (stride 2) inside the model's projected bounding
      box and depth band, squared distance to the nearest posed model vertex (k-d tree),
      truncated at the gate. The box and band are the union over each ``group`` consecutive
      samples (the starts of one frame), so that all of them are judged on the same data.

    A chamfer-like score: the first term says how well the matched part fits, the second that
    all of the face in the data is explained. The first alone (or counting rejections) prefers
    a closed mouth over a wide-open jaw, whose chin slides along itself and exposes fewer
    vertices; the chin data below a closed model's jaw line tells them apart.
    """
    from scipy.spatial import cKDTree

    g2 = options.max_distance_m**2
    A, b, w = geometry_system(model, pose, x, images, options)
    r2 = ((A @ x.unsqueeze(-1)).squeeze(-1) - b) ** 2
    ok = w > 0
    to_data = (r2 * ok).sum(-1) / ok.sum(-1).clamp_min(1)
    to_data = torch.where(ok.float().mean(-1) < 0.3, torch.full_like(to_data, g2), to_data)
    X = (model.vertices(x) @ pose.rotation.mT + pose.translation.unsqueeze(1)).double()
    B, H, W = images.depth.shape
    K = images.K.double()
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]
    u = fx * X[..., 0] / X[..., 2] + cx
    v = fy * X[..., 1] / X[..., 2] + cy
    z = X[..., 2]

    def union(t: Tensor, fn: str) -> Tensor:
        # per sample, then over its group: (B,)
        r = getattr(t, fn)(dim=-1).view(-1, group)
        return getattr(r, fn)(dim=-1).repeat_interleave(group)

    box = torch.stack((union(u, "amin"), union(u, "amax"), union(v, "amin"), union(v, "amax")), -1)
    band = torch.stack((union(z, "amin") - options.max_distance_m, union(z, "amax")), -1)
    to_model = torch.zeros_like(to_data)
    for i in range(B):
        u0, u1 = max(int(box[i, 0]), 0), min(int(box[i, 1]) + 1, W)
        v0, v1 = max(int(box[i, 2]), 0), min(int(box[i, 3]) + 1, H)
        zi = images.depth[i, v0:v1:2, u0:u1:2].double()
        vv, uu = torch.meshgrid(
            torch.arange(v0, v1, 2, dtype=zi.dtype), torch.arange(u0, u1, 2, dtype=zi.dtype), indexing="ij"
        )
        inside = (zi > band[i, 0]) & (zi < band[i, 1])
        if not bool(inside.any()):
            to_model[i] = g2
            continue
        zs = zi[inside]
        P = torch.stack(((uu[inside] - cx[i]) / fx[i] * zs, (vv[inside] - cy[i]) / fy[i] * zs, zs), dim=-1)
        d, _ = cKDTree(X[i].numpy()).query(P.numpy(), k=1, distance_upper_bound=options.max_distance_m)
        to_model[i] = float((torch.from_numpy(d).clamp(max=options.max_distance_m) ** 2).mean())
    return to_data + to_model.to(to_data.dtype)


def _fit_rounds(
    model: ExpressionModel,
    images: FrameImages,
    pose: Rigid,
    x: Tensor,
    opt: ExpressionOptions,
    texture: tuple[Tensor, Tensor] | Literal["rig"] | None,
    prior: WindowPriorLike | None,
    history: Tensor | None,
    initial: bool,
    joint: bool = False,
) -> ExpressionResult:
    """The rounds of ``fit_expression`` from one start per sample. Which vertices the texture
    term sees is decided in the first round (a frame's rounds move the face by a fraction of a
    pixel), except from a first frame's start, where every round decides anew."""
    use_tex = opt.use_texture and texture is not None
    use_prior = opt.use_prior and prior is not None and history is not None and opt.prior_weight > 0
    cost = x.new_zeros(x.shape[0])
    converged = torch.zeros(x.shape[0], dtype=torch.bool)
    iterations = torch.zeros(x.shape[0], dtype=torch.long)
    geo: tuple[Tensor, Tensor, Tensor] | None = None
    tex: tuple[Tensor, Tensor, Tensor] | None = None
    rounds = opt.init_outer_iterations if initial else opt.outer_iterations
    history64 = history.double() if use_prior and history is not None else None  # once per frame
    moved = x.new_zeros(x.shape[0], 6)  # the pose increments of earlier rounds, summed
    sig = [math.radians(opt.joint_pose_sigma_deg)] * 3 + [opt.joint_pose_sigma_m] * 3
    pose_precision = x.new_tensor([1.0 / v**2 if v > 0 else 0.0 for v in sig])
    for k in range(rounds):
        gate = max(opt.max_distance_m, opt.init_distance_m * 0.6**k) if initial else opt.max_distance_m
        gated = replace(opt, max_distance_m=gate)
        view = View.of(model, pose, x, images.K)
        corr = associate(model, pose, x, images, gated, view)
        geo = geometry_rows(model, pose, corr, gated)
        data = [geo]
        dirs = [corr.normals]
        points = [view.X]  # the vertices each system's rows belong to (for the pose columns)
        if use_tex:
            assert texture is not None
            if k == 0 or initial:
                seen, on_surface = _visibility(view, images, opt)
                visible = seen if opt.texture_free_space else on_surface
                if isinstance(texture, str):
                    # the shading is fitted where the model sits on the data; the rig's albedo
                    # is known everywhere, so the rows are gated by ``visible`` alone
                    T, fitted = _shade(model, view, on_surface, images, opt)
                    target = (T, fitted.any(-1, keepdim=True).expand_as(T))
            if not isinstance(texture, str):
                target = texture
            *tex_rows, jcam = _texture_parts(model, pose, x, target[0], target[1], visible, images, opt, view)
            tex = (tex_rows[0], tex_rows[1], tex_rows[2])
            data.append(tex)
            dirs.append(jcam)
            rows = model.texture_rows
            points.append(view.X if rows is None else view.X[:, rows])
        z, lower, upper = x, 0.0, 1.0
        center = x.new_zeros(x.shape[0], 3)
        if joint:
            X = view.X
            center = X.mean(1)
            # unknowns (x, w, tau): the pose increment starts at 0 each round, unbounded
            data = [
                (torch.cat((A, pose_columns(P, center, d)), -1), b, w)
                for (A, b, w), d, P in zip(data, dirs, points)
            ]
            z = torch.cat((x, x.new_zeros(x.shape[0], 6)), -1)
            inf = torch.full((6,), math.inf, dtype=x.dtype)
            lower = torch.cat((torch.zeros_like(x[0]), -inf))  # type: ignore[assignment]
            upper = torch.cat((torch.ones_like(x[0]), inf))  # type: ignore[assignment]
        H, g, c = _normal_form(data, z)
        if use_prior:
            assert prior is not None and history64 is not None
            Hp, gp, vp = prior.gauss_newton_terms(x.double(), history64)
            s = opt.prior_weight
            pad = z.shape[-1] - x.shape[-1]
            H = H + F.pad(s * Hp, (0, pad, 0, pad)).to(x.dtype)
            g = g + F.pad(s * gp, (0, pad)).to(x.dtype)
            c = c + (s * vp).to(x.dtype)
        if joint:
            # E_pose = 1/2 sum_i p_i (moved_i + d_i)^2 over the increment d of this round
            H = H + torch.diag_embed(F.pad(pose_precision, (m0 := x.shape[-1], 0))).expand_as(H)
            g = g + F.pad(pose_precision * moved, (m0, 0))
            c = c + 0.5 * (pose_precision * moved * moved).sum(-1)
        # data and prior in one quadratic about z: the solver's iterations cost (P, P) products
        terms: list[Term] = [QuadraticTerm(0.5 * (H + H.mT), g, c, center=z)]
        res = solve_box(terms, z, lower, upper, max_iter=opt.inner_iterations, damping=1e-4)
        m = x.shape[-1]
        x, cost, converged = res.x[:, :m], res.cost, res.converged
        if joint:
            moved = moved + res.x[:, m:]
            dR = axis_angle_to_matrix(res.x[:, m : m + 3])
            c = center.unsqueeze(-1)
            # X' = dR (X - c) + c + tau with X = R v + t
            pose = Rigid(
                dR @ pose.rotation,
                ((dR @ (pose.translation.unsqueeze(-1) - c)) + c).squeeze(-1) + res.x[:, m + 3 :],
            )
        iterations = iterations + res.iterations
    # statistics at the solution, with the last round's correspondences and linearisation
    assert geo is not None
    geo_rms, inliers = _rms(geo, x)
    tex_rms = _rms(tex, x)[0] if tex is not None else torch.full_like(geo_rms, float("nan"))
    return ExpressionResult(
        x, cost, converged, geo_rms, inliers, tex_rms, iterations, pose if joint else None
    )


def _normal_form(systems: list[tuple[Tensor, Tensor, Tensor]], x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(H, g, c)`` of the weighted least-squares rows ``sum_i w_i (A_i x - b_i)^2 / 2`` of
    several linear systems at x: ``H = A^T W A`` once per round, so the solver's iterations cost
    (P, P) products instead of (N, P) ones. Exact: the rows are linear in x."""
    # per sample (B is 1 while tracking) and per system, over the accepted rows only: the same
    # float32 kernels batched or not, so a batch gives the per-sample results bit for bit
    Hs, gs, cs = [], [], []
    for i in range(x.shape[0]):
        H = x.new_zeros(x.shape[-1], x.shape[-1])
        g = x.new_zeros(x.shape[-1])
        c = x.new_zeros(())
        for A, b, w in systems:
            keep = (w[i] > 0).nonzero().squeeze(-1)
            Ai, wi = A[i, keep], w[i, keep]
            r = Ai @ x[i] - b[i, keep]
            Aw = Ai * wi.unsqueeze(-1)
            # H[p, q] = sum_n A[n, p] w[n] A[n, q]; g[p] = sum_n A[n, p] w[n] r[n]
            H = H + Aw.mT @ Ai
            g = g + r @ Aw
            c = c + 0.5 * (wi * r * r).sum()
        Hs.append(H)
        gs.append(g)
        cs.append(c)
    return torch.stack(Hs), torch.stack(gs), torch.stack(cs)


def _rms(system: tuple[Tensor, Tensor, Tensor], x: Tensor) -> tuple[Tensor, Tensor]:
    """RMS of the unweighted residuals over accepted rows, and the fraction of rows accepted."""
    A, b, w = system
    ok = w > 0
    r = ((A * x.unsqueeze(1)).sum(-1) - b) * ok
    return ((r * r).sum(-1) / ok.sum(-1).clamp_min(1)).sqrt(), ok.float().mean(-1)
