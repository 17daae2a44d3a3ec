"""Face detection (Haar cascade, the head in depth, the old depth blob) and the coarse pose."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tests._faces import head_pose, make_face_rig, render_frames, rotation_error_deg, small_intrinsics
from tests._shared import shared_data
from torchface.errors import TorchfaceError
from torchface.geometry.camera import Intrinsics
from torchface.geometry.transforms import Rigid
from torchface.landmarks.types import LANDMARK_COUNT, Landmarks
from torchface.registration import detect
from torchface.registration.detect import (
    DetectOptions,
    coarse_pose,
    depth_blob,
    depth_heads,
    detect_face,
    haar_faces,
    landmark_pose,
)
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
@pytest.mark.parametrize("method", ["depth", "blob"])
def test_a_face_mask_in_front_of_a_wall_is_found_in_depth(frames: list, i: int, method: str) -> None:
    f = frames[i]
    if method == "blob":
        assert depth_blob(f.depth, f.intrinsics) is not None
    det = detect_face(None, f.depth, f.intrinsics, DetectOptions(method=method))  # type: ignore[arg-type]
    assert det is not None and det.method == method and 0.6 < det.depth_m < 0.85


def test_nothing_found_in_an_empty_scene() -> None:
    K = small_intrinsics()
    color = np.full((K.height, K.width, 3), 90, np.uint8)
    wall = np.full((K.height, K.width), 1.6, np.float32)
    assert depth_blob(wall, K) is None
    assert depth_blob(np.zeros_like(wall), K) is None
    assert depth_heads(wall, K) == [] and depth_heads(np.zeros_like(wall), K) == []
    assert detect_face(color, wall, K) is None


@pytest.mark.parametrize("method", ["haar", "depth", "blob"])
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
    with pytest.raises(TorchfaceError, match="start_yaws_deg"):
        DetectOptions(start_yaws_deg=())
    with pytest.raises(TorchfaceError, match="start_yaws_deg"):
        DetectOptions(start_yaws_deg=(0.0, 120.0))


def test_a_depth_map_of_the_wrong_size_is_refused() -> None:
    K = small_intrinsics()
    with pytest.raises(TorchfaceError, match=r"depth: expected \(240, 320\)"):
        depth_heads(np.ones((480, 640), np.float32), K)


# ---------------------------------------------------------------- a person, as real depth shows one
DISTANCES = (0.5, 1.0, 1.5)
YAWS = (0.0, 25.0, -25.0, 45.0, -45.0)


def _at(yaw: float, face_m: float, nose_z: float) -> Rigid:
    """The test rig turned ``yaw`` with its nose tip ``face_m`` from the camera."""
    p = head_pose(yaw, 0.0, 0.0, (0.0, 0.0, 0.0))
    t = torch.tensor([0.02, 0.03, face_m], dtype=torch.float64)
    t[2] -= float((p.rotation @ torch.tensor([0.0, 0.0, nose_z], dtype=torch.float64))[2])
    return Rigid(p.rotation, t)


@pytest.fixture(scope="module")
def people() -> dict:
    """Depth-only frames of the test rig dressed as a seated person (skull with hair holes, neck,
    torso, chair, wall, Kinect noise, eye holes, flying pixels, correlated noise)."""
    from torchface.render.offscreen import Renderer
    from torchface.synth.person import dress

    rig = make_face_rig()
    K = small_intrinsics()
    nose_z = float(rig.neutral[:, 2].max())
    rng = np.random.default_rng(3)
    out = {}
    with Renderer(K) as r:
        for face_m in DISTANCES:
            for yaw in YAWS:
                pose = _at(yaw, face_m, nose_z)
                img = r.render_rig(
                    rig, None, Rigid(pose.rotation.float(), pose.translation.float()), depth_only=True
                )
                out[face_m, yaw] = (dress(rig, pose, img.depth, None, K, rng), pose)
    return out


def _nose_px(pose: Rigid, K: Intrinsics) -> tuple[float, float, np.ndarray]:
    rig = make_face_rig()
    p = pose.apply(rig.neutral[int(torch.argmax(rig.neutral[:, 2]))].double()[None])[0].numpy()
    return K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy, p


@pytest.mark.parametrize("yaw", YAWS)
@pytest.mark.parametrize("face_m", DISTANCES)
def test_the_head_of_a_person_is_found_in_depth_alone(people: dict, face_m: float, yaw: float) -> None:
    scene, pose = people[face_m, yaw]
    K = small_intrinsics()
    det = detect_face(np.zeros((K.height, K.width, 3), np.uint8), scene.depth, K)  # a dark room: auto
    assert det is not None and det.method == "depth"
    u, v, _ = _nose_px(pose, K)
    x0, y0, x1, y1 = det.box
    assert x0 <= u < x1 and y0 <= v < y1, f"the nose tip ({u:.0f}, {v:.0f}) is outside {det.box}"
    # the box is one head, not the head and the shoulders
    assert (x1 - x0) * face_m / K.fx < 0.3 and (y1 - y0) * face_m / K.fy < 0.4
    # the head's front (the surface within 1.5 cm of its nearest point, where the coarse pose
    # anchors the model): the true face's front, computed from the posed rig
    assert det.nearest is not None
    un, vn, zn = det.nearest
    near = np.array([(un - K.cx) / K.fx * zn, (vn - K.cy) / K.fy * zn, zn])
    face = pose.apply(make_face_rig().neutral.double()).numpy()
    truth = face[face[:, 2] < face[:, 2].min() + 0.015].mean(0)
    assert np.linalg.norm(near - truth) < 0.02


def test_the_old_depth_blob_misses_the_dressed_person(people: dict) -> None:
    # why "depth" replaced "blob": the blob takes the head with the shoulders or a stray pixel
    misses = 0
    K = small_intrinsics()
    for (face_m, _), (scene, pose) in people.items():
        box = depth_blob(scene.depth, K)
        u, v, _ = _nose_px(pose, K)
        if (
            box is None
            or not (box[0] <= u < box[2] and box[1] <= v < box[3])
            or (box[2] - box[0]) * face_m / K.fx > 0.3
        ):
            misses += 1
    assert misses >= len(people) // 3


def test_a_pillar_and_a_chair_without_a_person_are_no_head() -> None:
    K = small_intrinsics()
    rng = np.random.default_rng(0)
    from torchface.synth.noise import KinectNoise

    z = np.full((K.height, K.width), 2.0, np.float32)
    zp = 1.0
    w = int(0.15 * K.fx / zp)  # a 15 cm pillar, floor to ceiling
    z[:, K.width // 2 - w // 2 : K.width // 2 + w // 2] = zp
    wc = int(0.5 * K.fx / 1.2)  # a chair back, 50 cm wide, from mid-height down
    z[K.height // 2 :, 20 : 20 + wc] = 1.2
    noisy = KinectNoise(lateral_px=0.4).apply(z, K.K().numpy(), rng)
    assert depth_heads(noisy, K) == []
    assert detect_face(None, noisy, K, DetectOptions(method="depth")) is None


# ------------------------------------------------------------------------- from the landmark model
def _frame_landmarks(points: np.ndarray) -> Landmarks:
    """Landmarks whose every point is ``points`` (478, 2), all in the image."""
    return Landmarks(points=points, confidence=np.ones(LANDMARK_COUNT), presence=0.9)


def test_given_landmarks_are_used_without_running_the_model(monkeypatch: pytest.MonkeyPatch) -> None:
    K = small_intrinsics()
    rng = np.random.default_rng(0)
    pts = np.column_stack((rng.uniform(120, 180, LANDMARK_COUNT), rng.uniform(90, 170, LANDMARK_COUNT)))

    def no_model() -> None:
        raise AssertionError("the landmark model ran although the frame had landmarks")

    monkeypatch.setattr(detect, "_landmarker", no_model)
    z = np.full((K.height, K.width), 0.8, np.float32)
    det = detect_face(None, z, K, DetectOptions(method="auto"), landmarks=_frame_landmarks(pts))
    assert det is not None and det.method == "landmarks" and det.landmarks is not None
    x0, y0, x1, y1 = det.box
    assert (x0, y0) == (int(np.floor(pts[:, 0].min())), int(np.floor(pts[:, 1].min())))
    assert (x1, y1) == (int(np.ceil(pts[:, 0].max())) + 1, int(np.ceil(pts[:, 1].max())) + 1)
    # no depth under the landmarks (a face on a screen out of range): the next detector's turn
    assert (
        detect_face(None, np.zeros_like(z), K, DetectOptions(method="landmarks"), _frame_landmarks(pts))
        is None
    )


def test_auto_goes_on_without_the_landmark_model_and_landmarks_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, frames: list
) -> None:
    from torchface.landmarks.runtime import LandmarkRuntimeMissing

    def missing() -> None:
        raise LandmarkRuntimeMissing()

    monkeypatch.setattr(detect, "_landmarker", missing)
    monkeypatch.setattr(detect, "landmarks_available", lambda: False)
    f = frames[0]
    det = detect_face(f.color, f.depth, f.intrinsics)  # auto: Haar or depth, never an error
    assert det is not None and det.method in ("haar", "depth")
    with pytest.raises(LandmarkRuntimeMissing, match=r"torchface\[landmarks\]"):
        detect_face(f.color, f.depth, f.intrinsics, DetectOptions(method="landmarks"))


def test_the_landmark_model_finds_the_face_and_auto_prefers_it(monkeypatch: pytest.MonkeyPatch) -> None:
    pytest.importorskip("ai_edge_litert", reason="the landmarks extra (ai-edge-litert) is not installed")
    bundle = shared_data("mediapipe", "face_landmarker.task")
    from torchface.landmarks import open_landmarker
    from torchface.models import open_rig
    from torchface.render.offscreen import Renderer

    lm = open_landmarker(bundle)
    monkeypatch.setattr(detect, "_landmarker", lambda: lm)  # the shared bundle, wherever it is
    monkeypatch.setattr(detect, "landmarks_available", lambda: True)
    rig = open_rig("default").to(dtype=torch.float32)
    K = small_intrinsics()
    pose = head_pose(30.0, 0.0, 0.0, (0.0, 0.0, 0.6))  # turned: Haar's frontal cascade would not do
    with Renderer(K) as r:
        out = r.render_rig(rig, None, Rigid(pose.rotation.float(), pose.translation.float()))
    color, depth = np.array(out.color), np.array(out.depth)
    depth[depth == 0] = 1.6
    det = detect_face(color, depth, K)
    assert det is not None and det.method == "landmarks" and det.landmarks is not None
    nose = pose.apply(rig.neutral[rig.landmarks["nose_tip"]].double()[None])[0].numpy()
    u, v = K.fx * nose[0] / nose[2] + K.cx, K.fy * nose[1] / nose[2] + K.cy
    x0, y0, x1, y1 = det.box
    assert x0 < u < x1 and y0 < v < y1
    assert np.hypot(*(det.landmarks.points[detect.LANDMARK_POINTS["nose_tip"]] - (u, v))) < 6.0


def test_landmark_pose_recovers_a_known_pose() -> None:
    # the named points of a pose projected, on a depth map that holds their depths exactly
    K = small_intrinsics()
    named = {
        "nose_tip": np.array([0.0, -0.01, 0.11]),
        "eye_outer_right": np.array([-0.045, 0.03, 0.07]),
        "eye_outer_left": np.array([0.045, 0.03, 0.07]),
        "mouth_corner_right": np.array([-0.025, -0.05, 0.08]),
        "mouth_corner_left": np.array([0.025, -0.05, 0.08]),
        "chin": np.array([0.0, -0.1, 0.08]),
    }
    truth = head_pose(25.0, -8.0, 4.0, (0.03, -0.02, 0.9))
    pts = np.zeros((LANDMARK_COUNT, 2))
    conf = np.zeros(LANDMARK_COUNT)
    z = np.zeros((K.height, K.width), np.float32)
    for name, p in named.items():
        c = truth.apply(torch.from_numpy(p)[None])[0].numpy()
        u, v = round(K.fx * c[0] / c[2] + K.cx), round(K.fy * c[1] / c[2] + K.cy)
        idx = detect.LANDMARK_POINTS[name]
        pts[idx] = (u, v)
        conf[idx] = 1.0
        z[v - 3 : v + 4, u - 3 : u + 4] = c[2]
    # the landmark's pixel is rounded: the point is the ray through it at its depth
    got = landmark_pose(Landmarks(pts, conf, 0.9), z, K, named)
    assert got is not None
    assert float(rotation_error_deg(got.rotation, truth.rotation)) < 1.5
    assert float((got.translation - truth.translation).norm()) < 0.004
    # fewer than 4 named points: no pose
    few = {k: named[k] for k in ("nose_tip", "chin", "eye_outer_left")}
    assert landmark_pose(Landmarks(pts, conf, 0.9), z, K, few) is None
