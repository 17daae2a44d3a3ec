"""VMC over OSC/UDP: a python-osc server on 127.0.0.1 receives, for each frame, every shape value
and one Apply, in order, with the values sent; head pose in Unity's frame."""

from __future__ import annotations

import math
import socket
import threading
from collections.abc import Iterator

import numpy as np
import pytest

from tests._faces import head_pose
from torchface.errors import MissingExtraError, ShapeError
from torchface.models.names import ARKIT52, mapping_for
from torchface.stream.net import DestinationError

pytest.importorskip("pythonosc", reason="VMC needs the 'stream' extra (python-osc)")
from pythonosc.dispatcher import Dispatcher  # noqa: E402
from pythonosc.osc_server import BlockingOSCUDPServer  # noqa: E402

from torchface.stream.vmc import (  # noqa: E402
    _BUNDLE_HEAD,
    MAX_DATAGRAM,
    PERFECT_SYNC,
    VRM_PRESETS,
    VmcError,
    VmcSender,
    unity_head_rotation,
    unity_root_pose,
    vrm_presets,
)

ICT_LIKE = ("eyeBlink_L", "eyeBlink_R", "jawOpen", "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L",
            "mouthFunnel", "mouthPucker")  # fmt: skip


class Receiver:
    """A python-osc UDP server on 127.0.0.1 (port 0) recording (address, args) in arrival order."""

    def __init__(self) -> None:
        self.got: list[tuple[str, tuple]] = []
        d = Dispatcher()
        d.set_default_handler(lambda addr, *args: self.got.append((addr, args)))
        self.server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
        # room for a burst of datagrams while the handler thread catches up
        self.server.socket.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02})
        self.thread.start()

    def wait_applies(self, n: int, timeout_s: float = 5.0) -> None:
        for _ in range(int(timeout_s / 0.02)):
            if sum(a == "/VMC/Ext/Blend/Apply" for a, _ in self.got) >= n:
                return
            threading.Event().wait(0.02)

    def frames(self) -> list[list[tuple[str, tuple]]]:
        """Messages split after each Apply."""
        out, cur = [], []
        for m in self.got:
            cur.append(m)
            if m[0] == "/VMC/Ext/Blend/Apply":
                out.append(cur)
                cur = []
        assert not cur, f"messages after the last Apply: {cur[:3]}"
        return out

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(5)


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.close()


def pose_matrix(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0, t=(0.0, 0.0, 0.75)) -> np.ndarray:
    p = head_pose(yaw, pitch, roll, t)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = p.rotation.numpy(), p.translation.numpy()
    return M


def test_every_shape_then_one_apply_per_frame_in_order(receiver: Receiver) -> None:
    rng = np.random.default_rng(0)
    W = rng.uniform(0, 1, (6, len(ICT_LIKE)))
    with VmcSender("127.0.0.1", receiver.port, ICT_LIKE) as s:
        for k in range(6):
            s.send_frame(W[k], pose_matrix(5.0 * k), k / 30.0)
    receiver.wait_applies(6)
    frames = receiver.frames()
    assert len(frames) == 6
    mapping = mapping_for(list(ICT_LIKE))
    for k, msgs in enumerate(frames):
        addrs = [a for a, _ in msgs]
        assert addrs[:2] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
        assert msgs[1][1][0] == pytest.approx(k / 30.0)
        assert addrs.count("/VMC/Ext/Blend/Apply") == 1 and addrs[-1] == "/VMC/Ext/Blend/Apply"
        assert addrs.index("/VMC/Ext/Bone/Pos") < addrs.index("/VMC/Ext/Blend/Val")
        vals = [args for a, args in msgs if a == "/VMC/Ext/Blend/Val"]
        names = [v[0] for v in vals]
        assert names == [*PERFECT_SYNC, *VRM_PRESETS]  # every ARKit shape, then the presets, in order
        got = dict(vals)
        arkit = mapping.rig_to_arkit(__import__("torch").tensor(W[k])).numpy()
        np.testing.assert_allclose([got[n] for n in PERFECT_SYNC], arkit, atol=1e-6)
        # by name: the split halves average, the ARKit shapes ICT lacks are 0
        assert got["BrowInnerUp"] == pytest.approx((W[k, 3] + W[k, 4]) / 2, abs=1e-6)
        assert got["EyeBlinkLeft"] == pytest.approx(W[k, 0], abs=1e-6) and got["TongueOut"] == 0.0
        presets = vrm_presets(arkit)
        np.testing.assert_allclose(
            [got[n] for n in VRM_PRESETS], [presets[n] for n in VRM_PRESETS], atol=1e-6
        )
        bone = [args for a, args in msgs if a == "/VMC/Ext/Bone/Pos"][0]
        assert bone[0] == "Head"
        np.testing.assert_allclose(bone[4:], unity_head_rotation(pose_matrix(5.0 * k)), atol=1e-6)


def test_rig_names_and_lost_frames_hold(receiver: Receiver) -> None:
    names = ("jawOpen", "cheekRaiser_L")
    with VmcSender("127.0.0.1", receiver.port, names, names="rig", vrm_presets=False, head="both") as s:
        s.send_frame(np.array([0.25, 0.5]), pose_matrix(), 0.0)
        s.send_frame(np.array([np.nan, np.nan]), None, 1 / 30)  # lost: hold the weights, no pose
    receiver.wait_applies(2)
    f0, f1 = receiver.frames()
    val, app = "/VMC/Ext/Blend/Val", "/VMC/Ext/Blend/Apply"
    head = ["/VMC/Ext/OK", "/VMC/Ext/T"]
    assert [a for a, _ in f0] == [*head, "/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos", val, val, app]
    assert [a for a, _ in f1] == [*head, val, val, app]
    for f in (f0, f1):
        vals = dict(args for a, args in f if a == "/VMC/Ext/Blend/Val")
        assert vals == {"jawOpen": 0.25, "cheekRaiser_L": 0.5}


def test_a_big_frame_splits_into_ordered_bundles(receiver: Receiver) -> None:
    names = tuple(f"shape_with_a_long_name_{k:04d}" for k in range(400))  # ~21 kB: three datagrams
    w = np.linspace(0, 1, len(names))
    with VmcSender("127.0.0.1", receiver.port, names, names="rig", vrm_presets=False, head="none") as s:
        assert len(_BUNDLE_HEAD) + sum(4 + len(m) for m in s.messages(w, None, 0.0)) > 2 * MAX_DATAGRAM
        s.send_frame(w, None, 0.0)
    receiver.wait_applies(1)
    (frame,) = receiver.frames()
    vals = [args for a, args in frame if a == "/VMC/Ext/Blend/Val"]
    assert [v[0] for v in vals] == list(names)
    np.testing.assert_allclose([v[1] for v in vals], w, atol=1e-6)


# ------------------------------------------------------------------------------- Unity conversion
def quat_y(deg: float) -> np.ndarray:
    h = math.radians(deg) / 2
    return np.array([0.0, math.sin(h), 0.0, math.cos(h)])


def same_rotation(q: np.ndarray, r: np.ndarray) -> bool:
    return abs(abs(float(np.dot(q, r))) - 1.0) < 1e-9


def test_facing_the_camera_is_the_identity_head_rotation() -> None:
    assert same_rotation(unity_head_rotation(pose_matrix()), np.array([0, 0, 0, 1.0]))
    # in the Unity world (camera looking along +z, y up) the avatar faces the camera: a half turn about y
    pos, q = unity_root_pose(pose_matrix(t=(0.1, 0.05, 0.75)))
    np.testing.assert_allclose(pos, [0.1, -0.05, 0.75])
    assert same_rotation(q, quat_y(180.0))


def test_turning_left_is_a_negative_unity_yaw() -> None:
    """The subject turns to their own left (about the head's up axis, our +y yaw). In Unity's
    left-handed frame a positive rotation about +y turns +z toward +x, the avatar's right; the
    avatar's left is -x, so the bone rotation is -20 degrees about y."""
    assert same_rotation(unity_head_rotation(pose_matrix(yaw=20.0)), quat_y(-20.0))


def test_unity_conversion_matches_a_point_mapping() -> None:
    """Independent check through points: a point p in the head frame lands at F (R p + t) in the
    Unity world; the root pose (quaternion -> matrix, standard formula) applied to the avatar
    coordinates S p must give the same point."""
    from scipy.spatial.transform import Rotation

    F, S = np.diag([1.0, -1.0, 1.0]), np.diag([-1.0, 1.0, 1.0])
    P = pose_matrix(yaw=30.0, pitch=-12.0, roll=7.0, t=(0.05, -0.02, 0.6))
    pos, q = unity_root_pose(P)
    p = np.array([0.03, 0.04, 0.09])
    world = F @ (P[:3, :3] @ p + P[:3, 3])
    np.testing.assert_allclose(Rotation.from_quat(q).as_matrix() @ (S @ p) + pos, world, atol=1e-12)


# ------------------------------------------------------------------------------------- presets
def test_vrm_presets_formulas() -> None:
    a = np.zeros(len(ARKIT52))
    g = {n: i for i, n in enumerate(ARKIT52)}
    a[g["eyeBlinkLeft"]], a[g["eyeBlinkRight"]] = 0.9, 0.6
    a[g["jawOpen"]] = 0.5
    for n in ("mouthStretchLeft", "mouthStretchRight", "mouthSmileLeft", "mouthSmileRight"):
        a[g[n]] = 0.4
    a[g["mouthFunnel"]], a[g["mouthPucker"]] = 0.2, 0.1
    p = vrm_presets(a)
    assert p["Blink"] == pytest.approx(0.6) and p["Blink_L"] == pytest.approx(0.3) and p["Blink_R"] == 0.0
    assert p["Blink"] + p["Blink_L"] == pytest.approx(0.9)  # a receiver adding them gets eyeBlinkLeft
    assert p["A"] == pytest.approx(0.5 * (1 - 0.4))
    assert p["I"] == pytest.approx(0.4 * 0.5) and p["E"] == pytest.approx(0.4 * 0.5)
    assert (p["U"], p["O"]) == (pytest.approx(0.1), pytest.approx(0.2))
    with pytest.raises(ShapeError):
        vrm_presets(np.zeros(3))


def test_bad_options_and_destinations() -> None:
    with pytest.raises(VmcError, match="names"):
        VmcSender("127.0.0.1", 9, ["jawOpen"], names="vrm")
    with pytest.raises(VmcError, match="head"):
        VmcSender("127.0.0.1", 9, ["jawOpen"], head="neck")
    with pytest.raises(DestinationError, match="cannot resolve"):
        VmcSender("no-such-host.invalid", 9, ["jawOpen"])
    s = VmcSender("127.0.0.1", 9, ["jawOpen"])
    with pytest.raises(ShapeError, match="weights"):
        s.send_frame(np.zeros(2), None, 0.0)
    s.close()
    with pytest.raises(VmcError, match="closed"):
        s.send_frame(np.zeros(1), None, 0.0)


def test_missing_extra_names_it(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    real_import = builtins.__import__

    def no_osc(name, *args, **kwargs):
        if name == "pythonosc" or name.startswith("pythonosc."):
            raise ImportError("no python-osc")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_osc)
    with pytest.raises(MissingExtraError, match=r"torchface\[stream\]"):
        VmcSender("127.0.0.1", 9, ["jawOpen"])


def test_a_refused_frame_is_reported_not_counted_as_sent(caplog: pytest.LogCaptureFixture) -> None:
    with VmcSender("255.255.255.255", 9, ["jawOpen"]) as s:  # broadcast without SO_BROADCAST: EACCES
        assert s.send_frame(np.zeros(1), None, 0.0) is False
        assert s.send_frame(np.zeros(1), None, 0.0) is False
    assert s.send_errors == 2 and s.frames_sent == 0
    assert sum("VMC: sending to 255.255.255.255:9 failed" in r.message for r in caplog.records) == 1


def test_a_sent_frame_is_counted(receiver: Receiver) -> None:
    with VmcSender("127.0.0.1", receiver.port, ["jawOpen"]) as s:
        assert s.send_frame(np.zeros(1), None, 0.0) is True
    assert (s.frames_sent, s.send_errors) == (1, 0)
