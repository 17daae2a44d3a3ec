"""The dressed person around a face render: geometry where the render is empty, real-frame artefacts."""

from __future__ import annotations

import numpy as np
import pytest

from tests._faces import head_pose, make_face_rig, small_intrinsics
from torchface.errors import ShapeError, TorchfaceError
from torchface.geometry.transforms import Rigid
from torchface.render.offscreen import import_pyrender
from torchface.synth.noise import KinectNoise
from torchface.synth.person import PersonConfig, dress, occlude

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)

QUIET = KinectNoise(
    axial=False,
    quantise=False,
    lateral_px=0.0,
    shadows=False,
    dropout=0.0,
    grazing_start_deg=89.0,
    grazing_end_deg=90.0,
)


@pytest.fixture(scope="module")
def render() -> tuple:
    from torchface.render.offscreen import Renderer

    rig = make_face_rig()
    K = small_intrinsics()
    pose = head_pose(0.0, 0.0, 0.0, (0.0, 0.0, 0.9))
    with Renderer(K) as r:
        img = r.render_rig(rig, None, Rigid(pose.rotation.float(), pose.translation.float()), depth_only=True)
    return rig, K, pose, np.array(img.depth)


def test_the_face_is_kept_and_the_body_is_below_and_behind_it(render: tuple) -> None:
    rig, K, pose, face = render
    clean = PersonConfig(hair_holes=0, eye_holes=0, flying=0, correlated_scale=0)
    d = dress(rig, pose, face, None, K, np.random.default_rng(0), clean, QUIET)
    on = face > 0
    np.testing.assert_allclose(d.depth[on], face[on], atol=1e-6)  # the rig stays the only surface there
    assert d.face.sum() == on.sum() and not (d.skull & on).any() and not (d.body & on).any()
    rows_face = np.flatnonzero(on.any(1))
    rows_body = np.flatnonzero(d.body.any(1))
    assert rows_body.max() == K.height - 1 and np.median(rows_body) > rows_face.max()
    assert np.median(d.depth[d.body]) > np.median(face[on])  # the torso behind the face
    # the skull widens the head beyond the face mask, by less than a head
    cols = np.flatnonzero((d.skull | on).any(0))
    width_m = (cols[-1] - cols[0] + 1) * 0.9 / K.fx
    assert 0.15 < width_m < 0.22


def test_the_artefacts_of_real_frames(render: tuple) -> None:
    rig, K, pose, face = render
    cfg = PersonConfig(hair_holes=0.7, eye_holes=1.0, flying=1.0, correlated_scale=0)
    d = dress(rig, pose, face, None, K, np.random.default_rng(1), cfg, QUIET)
    top = d.skull.copy()
    top[int(d.head_centre[1] / d.head_centre[2] * K.fy + K.cy) - 5 :] = False  # the skull's upper part
    assert 0.4 < float((d.depth[top] == 0).mean()) < 0.95  # hair: mostly holes
    eyes = np.zeros_like(d.face)
    for name in ("eye_left", "eye_right"):
        p = pose.apply(rig.neutral[rig.regions[name]].double()).numpy()
        eyes[
            np.rint(p[:, 1] / p[:, 2] * K.fy + K.cy).astype(int),
            np.rint(p[:, 0] / p[:, 2] * K.fx + K.cx).astype(int),
        ] = True
    assert float((d.depth[eyes] == 0).mean()) > 0.8
    # flying pixels: depths between the face and the wall, which the clean composite has none of
    clean = dress(
        rig,
        pose,
        face,
        None,
        K,
        np.random.default_rng(1),
        PersonConfig(hair_holes=0, eye_holes=0, flying=0, correlated_scale=0),
        QUIET,
    )
    gap = lambda z: int(((z > 1.25) & (z < 1.75)).sum())  # noqa: E731 -- between the body and the wall
    assert gap(d.depth) > gap(clean.depth) + 20


def test_the_correlated_error_is_smooth(render: tuple) -> None:
    rig, K, pose, face = render
    cfg = PersonConfig(hair_holes=0, eye_holes=0, flying=0, correlated_scale=3.0)
    base = dress(
        rig,
        pose,
        face,
        None,
        K,
        np.random.default_rng(2),
        PersonConfig(hair_holes=0, eye_holes=0, flying=0, correlated_scale=0),
        QUIET,
    )
    d = dress(rig, pose, face, None, K, np.random.default_rng(2), cfg, QUIET)
    e = (d.depth - base.depth)[40:80, 10:60]  # on the wall
    assert e.std() > 0.005
    # neighbours share most of the error: correlation over a few pixels, not per pixel
    assert np.corrcoef(e[:, :-1].ravel(), e[:, 1:].ravel())[0, 1] > 0.8


def test_occlude_puts_a_box_in_front() -> None:
    K = small_intrinsics()
    z = np.full((K.height, K.width), 1.0, np.float32)
    c = np.zeros((K.height, K.width, 3), np.uint8)
    d, col = occlude(z, c, K, np.array([0.0, 0.0, 1.0]))
    assert (
        np.isclose(d[K.height // 2, K.width // 2], 0.75)
        and d[0, 0] == 1.0
        and col[K.height // 2, K.width // 2].any()
    )
    with pytest.raises(TorchfaceError, match="behind the camera"):
        occlude(z, c, K, np.array([0.0, 0.0, 0.2]))


def test_bad_settings_and_shapes_are_refused(render: tuple) -> None:
    rig, K, pose, face = render
    with pytest.raises(TorchfaceError, match="hair_holes"):
        PersonConfig(hair_holes=1.5)
    with pytest.raises(TorchfaceError, match="neck_top_m"):
        PersonConfig(neck_top_m=0.3, neck_bottom_m=0.1)
    with pytest.raises(ShapeError, match=r"face_depth: expected \(240, 320\)"):
        dress(rig, pose, face[:100], None, K, np.random.default_rng(0))
