"""Two decoders of Live Link Face UDP packets that share nothing with ``torchface.stream.livelink``,
and a local receiver for them.

- ``decode_unreal``: written from Unreal's reader (``FAppleARKitLiveLinkRemoteListener::Tick`` with
  ``FNboSerializeFromBuffer``, AppleARKitFaceSupport): uint8 version (must be 6); device id and
  subject as int32 big-endian length (0 <= length <= bytes left) + UTF-8; int32 frame, float32
  sub-frame, int32 rate numerator, int32 denominator; uint8 count (must be 61); 61 big-endian
  float32 in ``EAR_FACE_BLEND_SHAPE`` order (Unreal's enum, copied here from its header).
- ``decode_pylivelinkface``: the PyPI package ``pylivelinkface`` 0.1. It reads another layout
  that happens to be byte-identical to version 6 when the device id is 36 bytes: a little-endian
  int32 "version" (the version byte and the top three zero bytes of the device id's length), a
  fixed 37-byte "uuid" (the length's low byte, 0x24 = ``$``, and the 36-byte id), then a
  big-endian int32 length + subject, ``!if2i`` frame time, a count byte and ``!61f``. It therefore
  decodes only packets whose device id is 36 bytes (the app's UUIDs and ours).
"""

from __future__ import annotations

import socket
import struct
from dataclasses import dataclass

EAR_FACE_BLEND_SHAPE = (  # noqa: SIM905 (one string reads as the enum does)
    "EyeBlinkLeft EyeLookDownLeft EyeLookInLeft EyeLookOutLeft EyeLookUpLeft EyeSquintLeft EyeWideLeft "
    "EyeBlinkRight EyeLookDownRight EyeLookInRight EyeLookOutRight EyeLookUpRight EyeSquintRight "
    "EyeWideRight JawForward JawLeft JawRight JawOpen MouthClose MouthFunnel MouthPucker MouthLeft "
    "MouthRight MouthSmileLeft MouthSmileRight MouthFrownLeft MouthFrownRight MouthDimpleLeft "
    "MouthDimpleRight MouthStretchLeft MouthStretchRight MouthRollLower MouthRollUpper MouthShrugLower "
    "MouthShrugUpper MouthPressLeft MouthPressRight MouthLowerDownLeft MouthLowerDownRight "
    "MouthUpperUpLeft MouthUpperUpRight BrowDownLeft BrowDownRight BrowInnerUp BrowOuterUpLeft "
    "BrowOuterUpRight CheekPuff CheekSquintLeft CheekSquintRight NoseSneerLeft NoseSneerRight TongueOut "
    "HeadYaw HeadPitch HeadRoll LeftEyeYaw LeftEyePitch LeftEyeRoll RightEyeYaw RightEyePitch RightEyeRoll"
).split()
"""Unreal's ``EARFaceBlendShape`` enum, values 0..60 (MAX = 61)."""


@dataclass
class Packet:
    version: int
    device_id: str
    subject: str
    frame: int
    sub_frame: float
    rate: tuple[int, int]
    values: dict[str, float]  # by EARFaceBlendShape name


def decode_unreal(data: bytes) -> Packet:
    """Decode as Unreal's listener does (it would drop the packet where this raises)."""
    pos = 0

    def take(fmt: str) -> tuple:
        nonlocal pos
        n = struct.calcsize(fmt)
        if pos + n > len(data):
            raise ValueError(f"overflow reading {fmt} at byte {pos} of {len(data)}")
        out = struct.unpack_from(fmt, data, pos)
        pos += n
        return out

    def string() -> str:
        nonlocal pos
        (n,) = take(">i")
        if not 0 <= n <= len(data) - pos:
            raise ValueError(f"string length {n} at byte {pos - 4} overflows the packet")
        s = data[pos : pos + n].decode("utf-8")
        pos += n
        return s

    (version,) = take(">B")
    if version != 6:
        raise ValueError(f"packet version {version}, the listener wants 6")
    device, subject = string(), string()
    frame, sub, num, den = take(">ifii")
    (count,) = take(">B")
    if count != len(EAR_FACE_BLEND_SHAPE):
        raise ValueError(f"blend shape count {count}, expected 61")
    vals = take(f">{count}f")
    if pos != len(data):
        raise ValueError(f"{len(data) - pos} bytes after the values")
    return Packet(version, device, subject, frame, sub, (num, den), dict(zip(EAR_FACE_BLEND_SHAPE, vals)))


def decode_pylivelinkface(data: bytes) -> Packet:
    """Decode with the ``pylivelinkface`` package (names from its ``FaceBlendShape`` enum)."""
    from pylivelinkface import FaceBlendShape, PyLiveLinkFace

    ok, face = PyLiveLinkFace.decode(data)
    if not ok:
        raise ValueError("pylivelinkface found no face in the packet")
    values = {b.name: float(face.get_blendshape(b)) for b in FaceBlendShape}
    return Packet(
        face._version, face.uuid, face.name, face._frames, face._sub_frame,
        (face.fps, face._denominator), values,
    )  # fmt: skip


class Receiver:
    """A UDP socket on 127.0.0.1 (a free port); the kernel queues what is sent until ``drain``."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])

    def drain(self, n: int, timeout_s: float = 5.0) -> list[bytes]:
        """Up to ``n`` datagrams; stops early only after ``timeout_s`` without one."""
        self.sock.settimeout(timeout_s)
        out: list[bytes] = []
        try:
            while len(out) < n:
                out.append(self.sock.recv(4096))
        except TimeoutError:
            pass
        return out

    def close(self) -> None:
        self.sock.close()
