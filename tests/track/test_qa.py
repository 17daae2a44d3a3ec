"""The QA video: the overlay sits on the true face, the MP4 decodes with one frame per tracked
frame at the take's size and rate, lost and unreadable frames are marked, not dropped."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from torchface.render.offscreen import import_pyrender

try:
    import_pyrender()
    import av
    import cv2
except ImportError as e:
    pytest.skip(f"QA needs the 'render', 'video' and 'detect' extras: {e}", allow_module_level=True)

from tests.torchface.render.test_overlay import iou, rasterise  # noqa: E402
from torchface.io.table import read_weights_table, write_weights_table  # noqa: E402
from torchface.models import open_rig  # noqa: E402
from torchface.sensors.tum import read_tum_trajectory  # noqa: E402
from track.evaluate import write_truth_result  # noqa: E402
from track.qa import FrameComposer, QAConfig, QAError, run  # noqa: E402
from track.result import load_result  # noqa: E402

FRAMES = 8
LOST = 3  # a frame the "tracker" lost
BROKEN = 5  # a frame whose colour file is corrupt on disk


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from torchface.geometry.camera import Intrinsics
    from torchface.synth.sequence import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("qa")
    rig = open_rig("default")
    cfg = SynthConfig(frames=FRAMES, intrinsics=Intrinsics.kinect_v1().scaled(0.5), seed=3, yaw_deg=30.0)
    synthesize(rig, root / "take", cfg)
    write_truth_result(root / "take", root / "gt", lost={LOST})
    return root


def test_overlay_is_aligned_with_the_true_face(take: Path) -> None:
    """The QA path's mesh (tracked weights + pose = the truth here) against an independent
    rasterisation of the true vertices, and the video's tinted pixels against the same."""
    rig = open_rig("default")
    result = load_result(take / "gt")
    t, P = read_tum_trajectory(take / "take" / "groundtruth.txt")
    _, W, _ = read_weights_table(take / "take" / "weights_gt_rig.csv")
    from torchface.sensors.sources import open_source

    src = open_source(f"tum:{take / 'take'}")
    K = src.intrinsics
    Kmat = K.K().double().numpy()
    neutral = rig.neutral.double().numpy()
    deltas = rig.deltas.double().numpy()
    tris = rig.triangles.numpy()
    cfg = QAConfig(source="", result=take / "gt", rig="default", out=take / "unused.mp4")
    truths = {}
    with FrameComposer(cfg, result, rig, K) as qa:
        for i in (0, FRAMES - 1):
            # v[n, c] = neutral[n, c] + sum_k w[k] deltas[k, n, c], then cam_from_head
            v = neutral + np.einsum("k,knc->nc", W[i], deltas)
            v_cam = v @ P[i, :3, :3].T + P[i, :3, 3]
            truth = rasterise(v_cam, tris, Kmat, (K.height, K.width))
            truths[i] = truth
            _, view = qa.model_view(i)
            assert truth.sum() > 3000
            # the issue asks >= 0.95; measured 1.0 (pixel for pixel). A one-pixel slip of the
            # overlay already costs more than the margin kept here:
            assert iou(view.mask, truth) >= 0.99
            assert iou(np.roll(view.mask, 1, axis=1), truth) < 0.99
    # end to end: where the decoded video differs from the source image is the true silhouette
    out = run(replace(cfg, source=f"tum:{take / 'take'}", out=take / "aligned.mp4"))
    with av.open(str(out.video)) as c:
        decoded = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    # the legend's box in the corner changes pixels too: leave it out of the comparison
    from torchface.render.overlay import draw_legend

    with FrameComposer(cfg, result, rig, K) as qa:
        x0, y0, x1, y1 = draw_legend(np.zeros((K.height, K.width, 3), np.uint8), qa._legend)
    for i, truth in truths.items():
        image = decoded[i][: K.height, : K.width].astype(int)
        changed = np.abs(image - src[i].color.astype(int)).max(-1) > 25
        changed = cv2.morphologyEx(changed.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
        assert changed[y0:y1, x0:x1].mean() > 0.5  # the legend is there
        changed[y0:y1, x0:x1] = False
        assert not truth[y0:y1, x0:x1].any()  # and does not hide the face
        assert iou(changed, truth) >= 0.9


def test_video_decodes_with_one_frame_per_tracked_frame(take: Path) -> None:
    rgb = sorted((take / "take" / "rgb").iterdir())
    broken = take / "broken"
    import shutil

    shutil.copytree(take / "take", broken)
    (broken / "rgb" / rgb[BROKEN].name).write_bytes(b"not a png")
    cfg = QAConfig(
        source=f"tum:{broken}", result=take / "gt", rig="default", out=take / "qa.mp4",
        summary=take / "summary.png", wireframe=True, shapes=8,
    )  # fmt: skip
    calls: list[tuple[int, int]] = []
    r = run(cfg, progress=lambda d, n: calls.append((d, n)))
    assert calls[-1] == (FRAMES, FRAMES)
    assert r.frames == FRAMES and [i for i, _ in r.placeholders] == [BROKEN]
    assert "unreadable" in r.placeholders[0][1] and rgb[BROKEN].name in r.placeholders[0][1]
    assert np.isnan(r.residual_median_mm[[LOST, BROKEN]]).all()
    posed = np.delete(r.residual_median_mm, [LOST, BROKEN])
    assert np.isfinite(posed).all() and (posed < 5.0).all()  # the truth fits its own noisy depth
    with av.open(str(r.video)) as c:
        s = c.streams.video[0]
        assert s.codec_context.name == "h264" and s.codec_context.pix_fmt == "yuv420p"
        assert s.average_rate == 30
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == FRAMES
    w, h = r.size
    assert frames[0].shape == (h, w, 3) and w % 2 == 0 and h % 2 == 0
    assert (w, h) == (320 + 320, 400 + 24 + 80)  # image + right-hand column (>= 400 high), status, curves
    # the lost frame carries the red LOST border; the broken one is a grey placeholder
    top_left = slice(0, 240), slice(0, 320)
    assert frames[LOST][2, 160, 0] > 180 and frames[LOST][2, 160, 1] < 90
    broken_img = frames[BROKEN][top_left]
    assert np.median(broken_img) == pytest.approx(70, abs=6)
    assert r.summary is not None and r.summary.is_file()
    from PIL import Image

    with Image.open(r.summary) as im:
        assert im.format == "PNG" and im.size[0] >= 800
    assert not list(take.glob(".qa.*")) and not list(take.glob(".summary.*"))  # no temp files left


def test_rig_and_result_must_match(take: Path, tmp_path: Path) -> None:
    other = tmp_path / "other"
    for name in ("poses.txt", "diagnostics.json"):
        (other / name).parent.mkdir(exist_ok=True)
        (other / name).write_bytes((take / "gt" / name).read_bytes())
    t, W, names = read_weights_table(take / "gt" / "weights_rig.csv")
    write_weights_table(other / "weights_rig.csv", t, W, ["renamed", *names[1:]])
    cfg = QAConfig(source=f"tum:{take / 'take'}", result=other, rig="default", out=tmp_path / "x.mp4")
    with pytest.raises(QAError, match="renamed"):
        run(cfg)
    assert not (tmp_path / "x.mp4").exists()
    with pytest.raises(QAError, match="alpha"):
        QAConfig(source="", result=other, rig="default", out=tmp_path / "x.mp4", alpha=2.0)


def test_a_rig_other_than_the_tracked_one_is_refused(take: Path, tmp_path: Path) -> None:
    """Same shape names, another face: refused before any output, naming what differs."""
    import json
    import shutil

    from torchface.models.rig import save_rig
    from track.rig_record import rig_identity

    rig = open_rig("default")
    result = tmp_path / "gt"
    shutil.copytree(take / "gt", result)
    diag = json.loads((result / "diagnostics.json").read_text())
    diag["rig_identity"] = rig_identity(rig)  # as the tracker records it
    (result / "diagnostics.json").write_text(json.dumps(diag))
    other = save_rig(replace(rig, neutral=rig.neutral + 0.001), tmp_path / "other.npz")
    cfg = QAConfig(source=f"tum:{take / 'take'}", result=result, rig=str(other), out=tmp_path / "x.mp4")
    with pytest.raises(QAError, match=r"not the rig .* was tracked with.*sha256 differ"):
        run(cfg)
    assert not (tmp_path / "x.mp4").exists()


def test_a_source_that_is_not_the_results_is_refused(take: Path, tmp_path: Path) -> None:
    from torchface.sensors.recording import RecordingWriter
    from torchface.sensors.sources import open_source

    src = open_source(f"tum:{take / 'take'}")
    frame = src[0]
    with RecordingWriter(tmp_path / "other", frame.intrinsics, fsync=False) as w:
        w.write(frame, timestamp=frame.timestamp + 1000.0)  # another take's clock
    cfg = QAConfig(source=str(tmp_path / "other"), result=take / "gt", rig="default", out=tmp_path / "x.mp4")
    with pytest.raises(QAError, match="none of the result's .* frame times are in this source"):
        run(cfg)
    assert not (tmp_path / "x.mp4").exists()


def test_cli_on_a_tracked_take(take: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A result the real tracker wrote (first frames only), through the command line."""
    from torchface.tracking.config import load_config
    from track.batch import BatchConfig
    from track.batch import run as track
    from track.cli import main

    cfg = BatchConfig(source=f"tum:{take / 'take'}", rig="default", out=tmp_path / "tracked",
                      track=load_config(None, ["expression.fit=false"]), max_frames=3)  # fmt: skip
    track(cfg)
    out = tmp_path / "qa.mp4"
    src, res = f"tum:{take / 'take'}", str(tmp_path / "tracked")
    argv = ["qa", "--source", src, "--result", res, "--rig", "default",
            "--out", str(out), "--summary", str(tmp_path / "s.png")]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out}: 3 frames" in printed and "s.png" in printed
    with av.open(str(out)) as c:
        assert sum(1 for _ in c.decode(video=0)) == 3
    assert main([*argv[:5], "--rig", "nonexistent.npz", "--out", str(tmp_path / "y.mp4")]) == 2
    assert "nonexistent.npz" in capsys.readouterr().err


class _FailingStream:
    """A libx264 stream whose encoder fails at its ``after``-th frame (a full disk, a codec error)."""

    def __init__(self, stream, after: int) -> None:
        self._stream, self._after, self.frames = stream, after, 0

    def __getattr__(self, name: str):
        return getattr(self._stream, name)

    def encode(self, frame=None):
        if frame is not None:
            self.frames += 1
            if self.frames == self._after:
                raise OSError(28, "No space left on device")
        return self._stream.encode(frame)


@pytest.mark.parametrize("thread", [True, False])
def test_an_encoder_error_surfaces_and_leaves_no_file(
    take: Path, tmp_path: Path, monkeypatch, thread
) -> None:
    """On its own thread or on the loop's, the encoder's error is raised by run (a QAError naming
    it), the frame loop does not hang on the full queue, and neither the video nor a temp file is
    left."""
    import track.qa as qa

    opened = qa._open_video

    def failing(path, size, fps, cfg):
        container, stream = opened(path, size, fps, cfg)
        return container, _FailingStream(stream, after=2)

    monkeypatch.setattr(qa, "_open_video", failing)
    monkeypatch.setattr(qa._Encoder, "DEPTH", 1)  # the loop blocks on the queue at once
    out = tmp_path / "qa.mp4"
    cfg = QAConfig(
        source=f"tum:{take / 'take'}", result=take / "gt", rig="default", out=out, encode_thread=thread
    )
    with pytest.raises(QAError, match="encoding the QA video failed.*No space left"):
        run(cfg)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("thread", [True, False])
def test_an_error_in_the_frame_loop_stops_the_encoder(
    take: Path, tmp_path: Path, monkeypatch, thread
) -> None:
    import threading

    compose = FrameComposer.compose

    def broken(self, i, frame, why="", out=None):
        if i == 4:
            raise RuntimeError("frame 4 broke")
        return compose(self, i, frame, why, out)

    monkeypatch.setattr(FrameComposer, "compose", broken)
    out = tmp_path / "qa.mp4"
    cfg = QAConfig(
        source=f"tum:{take / 'take'}", result=take / "gt", rig="default", out=out, encode_thread=thread
    )
    with pytest.raises(RuntimeError, match="frame 4 broke"):
        run(cfg)
    assert list(tmp_path.iterdir()) == []
    assert not [t for t in threading.enumerate() if t.name.startswith("qa-")]  # encoder and reader ended


def test_the_encoder_thread_writes_the_same_video(take: Path, tmp_path: Path) -> None:
    # on a thread of its own or on the frame loop's, libx264 gets the same frames: the same file
    videos = []
    for thread in (True, False):
        out = tmp_path / f"qa-{thread}.mp4"
        cfg = QAConfig(
            source=f"tum:{take / 'take'}", result=take / "gt", rig="default", out=out, wireframe=True,
            encode_thread=thread,
        )  # fmt: skip
        assert run(cfg).frames == FRAMES
        videos.append(out.read_bytes())
    assert len(videos[0]) > 10_000 and videos[0] == videos[1]
