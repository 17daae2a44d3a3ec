"""The procedural appearance: painted where the rig's regions are, eyes that open and close."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._shared import shared_data
from torchface.geometry.camera import Intrinsics, project
from torchface.geometry.transforms import Rigid, look_at_head
from torchface.models.names import ARKIT52
from torchface.models.rig import Rig
from torchface.render.offscreen import Renderer, import_pyrender
from torchface.synth.appearance import (
    Appearance,
    AppearanceError,
    FaceLook,
    gaze_directions,
    person_appearance,
    procedural_look,
)
from torchface.synth.sequence import SynthConfig, SynthError, synthesize

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"the appearance renders: needs the 'render' extra ({e})", allow_module_level=True)


@pytest.fixture(scope="module")
def ict() -> Rig:
    from torchface.io.ict import import_ict

    return import_ict(shared_data("ict-facekit"), max_identity_modes=0)


@pytest.fixture(scope="module")
def look(ict: Rig) -> FaceLook:
    return procedural_look(ict)


@pytest.fixture(scope="module")
def renderer():
    with Renderer(Intrinsics.kinect_v1()) as r:
        yield r


def luminance(c: np.ndarray) -> np.ndarray:
    return c.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


@pytest.mark.parametrize(
    ("painted", "regions"), [("lips", ("mouth",)), ("brows", ("brow_left", "brow_right")),
                             ("lashes", ("eye_left", "eye_right"))],
)  # fmt: skip
def test_painted_regions_lie_in_the_rig_masks(ict: Rig, look: FaceLook, painted: str, regions) -> None:
    w = look.regions[painted]
    on = w > 0.5
    inside = np.zeros(ict.num_vertices, bool)
    for r in regions:
        inside |= ict.regions[r].numpy()
    assert on.sum() >= 20
    assert inside[on].all(), f"{(~inside[on]).sum()} {painted} vertices outside {regions}"
    # both sides of the face have it
    x = ict.neutral[:, 0].numpy()
    assert (on & (x > 0)).sum() >= 5 and (on & (x < 0)).sum() >= 5


def test_lips_are_redder_and_brows_darker_than_the_skin(look: FaceLook) -> None:
    c = look.colors.astype(np.float64)
    skin = (look.regions["lips"] < 0.05) & (look.regions["brows"] < 0.05) & (look.regions["lashes"] < 0.05)
    lips, brows = look.regions["lips"] > 0.9, look.regions["brows"] > 0.9
    redness = c[:, 0] / np.maximum(c[:, 1], 1.0)
    assert np.median(redness[lips]) > np.median(redness[skin]) + 0.15
    assert np.median(luminance(c[brows])) < 0.6 * np.median(luminance(c[skin]))


def test_eyeballs_sit_in_the_eye_openings(ict: Rig, look: FaceLook) -> None:
    assert look.eye_sides == ("right", "left")
    for centre, side in zip(look.eye_centres, look.eye_sides):
        inner = ict.neutral[ict.landmarks[f"eye_inner_{side}"]].numpy()
        outer = ict.neutral[ict.landmarks[f"eye_outer_{side}"]].numpy()
        lo, hi = sorted((inner[0], outer[0]))
        assert lo < centre[0] < hi
        assert centre[2] < min(inner[2], outer[2])  # behind the lids


def eye_box(ict: Rig, side: str, pose: Rigid, K: Intrinsics) -> tuple[slice, slice]:
    ids = [ict.landmarks[f"mp68_{i:02d}"] for i in (range(42, 48) if side == "left" else range(36, 42))]
    uv = project(pose.apply(ict.neutral[ids]), K.K(torch.float32)).numpy()
    (u0, v0), (u1, v1) = np.floor(uv.min(0)).astype(int), np.ceil(uv.max(0)).astype(int)
    return slice(v0 - 2, v1 + 3), slice(u0, u1 + 1)


def test_a_closed_eye_renders_other_pixels_than_an_open_one(ict: Rig, look: FaceLook, renderer) -> None:
    K = renderer.intrinsics
    pose = look_at_head(0.6)
    w = ict.zeros()
    open_img = look.render(renderer, ict, w, pose).color
    w[ict.index("eyeBlink_L")] = 1.0  # a wink of the subject's left eye
    wink_img = look.render(renderer, ict, w, pose).color
    assert open_img is not None and wink_img is not None
    left, right = eye_box(ict, "left", pose, K), eye_box(ict, "right", pose, K)
    dark = 70.0
    # open: iris and pupil show in both eyes
    assert (luminance(open_img[left]) < dark).sum() >= 10
    assert (luminance(open_img[right]) < dark).sum() >= 10
    # the winking eye is covered by skin; the other stays open
    assert (luminance(wink_img[left]) < dark).sum() <= 0.25 * (luminance(open_img[left]) < dark).sum()
    changed = np.abs(wink_img[left].astype(int) - open_img[left].astype(int)).max(-1) > 40
    assert changed.mean() > 0.2
    # (ICT's eyeBlink_L moves the other side by < 0.1 mm: a grey level here and there)
    np.testing.assert_allclose(wink_img[right].astype(int), open_img[right].astype(int), atol=3)


def test_the_rigid_parts_are_in_depth_only_when_solid(ict: Rig, look: FaceLook, renderer) -> None:
    pose = look_at_head(0.6)
    bare = renderer.render_rig(ict, None, pose, depth_only=True).depth
    flat = look.render(renderer, ict, ict.zeros(), pose, solid=False)
    solid = look.render(renderer, ict, ict.zeros(), pose, solid=True)
    np.testing.assert_array_equal(flat.depth, bare)
    np.testing.assert_array_equal(flat.color, solid.color)
    np.testing.assert_array_equal(solid.depth, solid.color_depth)
    box = eye_box(ict, "left", pose, renderer.intrinsics)
    hole = bare[box] <= 0  # the eye opening: nothing in the bare rig's depth
    assert hole.sum() >= 10
    assert (flat.color_depth[box][hole] > 0).all()  # the eyeball fills the opening in colour
    np.testing.assert_array_equal(solid.depth[box][hole] > 0, flat.color_depth[box][hole] > 0)


def test_gaze_follows_the_look_shapes() -> None:
    a = np.zeros((3, len(ARKIT52)))
    a[1, ARKIT52.index("eyeLookOutLeft")] = 1.0  # the left eye turns to the subject's left: +x
    a[1, ARKIT52.index("eyeLookInRight")] = 1.0  # and the right eye with it
    a[2, ARKIT52.index("eyeLookUpLeft")] = 1.0
    g = gaze_directions(a, ("right", "left"))
    assert g.shape == (3, 2, 3)
    np.testing.assert_allclose(np.linalg.norm(g, axis=-1), 1.0)
    np.testing.assert_allclose(g[0], [[0, 0, 1], [0, 0, 1]], atol=1e-12)
    assert g[1, 0, 0] > 0.5 and g[1, 1, 0] > 0.5
    assert g[2, 1, 1] > 0.4 and g[2, 0, 1] == pytest.approx(0.0)


def test_people_differ_and_bad_colours_are_refused() -> None:
    skins = np.array([person_appearance(s).skin for s in range(1, 9)])
    assert np.ptp(skins.mean(1)) > 0.1  # light and dark skin among eight people
    assert person_appearance(0) == Appearance()
    assert person_appearance(5) == person_appearance(5)
    with pytest.raises(AppearanceError, match="appearance.lips"):
        Appearance(lips=(1.5, 0.2, 0.2))


def test_a_rig_without_the_landmarks_is_refused_by_name() -> None:
    from torchface.models import open_rig

    with pytest.raises(AppearanceError, match="mp68_17"):
        procedural_look(open_rig("default"))
    with pytest.raises(SynthError, match="appearance"):
        SynthConfig(appearance="painted")


def test_synthesize_draws_the_procedural_face(ict: Rig, tmp_path) -> None:
    cfg = SynthConfig(frames=2, noise="none", appearance="auto", person=3, yaw_deg=0, pitch_deg=0,
                      roll_deg=0, translation_m=0.0)  # fmt: skip
    res = synthesize(ict, tmp_path / "seq", cfg)
    from torchface.sensors.sources import open_source

    with open_source(str(res.out)) as src:
        frame = next(iter(src))
    color = frame.color
    assert color is not None
    face = frame.depth < 1.5
    # many colours on the face (lips, brows, eyes), not one uniform skin shade
    levels = np.unique((color[face] // 16).reshape(-1, 3), axis=0)
    assert len(levels) > 25
    assert (luminance(color[face]) < 60).sum() > 20  # irises, pupils, lash lines
