"""No command listens on a non-loopback address unless asked (issue 19).

Each command that could open a socket runs on tiny inputs in a child process while its process
tree's sockets are sampled from /proc every 20 ms (``tests._listeners``): a TCP socket in LISTEN
or a bound, unconnected UDP socket (it takes datagrams from anyone) on anything but 127.0.0.1 /
::1 fails the test. The sampler itself is checked on a process that does listen everywhere.
"""

from __future__ import annotations

import math
import os
import socket
import sys
from pathlib import Path

import pytest

from tests._listeners import Watched, watch

if not Path("/proc/net/tcp").is_file():
    pytest.skip("listeners are read from /proc/net (Linux)", allow_module_level=True)

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 240.0) -> Watched:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    w = watch([sys.executable, *args], env=env, timeout=timeout, cwd=str(REPO))
    assert w.returncode == 0, w.stderr[-3000:]
    assert w.samples >= 3, "the command ended before its sockets could be sampled"
    return w


def _assert_loopback_only(w: Watched) -> None:
    assert not w.exposed, "listening beyond loopback:\n" + "\n".join(map(str, w.exposed))


# -- the sampler finds what it must


_SERVE = """
import socket, sys, time
family, host = (socket.AF_INET6, "::") if sys.argv[1] == "6" else (socket.AF_INET, sys.argv[1])
s = socket.socket(family, socket.SOCK_STREAM)
s.bind((host, 0))
s.listen()
u = socket.socket(family, socket.SOCK_DGRAM)
u.bind((host, 0))
time.sleep(0.5)
"""


@pytest.mark.parametrize(("host", "exposed"), [("0.0.0.0", 2), ("6", 2), ("127.0.0.1", 0)])
def test_the_sampler_sees_listeners_of_a_child(host: str, exposed: int) -> None:
    if host == "6" and not socket.has_ipv6:
        pytest.skip("no IPv6")
    # the listening process is a grandchild: the whole tree is searched
    w = _run("-c", f"import subprocess, sys; subprocess.run([sys.executable, '-c', {_SERVE!r}, {host!r}])")
    assert len(w.exposed) == exposed, w.seen
    assert len(w.seen) == 2  # the loopback ones are seen too, just not counted
    assert {s.proto[:3] for s in w.seen} == {"tcp", "udp"}


# -- the commands


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    from tests.train.test_corpus import smooth_take
    from torchface.io.livelink import write_weights
    from torchface.models.names import ARKIT52

    root = tmp_path_factory.mktemp("corpus")
    takes = [smooth_take(90, 30, seed=i) for i in range(2)]
    return [str(write_weights(root / f"t{i}.npz", None, w, ARKIT52, 30.0)) for i, w in enumerate(takes)]


@pytest.fixture(scope="module")
def takes(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A folder of two 3-frame recordings of a small face (and beside it ``paced``: 6 frames at
    10 Hz, a live replay long enough to be sampled while it streams), and the face's rig file."""
    try:
        from torchface.render.offscreen import import_pyrender

        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering the takes needs the 'render' extra: {e}")
    from tests._faces import head_pose, make_face_rig, render_frames
    from torchface.models.rig import save_rig
    from torchface.sensors.recording import RecordingWriter

    root = tmp_path_factory.mktemp("takes")
    rig = make_face_rig(subdivisions=3)
    rig_path = save_rig(rig, root / "face.npz")
    for k in range(2):
        frames = render_frames(rig, [head_pose(6 * math.sin(i + k), 0.0, 0.0) for i in range(3)], wall_m=None)
        with RecordingWriter(root / "takes" / f"take_{k}", frames[0].intrinsics, fsync=False) as w:
            for f in frames:
                w.write(f)
    poses = [head_pose(6 * math.sin(i), 0.0, 0.0) for i in range(6)]
    frames = render_frames(rig, poses, wall_m=None, fps=10.0)
    with RecordingWriter(root / "paced", frames[0].intrinsics, fsync=False) as w:
        for f in frames:
            w.write(f)
    return root / "takes", rig_path


@pytest.mark.slow
def test_prior_fitting_on_a_local_dask_cluster(corpus: list[str], tmp_path: Path) -> None:
    pytest.importorskip("dask.distributed", reason="the 'dask' extra")
    args = ["-K", "2", "-q", "2", "-n", "1", "--max-iter", "3", "--dask", "local"]
    w = _run("-m", "train.cli", "prior", "--corpus", *corpus, *args, "--out", str(tmp_path / "p.npz"))
    assert (tmp_path / "p.npz").is_file()
    assert w.seen, "a local cluster listens (on loopback): none seen, so the sampling missed it"
    _assert_loopback_only(w)


@pytest.mark.slow
@pytest.mark.parametrize("where", [["--dask", "local"], ["--workers", "2"]], ids=["dask", "processes"])
def test_batch_over_many_recordings(where: list[str], takes: tuple[Path, Path], tmp_path: Path) -> None:
    if where[0] == "--dask":
        pytest.importorskip("dask.distributed", reason="the 'dask' extra")
    folder, rig = takes
    out = tmp_path / "out"
    w = _run("-m", "track.cli", "batch", "--source", str(folder), "--rig", str(rig), "--out", str(out),
             "--set", "expression.fit=false", *where)  # fmt: skip
    assert sorted(p.name for p in out.iterdir() if p.is_dir()) == ["take_0", "take_1"]
    if where[0] == "--dask":
        assert w.seen, "a local cluster listens (on loopback): none seen, so the sampling missed it"
    _assert_loopback_only(w)


def test_live_replay_streaming_vmc_to_loopback(takes: tuple[Path, Path], tmp_path: Path) -> None:
    pytest.importorskip("pythonosc", reason="VMC needs the 'stream' extra")
    folder, rig = takes
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(0.0)
    try:
        target = f"127.0.0.1:{receiver.getsockname()[1]}"
        # paced at its timestamps (0.5 s): the sender's socket lives long enough to be sampled
        w = _run("-m", "track.cli", "live", "--source", f"rec:{folder.parent / 'paced'}", "--realtime",
                 "--rig", str(rig), "--vmc", target, "--set", "expression.fit=false")  # fmt: skip
        got = 0
        while True:
            try:
                receiver.recv(65536)
            except BlockingIOError:
                break
            got += 1
    finally:
        receiver.close()
    assert got > 0, "no VMC datagram arrived: the sender's socket was never exercised"
    _assert_loopback_only(w)
