"""Stage "calibrate": the user's own blendshape rig from a capture recording and a template rig.

``run(cfg)``: aggregate the capture's segments into fused scans (``train.calibrate.scan``), then
``build_user_rig``:

1. identity: the template's identity basis and a rigid refinement fitted to the neutral scan
   (``train.calibrate.identity``); everything after is in that scan frame;
2. per expression scan: a rigid correction on the rig's ``rigid`` region, the template's weights
   fitted to the scan (batched box-constrained Gauss-Newton), then non-rigid registration of the
   blendshape fit onto the scan (``train.calibrate.nonrigid``, all scans in one batched solve);
3. EBFR: the user's deltas from the registered examples, regularised towards the template's
   Laplacian coordinates, alternating with re-estimating the examples' weights
   (``train.calibrate.ebfr``); the neutral is the registered neutral scan;
4. texture: the neutral scan's colours baked into the rig's UV texture (``train.calibrate.texture``).

The user rig keeps the template's names, topology, regions, landmarks and UVs (and its identity
basis, rotated into the user's frame) and is written with ``save_rig`` (atomic). The JSON report
has per-stage residuals and timings and names the picture written beside it: the template and
the user rig side by side for a few shapes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchface.adaptation.basis import align_head_frame
from torchface.config import ConfigError, load, ranged
from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path, atomic_write_text
from torchface.models.rig import Rig, save_rig
from train.calibrate.ebfr import EBFRConfig, ebfr
from train.calibrate.identity import IdentityConfig, fit_identity
from train.calibrate.nonrigid import (
    NonrigidConfig,
    align_rigid,
    fit_weights,
    register_batch,
    uniform_laplacian,
    unreliable_mask,
)

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "rig.yaml"
Progress = Callable[[int, int], None]


class RigConfigError(ConfigError):
    """A rig-config key is unknown or its value is not allowed; the message names both."""


@dataclass
class RigConfig:
    """Settings of the calibration stage (``configs/rig.yaml`` documents each)."""

    capture: str | None = None
    template: str | None = None
    out: str | None = None
    report: str | None = None
    protocol: str | None = None
    reaggregate: bool = True  # fuse the capture a second time against the identity-fitted template
    texture: bool = True
    texture_size: int = ranged(512, 16, 8192)
    landmarks: bool = True  # write the rig's landmark embedding beside it (needs the landmarks extra)
    min_expressions: int = ranged(8, 0, 1000)  # expression scans (besides the neutral) needed to build a rig
    picture_shapes: list[str] = field(default_factory=lambda: ["jawOpen", "mouthSmileLeft", "eyeBlinkLeft"])
    identity: IdentityConfig = field(default_factory=IdentityConfig)
    nonrigid: NonrigidConfig = field(default_factory=NonrigidConfig)
    ebfr: EBFRConfig = field(default_factory=EBFRConfig)

    def __post_init__(self) -> None:
        s = self.nonrigid.stiffness
        if not (s and all(v > 0 for v in s)):
            raise RigConfigError(
                f"nonrigid.stiffness: expected a non-empty list of positive numbers, got {s!r}"
            )


def load_config(
    path: str | os.PathLike[str] | None = None, overrides: Mapping[str, Any] | None = None
) -> RigConfig:
    """A ``RigConfig`` from YAML (None: ``configs/rig.yaml`` if present) with ``overrides`` (None
    values ignored; ``section.key`` names a solver setting) on top."""
    if path is None and DEFAULT_CONFIG.exists():
        path = DEFAULT_CONFIG
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    return load(RigConfig, path, overrides, error=RigConfigError)


@dataclass(frozen=True)
class RigResult:
    """What ``run``/``build_user_rig`` produced; ``report`` is the JSON written beside the rig."""

    rig: Rig
    report: dict[str, Any]
    rig_path: Path | None = None
    report_path: Path | None = None
    picture_path: Path | None = None


def _confidence(c: np.ndarray | None, n: int) -> np.ndarray:
    if c is None:
        return np.ones(n)
    c = np.asarray(c, dtype=np.float64)
    med = float(np.median(c[c > 0])) if (c > 0).any() else 1.0
    return np.clip(c / max(med, 1e-12), 0.0, 3.0)


def build_user_rig(
    template: Rig,
    scans: Sequence[Any],
    generic: Mapping[str, np.ndarray],
    cfg: RigConfig | None = None,
    *,
    neutral: str | None = None,
    progress: Progress | None = None,
) -> RigResult:
    """The user's rig from fused scans (stages 1-4 of the module docstring).

    scans: ``SegmentScan``-like objects (label, points, normals, colors, confidence)
    generic: label -> (m,) the protocol's generic weights in the template's shape order
    neutral: the neutral scan's label (default: the first scan's)
    """
    cfg = cfg or RigConfig()
    if not scans:
        raise TorchfaceError("calibration: no usable scans")
    missing = [s.label for s in scans if s.label not in generic]
    if missing:
        raise TorchfaceError(f"calibration: scans {missing} have no generic weights in the protocol")
    neutral = neutral or scans[0].label
    labels = [s.label for s in scans]
    if neutral not in labels:
        raise TorchfaceError(f"calibration: no scan of the neutral segment {neutral!r} (have {labels})")
    i0 = labels.index(neutral)
    T64 = template.to(torch.float64)
    tri = T64.triangles.numpy()
    V = template.num_vertices
    timings: dict[str, float] = {}
    rep: dict[str, Any] = {"template": template.meta.get("name", ""), "scans": labels, "neutral": neutral}

    # 1. identity -----------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    s0 = scans[i0]
    idr = fit_identity(T64, s0.points, s0.normals, _confidence(s0.confidence, len(s0.points)), cfg.identity)
    R, t = idr.scan_from_model[:3, :3], idr.scan_from_model[:3, 3]
    Y = idr.vertices
    A = np.einsum("ab,mvb->mva", R, T64.deltas.numpy())  # template deltas in the scan frame
    timings["identity_s"] = time.perf_counter() - t0
    rep["identity"] = {
        "coeffs": [round(float(c), 4) for c in idr.coeffs],
        "rms_mm": [round(r * 1e3, 4) for r in idr.rms_m],
        "inlier_ratio": round(idr.inlier_ratio, 4),
        "rigid_translation_mm": [round(float(x) * 1e3, 3) for x in t],
        "rigid_rotation_deg": round(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))), 4),
    }
    if progress is not None:
        progress(1, 4)

    # 2. per-expression rigid correction, weight fit, non-rigid registration --------------------------------
    t0 = time.perf_counter()
    G = np.stack([np.asarray(generic[lab], dtype=np.float64) for lab in labels])
    bad = unreliable_mask(template.regions, V)
    rigid_mask = template.regions["rigid"].numpy() if "rigid" in template.regions else np.ones(V, dtype=bool)
    prepared = []
    corrections = []
    for e, s in enumerate(scans):
        pts, nrm = np.asarray(s.points, dtype=np.float64), np.asarray(s.normals, dtype=np.float64)
        if e != i0 and cfg.nonrigid.rigid_iterations > 0:
            src = Y + np.einsum("k,kvc->vc", G[e], A)
            C = align_rigid(src, tri, rigid_mask, pts, nrm, cfg.nonrigid.rigid_iterations)
            pts, nrm = pts @ C[:3, :3].T + C[:3, 3], nrm @ C[:3, :3].T
        else:
            C = np.eye(4)
        corrections.append(C)
        prepared.append((pts, nrm, _confidence(s.confidence, len(pts))))
    vw = np.where(bad, cfg.nonrigid.region_data_weight, 1.0)
    W, wrms = fit_weights(Y, A, tri, prepared, G, vw, cfg.nonrigid)
    timings["weights_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    L = uniform_laplacian(tri, V)
    sources = Y[None] + np.einsum("ek,kvc->evc", W, A)
    regs = register_batch(sources, tri, prepared, cfg.nonrigid, unreliable=bad, laplacian=L, labels=labels)
    S = np.stack([r.vertices for r in regs])
    timings["nonrigid_s"] = time.perf_counter() - t0
    rep["expressions"] = {
        lab: {
            "points": int(len(scans[e].points)),
            "rigid_correction_mm": round(float(np.linalg.norm(corrections[e][:3, 3])) * 1e3, 4),
            "weight_fit_rms_mm": round(float(wrms[e]) * 1e3, 4),
            "weight_change": round(float(np.abs(W[e] - G[e]).max()), 4),
            "nonrigid_rms_mm": [round(regs[e].rms_m[0] * 1e3, 4), round(regs[e].rms_m[-1] * 1e3, 4)],
            "inlier_ratio": round(regs[e].inlier_ratio, 4),
        }
        for e, lab in enumerate(labels)
    }
    if progress is not None:
        progress(2, 4)

    # 3. EBFR ---------------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    B0 = S[i0]
    fixed = np.zeros(len(scans), dtype=bool)
    fixed[i0] = not cfg.ebfr.reestimate_neutral
    eb = ebfr(G, S - B0, A, L, cfg.ebfr, fixed_rows=fixed)
    timings["ebfr_s"] = time.perf_counter() - t0
    rep["ebfr"] = {
        "example_residual_mm": [round(r * 1e3, 4) for r in eb.residual_m],
        "weight_change": [round(c, 4) for c in eb.weight_change],
        "weights": {
            lab: {
                template.names[k]: round(float(eb.weights[e, k]), 3)
                for k in np.flatnonzero(eb.weights[e] > 0.01)
            }
            for e, lab in enumerate(labels)
        },
    }
    if progress is not None:
        progress(3, 4)

    # 4. texture ------------------------------------------------------------------------------------------
    t0 = time.perf_counter()
    texture = template.texture
    if cfg.texture and template.uvs is not None and getattr(s0, "colors", None) is not None:
        from train.calibrate.texture import bake_texture, vertex_colors

        P0 = prepared[i0]
        cols, seen = vertex_colors(B0, P0[0], np.asarray(s0.colors, dtype=np.float64), P0[2], tri)
        size = (cfg.texture_size, cfg.texture_size)
        texture = torch.from_numpy(
            bake_texture(template.uvs.double().numpy(), tri, cols, size, observed=seen)
        )
        rep["texture"] = {"size": list(size), "vertices_observed": round(float(seen.mean()), 4)}
    else:
        rep["texture"] = {
            "size": None,
            "reason": "disabled, no UVs or no scan colours: template texture kept",
        }
    timings["texture_s"] = time.perf_counter() - t0
    if progress is not None:
        progress(4, 4)

    dtype = template.neutral.dtype
    identity = None
    if template.identity is not None:
        identity = torch.from_numpy(np.einsum("ab,kvb->kva", R, T64.identity.numpy())).to(dtype)  # type: ignore[union-attr]
    meta = {k: v for k, v in template.meta.items() if k != "source_file"}
    meta.update(
        {
            "name": f"user-of-{template.meta.get('name', 'template')}",
            "template": template.meta.get("name", ""),
            "calibration": {"scans": labels, "identity_coeffs": rep["identity"]["coeffs"]},
        }
    )
    user = dataclasses.replace(
        template,
        neutral=torch.from_numpy(B0).to(dtype),
        deltas=torch.from_numpy(eb.deltas).to(dtype),
        texture=texture,
        identity=identity,
        meta=meta,
    )
    # how far the user rig's rigid region sits from the template's; ``align_head_frame`` would
    # remove it, but on the demo's synthetic user that offset (0.3 deg, 1.1 mm) is the person's
    # own skull shape, and removing it raised the face error against the truth 0.74 -> 1.2 mm
    moved, R_h, _ = align_head_frame(user, template)
    rigid = template.regions.get("rigid", torch.ones(V, dtype=torch.bool))
    rep["head_frame"] = {
        "rotation_deg": round(
            float(torch.rad2deg(torch.arccos(((torch.trace(R_h) - 1) / 2).clamp(-1, 1)))), 4
        ),
        "rigid_region_mm": round(float((moved.neutral - user.neutral)[rigid].norm(dim=-1).mean()) * 1e3, 3),
    }
    rep["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    rep["weights_fit"] = W.tolist()
    return RigResult(user, rep)


def render_comparison(template: Rig, user: Rig, shapes: Sequence[str], out: str | Path) -> Path:
    """PNG: row 1 the template, row 2 the user rig; columns neutral then each shape at weight 1."""
    from PIL import Image, ImageDraw

    from torchface.render.offscreen import Renderer
    from torchface.render.sheet import framing

    names = [n for n in shapes if n in template.names]
    tile = (200, 240)
    K, pose = framing(template, tile)
    cols = 1 + len(names)
    sheet = Image.new("RGB", (cols * tile[0], 2 * (tile[1] + 16)), (24, 24, 28))
    draw = ImageDraw.Draw(sheet)
    with Renderer(K, background=(40, 40, 48)) as r:
        for row, (title, rig) in enumerate((("template", template), ("user", user))):
            for c, name in enumerate(["neutral", *names]):
                w = rig.zeros()
                if name != "neutral":
                    w[rig.index(name)] = 1.0
                img = r.render_rig(rig, w, pose).color
                x0, y0 = c * tile[0], row * (tile[1] + 16)
                if img is not None:
                    sheet.paste(Image.fromarray(img), (x0, y0 + 16))
                draw.text((x0 + 4, y0 + 2), f"{title}: {name}", fill=(230, 230, 230))
    with atomic_path(out) as tmp:
        sheet.save(tmp, format="PNG")
    return Path(out)


def aggregate(capture: Any, protocol: Any, template: Rig, cfg: RigConfig) -> tuple[list[Any], list[str], int]:
    """Fused scans of a capture -> (scans, problems, passes).

    The segments' frames are aligned by ICP against the template: with a face unlike the
    template's the poses are biased and the fusion blurs. With ``cfg.reaggregate`` the identity
    is fitted on the first neutral scan and the capture fused again against the template at that
    identity (the same model frame).
    """
    from train.calibrate.scan import aggregate_capture

    scans, problems = aggregate_capture(capture, protocol, template, progress=None)
    if not (cfg.reaggregate and template.identity is not None):
        return scans, problems, 1
    s0 = next((s for s in scans if s.label == protocol.names[0]), None)
    if s0 is None:
        return scans, problems, 1
    first = fit_identity(
        template.to(torch.float64),
        s0.points,
        s0.normals,
        _confidence(s0.confidence, len(s0.points)),
        dataclasses.replace(cfg.identity, rigid=False),
    )
    closer = template.with_identity(torch.from_numpy(first.coeffs))
    scans, problems = aggregate_capture(capture, protocol, closer, progress=None)
    return scans, problems, 2


def run(cfg: RigConfig, progress: Progress | None = None) -> RigResult:
    """The calibration stage: ``cfg.capture`` + ``cfg.template`` -> ``cfg.out`` (+ report, picture)."""
    from torchface.calibration.protocol import load_protocol
    from torchface.models import open_rig

    for key in ("capture", "template", "out"):
        if not getattr(cfg, key):
            raise RigConfigError(f"config key {key!r}: required (e.g. --{key})")
    t_all = time.perf_counter()
    template = open_rig(str(cfg.template))
    protocol = load_protocol(cfg.protocol)
    t0 = time.perf_counter()
    scans, problems, passes = aggregate(cfg.capture, protocol, template, cfg)
    t_agg = time.perf_counter() - t0
    for p in problems:
        log.warning("capture: %s", p)
    have = {sc.label for sc in scans}
    usable = len(have - {protocol.names[0]})
    if usable < cfg.min_expressions:
        missing = [n for n in protocol.names if n not in have]
        raise TorchfaceError(
            f"{cfg.capture}: only {usable} usable expression segments (min_expressions: "
            f"{cfg.min_expressions}); missing or failed: {', '.join(missing)}. Is it a capture of "
            f"this protocol ({protocol.source})?"
        )
    G = protocol.weights_for(template.names)
    generic = {name: G[i] for i, name in enumerate(protocol.names)}
    res = build_user_rig(template, scans, generic, cfg, neutral=protocol.names[0], progress=progress)
    out = Path(str(cfg.out))
    save_rig(res.rig, out)
    embedding = None
    if cfg.landmarks:
        from train.embed import write_beside

        embedding = write_beside(res.rig, out)
    report_path = Path(cfg.report) if cfg.report else out.with_suffix(".report.json")
    picture = report_path.with_suffix(".png")
    picture_path: Path | None = None
    try:
        picture_path = render_comparison(template, res.rig, cfg.picture_shapes, picture)
    except ImportError as e:  # no renderer installed: the rig and the report still count
        log.warning("no picture: %s", e)
    rep = dict(res.report)
    rep["timings_s"] = {"aggregate_s": round(t_agg, 3), **rep["timings_s"]}
    rep["timings_s"]["total_s"] = round(time.perf_counter() - t_all, 3)
    rep.update(
        {
            "capture": str(cfg.capture),
            "template_path": str(cfg.template),
            "rig": str(out),
            "picture": None if picture_path is None else str(picture_path),
            "landmark_embedding": embedding,
            "problems": problems,
            "aggregate_passes": passes,
            "aggregate": {
                s.label: {
                    "frames_used": s.frames_used,
                    "frames_total": s.frames_total,
                    "alignment_rms_mm": round(float(s.alignment_rms_m) * 1e3, 4),
                }
                for s in scans
            },
            "config": dataclasses.asdict(cfg),
        }
    )
    atomic_write_text(report_path, json.dumps(rep, indent=2, default=str))
    log.info("wrote %s and %s", out, report_path)
    return RigResult(res.rig, rep, out, report_path, picture_path)
