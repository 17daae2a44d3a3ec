"""The LiteRT landmarker on the shared sample frames: it finds the face, agrees with the mediapipe
Tasks API's own points, keeps MediaPipe's index convention, tracks, and says no face when there
is none. Skipped without the runtime (the ``landmarks`` extra) or the shared data."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests._shared import shared_data
from torchface.errors import ShapeError, TorchfaceError
from torchface.landmarks.detector import iou
from torchface.landmarks.landmarker import (
    SUBJECT_LEFT_EYE,
    SUBJECT_LEFT_IRIS,
    SUBJECT_RIGHT_EYE,
    SUBJECT_RIGHT_IRIS,
    Landmarker,
    open_landmarker,
)
from torchface.landmarks.roi import Roi
from torchface.landmarks.runtime import LandmarkRuntimeMissing

REFERENCE = Path(__file__).parent / "data" / "tasks_reference.npz"
NOSE_TIP, UPPER_LIP, LOWER_LIP, CHIN = 1, 13, 14, 152


@pytest.fixture(scope="module")
def landmarker() -> Landmarker:
    pytest.importorskip("ai_edge_litert", reason="the landmarks extra (ai-edge-litert) is not installed")
    bundle = shared_data("mediapipe", "face_landmarker.task")
    return open_landmarker(bundle)


@pytest.fixture(scope="module")
def frames() -> dict[str, np.ndarray]:
    rgb = shared_data("sample-tum-ict", "rgb")
    names = sorted(p.name for p in rgb.glob("*.png"))[:12]
    return {n: np.asarray(Image.open(rgb / n).convert("RGB")) for n in names}


def first(frames: dict[str, np.ndarray]) -> np.ndarray:
    return next(iter(frames.values()))


def test_detect_finds_the_face_inside_its_box(landmarker: Landmarker, frames: dict[str, np.ndarray]) -> None:
    rgb = first(frames)
    got = landmarker.detect(rgb)
    assert got is not None and got.presence > 0.9
    det = landmarker.last_detection
    assert det is not None and det.score > 0.5
    x0, y0, x1, y1 = det.box
    assert 0 <= x0 < x1 <= rgb.shape[1] and 0 <= y0 < y1 <= rgb.shape[0]
    # the box is the face's (brows to mouth), the mesh reaches a little past it (forehead, chin)
    w, h = x1 - x0, y1 - y0
    p = got.points
    inside = (
        (p[:, 0] > x0 - 0.25 * w)
        & (p[:, 0] < x1 + 0.25 * w)
        & (p[:, 1] > y0 - 0.25 * h)
        & (p[:, 1] < y1 + 0.25 * h)
    )
    assert inside.all()
    assert (got.confidence == 1).all()  # the whole face is in the image
    # the detector's eye keypoints sit on the mesh's eyes (image-left one first)
    for kp, (outer, inner) in zip(det.keypoints[:2], (SUBJECT_RIGHT_EYE, SUBJECT_LEFT_EYE)):
        assert np.linalg.norm(kp - (p[outer] + p[inner]) / 2) < 0.1 * w


def test_index_convention_subject_left_is_image_right(
    landmarker: Landmarker, frames: dict[str, np.ndarray]
) -> None:
    rgb = first(frames)
    got = landmarker.detect(rgb)
    assert got is not None
    p = got.points
    right_eye, left_eye = p[list(SUBJECT_RIGHT_EYE)], p[list(SUBJECT_LEFT_EYE)]
    assert right_eye[:, 0].max() < p[NOSE_TIP, 0] < left_eye[:, 0].min()  # an unmirrored frontal face
    # each iris centre lies between its own eye's corners, the eyes above the nose, the mouth below
    for iris, (outer, inner) in (
        (SUBJECT_RIGHT_IRIS, SUBJECT_RIGHT_EYE),
        (SUBJECT_LEFT_IRIS, SUBJECT_LEFT_EYE),
    ):
        lo, hi = sorted((p[outer, 0], p[inner, 0]))
        assert lo < p[iris[0], 0] < hi
        assert p[iris[0], 1] < p[NOSE_TIP, 1]
    assert p[NOSE_TIP, 1] < p[UPPER_LIP, 1] <= p[LOWER_LIP, 1] < p[CHIN, 1]
    # the model names the eyes by image side: in a mirrored image point 263 is still on the right,
    # now on the mirror image of the subject's RIGHT eye (so "subject's left" needs an unmirrored
    # camera image)
    flipped = landmarker.detect(np.ascontiguousarray(rgb[:, ::-1]))
    assert flipped is not None
    q, W = flipped.points, rgb.shape[1]
    assert q[SUBJECT_RIGHT_EYE[0], 0] < q[SUBJECT_LEFT_EYE[0], 0]
    for a, b in ((SUBJECT_LEFT_EYE[0], SUBJECT_RIGHT_EYE[0]), (SUBJECT_LEFT_IRIS[0], SUBJECT_RIGHT_IRIS[0])):
        assert np.linalg.norm(q[a] - [W - 1 - p[b, 0], p[b, 1]]) < 3.0


def test_agrees_with_the_tasks_api(landmarker: Landmarker) -> None:
    ref = np.load(REFERENCE)
    rgb_dir = shared_data("sample-tum-ict", "rgb")
    for name, want in zip(ref["frames"], ref["points"]):
        got = landmarker.detect(np.asarray(Image.open(rgb_dir / str(name)).convert("RGB")))
        assert got is not None
        err = np.linalg.norm(got.points - want, axis=1)
        # the same crops and model: differences are the warp's rounding (OpenCV's fixed point
        # here as in MediaPipe: hundredths of a pixel); 1 px would mean another ROI or mapping
        assert np.median(err) < 0.1 and err.max() < 0.5, (name, np.median(err), err.max())


def test_rotated_face_gives_the_rotated_points(landmarker: Landmarker, frames: dict[str, np.ndarray]) -> None:
    rgb = first(frames)
    base = landmarker.detect(rgb)
    assert base is not None
    # a quarter turn clockwise: the ROI must turn with the eyes for the model to see an upright face
    rot = np.ascontiguousarray(np.rot90(rgb, k=-1))
    got = landmarker.detect(rot)
    assert got is not None
    H = rgb.shape[0]
    # rot90 k=-1: image point (x, y) goes to (H - 1 - y, x)
    want = np.stack([H - 1 - base.points[:, 1], base.points[:, 0]], axis=1)
    err = np.linalg.norm(got.points - want, axis=1)
    # not exact: the detector's box on the turned (portrait, differently letterboxed) image is
    # not the turned box, and the model's answer moves a little with its crop (3.6 px here, a
    # face of 110 px); an unturned crop gives a sideways face and errors of tens of pixels
    assert np.median(err) < 6.0, np.median(err)


def test_track_follows_without_detecting(landmarker: Landmarker, frames: dict[str, np.ndarray]) -> None:
    landmarker.reset()
    calls = 0
    detector = landmarker.detector

    class Counting:
        def __call__(self, rgb: np.ndarray, max_faces: int | None = 1) -> object:
            nonlocal calls
            calls += 1
            return detector(rgb, max_faces)

    landmarker.detector = Counting()  # type: ignore[assignment]
    try:
        for rgb in frames.values():
            got = landmarker.track(rgb)
            assert got is not None
            ref = landmarker.in_roi(rgb, detector(rgb)[0].roi())
            # the tracked ROI (from last frame's mesh) and the detection's ROI see the same face
            assert np.median(np.linalg.norm(got.points - ref.points[:, :2], axis=1)) < 2.0
        assert calls == 1  # the first frame only
        # a frame without a face: tracking loses it, detects, finds none; the next face is detected
        assert landmarker.track(np.zeros_like(first(frames))) is None
        assert calls == 2
        assert landmarker.track(first(frames)) is not None
        assert calls == 3
    finally:
        landmarker.detector = detector
        landmarker.reset()


def shrunk(rgb: np.ndarray, scale: float, shift: tuple[int, int]) -> tuple[np.ndarray, int, int]:
    """The image scaled by ``scale`` (a face as if farther away) on a grey canvas of the same size,
    its corner at (x0, y0) = centred + shift."""
    img = Image.fromarray(rgb).resize(
        (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale)), Image.BILINEAR
    )
    canvas = np.full_like(rgb, 128)
    x0, y0 = (rgb.shape[1] - img.width) // 2 + shift[0], (rgb.shape[0] - img.height) // 2 + shift[1]
    canvas[y0 : y0 + img.height, x0 : x0 + img.width] = np.asarray(img)
    return canvas, x0, y0


def test_a_small_face_is_found_on_zoomed_tiles(landmarker: Landmarker, frames: dict[str, np.ndarray]) -> None:
    rgb = first(frames)
    base = landmarker.detect(rgb)
    assert base is not None
    small, x0, y0 = shrunk(rgb, 0.5, (120, -60))  # a face of ~47 px: a person at ~1.5 m
    # the whole-image pass (MediaPipe's) sees it at 9 input pixels and misses it
    assert landmarker.faces(small, zooms=()) == []
    got = landmarker.detect(small)
    assert got is not None and landmarker.last_detection is not None
    err = np.linalg.norm(got.points - (base.points * 0.5 + [x0, y0]), axis=1)
    assert np.median(err) < 1.0, np.median(err)  # image pixels of the small face
    # a region around it (say from the depth) finds it in one pass
    found = landmarker.faces(small, region=Roi(x0 + 160, y0 + 120, 200, 200))
    assert len(found) == 1
    # the same face (another crop moves the box by a few pixels)
    assert iou(found[0].box, landmarker.last_detection.box[None])[0] > 0.8


def test_blank_and_noise_give_none(landmarker: Landmarker) -> None:
    assert landmarker.detect(np.zeros((480, 640, 3), np.uint8)) is None
    assert landmarker.last_detection is None
    assert landmarker.detect(np.full((240, 320, 3), 200, np.uint8)) is None
    landmarker.reset()
    assert landmarker.track(np.zeros((480, 640, 3), np.uint8)) is None


def test_points_outside_the_image_get_no_confidence(
    landmarker: Landmarker, frames: dict[str, np.ndarray]
) -> None:
    rgb = first(frames)
    full = landmarker.detect(rgb)
    assert full is not None
    cut = int(np.median(full.points[:, 0]))  # the image cut through the middle of the face
    got = landmarker.in_roi(rgb[:, :cut].copy(), landmarker.last_detection.roi())  # type: ignore[union-attr]
    res = landmarker._result(rgb[:, :cut], got)
    assert res is not None
    outside = res.points[:, 0] > cut - 0.5
    assert outside.any() and (~outside).any()
    assert np.array_equal(res.confidence, (~outside).astype(float))


def test_bad_input_is_a_clear_error(landmarker: Landmarker) -> None:
    for bad in (
        np.zeros((48, 64), np.uint8),
        np.zeros((48, 64, 3), np.float32),
        np.zeros((48, 64, 4), np.uint8),
    ):
        with pytest.raises(ShapeError, match=r"\(H, W, 3\) uint8"):
            landmarker.detect(bad)


def test_missing_runtime_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ai_edge_litert", None)
    monkeypatch.setitem(sys.modules, "ai_edge_litert.interpreter", None)
    with pytest.raises(LandmarkRuntimeMissing, match=r"pip install 'torchface\[landmarks\]'") as e:
        open_landmarker()
    assert isinstance(e.value, TorchfaceError) and "setup.sh" in str(e.value)
