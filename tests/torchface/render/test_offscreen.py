"""The renderer's geometry: what it draws is where the camera model says it is."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from torchface.geometry.camera import Intrinsics, depth_to_points, project
from torchface.geometry.transforms import Rigid, axis_angle_to_matrix, look_at_head
from torchface.models.rig import Rig
from torchface.render.offscreen import Renderer, import_pyrender

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)


def blob_rig() -> Rig:
    """A bumpy closed surface (an icosphere with smooth bumps), 10 cm across."""
    s = trimesh.creation.icosphere(subdivisions=4, radius=0.06)
    v = torch.tensor(s.vertices, dtype=torch.float32)
    bump = 1 + 0.15 * torch.sin(5 * v[:, 0] / 0.06) * torch.cos(3 * v[:, 1] / 0.06)
    return Rig(
        neutral=v * bump[:, None],
        deltas=torch.zeros(0, len(v), 3),
        triangles=torch.tensor(s.faces, dtype=torch.long),
        names=(),
    )


POSES = [
    (0.0, 0.0, 0.0, 0.6),
    (0.0, math.radians(30), 0.0, 0.8),
    (math.radians(-20), math.radians(-15), math.radians(10), 1.1),
    (math.radians(10), math.radians(60), 0.0, 0.7),
]


def posed(pose: tuple[float, float, float, float]) -> Rigid:
    base = look_at_head(pose[3])
    turn = axis_angle_to_matrix(torch.tensor(pose[:3]))
    return Rigid(base.rotation @ turn, base.translation + torch.tensor([0.02, -0.01, 0.0]))


@pytest.fixture(scope="module")
def renderer():
    with Renderer(Intrinsics.kinect_v1()) as r:
        yield r


@pytest.mark.parametrize("pose", POSES)
def test_unprojected_depth_lies_on_the_mesh(renderer: Renderer, pose) -> None:
    rig = blob_rig()
    cam_from_head = posed(pose)
    out = renderer.render_rig(rig, None, cam_from_head, depth_only=True)
    K = renderer.intrinsics.K(torch.float64)
    pts = depth_to_points(torch.from_numpy(out.depth).double(), K)
    valid = torch.isfinite(pts[..., 2])
    assert valid.sum() > 2000
    verts_cam = cam_from_head.apply(rig.neutral).double().numpy()
    mesh = trimesh.Trimesh(verts_cam, rig.triangles.numpy(), process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[valid].numpy())
    # depth-buffer precision at 1 m is ~1e-6 m; anything near a pixel's footprint (~1.5 mm) is a bug
    assert np.percentile(dist, 99) < 2e-5, f"99th percentile {np.percentile(dist, 99) * 1e3:.4f} mm"


@pytest.mark.parametrize("pose", POSES)
def test_visible_vertices_project_onto_matching_depth(renderer: Renderer, pose) -> None:
    rig = blob_rig()
    cam_from_head = posed(pose)
    out = renderer.render_rig(rig, None, cam_from_head, depth_only=True)
    verts_cam = cam_from_head.apply(rig.neutral)
    normals = cam_from_head.rotate(rig.normals(rig.neutral))
    facing = (normals * verts_cam).sum(-1) / verts_cam.norm(dim=-1) < -0.5  # well inside the silhouette
    uv = project(verts_cam[facing], renderer.intrinsics.K())
    u, v = uv.round().long().unbind(-1)
    z = out.depth[v.numpy(), u.numpy()]
    err = np.abs(z - verts_cam[facing, 2].numpy())
    # the nearest pixel centre is at most half a pixel away: the surface slope bounds the error
    assert facing.sum() > 200
    assert np.median(err) < 5e-4, f"median {np.median(err) * 1e3:.3f} mm"


def test_colour_is_drawn_where_depth_is(renderer: Renderer) -> None:
    rig = blob_rig()
    out = renderer.render_rig(rig, None, posed(POSES[1]))
    assert out.color is not None and out.color.shape == (480, 640, 3) and out.color.dtype == np.uint8
    drawn = out.depth > 0
    assert out.color[drawn].mean() > 60 and out.color[~drawn].max() == 0


@pytest.fixture(scope="module")
def ict_face_rig():
    from tests._shared import shared_data
    from torchface.io.ict import import_ict

    return import_ict(shared_data("ict-facekit"))


@pytest.mark.parametrize("pose", POSES[:3])
def test_ict_depth_lands_on_the_posed_face(renderer: Renderer, ict_face_rig: Rig, pose) -> None:
    rig = ict_face_rig
    w = torch.zeros(rig.num_shapes)
    w[rig.index("jawOpen")] = 0.6
    w[rig.index("mouthSmile_L")] = 0.8
    cam_from_head = posed(pose)
    out = renderer.render_rig(rig, w, cam_from_head, depth_only=True)
    pts = depth_to_points(torch.from_numpy(out.depth).double(), renderer.intrinsics.K(torch.float64))
    valid = torch.isfinite(pts[..., 2])
    verts_cam = cam_from_head.apply(rig.evaluate(w)).double().numpy()
    mesh = trimesh.Trimesh(verts_cam, rig.triangles.numpy(), process=False)
    _, dist, _ = trimesh.proximity.closest_point(mesh, pts[valid].numpy()[::7])
    assert np.percentile(dist, 99) < 2e-5, f"99th percentile {np.percentile(dist, 99) * 1e3:.4f} mm"


# -- the normals-and-depth pass of overlays --------------------------------------------------------


@pytest.fixture(scope="module")
def surface():
    from torchface.render.offscreen import SurfaceRenderer

    with SurfaceRenderer(Intrinsics.kinect_v1()) as r:
        yield r


def _surface_render(r, rig: Rig, pose: Rigid):
    from torchface.geometry.mesh import vertex_normals

    v = pose.apply(rig.neutral).float()
    return r.render(v.numpy(), vertex_normals(v, rig.triangles).numpy(), rig.triangles.numpy())


def _full(out, hw: tuple[int, int]) -> np.ndarray:
    x0, y0, x1, y1 = out.box
    depth = np.zeros(hw, np.float32)
    depth[y0:y1, x0:x1] = out.depth
    return depth


@pytest.mark.parametrize("pose", POSES)
def test_surface_pass_agrees_with_pyrender(renderer: Renderer, surface, pose) -> None:
    """Our own GL pass against pyrender's (an independent pipeline: its camera, its depth
    linearisation): the same pixels drawn, the same depth."""
    rig = blob_rig()
    cam_from_head = posed(pose)
    ref = renderer.render_rig(rig, None, cam_from_head, depth_only=True).depth
    depth = _full(_surface_render(surface, rig, cam_from_head), ref.shape)
    a, b = depth > 0, ref > 0
    assert a.sum() > 2000
    # pyrender resolves 4x multisampled depth with one sample: it may differ on silhouette pixels
    assert (a & b).sum() / (a | b).sum() > 0.99
    both = a & b
    assert np.abs(depth[both] - ref[both]).max() < 1e-4  # pyrender's 24-bit depth: ~1e-6 m at 1 m


def test_surface_pass_gives_outward_normals_and_the_box_holds_the_mesh(surface) -> None:
    rig = blob_rig()
    cam_from_head = posed(POSES[1])
    out = _surface_render(surface, rig, cam_from_head)
    drawn = out.depth > 0
    n = out.normals[drawn]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-5)
    # every drawn normal faces the camera (back faces are culled): n . ray < 0
    H, W = drawn.shape
    x0, y0 = out.box[:2]
    rows, cols = np.nonzero(drawn)
    K = surface.intrinsics
    rays = np.stack(((cols + x0 - K.cx) / K.fx, (rows + y0 - K.cy) / K.fy, np.ones(len(rows))), 1)
    assert ((n * rays).sum(-1) < 0.05).mean() > 0.999
    # the box is the projection's bounding box: the whole mesh is drawn inside it, none cut off
    assert drawn[0].sum() == drawn[-1].sum() == drawn[:, 0].sum() == drawn[:, -1].sum() == 0


def test_surface_pass_reuses_its_buffers_exactly(surface) -> None:
    """Vertex and index buffers are updated in place: another mesh in between (other vertex and
    triangle counts) leaves no trace, and a fresh renderer draws the same."""
    from torchface.render.offscreen import SurfaceRenderer

    a, b = blob_rig(), blob_rig()
    small = trimesh.creation.icosphere(subdivisions=2, radius=0.05)
    b = Rig(torch.tensor(small.vertices, dtype=torch.float32), torch.zeros(0, len(small.vertices), 3),
            torch.tensor(small.faces, dtype=torch.long), ())  # fmt: skip
    first = _surface_render(surface, a, posed(POSES[0]))
    other = _surface_render(surface, b, posed(POSES[2]))
    again = _surface_render(surface, a, posed(POSES[0]))
    assert first.box == again.box
    assert np.array_equal(first.depth, again.depth) and np.array_equal(first.normals, again.normals)
    with SurfaceRenderer(Intrinsics.kinect_v1()) as fresh:
        alone = _surface_render(fresh, b, posed(POSES[2]))
    assert alone.box == other.box and np.array_equal(alone.depth, other.depth)


def test_surface_pass_off_screen_and_through_the_near_plane(surface) -> None:
    rig = blob_rig()
    aside = Rigid(torch.eye(3), torch.tensor([5.0, 0.0, 1.0]))  # far to the right: nothing drawn
    out = _surface_render(surface, rig, aside)
    assert out.depth.size == 0 or not (out.depth > 0).any()
    # half of it behind the near plane: drawn over the whole window, only the part in front
    near = Rigid(torch.eye(3), torch.tensor([0.0, 0.0, 0.1]))  # its front at 0.03-0.05 m
    out = _surface_render(surface, rig, near)
    assert out.box == (0, 0, 640, 480)
    drawn = out.depth > 0
    assert drawn.sum() > 1000 and (out.depth[drawn] >= surface.znear).all()
    # cut at the image edge: the window is clipped to the image, the depth still right
    edge = Rigid(torch.eye(3), torch.tensor([0.5, 0.0, 0.8]))  # centre ~330 px right of the axis
    out = _surface_render(surface, rig, edge)
    assert out.box[2] == 640 and (out.depth > 0).any()
