"""Landmark embeddings: exact back-projection, fusion, storage, lookup, the project's own files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._landmarks import VIEWS, K, ProjectingDetector, dome_rig, random_surface_points, view_images
from tests._shared import shared_data
from torchface.landmarks import embedding as E
from torchface.landmarks.groups import GROUP_NAMES, PAIRED, group_ids, groups_for
from torchface.landmarks.surface import closest_points, raycast
from torchface.landmarks.types import LANDMARK_COUNT, LandmarkEmbedding, Landmarks
from torchface.models.rig import Rig


@pytest.fixture(scope="module")
def dome() -> Rig:
    return dome_rig()


@pytest.fixture(scope="module")
def truth(dome: Rig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tri, bary = random_surface_points(dome, LANDMARK_COUNT)
    F = dome.triangles.numpy()
    V = dome.neutral.numpy()
    return F[tri], bary, np.einsum("kj,kjc->kc", bary, V[F[tri]])


@pytest.fixture(scope="module")
def made(dome: Rig, truth: tuple[np.ndarray, np.ndarray, np.ndarray]) -> E.MadeEmbedding:
    det = ProjectingDetector(dome, truth[2], VIEWS)
    return E.make_embedding(dome, det, VIEWS, images=view_images(len(VIEWS)))


# ------------------------------------------------------------------------- making
def test_back_projection_recovers_the_surface_points(
    made: E.MadeEmbedding, dome: Rig, truth: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    tri, bary, pts = truth
    emb = made.embedding
    # no eyeballs: the irises have no surface and are left out; every face-mesh landmark stays
    assert list(emb.ids) == list(range(468))
    np.testing.assert_allclose(emb.points(dome.neutral.numpy()), pts[:468], atol=1e-9)
    np.testing.assert_array_equal(emb.vertices, tri[:468])
    np.testing.assert_allclose(emb.weights, bary[:468], atol=1e-6)
    np.testing.assert_allclose(emb.weights.sum(axis=1), 1.0, atol=1e-12)
    assert np.nanmax(made.spread_mm) < 1e-5  # every view agrees
    assert (made.views_used == len(VIEWS)).all()
    assert "unstable" not in emb.groups


def test_a_view_that_disagrees_is_outvoted_and_flagged(
    dome: Rig, truth: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    pts = truth[2]
    det = ProjectingDetector(dome, pts, VIEWS)
    calls = {"n": 0}

    def slipping(rgb: np.ndarray) -> Landmarks | None:
        lm = det(rgb)
        assert lm is not None
        calls["n"] += 1
        if calls["n"] <= 2:  # two of four views put landmark 5 ten pixels to the right
            p = lm.points.copy()
            p[5, 0] += 10.0
            return Landmarks(p, lm.confidence, 1.0)
        return lm

    m = E.make_embedding(dome, slipping, VIEWS, images=view_images(len(VIEWS)))
    k = int(np.flatnonzero(m.embedding.ids == 5)[0])
    assert m.spread_mm[k] > E.UNSTABLE_MM
    assert k in m.embedding.groups["unstable"]
    others = np.delete(np.arange(len(m.embedding.ids)), k)
    assert m.spread_mm[others].max() < 1e-5


def test_points_without_confidence_are_not_used(
    dome: Rig, truth: tuple[np.ndarray, np.ndarray, np.ndarray]
) -> None:
    det = ProjectingDetector(dome, truth[2], VIEWS)

    def half_blind(rgb: np.ndarray) -> Landmarks | None:
        lm = det(rgb)
        assert lm is not None
        conf = lm.confidence.copy()
        p = lm.points.copy()
        if int(rgb[0, 0, 0]) < 3:  # three of four views have no pixels for landmark 7
            conf[7], p[7] = 0.0, (1e4, 1e4)
        return Landmarks(p, conf, 1.0)

    m = E.make_embedding(dome, half_blind, VIEWS, images=view_images(len(VIEWS)))
    assert 7 not in m.embedding.ids.tolist()  # one view is fewer than min_views = 2
    assert len(m.embedding.ids) == 467


def test_too_few_faces_is_an_error(dome: Rig) -> None:
    with pytest.raises(E.EmbeddingError, match="found a face in 0 of 4"):
        E.make_embedding(dome, lambda rgb: None, VIEWS, images=view_images(len(VIEWS)))


def test_a_ray_through_an_opening_takes_the_nearest_edge() -> None:
    rig = dome_rig(hole=True)
    n = 24
    V = rig.neutral.numpy()
    F = rig.triangles.numpy()
    R, t = E.view_pose(E.View(0.0), E.face_centre(rig))
    # the slit lies between vertex rows n//2 and n//2 + 1: aim between two of their vertices,
    # nearer the upper row's
    a, b = V[(n // 2) * n + 10], V[(n // 2 + 1) * n + 10]
    p = 0.6 * a + 0.4 * b
    cam = p @ R.T + t
    px = (cam[:2] / cam[2] * [K.fx, K.fy] + [K.cx, K.cy])[None]
    Km = K.K(torch.float64).numpy()
    pts, hit = E.back_project(px, Km, R, t, V, F)
    assert hit[0] == -1 and np.isnan(pts).all()  # the ray passes through the slit
    edge = E.nearest_edge_points(px, Km, R, t, V, F)
    np.testing.assert_allclose(edge[0], a, atol=1e-12)


# ------------------------------------------------------------------ mesh queries
def test_raycast_against_trimesh(dome: Rig) -> None:
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("rtree")
    R, t = E.view_pose(E.View(15.0, 5.0), E.face_centre(dome))
    cam = dome.neutral.numpy() @ R.T + t
    F = dome.triangles.numpy()
    rng = np.random.default_rng(1)
    px = rng.uniform([250, 170], [390, 310], size=(60, 2))
    ours = raycast(px, K.K(torch.float64).numpy(), cam, F)
    dirs = np.c_[(px - [K.cx, K.cy]) / [K.fx, K.fy], np.ones(len(px))]
    mesh = trimesh.Trimesh(cam, F, process=False)
    loc, ray, tri = mesh.ray.intersects_location(np.zeros_like(dirs), dirs, multiple_hits=True)
    for i in range(len(px)):
        hits = loc[ray == i]
        if not len(hits):
            assert ours.triangle[i] == -1
            continue
        first = hits[np.argmin(hits[:, 2])]
        np.testing.assert_allclose(ours.point[i], first, atol=1e-9)
        assert ours.distance[i] == pytest.approx(first[2], abs=1e-9)


def test_closest_points_against_trimesh(dome: Rig) -> None:
    trimesh = pytest.importorskip("trimesh")
    pytest.importorskip("rtree")
    V, F = dome.neutral.numpy(), dome.triangles.numpy()
    rng = np.random.default_rng(2)
    q = rng.uniform([-0.1, -0.12, -0.02], [0.1, 0.12, 0.06], size=(80, 3))  # off the border too
    ours = closest_points(q, V, F)
    ref, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, F, process=False), q)
    # trimesh's search is within a tolerance (it returned points up to 0.1 um further here): ours
    # is never further, and agrees within 1 um (the points themselves may differ where two are
    # equally near, off the dome's rim)
    assert (ours.distance <= dist + 1e-12).all()
    np.testing.assert_allclose(ours.distance, dist, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ours.point - q, axis=1), ours.distance, atol=1e-12)
    unique = np.linalg.norm(ref - ours.point, axis=1) < 1e-5
    assert unique.mean() > 0.9
    again = np.einsum("nj,njc->nc", ours.bary, V[F[ours.triangle]])
    np.testing.assert_allclose(again, ours.point, atol=1e-12)


# ----------------------------------------------------------------------- points()
def test_points_against_a_naive_loop() -> None:
    rng = np.random.default_rng(3)
    Kn, Vn = 17, 40
    w = rng.uniform(size=(Kn, 3))
    emb = LandmarkEmbedding(
        ids=np.arange(Kn), vertices=rng.integers(0, Vn, size=(Kn, 3)), weights=w / w.sum(1, keepdims=True)
    )
    X = rng.normal(size=(2, 3, Vn, 3))
    naive = np.zeros((2, 3, Kn, 3))
    for b in np.ndindex(2, 3):
        for k in range(Kn):
            for j in range(3):
                naive[b][k] += emb.weights[k, j] * X[b][emb.vertices[k, j]]
    np.testing.assert_allclose(emb.points(X), naive, atol=1e-12)


# ------------------------------------------------------------------------- groups
def test_groups_are_disjoint_where_they_should_be_and_paired() -> None:
    seen: dict[int, str] = {}
    for name in GROUP_NAMES:
        ids = group_ids(name)
        assert ((ids >= 0) & (ids < LANDMARK_COUNT)).all() and len(set(ids.tolist())) == len(ids)
        if name.startswith(("eyelid", "iris", "brow")):
            for i in ids.tolist():
                assert i not in seen, (name, i, seen.get(i))
                seen[i] = name
    for left, right in PAIRED.items():
        assert len(group_ids(left)) == len(group_ids(right))
    pos = groups_for(np.array([263, 33, 1]))
    assert pos["eye_corners"].tolist() == [1, 0] and pos["nose_tip"].tolist() == [2]
    assert "lips_outer" not in pos


# ------------------------------------------------------------------------ storage
def test_round_trip(made: E.MadeEmbedding, dome: Rig, tmp_path) -> None:
    p = E.save_embedding(made, tmp_path / "e.npz")
    back = E.load_embedding(p, dome)
    for f in ("ids", "vertices", "weights"):
        np.testing.assert_array_equal(getattr(back.embedding, f), getattr(made.embedding, f))
    assert back.embedding.groups.keys() == made.embedding.groups.keys()
    for g in made.embedding.groups:
        np.testing.assert_array_equal(back.embedding.groups[g], made.embedding.groups[g])
    np.testing.assert_array_equal(back.neutral_points, made.neutral_points)
    assert back.meta["rig_hash"] == E.rig_hash(dome)


def _rewrite(src, dst, **changes) -> None:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    np.savez(dst, **arrays)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ("vertex_out_of_range", "field 'vertices': index 10000 outside the rig's 576 vertices"),
        ("weights_sum", "member 'weights': barycentric weights of row 3 sum to 0.9"),
        ("another_rig", "field 'neutral_points'.*made for another rig"),
        ("format", "member 'format': not a landmark embedding"),
        ("missing_ids", "lacks the field 'ids'"),
        ("group_range", "member 'group/nose_tip': positions must lie in"),
        ("duplicate_ids", "member 'ids': landmark ids must be distinct"),
    ],
)
def test_bad_files_name_the_file_and_field(
    made: E.MadeEmbedding, dome: Rig, tmp_path, change, message
) -> None:
    good = E.save_embedding(made, tmp_path / "good.npz")
    bad = tmp_path / "bad.npz"
    rig = dome
    with np.load(good) as z:
        vertices, weights, ids = z["vertices"].copy(), z["weights"].copy(), z["ids"].copy()
    if change == "vertex_out_of_range":
        vertices[2, 1] = 10000
        _rewrite(good, bad, vertices=vertices)
    elif change == "weights_sum":
        weights[3] *= 0.9
        _rewrite(good, bad, weights=weights)
    elif change == "another_rig":
        _rewrite(good, bad)
        moved = dome.neutral.clone()
        moved[:, 2] += 0.005 * moved[:, 0] / 0.08  # a slightly different face, same topology
        rig = Rig(moved, dome.deltas, dome.triangles, dome.names, dome.regions, meta={"name": "other"})
    elif change == "format":
        _rewrite(good, bad, format=np.array("torchface-rig"))
    elif change == "missing_ids":
        _rewrite(good, bad, ids=None)
    elif change == "group_range":
        _rewrite(good, bad, **{"group/nose_tip": np.array([0, 9999])})
    elif change == "duplicate_ids":
        ids[1] = ids[0]
        _rewrite(good, bad, ids=ids)
    with pytest.raises(E.EmbeddingError, match=message) as info:
        E.load_embedding(bad, rig)
    assert str(bad) in str(info.value)


def test_not_an_npz_is_an_error(tmp_path) -> None:
    p = tmp_path / "junk.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(E.EmbeddingError, match="junk.npz"):
        E.load_embedding(p)


# ------------------------------------------------------------------------- lookup
def test_embedding_for_makes_once_then_caches(
    dome: Rig, truth: tuple[np.ndarray, np.ndarray, np.ndarray], tmp_path, monkeypatch
) -> None:
    monkeypatch.setenv("TORCHFACE_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(E, "DEFAULT_VIEWS", VIEWS)
    monkeypatch.setattr(E, "render_views", lambda rig, views, *a: view_images(len(views)))
    det = ProjectingDetector(dome, truth[2], VIEWS)
    first = E.embedding_for(dome, det)
    assert det.calls == len(VIEWS)
    assert (tmp_path / "cache" / "landmark-embeddings" / f"{E.rig_hash(dome)}.npz").is_file()
    again = E.embedding_for(dome, det)
    assert det.calls == len(VIEWS)  # from the cache, no detection
    np.testing.assert_array_equal(again.vertices, first.vertices)


def test_embedding_for_stored_only(dome: Rig, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("TORCHFACE_CACHE_DIR", str(tmp_path / "empty"))
    with pytest.raises(E.EmbeddingError, match="no stored landmark embedding"):
        E.embedding_for(dome, make=False)


def test_embedding_for_prefers_the_file_beside_the_rig(made: E.MadeEmbedding, dome: Rig, tmp_path) -> None:
    rig_path = tmp_path / "user.npz"
    rig = Rig(
        dome.neutral,
        dome.deltas,
        dome.triangles,
        dome.names,
        dome.regions,
        meta={"source_file": str(rig_path)},
    )
    E.save_embedding(made, E.beside_path(rig_path))
    assert E.beside_path(rig_path).name == "user.landmarks.npz"

    def no_detector(rgb: np.ndarray) -> Landmarks | None:
        raise AssertionError("nothing should be detected: the embedding is stored")

    got = E.embedding_for(rig, no_detector)
    np.testing.assert_array_equal(got.vertices, made.embedding.vertices)
    # a damaged file beside the rig is an error naming it, not silently remade
    E.beside_path(rig_path).write_bytes(b"junk")
    with pytest.raises(E.EmbeddingError, match="user.landmarks.npz"):
        E.embedding_for(rig, no_detector)


# ---------------------------------------------------------------- project's rigs
MM = 1e-3


def _no_detector(rgb: np.ndarray) -> Landmarks | None:
    raise AssertionError("the project's rigs have stored embeddings")


def _mean_x(emb: LandmarkEmbedding, V: np.ndarray, group: str) -> float:
    return float(emb.points(V)[emb.groups[group], 0].mean())


def test_default_rig_embedding_is_stored_and_sided() -> None:
    from torchface.models.default_rig import default_rig

    rig = default_rig()
    emb = E.embedding_for(rig, _no_detector)
    V = rig.neutral.double().numpy()
    for left, right in PAIRED.items():
        assert _mean_x(emb, V, left) > 0.01 > -0.01 > _mean_x(emb, V, right), left
    # the default rig's eye openings are smaller than a person's and its inner corners sit
    # deep beside the nose: MediaPipe's corners land up to ~5 mm beside the rig's own corner
    # vertices in the frontal image plane (x, y), and on the nose's side wall up to 1 cm in front
    # of them (all views agree: spread ~2 mm), never nearer the other eye's
    lm = rig.landmarks
    corners = {263: "eye_outer_left", 362: "eye_inner_left", 33: "eye_outer_right", 133: "eye_inner_right"}
    for mp_id, name in corners.items():
        k = int(np.flatnonzero(emb.ids == mp_id)[0])
        p = emb.points(V)[k]
        other = name.replace("left", "RIGHT").replace("right", "left").replace("RIGHT", "right")
        assert np.linalg.norm((p - V[lm[name]])[:2]) < 6 * MM, name
        assert np.linalg.norm(p - V[lm[name]]) < np.linalg.norm(p - V[lm[other]]), name


def _lids_follow_the_blink(rig: Rig, blink_left: str) -> None:
    """The embedded upper-lid landmarks sit on the lid margin: the middle ones move with the rig's
    own left blink by most of its largest travel; the right lid's do not move at all."""
    emb = E.embedding_for(rig, _no_detector, make=False)
    w = rig.zeros()
    w[rig.index(blink_left)] = 1.0
    X0, X1 = rig.neutral.double().numpy(), rig.evaluate(w).double().numpy()
    moved = np.linalg.norm(emb.points(X1) - emb.points(X0), axis=1)
    travel = float(np.linalg.norm(X1 - X0, axis=1).max())
    upper = moved[emb.groups["eyelid_upper_left"]]
    assert upper[2:5].min() > 0.65 * travel, (upper, travel)
    assert moved[emb.groups["eyelid_lower_left"]].max() < upper.max()
    for g in ("eyelid_upper_right", "eyelid_lower_right", "brow_right"):
        assert moved[emb.groups[g]].max() < 1e-4, g


def test_default_rig_lids_follow_its_blink() -> None:
    from torchface.models.default_rig import default_rig

    _lids_follow_the_blink(default_rig(), "eyeBlinkLeft")


def test_ict_lids_follow_its_blink(ict_face: Rig) -> None:
    _lids_follow_the_blink(ict_face, "eyeBlink_L")


@pytest.fixture(scope="module")
def ict_face() -> Rig:
    from torchface.io.ict import import_ict

    return import_ict(shared_data("ict-facekit"), max_identity_modes=0)


@pytest.mark.parametrize(
    ("mp_id", "kit"),
    [(263, "eye_outer_left"), (362, "eye_inner_left"), (33, "eye_outer_right"), (133, "eye_inner_right")],
)
def test_ict_eye_corners_lie_on_the_kits_own(ict_face: Rig, mp_id: int, kit: str) -> None:
    emb = E.embedding_for(ict_face, _no_detector)
    V = ict_face.neutral.double().numpy()
    k = int(np.flatnonzero(emb.ids == mp_id)[0])
    assert np.linalg.norm(emb.points(V)[k] - V[ict_face.landmarks[kit]]) < 4 * MM


def test_ict_lids_lie_near_the_kits_eye_contour_and_left_is_left(ict_face: Rig) -> None:
    emb = E.embedding_for(ict_face, _no_detector)
    V = ict_face.neutral.double().numpy()
    P = emb.points(V)
    # Multi-PIE 42-47: the subject's left eye contour; 36-41: the right
    for side, rng in (("left", range(42, 48)), ("right", range(36, 42))):
        contour = V[[ict_face.landmarks[f"mp68_{i:02d}"] for i in rng]]
        for lid in ("upper", "lower"):
            pts = P[emb.groups[f"eyelid_{lid}_{side}"]]
            d = np.linalg.norm(pts[:, None] - contour[None], axis=2).min(axis=1)
            assert np.median(d) < 4 * MM, (side, lid, d)
    for left, right in PAIRED.items():
        if left in emb.groups:
            assert _mean_x(emb, V, left) > 0.01 > -0.01 > _mean_x(emb, V, right), left
    assert "iris_left" not in emb.groups  # the face part has no eyeballs


# ------------------------------------------------------------ the canonical face
@pytest.fixture(scope="module")
def canonical() -> np.ndarray:
    from torchface.landmarks.canonical import canonical_face

    return canonical_face(shared_data("mediapipe", "face_landmarker.task"))


def test_canonical_face_is_in_the_rig_frame(canonical: np.ndarray) -> None:
    assert canonical.shape == (468, 3)
    assert canonical[263, 0] > 0.03 and canonical[33, 0] < -0.03  # the subject's left is +x
    assert canonical[1, 2] > canonical[263, 2]  # the nose tip is in front (+z)
    extent = canonical.max(axis=0) - canonical.min(axis=0)
    assert 0.12 < extent[0] < 0.2 and 0.12 < extent[1] < 0.22  # a face, in metres


def test_canonical_similarity_recovers_a_known_transform(canonical: np.ndarray) -> None:
    from torchface.geometry.transforms import rodrigues
    from torchface.landmarks.canonical import similarity

    R = rodrigues(np.array([0.2, -0.4, 0.1]))
    dst = 1.3 * canonical @ R.T + [0.01, -0.02, 0.5]
    s, R2, t = similarity(canonical, dst)
    assert s == pytest.approx(1.3, abs=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t, [0.01, -0.02, 0.5], atol=1e-9)


def test_ict_embedding_has_the_canonical_layout_and_a_mirrored_one_not(
    ict_face: Rig, canonical: np.ndarray
) -> None:
    """A check independent of how the embedding is made: after a similarity, the embedded points
    lie within a few mm of MediaPipe's canonical face; with left and right swapped, centimetres."""
    from scipy.spatial import cKDTree

    from torchface.landmarks.canonical import canonical_residuals

    emb = E.embedding_for(ict_face, _no_detector, make=False)
    V = ict_face.neutral.double().numpy()
    r = canonical_residuals(emb, V, canonical)
    assert np.nanmedian(r) < 4 * MM
    # the canonical face's own mirror map: vertex i <-> the vertex nearest (-x, y, z)
    _, mirror = cKDTree(canonical).query(canonical * [-1.0, 1.0, 1.0])
    face = emb.ids < 468
    swapped = LandmarkEmbedding(mirror[emb.ids[face]], emb.vertices[face], emb.weights[face], {})
    r_swapped = canonical_residuals(swapped, V, canonical)
    eyes = np.isin(swapped.ids, np.concatenate([group_ids(g) for g in PAIRED if not g.startswith("iris")]))
    assert np.median(r_swapped[eyes]) > 15 * MM


def test_drawn_mesh_appearance(dome: Rig, ict_face: Rig) -> None:
    plain = E.drawn_mesh(dome)
    assert plain.appearance == "plain" and len(plain.vertices) == dome.num_vertices
    # ICT's face part has no texture but names its Multi-PIE landmarks: the synthetic takes'
    # look, with eyeballs and a mouth interior added behind its openings
    look = E.drawn_mesh(ict_face)
    assert look.appearance == "procedural" and len(look.vertices) > ict_face.num_vertices
    assert look.colours is not None and len(look.colours) == len(look.vertices)
    np.testing.assert_array_equal(look.vertices[: ict_face.num_vertices], ict_face.neutral.double().numpy())
