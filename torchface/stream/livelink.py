"""Live Link Face over UDP: the packets Epic's iPhone app sends to Unreal (MetaHuman) in realtime.

Unreal's Apple ARKit Face Support source (Live Link, "Apple ARKit" / Live Link Face) listens on
UDP port 11111 and reads one packet per frame, version 6, every field big-endian (Unreal's
network-byte-order serializer)::

    uint8    version                     6
    uint32   length, then UTF-8 bytes    device id (the app: the phone's UUID, 36 characters)
    uint32   length, then UTF-8 bytes    subject name (the Live Link subject Unreal shows)
    int32    frame number                }
    float32  sub-frame, in [0, 1)        } the frame time: (frame + sub-frame) / (num / den) s
    int32    rate numerator              }
    int32    rate denominator            }
    uint8    count                       61
    float32  x 61                        the 52 shapes in EARFaceBlendShape order, then HeadYaw,
                                         HeadPitch, HeadRoll, LeftEyeYaw, LeftEyePitch,
                                         LeftEyeRoll, RightEyeYaw, RightEyePitch, RightEyeRoll

``EAR_FACE_ORDER`` is Unreal's enum order. It is ARKit's, with ``JawLeft`` before ``JawRight`` and
``MouthLeft`` before ``MouthRight`` — the app's CSV (and ``ARKIT52``) lists those pairs the other
way round, so values are placed by name, never by CSV position. Unreal reads into a buffer of
1 + 16 + 1 + 61*4 + 2*512 bytes, so device id and subject share at most 1016 bytes; here the device
id is a 36-character UUID and the subject at most ``MAX_SUBJECT_BYTES``.

Frame time: a timestamp ``t`` (seconds) is read as seconds of the day (``t mod 86400``), the
timecode the app and our Live Link Face CSV (``track/export.py``) both write, at a 60/1 rate
(the app's timecode base): frame ``floor(60 t)``, sub-frame the rest (to 1/1000 frame). A CSV row's
``HH:MM:SS:FF.fff`` and a packet of the same frame therefore name the same instant.

Rotations (radians) are the CSV's: ``torchface.io.livelink.livelink_rotations`` (the head's
yaw, pitch, roll from ``cam_from_head`` as the app's Unreal rotators — yaw positive toward the
subject's right, pitch positive chin down, roll positive toward the left shoulder — and the
eyes' from the gaze shapes), so a packet and the CSV row of the same frame carry the same values.

Lost frames: non-finite weights repeat the last finite ones and a missing or non-finite pose
repeats the last head angles, so Unreal holds the last expression and pose (the rule of the
file exports).
"""

from __future__ import annotations

import logging
import socket
import struct
import uuid
from collections.abc import Sequence

import numpy as np

from torchface.errors import ShapeError, TorchfaceError
from torchface.io.livelink import LIVELINK_EXTRA, livelink_rotations
from torchface.models.names import ARKIT52, mapping_for
from torchface.stream.net import UdpTarget

log = logging.getLogger(__name__)

DEFAULT_PORT = 11111
PACKET_VERSION = 6
TIMECODE_RATE = (60, 1)
MAX_SUBJECT_BYTES = 256

EAR_FACE_ORDER: tuple[str, ...] = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft",
    "EyeSquintLeft", "EyeWideLeft",
    "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight",
    "JawForward", "JawLeft", "JawRight", "JawOpen",
    "MouthClose", "MouthFunnel", "MouthPucker", "MouthLeft", "MouthRight",
    "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft", "MouthFrownRight",
    "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper",
    "MouthPressLeft", "MouthPressRight", "MouthLowerDownLeft", "MouthLowerDownRight",
    "MouthUpperUpLeft", "MouthUpperUpRight",
    "BrowDownLeft", "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight",
    "CheekPuff", "CheekSquintLeft", "CheekSquintRight",
    "NoseSneerLeft", "NoseSneerRight",
    "TongueOut",
)  # fmt: skip
"""The 52 shapes in Unreal's ``EARFaceBlendShape`` order (the packet's order)."""
PACKET_VALUES: tuple[str, ...] = EAR_FACE_ORDER + LIVELINK_EXTRA
"""The packet's 61 values, in order."""
_ARKIT_INDEX = {n.lower(): i for i, n in enumerate(ARKIT52)}
PACKET_FROM_ARKIT = np.array([_ARKIT_INDEX[n.lower()] for n in EAR_FACE_ORDER])
"""``packet[:52] = arkit[PACKET_FROM_ARKIT]`` for weights in ``ARKIT52`` order."""
C_FACING = np.diag([1.0, -1.0, -1.0])  # cam_from_head's rotation facing the camera (look_at_head)


class LiveLinkError(TorchfaceError):
    """Bad Live Link sender option (subject name, rate, device id)."""


def frame_time(timestamp: float, rate: tuple[int, int] = TIMECODE_RATE) -> tuple[int, float]:
    """(frame number, sub-frame in [0, 1)) of a timestamp's second of the day at ``num/den`` fps.

    Rounded to a thousandth of a frame, as the CSV's timecode (``format_timecode``): a Unix
    timestamp carries ~1e-5 frames of float error, which would otherwise put a frame that falls
    on a frame boundary at 0.99999 of the frame before.

    >>> frame_time(13 * 3600 + 13 * 60 + 4 + 31.5 / 60)
    (2855071, 0.5)
    """
    num, den = rate
    milli = round((float(timestamp) % 86400.0) * num / den * 1000.0)
    frame, sub = divmod(milli, 1000)
    return int(frame), sub / 1000.0


def _string(text: str) -> bytes:
    b = text.encode("utf-8")
    return struct.pack(">I", len(b)) + b


def encode_packet(
    device_id: str, subject: str, frame: int, sub_frame: float, rate: tuple[int, int], values: np.ndarray
) -> bytes:
    """One version-6 packet (layout: module docstring); values (61,) in ``PACKET_VALUES`` order."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.shape != (len(PACKET_VALUES),):
        raise ShapeError(f"values: expected ({len(PACKET_VALUES)},) in packet order, got {v.shape}")
    head = struct.pack(">B", PACKET_VERSION) + _string(device_id) + _string(subject)
    time = struct.pack(">ifii", int(frame), float(sub_frame), int(rate[0]), int(rate[1]))
    return head + time + struct.pack(">B", len(PACKET_VALUES)) + v.astype(">f4").tobytes()


def default_device_id(subject: str) -> str:
    """A stable 36-character UUID for this machine and subject (the app sends the phone's UUID;
    Unreal tells devices apart by it, so a restarted sender stays the same device)."""
    return str(uuid.uuid5(uuid.NAMESPACE_DNS, f"torchface.{socket.gethostname()}.{subject}")).upper()


def check_subject(subject: str, option: str = "--subject") -> str:
    """A Live Link subject name: 1..MAX_SUBJECT_BYTES bytes of UTF-8, no control characters."""
    s = str(subject)
    n = len(s.encode("utf-8", errors="replace"))
    if not s or n > MAX_SUBJECT_BYTES:
        raise LiveLinkError(f"{option} {s[:40]!r}: expected 1 to {MAX_SUBJECT_BYTES} bytes of UTF-8, got {n}")
    bad = next((c for c in s if ord(c) < 32 or ord(c) == 127 or 0xD800 <= ord(c) <= 0xDFFF), None)
    if bad is not None:
        raise LiveLinkError(f"{option} {s[:40]!r}: control or surrogate character {bad!r} in the name")
    return s


class LiveLinkSender:
    """Send tracked frames to Unreal's Live Link Face listener at ``host:port`` (UDP).

    rig_names: the rig's shape names, the order of ``send_frame``'s weights (mapped to ARKit by
        ``torchface.models.names.mapping_for``; ARKit shapes the rig lacks are sent as 0)
    subject: the Live Link subject name; device_id: None for ``default_device_id(subject)``
    rate: the frame time's rate (numerator, denominator), 60/1 as the app

    The UDP socket is opened here (no traffic until ``send_frame``); ``close()`` closes it.
    Usable as a context manager.
    """

    def __init__(
        self,
        host: str,
        port: int,
        rig_names: Sequence[str],
        *,
        subject: str = "torchface",
        device_id: str | None = None,
        rate: tuple[int, int] = TIMECODE_RATE,
    ) -> None:
        self.subject = check_subject(subject)
        self.device_id = default_device_id(self.subject) if device_id is None else str(device_id)
        if not 0 < len(self.device_id.encode("utf-8")) <= 64:
            raise LiveLinkError(f"device_id: expected 1 to 64 bytes, got {self.device_id[:80]!r}")
        num, den = (int(rate[0]), int(rate[1]))
        if not (0 < num < 2**31 and 0 < den < 2**31 and num <= 1000 * den):
            # a day's frames must fit the packet's int32 frame number: 86400 s x 1000 fps does
            raise LiveLinkError(f"rate: expected numerator/denominator > 0, at most 1000 fps, got {rate}")
        self.rate = (num, den)
        self.rig_names = tuple(str(n) for n in rig_names)
        mapping = mapping_for(list(self.rig_names))
        self._to_arkit = mapping.to_arkit.numpy()  # (52, m)
        if mapping.unmatched:
            log.info("Live Link: rig shapes without an ARKit name (not sent): %s", mapping.unmatched)
        self._last_w = np.zeros(len(self.rig_names))
        self._last_pose = C_FACING  # until the first tracked pose: facing the camera (angles 0)
        self.target = UdpTarget(host, port, "Live Link")
        self.frames_sent = 0
        self.send_errors = 0

    def __enter__(self) -> LiveLinkSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def values(self, weights: np.ndarray, cam_from_head: np.ndarray | None) -> np.ndarray:
        """The packet's 61 values (``PACKET_VALUES`` order) for one frame (holds lost frames)."""
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(self.rig_names),):
            raise ShapeError(f"weights: expected shape ({len(self.rig_names)},) in rig order, got {w.shape}")
        if np.isfinite(w).all():
            self._last_w = np.clip(w, 0.0, 1.0)
        if cam_from_head is not None:
            P = np.asarray(cam_from_head, dtype=np.float64)
            if P.shape != (4, 4):
                raise ShapeError(f"cam_from_head: expected shape (4, 4), got {P.shape}")
            if np.isfinite(P).all():
                self._last_pose = P[:3, :3]
        arkit = np.clip(self._to_arkit @ self._last_w, 0.0, 1.0)  # a[j] = sum_k to_arkit[j, k] x[k]
        return np.concatenate([arkit[PACKET_FROM_ARKIT], livelink_rotations(self._last_pose, arkit)])

    def packet(self, weights: np.ndarray, cam_from_head: np.ndarray | None, timestamp: float) -> bytes:
        """The frame's packet: weights (m,) in rig order, cam_from_head (4, 4) or None, seconds."""
        frame, sub = frame_time(timestamp, self.rate)
        return encode_packet(self.device_id, self.subject, frame, sub, self.rate,
                             self.values(weights, cam_from_head))  # fmt: skip

    def send_frame(self, weights: np.ndarray, cam_from_head: np.ndarray | None, timestamp: float) -> bool:
        """Send one frame; True if the kernel took the packet, False (counted in ``send_errors``,
        logged) if it refused it."""
        if self.target.closed:
            raise LiveLinkError("Live Link sender is closed")
        ok = self.target.send(self.packet(weights, cam_from_head, timestamp))
        if ok:
            self.frames_sent += 1
        else:
            self.send_errors += 1
        return ok

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self.target.close()
