"""Offscreen rendering of rigs to colour and metric depth (pyrender on OSMesa, no GPU needed).

Conventions: the mesh is given in the OpenCV camera frame (``torchface.geometry.camera``); this
module alone converts to OpenGL's camera (y up, looking down −z) and pixel-centre convention, so
that ``project(v, K)`` of a rendered vertex lands on the pixel where it is drawn and unprojecting
the depth map gives the surface back. Depth is z in metres, 0 where nothing was drawn.

``Renderer`` draws lit, textured meshes through pyrender's scene. ``SurfaceRenderer`` is the QA
overlay's pass: normals and depth of one mesh per frame, with its own shader and buffers on the
same OSMesa platform (pyrender builds a new mesh on the GPU side every frame and renders 4x
multisampled; neither is needed there).

pyrender needs ``PYOPENGL_PLATFORM=osmesa`` set before OpenGL loads and ``np.infty`` (removed in
numpy 2); ``import_pyrender`` does both. Install with ``pip install 'torchface[render]'`` and
Debian's ``libosmesa6``.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np
import torch
from torch import Tensor

from torchface.errors import MissingExtraError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.mesh import vertex_normals
from torchface.geometry.transforms import Rigid
from torchface.models.rig import Rig

SKIN_RGB = (0.78, 0.60, 0.50)
# OpenGL camera axes from OpenCV ones: a half turn about x (y down -> up, z forward -> backward)
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def import_pyrender() -> ModuleType:
    """Import pyrender for offscreen OSMesa rendering (sets the platform and numpy shim)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # type: ignore[attr-defined]  # pyrender 0.1.45 still uses np.infty
    try:
        import pyrender
    except ImportError as e:
        raise MissingExtraError("pyrender", "render", "rendering") from e
    return pyrender


@dataclass(frozen=True)
class RenderOutput:
    """color: (H, W, 3) uint8 RGB or None; depth: (H, W) float32 metres, 0 = background."""

    color: np.ndarray | None
    depth: np.ndarray


class Renderer:
    """Renders triangle meshes seen by one pinhole camera. Not thread-safe; reuse per thread."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        znear: float = 0.05,
        zfar: float = 10.0,
        background: tuple[int, int, int] = (0, 0, 0),
    ) -> None:
        pr = import_pyrender()
        self._pr = pr
        self.intrinsics = intrinsics
        self._renderer = pr.OffscreenRenderer(intrinsics.width, intrinsics.height)
        # pyrender puts pixel i's centre at i + 0.5; OpenCV at i: shift the principal point
        camera = pr.IntrinsicsCamera(
            intrinsics.fx, intrinsics.fy, intrinsics.cx + 0.5, intrinsics.cy + 0.5, znear=znear, zfar=zfar
        )
        self._scene = pr.Scene(bg_color=[c / 255 for c in background] + [1.0], ambient_light=[0.35] * 3)
        self._scene.add(camera, pose=_GL_FROM_CV)
        # key light at the camera, a softer fill from above: enough shading to read shape
        self._scene.add(pr.DirectionalLight(color=np.ones(3), intensity=2.2), pose=_GL_FROM_CV)
        above = _GL_FROM_CV.copy()
        c, s = np.cos(np.radians(35)), np.sin(np.radians(35))
        above[:3, :3] = _GL_FROM_CV[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        self._scene.add(pr.DirectionalLight(color=np.ones(3), intensity=1.2), pose=above)
        self._mesh_node: Any = None
        # materials by the identity of the caller's texture object (kept alive beside them, so
        # the id is not reused): a texture uploads once, not every frame
        self._materials: dict[Any, tuple[Any, Any]] = {}

    def close(self) -> None:
        self._renderer.delete()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _material(self, texture: Tensor | np.ndarray | None, color: tuple[float, float, float]) -> Any:
        key = ("tex", id(texture)) if texture is not None else ("rgb", color)
        if key not in self._materials:
            pr = self._pr
            tex = None
            if texture is not None:
                source = np.ascontiguousarray(np.asarray(texture, dtype=np.uint8))
                tex = pr.Texture(source=source, source_channels="RGB")
            material = pr.MetallicRoughnessMaterial(
                baseColorFactor=[*color, 1.0] if tex is None else [1.0, 1.0, 1.0, 1.0],
                baseColorTexture=tex,
                metallicFactor=0.0,
                roughnessFactor=0.8,
                doubleSided=False,
            )
            self._materials[key] = (material, texture)
        return self._materials[key][0]

    def render_mesh(
        self,
        vertices_cam: Tensor | np.ndarray,
        triangles: Tensor | np.ndarray,
        *,
        uvs: Tensor | np.ndarray | None = None,
        texture: Tensor | np.ndarray | None = None,
        vertex_colors: np.ndarray | None = None,
        color: tuple[float, float, float] = SKIN_RGB,
        depth_only: bool = False,
        flat: bool = False,
    ) -> RenderOutput:
        """Render a mesh given in the camera frame.

        flat: unlit (the colours as given: e.g. normals encoded as vertex colours)

        vertices_cam: (V, 3) OpenCV camera frame, metres
        triangles: (F, 3), counter-clockwise seen from outside
        uvs: (V, 2) bottom-left origin, with texture (Ht, Wt, 3) uint8; or vertex_colors (V, 3) uint8
        """
        pr = self._pr
        v = torch.as_tensor(vertices_cam, dtype=torch.float32)
        f = torch.as_tensor(triangles, dtype=torch.long)
        normals = vertex_normals(v, f)
        # OpenGL frame for positions/normals is the same as the scene's world = OpenCV camera
        prim = pr.Primitive(
            positions=v.numpy(),
            normals=normals.numpy(),
            indices=f.numpy().astype(np.uint32),
            texcoord_0=None if (uvs is None or texture is None) else np.asarray(uvs, dtype=np.float32),
            color_0=None if vertex_colors is None else np.asarray(vertex_colors),
            material=self._material(texture if uvs is not None else None, color),
        )
        if self._mesh_node is not None:
            self._scene.remove_node(self._mesh_node)
        self._mesh_node = self._scene.add(pr.Mesh([prim]))
        flags = pr.RenderFlags.FLAT if flat else pr.RenderFlags.NONE
        flags = pr.RenderFlags.DEPTH_ONLY if depth_only else flags
        out = self._renderer.render(self._scene, flags=flags)
        if depth_only:
            return RenderOutput(None, np.asarray(out, dtype=np.float32))
        color_img, depth = out
        return RenderOutput(np.ascontiguousarray(color_img[..., :3]), np.asarray(depth, dtype=np.float32))

    def render_rig(
        self,
        rig: Rig,
        weights: Tensor | None,
        cam_from_head: Rigid,
        *,
        textured: bool = True,
        depth_only: bool = False,
        identity_coeffs: Tensor | None = None,
    ) -> RenderOutput:
        """Render ``rig`` with blendshape ``weights`` (m,) at pose ``cam_from_head``."""
        w = rig.zeros() if weights is None else torch.as_tensor(weights, dtype=rig.neutral.dtype)
        verts = rig.evaluate(w, identity_coeffs)
        verts_cam = cam_from_head.apply(verts.to(cam_from_head.rotation.dtype))
        use_tex = textured and rig.texture is not None and rig.uvs is not None
        return self.render_mesh(
            verts_cam.detach(),
            rig.triangles,
            uvs=rig.uvs if use_tex else None,
            texture=rig.texture if use_tex else None,
            depth_only=depth_only,
        )


# -- one pass of normals and depth, for overlays -------------------------------------------------

_SURFACE_VS = """
#version 330 core
layout(location = 0) in vec3 position;  // OpenCV camera frame, metres
layout(location = 1) in vec3 normal;
uniform vec4 intrinsics;  // fx, fy, cx, cy (OpenCV: pixel centres at integer coordinates)
uniform vec2 size;  // width, height in pixels
uniform vec2 clip;  // znear, zfar
out vec3 v_normal;
out float v_z;
void main() {
    float z = position.z;
    // window coordinates (before the divide by w = z): pixel u's centre is at u + 0.5, and GL
    // row r holds image row r (y down, no flip on read-back)
    float u = intrinsics.x * position.x + (intrinsics.z + 0.5) * z;
    float v = intrinsics.y * position.y + (intrinsics.w + 0.5) * z;
    float n = clip.x, f = clip.y;
    gl_Position = vec4(2.0 * u / size.x - z, 2.0 * v / size.y - z,
                       (f + n) / (f - n) * z - 2.0 * f * n / (f - n), z);
    v_normal = normal;
    v_z = z;
}
"""

_SURFACE_FS = """
#version 330 core
in vec3 v_normal;
in float v_z;
layout(location = 0) out vec4 normal_depth;
void main() {
    // z is linear in the surface point, so its perspective-correct interpolation is exact
    normal_depth = vec4(normalize(v_normal), v_z);
}
"""


@dataclass(frozen=True)
class SurfaceOutput:
    """normals: (h, w, 3) float32 unit camera-frame normals, 0 where nothing was drawn; depth:
    (h, w) float32 z in metres, 0 = background; both of the window ``box`` = (x0, y0, x1, y1)
    (exclusive ends) of the image, outside which nothing was drawn."""

    normals: np.ndarray
    depth: np.ndarray
    box: tuple[int, int, int, int]


class SurfaceRenderer:
    """Per-pixel normals and metric depth of a triangle mesh in one OpenGL pass (OSMesa, no MSAA).

    Made for one mesh drawn every frame (a tracked rig): the context, framebuffer, shader and
    buffers are created once and the vertex buffer is updated in place; only the window around
    the mesh's projection is cleared and read back. Not thread-safe: use it from one thread.

    Same conventions as ``Renderer`` (OpenCV camera frame, metres, pixel centres at integer
    coordinates, back faces of counter-clockwise triangles culled), without pyrender's scene:
    pyrender re-uploads a new mesh each frame and renders 4x multisampled, which a normals and
    depth read-out does not need.
    """

    def __init__(self, intrinsics: Intrinsics, znear: float = 0.05, zfar: float = 10.0) -> None:
        import_pyrender()
        from OpenGL import GL as gl
        from OpenGL.GL import shaders
        from pyrender.platforms.osmesa import OSMesaPlatform

        self._gl = gl
        self.intrinsics = intrinsics
        self.znear, self.zfar = float(znear), float(zfar)
        W, H = intrinsics.width, intrinsics.height
        self._platform: Any = OSMesaPlatform(W, H)
        self._platform.init_context()
        self._platform.make_current()
        self._program = shaders.compileProgram(
            shaders.compileShader(_SURFACE_VS, gl.GL_VERTEX_SHADER),
            shaders.compileShader(_SURFACE_FS, gl.GL_FRAGMENT_SHADER),
        )
        # a float colour target holds the unit normal and z exactly (no 8-bit encoding)
        self._fbo = gl.glGenFramebuffers(1)
        self._rbo = gl.glGenRenderbuffers(2)
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self._fbo)
        for rbo, fmt, attachment in (
            (self._rbo[0], gl.GL_RGBA32F, gl.GL_COLOR_ATTACHMENT0),
            (self._rbo[1], gl.GL_DEPTH_COMPONENT24, gl.GL_DEPTH_ATTACHMENT),
        ):
            gl.glBindRenderbuffer(gl.GL_RENDERBUFFER, rbo)
            gl.glRenderbufferStorage(gl.GL_RENDERBUFFER, fmt, W, H)
            gl.glFramebufferRenderbuffer(gl.GL_FRAMEBUFFER, attachment, gl.GL_RENDERBUFFER, rbo)
        status = gl.glCheckFramebufferStatus(gl.GL_FRAMEBUFFER)
        if status != gl.GL_FRAMEBUFFER_COMPLETE:
            raise RuntimeError(f"OSMesa: the float framebuffer is incomplete (status {status:#x})")
        self._vao = gl.glGenVertexArrays(1)
        self._vbo, self._ebo = gl.glGenBuffers(2)
        gl.glBindVertexArray(self._vao)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        gl.glBindBuffer(gl.GL_ELEMENT_ARRAY_BUFFER, self._ebo)  # recorded in the VAO
        stride = 6 * 4  # x y z nx ny nz, float32
        gl.glVertexAttribPointer(0, 3, gl.GL_FLOAT, gl.GL_FALSE, stride, None)
        gl.glVertexAttribPointer(1, 3, gl.GL_FLOAT, gl.GL_FALSE, stride, ctypes.c_void_p(12))
        gl.glEnableVertexAttribArray(0)
        gl.glEnableVertexAttribArray(1)
        gl.glBindVertexArray(0)
        gl.glUseProgram(self._program)
        loc = gl.glGetUniformLocation
        K = intrinsics
        gl.glUniform4f(loc(self._program, "intrinsics"), K.fx, K.fy, K.cx, K.cy)
        gl.glUniform2f(loc(self._program, "size"), float(W), float(H))
        gl.glUniform2f(loc(self._program, "clip"), self.znear, self.zfar)
        gl.glViewport(0, 0, W, H)
        gl.glEnable(gl.GL_DEPTH_TEST)
        gl.glDepthFunc(gl.GL_LESS)
        # window y runs down the image here, which mirrors the winding: a triangle that is
        # counter-clockwise seen from outside and faces the camera is clockwise in the window
        gl.glEnable(gl.GL_CULL_FACE)
        gl.glFrontFace(gl.GL_CW)
        gl.glCullFace(gl.GL_BACK)
        gl.glEnable(gl.GL_SCISSOR_TEST)
        gl.glClearColor(0.0, 0.0, 0.0, 0.0)
        self._vertex_data = np.zeros((0, 6), np.float32)  # what the vertex buffer holds
        self._indices = np.zeros((0, 3), np.uint32)  # what the element buffer holds

    def close(self) -> None:
        if self._platform is not None:
            gl = self._gl
            self._platform.make_current()
            gl.glDeleteBuffers(2, [self._vbo, self._ebo])
            gl.glDeleteVertexArrays(1, [self._vao])
            gl.glDeleteRenderbuffers(2, self._rbo)
            gl.glDeleteFramebuffers(1, [self._fbo])
            gl.glDeleteProgram(self._program)
            self._platform.delete_context()
            self._platform = None

    def __enter__(self) -> SurfaceRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _window(self, v: np.ndarray) -> tuple[int, int, int, int]:
        """The pixels the mesh can cover: its projection's bounding box, one pixel wider."""
        K, W, H = self.intrinsics, self.intrinsics.width, self.intrinsics.height
        z = v[:, 2]
        if not len(v) or not (z > self.znear).all():  # a vertex at or behind the near plane
            return 0, 0, W, H
        u = K.fx * v[:, 0] / z + K.cx
        r = K.fy * v[:, 1] / z + K.cy
        x0, x1 = int(np.clip(np.floor(u.min()) - 1, 0, W)), int(np.clip(np.ceil(u.max()) + 2, 0, W))
        y0, y1 = int(np.clip(np.floor(r.min()) - 1, 0, H)), int(np.clip(np.ceil(r.max()) + 2, 0, H))
        return x0, y0, max(x1, x0), max(y1, y0)

    def render(self, vertices_cam: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> SurfaceOutput:
        """vertices_cam, normals: (V, 3) OpenCV camera frame (metres; unit, outward);
        triangles: (F, 3), counter-clockwise seen from outside."""
        gl = self._gl
        data = np.empty((len(vertices_cam), 6), np.float32)
        data[:, :3] = vertices_cam
        data[:, 3:] = normals
        box = self._window(data[:, :3])
        x0, y0, x1, y1 = box
        w, h = x1 - x0, y1 - y0
        if w == 0 or h == 0:
            return SurfaceOutput(np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32), box)
        self._platform.make_current()
        gl.glBindFramebuffer(gl.GL_FRAMEBUFFER, self._fbo)
        gl.glBindBuffer(gl.GL_ARRAY_BUFFER, self._vbo)
        if data.shape == self._vertex_data.shape:
            gl.glBufferSubData(gl.GL_ARRAY_BUFFER, 0, data.nbytes, data)
        else:
            gl.glBufferData(gl.GL_ARRAY_BUFFER, data.nbytes, data, gl.GL_DYNAMIC_DRAW)
        self._vertex_data = data
        gl.glBindVertexArray(self._vao)
        tri = np.asarray(triangles)
        if tri.shape != self._indices.shape or not np.array_equal(tri, self._indices):
            self._indices = np.ascontiguousarray(tri, dtype=np.uint32)
            size = self._indices.nbytes
            gl.glBufferData(gl.GL_ELEMENT_ARRAY_BUFFER, size, self._indices, gl.GL_STATIC_DRAW)
        gl.glUseProgram(self._program)
        # only the window is cleared, drawn into and read back: outside it nothing can be drawn
        gl.glScissor(x0, y0, w, h)
        gl.glClear(gl.GL_COLOR_BUFFER_BIT | gl.GL_DEPTH_BUFFER_BIT)
        gl.glDrawElements(gl.GL_TRIANGLES, self._indices.size, gl.GL_UNSIGNED_INT, None)
        gl.glBindVertexArray(0)
        gl.glReadBuffer(gl.GL_COLOR_ATTACHMENT0)
        buf = gl.glReadPixels(x0, y0, w, h, gl.GL_RGBA, gl.GL_FLOAT)
        out = np.frombuffer(buf, np.float32).reshape(h, w, 4)
        return SurfaceOutput(out[..., :3], np.ascontiguousarray(out[..., 3]), box)
