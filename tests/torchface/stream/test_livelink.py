"""Live Link Face packets (version 6) sent to a UDP socket on 127.0.0.1 and decoded by two decoders
that share nothing with the sender (``tests/_livelink.py``: one from Unreal's reader, one the PyPI
package pylivelinkface): every shape by name in Unreal's order, the frame times, the head and eye
angles in the app's conventions."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch

from tests._faces import head_pose
from tests._livelink import EAR_FACE_BLEND_SHAPE, Receiver, decode_pylivelinkface, decode_unreal
from torchface.errors import ShapeError
from torchface.io.livelink import eye_yaw_pitch_roll
from torchface.models.names import ARKIT52, mapping_for
from torchface.stream.livelink import LiveLinkError, LiveLinkSender, encode_packet, frame_time
from torchface.stream.net import DestinationError

ICT_LIKE = ("eyeBlink_L", "eyeBlink_R", "jawOpen", "jawLeft", "jawRight", "mouthLeft", "mouthRight",
            "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L", "eyeLookIn_L", "eyeLookDown_R")  # fmt: skip


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.close()


def pose_matrix(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    p = head_pose(yaw, pitch, roll, (0.01, -0.02, 0.7))
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = p.rotation.numpy(), p.translation.numpy()
    return M


def pascal(name: str) -> str:
    return name[0].upper() + name[1:]


def yxz_reference(cam_from_head: np.ndarray) -> np.ndarray:
    """Head yaw, pitch, roll by another route than the sender's (Unreal rotators of the ARKit
    transform): the rotation from facing the camera, R C, in the axes (x, -y, -z) of the head
    (x the subject's left: pitch > 0 chin down; -y down: yaw > 0 toward the subject's right;
    -z backward), read as intrinsic Y-X-Z Euler angles by scipy."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(cam_from_head[:3, :3] @ np.diag([1.0, -1.0, -1.0])).as_euler("YXZ")


@pytest.mark.parametrize("decode", [decode_unreal, decode_pylivelinkface], ids=["unreal", "pylivelinkface"])
def test_every_packet_decodes_to_the_sent_frame(receiver: Receiver, decode) -> None:
    if decode is decode_pylivelinkface:
        pytest.importorskip("pylivelinkface", reason="the dev extra's pylivelinkface decoder")
    rng = np.random.default_rng(3)
    T = 12
    W = rng.uniform(0, 1, (T, len(ICT_LIKE)))
    t0 = 13 * 3600 + 13 * 60 + 4.25  # 13:13:04.25 of some day
    times = 86400.0 * 20000 + t0 + np.arange(T) / 30.0  # a Unix-like timestamp: the day is dropped
    with LiveLinkSender("127.0.0.1", receiver.port, ICT_LIKE, subject="Face Ünïcode") as s:
        for k in range(T):
            assert s.send_frame(W[k], pose_matrix(4.0 * k, -2.0 * k, 1.0 * k), float(times[k]))
        device = s.device_id
    packets = [decode(d) for d in receiver.drain(T)]
    assert len(packets) == T and s.frames_sent == T and s.send_errors == 0
    mapping = mapping_for(list(ICT_LIKE))
    for k, p in enumerate(packets):
        assert p.version == 6 and p.subject == "Face Ünïcode" and p.rate == (60, 1)
        assert p.device_id.endswith(device) and len(device) == 36
        # frame time: the second of the day at 60 fps; 30 fps frames step by 2
        assert p.frame + p.sub_frame == pytest.approx((t0 + k / 30.0) * 60.0, abs=1e-3)
        assert p.frame == round((t0 + k / 30.0) * 60.0)  # on a frame: no 0.99999 of the last one
        arkit = mapping.rig_to_arkit(torch.tensor(W[k])).numpy()
        sent = {pascal(n): float(arkit[j]) for j, n in enumerate(ARKIT52)}
        assert list(p.values)[:52] == EAR_FACE_BLEND_SHAPE[:52]
        for name in EAR_FACE_BLEND_SHAPE[:52]:
            assert p.values[name] == pytest.approx(sent[name], abs=1e-6), name
        # the pairs the CSV orders the other way, by name: JawLeft comes from jawLeft
        assert p.values["JawLeft"] == pytest.approx(W[k, 3], abs=1e-6)
        assert p.values["JawRight"] == pytest.approx(W[k, 4], abs=1e-6)
        assert p.values["MouthLeft"] == pytest.approx(W[k, 5], abs=1e-6)
        assert p.values["BrowInnerUp"] == pytest.approx((W[k, 7] + W[k, 8]) / 2, abs=1e-6)
        assert p.values["TongueOut"] == 0.0  # a shape the rig lacks
        head = yxz_reference(pose_matrix(4.0 * k, -2.0 * k, 1.0 * k))
        got = [p.values[n] for n in ("HeadYaw", "HeadPitch", "HeadRoll")]
        np.testing.assert_allclose(got, head, atol=1e-6)
        eyes = eye_yaw_pitch_roll(arkit)
        np.testing.assert_allclose([p.values[n] for n in EAR_FACE_BLEND_SHAPE[55:]], eyes, atol=1e-6)


def test_unreal_decoder_takes_any_device_id_length(receiver: Receiver) -> None:
    with LiveLinkSender("127.0.0.1", receiver.port, ["jawOpen"], device_id="phone-1") as s:
        s.send_frame(np.array([0.5]), None, 1.0)
    (data,) = receiver.drain(1)
    p = decode_unreal(data)
    assert p.device_id == "phone-1" and p.values["JawOpen"] == 0.5 and p.frame == 60


def test_packet_bytes() -> None:
    """The header bytes spelled out: version, lengths, strings, frame time, count."""
    data = encode_packet("D", "S", 7, 0.25, (60, 1), np.arange(61, dtype=float))
    assert data[:12] == b"\x06\x00\x00\x00\x01D\x00\x00\x00\x01S\x00"
    assert data[11:27] == bytes.fromhex("000000073e8000000000003c00000001")
    assert data[27] == 61 and len(data) == 28 + 61 * 4
    assert data[28 + 4 * 15 : 28 + 4 * 16] == bytes.fromhex("41700000")  # value 15.0, big-endian
    with pytest.raises(ShapeError):
        encode_packet("D", "S", 0, 0.0, (60, 1), np.zeros(52))


# ---------------------------------------------------------------------------------------- angles
@pytest.mark.parametrize(
    "pose, expected",
    [
        ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((-20.0, 0.0, 0.0), (20.0, 0.0, 0.0)),  # head_pose's yaw > 0 turns to the subject's left
        ((0.0, 15.0, 0.0), (0.0, 15.0, 0.0)),  # head_pose's pitch > 0 about +x: chin down
        ((0.0, 0.0, 10.0), (0.0, 0.0, -10.0)),  # about +z: left ear up, toward the right shoulder
        ((-30.0, 12.0, 7.0), None),  # all three: against the Y-X-Z reference
    ],
)
def test_head_angles_in_the_packet(receiver: Receiver, pose: tuple, expected: tuple | None) -> None:
    with LiveLinkSender("127.0.0.1", receiver.port, ["jawOpen"]) as s:
        s.send_frame(np.zeros(1), pose_matrix(*pose), 0.0)
    (p,) = [decode_unreal(d) for d in receiver.drain(1)]
    got = [p.values[n] for n in ("HeadYaw", "HeadPitch", "HeadRoll")]
    want = yxz_reference(pose_matrix(*pose)) if expected is None else np.radians(expected)
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_frame_time_rounds_as_the_csv_timecode() -> None:
    from torchface.io.livelink import format_timecode

    assert frame_time(1.0 - 1e-9) == (60, 0.0)  # float error below a thousandth: the next frame
    assert frame_time(86400.0 + 0.5) == (30, 0.0)  # the day wraps as the timecode does
    assert frame_time(0.5, (30000, 1001)) == (14, 0.985)
    for t in (47584.25, 1.728e9 + 47584.25 + 7 / 30, 86399.999):
        frame, sub = frame_time(t)
        hh, mm, ss, ff = format_timecode(t % 86400, 60).split(":")
        assert frame == ((int(hh) * 60 + int(mm)) * 60 + int(ss)) * 60 + int(ff.split(".")[0])
        assert sub == float("0." + ff.split(".")[1])


# ------------------------------------------------------------------------------ lost frames, errors
def test_lost_frames_hold_the_last_expression_and_pose(receiver: Receiver) -> None:
    with LiveLinkSender("127.0.0.1", receiver.port, ["jawOpen"]) as s:
        s.send_frame(np.array([0.75]), pose_matrix(-10.0), 0.0)
        s.send_frame(np.array([np.nan]), None, 1 / 30)
        s.send_frame(np.array([np.nan]), np.full((4, 4), np.nan), 2 / 30)
    p = [decode_unreal(d) for d in receiver.drain(3)]
    assert [q.values["JawOpen"] for q in p] == [0.75] * 3
    assert [q.values["HeadYaw"] for q in p] == pytest.approx([math.radians(10.0)] * 3, abs=1e-6)


def test_a_refused_packet_is_reported_not_counted_as_sent() -> None:
    with LiveLinkSender("255.255.255.255", 11111, ["jawOpen"]) as s:  # broadcast: EACCES
        assert s.send_frame(np.zeros(1), None, 0.0) is False
    assert (s.frames_sent, s.send_errors) == (0, 1)
    assert s.target.last_error is not None


def test_bad_options() -> None:
    for bad in ("", "x" * 300, "tab\there"):
        with pytest.raises(LiveLinkError, match="--subject"):
            LiveLinkSender("127.0.0.1", 9, ["jawOpen"], subject=bad)
    with pytest.raises(LiveLinkError, match="rate"):
        LiveLinkSender("127.0.0.1", 9, ["jawOpen"], rate=(0, 1))
    with pytest.raises(DestinationError, match="cannot resolve"):
        LiveLinkSender("no-such-host.invalid", 9, ["jawOpen"])
    s = LiveLinkSender("127.0.0.1", 9, ["jawOpen"])
    with pytest.raises(ShapeError, match="weights"):
        s.send_frame(np.zeros(2), None, 0.0)
    with pytest.raises(ShapeError, match="cam_from_head"):
        s.send_frame(np.zeros(1), np.eye(3), 0.0)
    s.close()
    with pytest.raises(LiveLinkError, match="closed"):
        s.send_frame(np.zeros(1), None, 0.0)
