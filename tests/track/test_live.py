"""``torchface-track live`` on fakenect replays through the real libfreenect fakenect library.

A synthetic take of the default rig is written in libfreenect's record layout
(``torchface.synth``), replayed by Debian's fakenect in the Kinect reader's child process, tracked
live with recording on; then checked against ``batch`` on exactly the frames the live loop tracked,
the recording against the source frames, Ctrl-C and ``kill -9`` mid-take.
"""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from torchface.render.offscreen import import_pyrender
from torchface.sensors.fakenect import FakenectSource, FakenectUnavailableError, FakenectWriter, fakenect_env
from torchface.sensors.recording import RecordingSource, RecordingWriter, depth_m_to_units
from torchface.tracking.config import load_config
from track.batch import BatchConfig
from track.batch import run as batch_run
from track.live import LiveConfig, Mailbox, run

try:
    import_pyrender()
except ImportError as e:
    pytest.skip(f"rendering the take needs the 'render' extra: {e}", allow_module_level=True)
if importlib.util.find_spec("freenect") is None:
    pytest.skip("the freenect binding is not installed (the 'kinect' extra)", allow_module_level=True)

REPO = Path(__file__).resolve().parents[2]
# a small expression fit keeps the tests quick; the weights still move
SETTINGS = [
    "expression.solver.outer_iterations=1",
    "expression.solver.inner_iterations=2",
    "expression.solver.max_vertices=800",
    "rigid.max_points=600",
]
# live and batch compared on the frames a paced replay tracked: batch sees them under other
# indices and without the dropped ones between them, and live runs the rig's updates in a worker
# thread; so the rig's updates would land elsewhere, and the landmarks (tracked from frame to
# frame, the dropped frames included in live) differ by a fraction of a pixel
NO_ADAPT = load_config(None, [*SETTINGS, "adapt.enabled=false", "expression.landmarks.enabled=false"])
CFG = load_config(None, SETTINGS)
N = 16  # frames of the take


@pytest.fixture(scope="module")
def take(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from torchface.models import open_rig
    from torchface.synth.sequence import SynthConfig, synthesize

    root = tmp_path_factory.mktemp("live") / "take"
    synthesize(open_rig("default"), root, SynthConfig(frames=N, fps=30.0, format="fakenect", seed=3))
    try:
        fakenect_env(root)
    except FakenectUnavailableError as e:
        pytest.skip(f"fakenect replay unavailable: {e}")
    return root


@pytest.fixture(scope="module")
def slow_take(take: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same frames at 4 Hz (4 s): long enough to interrupt mid-take."""
    src = FakenectSource(take)
    root = tmp_path_factory.mktemp("slow") / "take"
    with FakenectWriter(root, src.intrinsics) as w:
        for i, e in enumerate(src.entries):
            w.write_raw(
                src[i].color, src.raw_depth(i), timestamp=e.timestamp * 7.5, counter=e.data["counter"]
            )
    return root


def _by_timestamp(src: FakenectSource) -> dict[float, int]:
    return {round(e.timestamp, 6): i for i, e in enumerate(src.entries)}


def _check_recording(rec: Path, take: Path, expect_frames: int | None = None) -> list[int]:
    """Every recorded frame equals the source frame of its counter (depth to the stored mm)."""
    src = FakenectSource(take)
    got = RecordingSource(rec)
    counters = []
    for f in got:
        c = int(f.extra["counter"])
        ref = src[c]
        assert np.array_equal(f.color, ref.color), f"colour of counter {c}"
        mm = depth_m_to_units(ref.depth, 0.001, "ref").astype(np.float32) * np.float32(0.001)
        assert np.array_equal(f.depth, mm), f"depth of counter {c}"
        assert f.timestamp == ref.timestamp
        counters.append(c)
    if expect_frames is not None:
        assert len(got) == expect_frames
    assert counters == sorted(counters)
    return counters


def test_fakenect_live_with_recording_equals_batch_of_the_tracked_frames(take: Path, tmp_path: Path) -> None:
    out, rec = tmp_path / "out", tmp_path / "rec"
    res = run(LiveConfig(source=f"fakenect:{take}", rig="default", out=out, record=rec, track=NO_ADAPT))
    s = res.stats
    assert res.stopped_by == "end" and res.error is None, s
    assert s["tracked"] + s["dropped"] == s["frames_in"]  # every delivered frame tracked or dropped
    assert s["latency_ms"]["median"] > 0 and s["paced"] == "sensor"
    assert s["depth_mode"].startswith("disparity")
    # the recording made while tracking: every delivered frame, identical to the source's
    assert s["record_written"] + s["record_dropped"] == s["frames_in"]
    recorded = _check_recording(rec, take, expect_frames=s["record_written"])
    # what the sensor side lost is counted too: the delivered counters span every frame
    # (frames replaced before the first delivered one count too, hence <=)
    assert (
        recorded[-1] >= N - 2 and recorded[-1] - recorded[0] + 1 <= s["frames_in"] + s["sensor_dropped"] <= N
    )
    assert s["dropped_share"] == pytest.approx(
        (s["dropped"] + s["sensor_dropped"]) / (s["frames_in"] + s["sensor_dropped"]), abs=1e-4
    )
    diag = json.loads((out / "diagnostics.json").read_text())
    assert diag["live"]["dropped"] == s["dropped"] and diag["frames"] == s["tracked"]
    # batch on exactly the frames the live loop tracked (same raw disparity, timestamps, intrinsics)
    src = FakenectSource(take)
    pos = _by_timestamp(src)
    tracked = [pos[round(f["timestamp"], 6)] for f in diag["per_frame"]]
    sub = tmp_path / "tracked"
    with FakenectWriter(sub, src.intrinsics) as w:
        for i in tracked:
            w.write_raw(src[i].color, src.raw_depth(i), timestamp=src.entries[i].timestamp)
    b = batch_run(
        BatchConfig(source=f"fakenect:{sub}", rig="default", out=tmp_path / "batch", track=NO_ADAPT)
    )
    assert b.frames == len(tracked)
    for name in ("poses.txt", "weights_rig.csv", "weights.csv"):
        assert (out / name).read_text() == (b.out / name).read_text(), name
    bd = json.loads(b.diagnostics.read_text())
    strip = ("timings_ms", "index")
    assert [{k: v for k, v in f.items() if k not in strip} for f in diag["per_frame"]] == [
        {k: v for k, v in f.items() if k not in strip} for f in bd["per_frame"]
    ]


def test_recording_in_lockstep_equals_batch(take: Path, tmp_path: Path) -> None:
    # a recording without --realtime: each frame waits for the tracker, nothing dropped
    res = run(LiveConfig(source=str(take), rig="default", out=tmp_path / "live", track=CFG))
    assert res.stats["dropped"] == 0 and res.stats["tracked"] == len(FakenectSource(take))
    b = batch_run(BatchConfig(source=str(take), rig="default", out=tmp_path / "batch", track=CFG))
    for name in ("poses.txt", "weights_rig.csv", "weights.csv"):
        assert (tmp_path / "live" / name).read_text() == (b.out / name).read_text(), name


def test_realtime_pacing_drops_stale_frames_and_counts_them(take: Path, tmp_path: Path) -> None:
    # the take's frames 200 Hz apart: paced at their timestamps, the tracker cannot keep up
    src = FakenectSource(take)
    fast = tmp_path / "fast"
    with RecordingWriter(fast, src.intrinsics, fsync=False) as w:
        for i in range(8):
            w.write(src[i], timestamp=i / 200.0)
    res = run(LiveConfig(source=f"rec:{fast}", rig="default", realtime=True, out=tmp_path / "o", track=CFG))
    s = res.stats
    assert s["frames_in"] == 8 and s["dropped"] > 0 and s["tracked"] + s["dropped"] == 8
    assert 0 <= s["dropped_before_first_result"] <= s["dropped"]  # the start's drops, told apart
    t = [f["timestamp"] for f in json.loads((tmp_path / "o" / "diagnostics.json").read_text())["per_frame"]]
    assert t == sorted(t) and t[-1] == pytest.approx(7 / 200.0)  # the last (newest) frame is tracked


def test_mailbox_keeps_only_the_newest() -> None:
    m = Mailbox()
    for i in range(5):
        m.put(i)
    assert m.get(0.01) == 4 and m.dropped == 4 and m.get(0.01) is None
    m.put(7)
    m.close()
    assert m.get(0.01) == 7 and m.done


def _count_lines(path: Path) -> int:
    try:
        return sum(1 for line in path.read_text().splitlines() if line and not line.startswith("#"))
    except FileNotFoundError:
        return 0


def test_sigint_leaves_every_output_complete(slow_take: Path, tmp_path: Path) -> None:
    from track.cli import main

    out, rec = tmp_path / "out", tmp_path / "rec"

    def interrupt() -> None:
        deadline = time.monotonic() + 60
        while _count_lines(out / "poses.txt.partial") < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)  # a real SIGINT through the CLI's handler

    threading.Thread(target=interrupt, daemon=True).start()
    args = [
        "live",
        "--source",
        f"fakenect:{slow_take}",
        "--rig",
        "default",
        "--out",
        str(out),
        "--record",
        str(rec),
    ]
    assert main([*args, *[x for s in SETTINGS for x in ("--set", s)]]) == 0
    diag = json.loads((out / "diagnostics.json").read_text())
    live = diag["live"]
    assert live["stopped_by"] == "interrupt" and 3 <= live["tracked"] < N
    assert not list(out.glob("*.partial*"))
    from torchface.io.livelink import read_livelink_csv
    from torchface.io.table import read_weights_table
    from torchface.sensors.tum import read_tum_trajectory

    times, _ = read_tum_trajectory(out / "poses.txt")
    assert len(times) == diag["frames_with_pose"] and len(
        read_weights_table(out / "weights_rig.csv")[0]
    ) == len(times)
    assert len(read_livelink_csv(out / "weights.csv").weights) == len(times)
    # the recording is complete: every frame the sensor delivered, nothing half-written
    assert RecordingSource(rec).skipped == []
    _check_recording(rec, slow_take, expect_frames=live["frames_in"])


def _readers_of(take: Path) -> list[int]:
    """Pids of live processes replaying ``take`` (their FAKENECT_PATH)."""
    pids = []
    want = f"FAKENECT_PATH={take.resolve()}".encode()
    for p in Path("/proc").iterdir():
        if p.name.isdigit():
            try:
                if want in (p / "environ").read_bytes().split(b"\0"):
                    pids.append(int(p.name))
            except OSError:
                continue
    return pids


def test_kill_9_leaves_the_recording_readable(slow_take: Path, tmp_path: Path) -> None:
    out, rec = tmp_path / "out", tmp_path / "rec"
    cmd = [sys.executable, "-m", "track.cli", "live", "--source", f"fakenect:{slow_take}", "--rig", "default"]
    cmd += ["--out", str(out), "--record", str(rec), *[x for s in SETTINGS for x in ("--set", s)]]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 90

        # the recorder runs ahead of the tracker (more so on a loaded machine): wait for both
        def started() -> bool:
            return _count_lines(rec / "frames.jsonl") >= 4 and _count_lines(out / "poses.txt.partial") >= 1

        while not started() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()[-2000:] if proc.stderr else ""
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    got = RecordingSource(rec)
    assert len(got) >= 4 and all(s.reason.startswith("truncated last index line") for s in got.skipped)
    _check_recording(rec, slow_take, expect_frames=len(got))
    # the tracking outputs so far are there too, line by line
    assert _count_lines(out / "poses.txt.partial") >= 1
    for line in (out / "diagnostics.partial.jsonl").read_text().splitlines()[:-1]:
        json.loads(line)
    from track.result import load_result

    res = load_result(out)  # an incomplete result: every frame written, with its pose and weights
    assert not res.complete and res.frames >= 1
    assert np.isfinite(res.weights[res.posed()]).all() and np.isfinite(res.cam_from_head[res.posed()]).all()
    # the fakenect reader child does not outlive its parent (its next write meets a closed pipe)
    deadline = time.monotonic() + 10
    while _readers_of(slow_take) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _readers_of(slow_take) == []


def test_vmc_sink_streams_each_frame(take: Path, tmp_path: Path) -> None:
    if importlib.util.find_spec("torchface.stream.vmc") is None:
        pytest.skip("torchface.stream.vmc (VmcSender) is not in the tree yet: another helper writes it")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.2)
    port = sock.getsockname()[1]
    packets: list[bytes] = []

    def listen() -> None:
        end = time.monotonic() + 60
        while time.monotonic() < end and not done.is_set():
            try:
                packets.append(sock.recv(65536))
            except TimeoutError:
                continue

    done = threading.Event()
    th = threading.Thread(target=listen, daemon=True)
    th.start()
    out = tmp_path / "out"
    res = run(LiveConfig(source=str(take), rig="default", out=out, vmc=f"127.0.0.1:{port}", track=CFG))
    time.sleep(0.3)
    done.set()
    th.join()
    sock.close()
    from pythonosc.osc_bundle import OscBundle

    from torchface.io.table import read_weights_table

    jaw = []  # the JawOpen value of each frame, in order
    for p in packets:
        for m in OscBundle(p):
            if m.address == "/VMC/Ext/Blend/Val" and m.params[0] == "JawOpen":
                jaw.append(m.params[1])
    _, W, names = read_weights_table(out / "weights_rig.csv")
    assert res.stats["tracked"] == len(W) and len(jaw) == len(W)
    assert np.allclose(jaw, W[:, names.index("jawOpen")], atol=1e-6)  # OSC floats are float32
    assert np.ptp(jaw) > 0  # the fitted expression moves


def test_stall_mid_take_ends_with_an_error_and_keeps_outputs(
    take: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from track.cli import main

    # from counter 8 on, the colour frames carry other counters: libfreenect delivers nothing pairable
    stalled = tmp_path / "stalled"
    src = FakenectSource(take)
    with FakenectWriter(stalled, src.intrinsics) as w:
        for i, e in enumerate(src.entries):
            w.write_raw(src[i].color, src.raw_depth(i), timestamp=e.timestamp, counter=e.data["counter"])
    index = stalled / "INDEX.txt"
    lines = []
    for line in index.read_text().splitlines():
        head, _, tail = line.rpartition("-")
        c = int(tail.split(".")[0])
        if line.startswith("r-") and c >= 8:
            new = f"{head}-{c + 1000}.ppm"
            (stalled / line).rename(stalled / new)
            line = new
        lines.append(line)
    index.write_text("\n".join(lines) + "\n")
    out, rec = tmp_path / "out", tmp_path / "rec"
    args = [
        "live",
        "--source",
        f"fakenect:{stalled}",
        "--rig",
        "default",
        "--out",
        str(out),
        "--record",
        str(rec),
    ]
    code = main([*args, "--timeout", "1", *[x for s in SETTINGS for x in ("--set", s)]])
    err = capsys.readouterr().err
    assert code == 2 and "no frame within 1 s" in err, err[-2000:]
    live = json.loads((out / "diagnostics.json").read_text())["live"]
    assert live["stopped_by"] == "error" and "no frame within" in live["error"]
    counters = _check_recording(rec, take, expect_frames=live["frames_in"])
    assert counters and max(counters) <= 7


def test_existing_recording_is_refused_before_any_output(take: Path, tmp_path: Path) -> None:
    from torchface.sensors._images import SourceError

    rec = tmp_path / "rec"
    with RecordingWriter(rec, FakenectSource(take).intrinsics, fsync=False):
        pass
    with pytest.raises(SourceError, match="already holds a recording"):
        run(LiveConfig(source=str(take), rig="default", out=tmp_path / "out", record=rec, track=CFG))
    assert not (tmp_path / "out").exists()


def test_livelink_sink_streams_each_tracked_frame(take: Path, tmp_path: Path) -> None:
    """The tracked take over Live Link Face UDP to 127.0.0.1: every packet decoded by decoders that
    share nothing with the sender (one from Unreal's reader, pylivelinkface) carries the frame's
    row of our own weights.csv — the 52 shapes and the eye columns by name, in Unreal's order — its
    timecode as the frame time, and the head angles of the pose in poses.txt."""
    from tests._livelink import EAR_FACE_BLEND_SHAPE, Receiver, decode_pylivelinkface, decode_unreal
    from torchface.io.livelink import head_yaw_pitch_roll, parse_timecode, read_livelink_csv
    from track.result import load_result

    rx = Receiver()
    out = tmp_path / "out"
    try:
        res = run(LiveConfig(source=str(take), rig="default", out=out, livelink=f"127.0.0.1:{rx.port}",
                             subject="Kinect Face", track=CFG))  # fmt: skip
        data = rx.drain(N, timeout_s=2.0)
    finally:
        rx.close()
    csv_take = read_livelink_csv(out / "weights.csv")
    tracked = load_result(out)
    posed = np.nonzero(tracked.has_pose)[0]
    assert res.stats["tracked"] == len(csv_take) == len(data) == len(posed) > N // 2
    rows = (out / "weights.csv").read_text().splitlines()
    header = rows[0].split(",")
    decoders = [decode_unreal]
    if importlib.util.find_spec("pylivelinkface") is not None:
        decoders.append(decode_pylivelinkface)
    for decode in decoders:
        for k, d in enumerate(data):
            p = decode(d)
            assert (p.version, p.subject, p.rate) == (6, "Kinect Face", (60, 1))
            assert list(p.values) == EAR_FACE_BLEND_SHAPE
            cells = rows[k + 1].split(",")
            h, m, s, f = parse_timecode(cells[0])
            assert p.frame + p.sub_frame == pytest.approx(((h * 60 + m) * 60 + s) * 60 + f, abs=1.1e-3)
            row = dict(zip(header[2:], map(float, cells[2:])))
            for name in EAR_FACE_BLEND_SHAPE[:52] + EAR_FACE_BLEND_SHAPE[55:]:
                assert p.values[name] == pytest.approx(row[name], abs=2e-6), (k, name)
            head = head_yaw_pitch_roll(tracked.cam_from_head[posed[k]])
            np.testing.assert_allclose([p.values[n] for n in EAR_FACE_BLEND_SHAPE[52:55]], head, atol=1e-5)
    jaw = [decode_unreal(d).values["JawOpen"] for d in data]
    yaw = [decode_unreal(d).values["HeadYaw"] for d in data]
    assert np.ptp(jaw) > 0 and np.ptp(yaw) > 1e-3  # the fitted expression and the head move


@pytest.mark.parametrize(
    "kw, what",
    [({"vmc": "::1:39539"}, "--vmc"), ({"livelink": "h:3_9"}, "--livelink"),
     ({"livelink": "127.0.0.1", "subject": ""}, "--subject")],
)  # fmt: skip
def test_a_bad_stream_option_fails_before_anything_opens(tmp_path: Path, kw: dict, what: str) -> None:
    from torchface.errors import TorchfaceError

    with pytest.raises(TorchfaceError, match=what):
        run(LiveConfig(source=str(tmp_path / "no-such-source"), rig=str(tmp_path / "no-rig.npz"), **kw))


def test_kinect_without_a_device_is_one_message_and_writes_nothing(
    tmp_path: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """Issue 20: no Kinect on the bus: one clear line (not libfreenect's, run together), and no
    --out or --record folder left behind with header-only files."""
    from torchface.sensors.devices import DeviceError, list_devices
    from track.cli import main

    try:
        if any(d.part == "camera" for d in list_devices()):
            pytest.skip("a Kinect is plugged in")
    except DeviceError as e:
        pytest.skip(str(e))
    out, rec = tmp_path / "out", tmp_path / "rec"
    code = main(["live", "--source", "kinect", "--rig", "default", "--out", str(out), "--record", str(rec)])
    captured = capfd.readouterr()  # the file descriptors: a child's or libfreenect's prints too
    assert code == 2
    lines = [ln for ln in (captured.out + captured.err).splitlines() if ln.strip()]
    assert len(lines) == 1, lines
    assert "Kinect 0: no Kinect v1 camera on the USB bus" in lines[0] and "`torchface devices`" in lines[0]
    assert not out.exists() and not rec.exists()


def test_stream_sink_holds_the_last_tracked_frame_through_lost_ones() -> None:
    import torch

    from torchface.geometry.transforms import Rigid
    from torchface.tracking.tracker import FrameResult
    from track.live import StreamSink

    sent: list[tuple[np.ndarray, np.ndarray, float]] = []

    class Sender:
        def send_frame(self, weights: np.ndarray, pose: np.ndarray, timestamp: float) -> bool:
            sent.append((weights, pose, timestamp))
            return True

    def result(k: int, lost: bool) -> FrameResult:
        pose = None if lost else Rigid(torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, 0.5 + k]))
        w = None if lost else torch.full((2,), 0.1 * k)
        status = "lost" if lost else "tracking"
        return FrameResult(index=k, timestamp=k / 30, status=status, cam_from_head=pose,
                           cam_from_head_raw=pose, weights=w, rmse_m=0.0, inlier_ratio=1.0,
                           iterations=1, converged=not lost)  # fmt: skip

    sink = StreamSink(Sender())
    for k, lost in enumerate([True, False, True, True, False]):
        sink(result(k, lost), None)  # type: ignore[arg-type]
    assert [t for _, _, t in sent] == [1 / 30, 2 / 30, 3 / 30, 4 / 30]  # nothing before the first lock
    np.testing.assert_allclose(sent[1][0], sent[0][0])  # lost frames repeat frame 1
    np.testing.assert_allclose(sent[2][1], sent[0][1])
    np.testing.assert_allclose(sent[3][1][:3, 3], [0.0, 0.0, 4.5])


def test_outputs_are_written_off_the_tracking_thread(
    take: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The result files and the caller's sinks run in the output thread: a sink held up until
    the tracker has tracked every frame (it would deadlock on the tracking thread) still gets
    every result in order, after the writer wrote it, and the files are whole at the end."""
    import torchface.tracking.tracker as tracking
    from track.outputs import ResultWriter

    processed: list[int] = []
    real_open = tracking.open_tracker

    def counting(*args: object, **kw: object) -> object:
        tracker = real_open(*args, **kw)  # type: ignore[arg-type]
        process = tracker.process

        def spy(frame: object) -> object:
            r = process(frame)  # type: ignore[arg-type]
            processed.append(r.index)
            return r

        tracker.process = spy  # type: ignore[method-assign]
        return tracker

    monkeypatch.setattr(tracking, "open_tracker", counting)
    write_threads: list[str] = []
    real_write = ResultWriter.write

    def write(self: ResultWriter, r: object) -> None:
        write_threads.append(threading.current_thread().name)
        real_write(self, r)  # type: ignore[arg-type]

    monkeypatch.setattr(ResultWriter, "write", write)
    n = len(FakenectSource(take))
    out = tmp_path / "out"

    class Held:
        def __init__(self) -> None:
            self.seen: list[tuple[int, int, str]] = []  # (index, frames written before, thread)

        def __call__(self, result: object, frame: object) -> None:
            deadline = time.monotonic() + 60
            while len(processed) < n and time.monotonic() < deadline:
                time.sleep(0.01)
            self.seen.append((result.index, _count_lines(out / "diagnostics.partial.jsonl"),  # type: ignore[attr-defined]
                              threading.current_thread().name))  # fmt: skip

        def close(self) -> None:
            pass

    held = Held()
    res = run(LiveConfig(source=str(take), rig="default", out=out, track=CFG), sinks=[held])
    assert res.stopped_by == "end" and res.stats["tracked"] == n == len(processed)
    assert [i for i, _, _ in held.seen] == processed  # every result, in order
    assert {t for _, _, t in held.seen} == {"outputs"} and set(write_threads) == {"outputs"}
    assert all(written >= k + 1 for k, (_, written, _) in enumerate(held.seen))  # after the writer
    assert json.loads((out / "diagnostics.json").read_text())["frames"] == n
    parts = res.stats["latency_parts_ms"]
    assert set(parts) == {"capture_to_mailbox", "in_mailbox", "tracking"}
    assert all(parts[p]["median"] >= 0 for p in parts) and res.stats["outputs_max_backlog"] >= 1


def test_a_failing_output_fails_the_run_and_keeps_the_partial_result(take: Path, tmp_path: Path) -> None:
    class Full:
        calls = 0

        def __call__(self, result: object, frame: object) -> None:
            self.calls += 1
            if self.calls == 3:
                raise OSError(28, "No space left on device")

        def close(self) -> None:
            pass

    out = tmp_path / "out"
    with pytest.raises(OSError, match="No space left"):
        run(LiveConfig(source=str(take), rig="default", out=out, track=CFG), sinks=[Full()])
    assert (out / "incomplete.json").is_file() and not (out / "diagnostics.json").exists()
    from track.result import load_result

    assert load_result(out).frames >= 3  # what was written before the failure stays readable
    assert not [t for t in threading.enumerate() if t.name in ("outputs", "sensor")]


def test_live_adapts_the_rig_and_writes_it(take: Path, tmp_path: Path) -> None:
    cfg = load_config(None, [*SETTINGS, "adapt.interval=3", "adapt.min_keyframes=2"])
    res = run(LiveConfig(source=str(take), rig="default", out=tmp_path / "live", track=cfg))
    assert res.stats["tracked"] == len(FakenectSource(take))
    diag = json.loads((tmp_path / "live" / "diagnostics.json").read_text())
    assert diag["adaptation"]["rig"] == "rig.npz" and diag["adaptation"]["updates"]
    from torchface.models import open_rig

    assert open_rig(tmp_path / "live" / "rig.npz").names == open_rig("default").names
