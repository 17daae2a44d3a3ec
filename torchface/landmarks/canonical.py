"""MediaPipe's canonical face (the bundle's 468-vertex face geometry), as a check on an embedding.

The bundle's ``geometry_pipeline_metadata_landmarks.binarypb`` is a protobuf message (MediaPipe's
``GeometryPipelineMetadata``): field 1 the canonical mesh (1 vertex type, 2 primitive type,
3 the vertex buffer: 5 floats per vertex, x y z u v, 4 the triangle index buffer), field 2 the
Procrustes landmark basis, field 3 the input source. ``canonical_face`` reads the vertex
positions with a minimal decoder of the protobuf wire format (no protobuf dependency); they are
in centimetres with y up, z out of the face and +x towards the subject's left (landmark 263,
the subject's left outer eye corner, is at x > 0), the rig's model frame.

``canonical_residuals``: the embedding's points on a rig's neutral against the canonical face
after the best similarity transform (Umeyama), per landmark. Not how embeddings are made (see
``torchface.landmarks.embedding``): an independent check that the embedding has the face's
layout (a swapped side or a landmark on the wrong feature stands out by centimetres), and a
measure of how the rig's proportions differ from the canonical face's.
"""

from __future__ import annotations

import os
import struct

import numpy as np

from torchface.landmarks.bundle import BundleError, find_bundle, read_members
from torchface.landmarks.types import LandmarkEmbedding

GEOMETRY_MEMBER = "geometry_pipeline_metadata_landmarks.binarypb"
CANONICAL_COUNT = 468
CM_TO_M = 0.01


def _varint(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(b):
            raise ValueError("truncated varint")
        c = b[i]
        i += 1
        value |= (c & 0x7F) << shift
        shift += 7
        if c < 0x80:
            return value, i


def _fields(b: bytes) -> list[tuple[int, int, object]]:
    """(field number, wire type, value) of one protobuf message: varints as int, length-delimited
    as bytes, 32-bit as float (the only kinds this file uses)."""
    out: list[tuple[int, int, object]] = []
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        number, wire = key >> 3, key & 7
        value: object
        if wire == 0:
            value, i = _varint(b, i)
        elif wire == 2:
            n, i = _varint(b, i)
            value, i = b[i : i + n], i + n
        elif wire == 5:
            value, i = struct.unpack_from("<f", b, i)[0], i + 4
        elif wire == 1:
            value, i = b[i : i + 8], i + 8
        else:
            raise ValueError(f"wire type {wire}")
        out.append((number, wire, value))
    return out


def parse_canonical(data: bytes, source: str = GEOMETRY_MEMBER) -> np.ndarray:
    """(468, 3) vertex positions in metres from the geometry metadata's bytes."""
    try:
        mesh = next(v for f, w, v in _fields(data) if f == 1 and isinstance(v, bytes))
        buf: list[float] = []
        for f, _, v in _fields(mesh):
            if f == 3 and isinstance(v, float):
                buf.append(v)
            elif f == 3 and isinstance(v, bytes):  # a packed vertex buffer
                buf.extend(struct.unpack(f"<{len(v) // 4}f", v))
    except (StopIteration, ValueError, struct.error) as e:
        raise BundleError(f"{source}: not MediaPipe's face geometry metadata ({e})") from e
    if len(buf) != CANONICAL_COUNT * 5:
        raise BundleError(f"{source}: {len(buf)} vertex floats, expected {CANONICAL_COUNT} x 5")
    return np.asarray(buf, dtype=np.float64).reshape(CANONICAL_COUNT, 5)[:, :3] * CM_TO_M


def canonical_face(path: str | os.PathLike[str] | None = None) -> np.ndarray:
    """(468, 3) MediaPipe's canonical face in metres (the bundle at ``path``; None: the project's)."""
    bundle = find_bundle(path)
    data = read_members(bundle, (GEOMETRY_MEMBER,))[GEOMETRY_MEMBER]
    return parse_canonical(data, f"{bundle}:{GEOMETRY_MEMBER}")


def similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama's least-squares similarity ``dst ~ s R src + t`` of (N, 3) point pairs (no
    reflection) -> (s, R (3, 3), t (3,))."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(U @ Vt)))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a**2).sum(axis=1).mean())
    return s, R, mu_d - s * R @ mu_s


def fitted_canonical(
    emb: LandmarkEmbedding, vertices: np.ndarray, canonical: np.ndarray, use: np.ndarray | None = None
) -> np.ndarray:
    """(468, 3) the canonical face moved by the similarity that best fits it to the embedded
    points on ``vertices`` (``use``: as ``canonical_residuals``)."""
    P = emb.points(vertices)
    face = emb.ids < CANONICAL_COUNT
    if use is None:
        use = face.copy()
        for g in ("contour", "unstable"):
            if g in emb.groups:
                use[emb.groups[g]] = False
    use = use & face
    s, R, t = similarity(canonical[emb.ids[use]], P[use])
    return np.asarray(canonical @ (s * R).T + t)


def canonical_residuals(
    emb: LandmarkEmbedding, vertices: np.ndarray, canonical: np.ndarray, use: np.ndarray | None = None
) -> np.ndarray:
    """(K,) distance (metres) of each embedded point on ``vertices`` (V, 3) from the canonical
    face fitted to them by a similarity (NaN for the irises, which the canonical face lacks).

    use: (K,) bool, the points the similarity is fitted to (default: every face-mesh point
    outside the ``contour`` and ``unstable`` groups).
    """
    P = emb.points(vertices)
    face = emb.ids < CANONICAL_COUNT
    fitted = fitted_canonical(emb, vertices, canonical, use)
    out = np.full(len(emb.ids), np.nan)
    out[face] = np.linalg.norm(fitted[emb.ids[face]] - P[face], axis=1)
    return out
