"""The Kinect source on the real libfreenect: replays through Debian's fakenect library (in a child
process, as LD_PRELOAD must be set at process start), stalls, a dying reader, no device."""

from __future__ import annotations

import importlib.util
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from torchface.geometry.camera import Intrinsics
from torchface.sensors._images import SourceError
from torchface.sensors.fakenect import FakenectSource, FakenectUnavailableError, FakenectWriter, fakenect_env

if importlib.util.find_spec("freenect") is None:
    pytest.skip("the freenect binding is not installed (the 'kinect' extra)", allow_module_level=True)

from torchface.sensors.kinect import (  # noqa: E402
    PIPE_BYTES,
    KinectProcessSource,
    KinectSource,
    fakenect_replay_source,
    replay_view,
    summarize_library_output,
)

K = Intrinsics(640, 480, 530.0, 528.0, 320.5, 241.0)  # not the default: the sidecar must be used


def _arrays(i: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(i)
    color = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
    disp = rng.integers(400, 1100, (480, 640)).astype(np.uint16)
    disp[:10] = 2047  # no reading
    return color, disp


def _write(root: Path, n: int, fps: float = 30.0, t0: float = 1000.0) -> Path:
    with FakenectWriter(root, K) as w:
        for i in range(n):
            w.write_raw(*_arrays(i), timestamp=t0 + i / fps)
    return root


def _env(rec: Path) -> dict[str, str]:
    try:
        return fakenect_env(rec)
    except FakenectUnavailableError as e:
        pytest.skip(f"fakenect replay unavailable: {e}")


def test_replay_through_libfakenect_gives_the_recorded_frames(tmp_path: Path) -> None:
    rec = _write(tmp_path / "rec", 12)
    _env(rec)
    ref = FakenectSource(rec)
    with fakenect_replay_source(rec, timeout_s=2.0) as src:
        assert src.intrinsics == K  # from the recording's intrinsics.json
        assert src.info()["depth_mode"].startswith("disparity")
        if sys.platform == "linux":  # a frame crosses the pipe in a few reads (kinect._grow_pipe)
            import fcntl

            assert fcntl.fcntl(src._fd, 1032) >= min(PIPE_BYTES, 1 << 20)  # F_GETPIPE_SZ
        frames = list(src)  # ends by itself at the recording's end
        info = src.info()
    counters = [f.extra["counter"] for f in frames]
    # in order, up to the end (fakenect may swallow the very last frame: see the module docstring);
    # frames lost on the way (the first colour frame plays before its stream starts; a loaded
    # machine may make the reader replace one) are counted
    assert counters == sorted(set(counters)) and counters[-1] >= 10, (counters, info)
    lost = info["counter_gaps"] + info["dropped_in_reader"]
    assert counters[-1] - counters[0] + 1 <= len(frames) + lost and len(frames) >= 8, (counters, info)
    for f in frames:
        r = ref[f.extra["counter"]]
        assert np.array_equal(f.color, r.color)
        assert f.depth.dtype == np.float32 and np.array_equal(f.depth, r.depth)  # the same disparity model
        assert f.timestamp == r.timestamp  # the recording's clock, matched by counter
        assert f.extra["rgb_counter"] == f.extra["counter"]
        assert abs(f.extra["host_time"] - time.time()) < 60  # the host's clock, not the recording's
    # fakenect paces itself at the recording's rate (30 Hz): 11 frame steps take >= ~0.3 s
    host = [f.extra["host_monotonic"] for f in frames]
    assert host == sorted(host)
    assert host[-1] - host[0] > 0.8 * (counters[-1] - counters[0]) / 30.0


_IN_PROCESS = """
import json, os, sys
from torchface.sensors.kinect import KinectSource
src = KinectSource(max_frames=int(sys.argv[1]), timeout_s=2.0)
got = [(f.index, f.extra["counter"], float(f.depth[200, 300])) for f in src]
print(json.dumps({"frames": got, "info": src.info()}))
sys.stdout.flush()
os._exit(0)
"""


def test_in_process_source_stops_at_max_frames(tmp_path: Path) -> None:
    rec = _write(tmp_path / "rec", 10)
    env = {**os.environ, **_env(rec)}
    r = subprocess.run(
        [sys.executable, "-c", _IN_PROCESS, "4"], env=env, capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert [f[0] for f in out["frames"]] == [0, 1, 2, 3]
    ref = FakenectSource(rec)
    for _, c, z in out["frames"]:
        assert z == pytest.approx(float(ref[c].depth[200, 300]), rel=1e-6)
    assert out["info"]["fakenect"] == str(rec.resolve()) and out["info"]["timestamps"].startswith("fakenect")


def test_stalled_stream_is_a_source_error(tmp_path: Path) -> None:
    # colour files whose counters never match the depth frames': libfreenect delivers nothing pairable
    rec = _write(tmp_path / "rec", 6)
    index = rec / "INDEX.txt"
    lines = []
    for line in index.read_text().splitlines():
        if line.startswith("r-"):
            head, _, tail = line.rpartition("-")
            new = f"{head}-{int(tail.split('.')[0]) + 1000}.ppm"
            (rec / line).rename(rec / new)
            line = new
        lines.append(line)
    index.write_text("\n".join(lines) + "\n")
    _env(rec)
    # the first frame is awaited when the source is opened: a stream that never starts fails there
    with pytest.raises(SourceError, match="no frame within 1 s of starting"):
        fakenect_replay_source(rec, timeout_s=1.0, start_timeout_s=1.0)


def test_dying_reader_process_is_a_source_error(tmp_path: Path) -> None:
    rec = _write(tmp_path / "rec", 30)
    with KinectProcessSource(env=_env(rec), timeout_s=2.0) as src:
        it = iter(src)
        next(it)
        os.kill(src.info()["reader_pid"], signal.SIGKILL)  # like a pulled cable, from our side
        with pytest.raises(SourceError, match="ended with exit code"):
            for _ in it:
                pass


def test_registered_depth_refused_under_fakenect(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rec = _write(tmp_path / "rec", 2)
    monkeypatch.setenv("FAKENECT_PATH", str(rec))
    with pytest.raises(SourceError, match="11-bit disparity only"):
        KinectSource(depth="registered")
    with pytest.raises(ValueError, match="depth"):
        KinectSource(depth="mm")


def test_no_device_is_one_clear_source_error(monkeypatch: pytest.MonkeyPatch) -> None:
    # the real libfreenect with no Kinect on the bus (CI): the bus is checked before libfreenect
    # starts, so the error says what to do and libfreenect prints nothing
    from torchface.sensors.devices import DeviceError, list_devices

    try:
        if any(d.part == "camera" for d in list_devices()):
            pytest.skip("a Kinect is plugged in")
    except DeviceError as e:
        pytest.skip(str(e))
    monkeypatch.delenv("FAKENECT_PATH", raising=False)
    with KinectSource(timeout_s=1.0, start_timeout_s=5.0) as src:
        assert src.info()["depth_mode"].startswith("registered")
        with pytest.raises(
            SourceError, match=r"^Kinect 0: no Kinect v1 camera on the USB bus\. Is it plugged in"
        ):
            next(iter(src))
    with pytest.raises(SourceError, match=r"^Kinect 2: no Kinect v1 camera") as e:
        KinectProcessSource(index=2, timeout_s=1.0, start_timeout_s=5.0)
    assert "libfreenect" not in str(e.value) and "\n" not in str(e.value)


# -- the end of a replay (the module docstring of torchface.sensors.kinect)


def test_replay_view_parks_fakenect_past_the_end(tmp_path: Path) -> None:
    rec = _write(tmp_path / "rec", 3)
    (rec / "INDEX.txt").write_text((rec / "INDEX.txt").read_text() + "\nr-9.000000-9.ppm\nnot a frame\n")
    view = replay_view(rec, tmp=tmp_path)
    lines = (view / "INDEX.txt").read_text().splitlines()
    original = [ln for ln in (rec / "INDEX.txt").read_text().splitlines() if ln.startswith(("d-", "r-"))]
    assert lines[:-1] == original[:-1]  # the blank line, the missing file and the bad name left out
    for name in lines[:-1]:
        assert (view / name).resolve() == (rec / name).resolve()
    last_t = max(float(n.split("-")[1]) for n in lines[:-1])
    kind, t, _ = lines[-1].split("-")
    assert kind == "a" and float(t) - last_t > 1e6 and (view / lines[-1]).stat().st_size == 12


@pytest.mark.parametrize("run", range(4))
def test_replay_ends_cleanly_with_its_last_frame(tmp_path: Path, run: int) -> None:
    """Issue 19 item 11: the reader child aborted (``free(): corrupted unsorted chunks``) or died
    by SIGSEGV at the end of a replay, and lost the last frame or two. glibc's malloc here fills
    freed memory with a pattern and checks the heap, so that any use of libfreenect_sync's freed
    device state fails loudly (before the fix: 3 of 10 replays died, half lost the last frame)."""
    rec = _write(tmp_path / "rec", 4)
    env = {**_env(rec), "MALLOC_PERTURB_": "165", "MALLOC_CHECK_": "3"}
    with KinectProcessSource(env=env, timeout_s=2.0) as src:
        counters = [f.extra["counter"] for f in src]
        view = Path(src.info()["fakenect_view"])
        assert view.is_dir()
    assert counters[-1] == 3, counters  # the recording's last frame, every time
    assert src.exit_code == 0, src.stderr_text
    for bad in ("free()", "corrupted", "Aborted", "Segmentation", "No more lines", "never came"):
        assert bad not in src.stderr_text, src.stderr_text
    assert not view.exists()  # removed once the child was gone


def test_what_libfreenect_prints_ends_up_in_the_error(tmp_path: Path) -> None:
    rec = _write(tmp_path / "rec", 3)
    first_depth = next(ln for ln in (rec / "INDEX.txt").read_text().splitlines() if ln.startswith("d-"))
    (rec / first_depth).write_bytes(b"P5 640 480 65535 but no line end")  # fakenect: exit(1)
    with pytest.raises(SourceError) as e:
        fakenect_replay_source(rec, timeout_s=2.0, start_timeout_s=5.0)
    message = str(e.value)
    assert "\n" not in message
    assert "exit code 1" in message and "(libfreenect: Error: PGM/PPM has incorrect formatting" in message


def test_library_lines_are_split_into_sentences() -> None:
    run_together = (
        "Failed to open camera subdevice or it is not disabled."
        "Failed to open motor subddevice or it is not disabled."
    )
    assert summarize_library_output([run_together, "Error: Invalid index [0]"]) == (
        "Failed to open camera subdevice or it is not disabled.; "
        "Failed to open motor subddevice or it is not disabled.; Error: Invalid index [0]"
    )
