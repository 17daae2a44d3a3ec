"""Face detection (Haar cascade and the depth-blob fallback) and the coarse pose from a box."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._faces import head_pose, make_face_rig, render_frames, rotation_error_deg, small_intrinsics
from torchface.errors import TorchfaceError
from torchface.registration.detect import DetectOptions, coarse_pose, depth_blob, detect_face, haar_faces
from torchface.registration.icp import icp_projective, region_weights
from torchface.render.offscreen import import_pyrender

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering needs the 'render' extra: {e}", allow_module_level=True)


@pytest.fixture(scope="module")
def frames() -> list:
    poses = [head_pose(0.0, 0.0, 0.0), head_pose(20.0, -10.0, 0.0, (0.03, -0.02, 0.8))]
    return render_frames(make_face_rig(), poses, wall_m=1.6)


def test_haar_cascade_fires_on_a_frontal_render(frames: list) -> None:
    pytest.importorskip("cv2", reason="Haar detection needs the 'detect' extra")
    boxes = haar_faces(frames[0].color)
    assert boxes, "the cascade found no face in the frontal render"
    det = detect_face(frames[0].color, frames[0].depth, frames[0].intrinsics, DetectOptions(method="haar"))
    assert det is not None and det.method == "haar"
    x0, y0, x1, y1 = det.box
    K = small_intrinsics()
    assert x0 < K.cx < x1 and y0 < K.cy + 20 < y1 + 20


@pytest.mark.parametrize("i", [0, 1])
def test_depth_blob_finds_the_head_in_front_of_a_wall(frames: list, i: int) -> None:
    f = frames[i]
    box = depth_blob(f.depth, f.intrinsics)
    assert box is not None
    det = detect_face(None, f.depth, f.intrinsics, DetectOptions(method="depth"))
    assert det is not None and det.method == "depth" and 0.6 < det.depth_m < 0.85


def test_nothing_found_in_an_empty_scene() -> None:
    K = small_intrinsics()
    color = np.full((K.height, K.width, 3), 90, np.uint8)
    wall = np.full((K.height, K.width), 1.6, np.float32)
    assert depth_blob(wall, K) is None
    assert depth_blob(np.zeros_like(wall), K) is None
    assert detect_face(color, wall, K) is None


@pytest.mark.parametrize("method", ["haar", "depth"])
def test_coarse_pose_is_refined_by_icp(frames: list, method: str) -> None:
    if method == "haar":
        pytest.importorskip("cv2", reason="Haar detection needs the 'detect' extra")
    rig = make_face_rig()
    gt = head_pose(0.0, 0.0, 0.0)
    f = frames[0]
    det = detect_face(f.color, f.depth, f.intrinsics, DetectOptions(method=method))  # type: ignore[arg-type]
    assert det is not None
    n = rig.normals(rig.neutral)
    start = coarse_pose(det, f.depth, f.intrinsics, rig.neutral, n)
    assert float((start.translation - gt.translation).norm()) < 0.03
    from torchface.tracking.config import RigidConfig

    opt = RigidConfig().init_icp
    res = icp_projective(
        rig.neutral, n, region_weights(rig.neutral, rig.regions), torch.from_numpy(f.depth), f.intrinsics.K(),
        type(start)(start.rotation[None].float(), start.translation[None].float()), opt,
    )  # fmt: skip
    assert float(rotation_error_deg(res.cam_from_model.rotation[0].double(), gt.rotation)) < 1.5
    assert float((res.cam_from_model.translation[0].double() - gt.translation).norm()) < 0.003


def test_options_are_checked() -> None:
    with pytest.raises(TorchfaceError, match="method"):
        DetectOptions(method="yolo")  # type: ignore[arg-type]
    with pytest.raises(TorchfaceError, match="head_min_m"):
        DetectOptions(head_min_m=0.5)
