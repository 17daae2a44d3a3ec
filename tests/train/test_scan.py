"""Scan aggregation: fused scans beat single frames, labels survive, bad segments are reported."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchface.calibration.protocol import protocol_from_dict, script_for
from torchface.geometry.camera import Intrinsics
from torchface.models import open_rig
from torchface.render.offscreen import import_pyrender
from torchface.sensors.recording import RecordingSource, RecordingWriter
from torchface.synth.capture import CaptureSynthConfig, synthesize_capture
from train.calibrate.scan import (
    AggregateConfig,
    ScanError,
    aggregate_capture,
    fuse_offsets,
    head_yaw_deg,
    pick_keyframes,
    sample_offsets,
    surface_distance,
)

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"synthetic captures render: needs the 'render' extra ({e})", allow_module_level=True)


def expr(name: str, weights: dict | None = None) -> dict:
    return {"name": name, "instruction": name, "weights": weights or {}, "hold_s": 1.0}


PROTOCOL = protocol_from_dict(
    {
        "countdown_s": 0.5,
        "expressions": [
            expr("neutral"),
            expr("jaw_open", {"jawOpen": 0.6}),
            expr("smile", {"mouthSmileLeft": 1.0, "mouthSmileRight": 1.0}),
            expr("brows_up", {"browInnerUp": 1.0}),  # face out of view
            expr("pucker", {"mouthPucker": 1.0}),  # too few frames
            expr("blink_left", {"eyeBlinkLeft": 1.0}),  # missing
        ],
    }
)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    rig = open_rig("default")
    cfg = CaptureSynthConfig(
        fps=6, period_s=1.0, yaw_deg=10.0, pitch_deg=4.0, seed=1,
        frames={"brows_up": 3, "pucker": 2, "blink_left": 0}, out_of_view=("brows_up",), color_format="jpg",
    )  # fmt: skip
    out = tmp_path_factory.mktemp("scan") / "rec"
    res = synthesize_capture(rig, script_for(PROTOCOL, rig.names), out, cfg)
    scans, problems = aggregate_capture(f"rec:{out}", PROTOCOL, rig)
    return rig, res, scans, problems


def truth_surface(rig, label: str) -> tuple[np.ndarray, np.ndarray]:
    w = torch.from_numpy(PROTOCOL.weights_for(rig.names)[PROTOCOL.names.index(label)]).float()
    v = rig.evaluate(w)
    return v.double().numpy(), rig.normals(v).double().numpy()


def test_good_segments_fused_with_labels(capture) -> None:
    rig, res, scans, problems = capture
    assert [s.label for s in scans] == ["neutral", "jaw_open", "smile"]
    for s in scans:
        assert s.frames_total == 6 and s.frames_used >= 5
        assert s.arkit_weights == PROTOCOL.expression(s.label).weights
        N = len(s.points)
        assert 0.7 * rig.num_vertices < N
        assert s.normals.shape == (N, 3) and np.allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
        assert (
            s.colors is not None and s.colors.shape == (N, 3) and 0 <= s.colors.min() <= s.colors.max() <= 1
        )
        assert s.confidence.shape == (N,) and s.confidence.min() >= 2
        assert 0 < s.alignment_rms_m < 0.003
        assert 3 <= len(s.keyframes) <= 5
        yaws = [head_yaw_deg(k.cam_from_head) for k in s.keyframes]
        assert max(yaws) - min(yaws) > 10.0  # spread over the head turn
        k = s.keyframes[0]
        assert k.color.shape == (480, 640, 3) and k.depth.dtype == np.float32
        # the estimated pose of each fused frame is close to the truth (template = performer here)
        T_true = res.cam_from_head[s.frame_indices]
        assert np.abs(s.cam_from_head[:, :3, 3] - T_true[:, :3, 3]).max() < 0.004


def test_fused_scan_is_closer_to_the_truth_than_a_single_frame(capture) -> None:
    rig, res, scans, problems = capture
    src = RecordingSource(res.out)
    for s in scans:
        tv, tn = truth_surface(rig, s.label)
        fused, _ = surface_distance(s.points, tv, tn)
        # one frame's depth points, put into the model frame by the TRUE pose (no alignment error)
        j = int(s.frame_indices[0])
        f = src[j]
        K = f.intrinsics
        vv, uu = np.nonzero((f.depth > 0) & (f.depth < 1.2))  # not the wall
        z = f.depth[vv, uu].astype(np.float64)
        P = np.stack(((uu - K.cx) / K.fx * z, (vv - K.cy) / K.fy * z, z), axis=1)
        T = res.cam_from_head[j]
        single, near = surface_distance((P - T[:3, 3]) @ T[:3, :3], tv, tn)
        single = single[near < 0.004]  # the face's points (a gate that flatters the single frame)
        assert single.size > 5000
        fm, fp = np.median(fused), np.percentile(fused, 95)
        sm, sp = np.median(single), np.percentile(single, 95)
        assert fm < 0.7 * sm, (s.label, fm, sm)
        assert fp < 0.8 * sp, (s.label, fp, sp)


def test_bad_segments_reported_by_name(capture) -> None:
    rig, res, scans, problems = capture
    text = "\n".join(problems)
    assert "segment 'blink_left': missing from the capture" in text
    assert "segment 'brows_up': face not found in any of its 3 frames" in text
    assert "segment 'pucker': too few valid frames: 2 of 2 aligned, 3 needed" in text
    assert len([p for p in problems if p.startswith("segment")]) == 3, problems


def copy(src_dir, dst_dir, keep=lambda label: True, labels: bool = True) -> None:
    src = RecordingSource(src_dir)
    with RecordingWriter(dst_dir, src.intrinsics, fsync=False, meta=src.header["meta"]) as w:
        for f in src:
            if keep(f.segment):
                w.write((f.color, f.depth), timestamp=f.timestamp, segment=f.segment if labels else None)


def test_unlabelled_capture_is_split_by_timing(capture, tmp_path) -> None:
    rig, res, scans, problems = capture
    copy(res.out, tmp_path / "raw", keep=lambda s: s in ("neutral", "smile"), labels=False)
    got, probs = aggregate_capture(f"rec:{tmp_path / 'raw'}", PROTOCOL, rig)
    assert [s.label for s in got] == ["neutral", "smile"]
    want = {s.label: s for s in scans}
    for s in got:
        assert s.frames_total == want[s.label].frames_total
        np.testing.assert_allclose(s.points, want[s.label].points, atol=1e-9)
    assert any("'jaw_open': missing" in p and "scheduled time" in p for p in probs)


class Stream:
    """A live-like source: iteration only, no random access (keyframes are kept while streaming)."""

    def __init__(self, rec: RecordingSource) -> None:
        self.rec, self.intrinsics, self.fps, self.skipped = rec, rec.intrinsics, rec.fps, []

    def __iter__(self):
        return iter(self.rec)

    def segments(self):
        return self.rec.segments()

    def close(self) -> None:
        pass


def test_streamed_source_gives_the_same_scans(capture, tmp_path) -> None:
    rig, res, scans, problems = capture
    copy(res.out, tmp_path / "live", keep=lambda s: s == "neutral")
    got, _ = aggregate_capture(Stream(RecordingSource(tmp_path / "live")), PROTOCOL, rig)
    np.testing.assert_allclose(got[0].points, scans[0].points, atol=1e-9)
    assert 3 <= len(got[0].keyframes) <= 5
    for k in got[0].keyframes:  # each keyframe is the frame its pose belongs to
        j = list(got[0].frame_indices).index(k.frame_index)
        np.testing.assert_array_equal(k.cam_from_head, got[0].cam_from_head[j])


def test_pick_keyframes_spreads_over_the_turn() -> None:
    yaw = np.linspace(-25, 25, 31)
    a = np.stack((yaw, np.zeros_like(yaw)), 1)
    picked = pick_keyframes(a, 4)
    assert len(picked) == 4 and picked == sorted(picked, key=lambda i: yaw[i])
    assert {0, 15, 30} <= set(picked)
    assert pick_keyframes(a[:2], 4) == [0, 1]


def test_missing_neutral_is_fatal(capture, tmp_path) -> None:
    rig, res, scans, problems = capture
    copy(res.out, tmp_path / "no-neutral", keep=lambda s: s == "pucker")
    with pytest.raises(ScanError, match="neutral.*missing"):
        aggregate_capture(f"rec:{tmp_path / 'no-neutral'}", PROTOCOL, rig)


def test_failed_neutral_is_fatal(capture, tmp_path) -> None:
    rig, res, scans, problems = capture
    copy(res.out, tmp_path / "few", keep=lambda s: s == "neutral")
    with pytest.raises(ScanError, match="neutral.*too few valid frames"):
        aggregate_capture(f"rec:{tmp_path / 'few'}", PROTOCOL, rig, AggregateConfig(min_frames=9))


# ----------------------------------------------------------------------------------- the maths
def test_sample_offsets_on_a_plane_against_the_analytic_intersection() -> None:
    K = Intrinsics(320, 240, 300.0, 300.0, 159.5, 119.5)
    z0 = 0.75  # exact in float32
    depth = np.full((240, 320), z0, np.float32)  # a fronto-parallel plane
    rng = np.random.default_rng(0)
    V = 200
    x = np.column_stack(
        (rng.uniform(-0.1, 0.1, V), rng.uniform(-0.08, 0.08, V), z0 + rng.uniform(-0.01, 0.01, V))
    )
    n = np.column_stack((rng.uniform(-0.3, 0.3, V), rng.uniform(-0.3, 0.3, V), -np.ones(V)))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    T = np.eye(4)  # model frame = camera frame
    s, _ = sample_offsets(x, n, T, depth, K)
    # the line x + s n meets the plane z = z0 at s = (z0 - x_z) / n_z
    np.testing.assert_allclose(s, (z0 - x[:, 2]) / n[:, 2], atol=1e-9)
    # a hole or an offset beyond the gate gives no sample
    depth[:, :160] = 0
    s2, _ = sample_offsets(x, n, T, depth, K, max_offset_m=0.005)
    u = K.fx * x[:, 0] / x[:, 2] + K.cx
    assert np.isnan(s2[u < 150]).all()
    far = np.abs((z0 - x[:, 2]) / n[:, 2]) > 0.005
    assert np.isnan(s2[far]).all() and np.isfinite(s2[(u > 170) & ~far]).all()


def test_fuse_offsets_against_a_loop() -> None:
    rng = np.random.default_rng(1)
    S = rng.normal(0.0, 0.001, (9, 50))
    S[rng.random(S.shape) < 0.2] = np.nan
    S[0, :10] = 0.02  # outliers
    S[:, 49] = np.nan
    fused, cnt, _ = fuse_offsets(S, inlier_m=0.003)
    for v in range(50):
        col = S[:, v][np.isfinite(S[:, v])]
        if col.size == 0:
            assert np.isnan(fused[v]) and cnt[v] == 0
            continue
        med = np.median(col)
        keep = col[np.abs(col - med) <= 0.003]
        assert cnt[v] == keep.size and fused[v] == pytest.approx(keep.mean(), abs=1e-15)
