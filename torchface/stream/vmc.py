"""The VMC protocol (Virtual Motion Capture, OSC over UDP): blendshapes and head pose per frame.

One ``VmcSender`` sends one OSC bundle per frame (timetag "immediately"), its messages in this
order (VMC's performer -> marionette messages)::

    /VMC/Ext/OK 1                                   (the avatar is available)
    /VMC/Ext/T <timestamp>                          (float seconds, the frame's time)
    /VMC/Ext/Root/Pos "root" px py pz qx qy qz qw   (head="root" or "both", when there is a pose)
    /VMC/Ext/Bone/Pos "Head" px py pz qx qy qz qw   (head="bone" or "both", when there is a pose)
    /VMC/Ext/Blend/Val <name> <value>               (every shape, then the VRM presets)
    /VMC/Ext/Blend/Apply                            (exactly once, last)

Receivers collect ``Blend/Val`` values and apply them together on ``Blend/Apply`` (as the
receiver code of EasyVirtualMotionCaptureForUnity does, matching names case-insensitively);
OSC bundles are unpacked in order, and a bundle keeps a frame's messages in one UDP datagram.
Messages are encoded by python-osc (templates built once, float32 arguments packed per frame).
A frame whose bundle would exceed ``MAX_DATAGRAM`` (8192) bytes, the most python-osc's server
reads of one datagram (a rig with hundreds of shapes and ``names="rig"``), is split into several
bundles sent in order, ``Apply`` in the last. Receivers listen on 39539 by default.

Names (``names=``): ``"arkit"`` sends the 52 ARKit shapes in PascalCase (``EyeBlinkLeft``, ...,
the "Perfect Sync" blendshape-clip names, matched case-insensitively by receivers), mapped from
the rig's weights by ``torchface.models.names.mapping_for`` (shapes the rig lacks are sent as 0);
``"rig"`` sends the rig's own names unchanged. With ``vrm_presets=True`` the VRM 0.x presets
follow, derived from the ARKit weights by ``vrm_presets`` (formulas there).

Head pose (``head=``), from ``cam_from_head`` (the head in our OpenCV camera frame: x right,
y down, z forward; head model frame y up, face toward +z, x the subject's left). VMC is Unity's
frame: left-handed, x right, y up, z forward. Two fixed axis changes (each a reflection, which
is what turns right-handed into left-handed):

- the camera frame into a Unity world whose +z is the camera's viewing direction:
  ``F = diag(1, -1, 1)``;
- the head frame into a Unity avatar frame (x the avatar's right): ``S = diag(-1, 1, 1)``.

``root``: ``/VMC/Ext/Root/Pos`` carries the head's pose in that world, rotation ``F R S``,
position ``F t`` (metres; the avatar faces the camera, -z, when the subject does).
``bone``: ``/VMC/Ext/Bone/Pos "Head"`` carries the rotation relative to facing the camera,
``S (C R) S`` with ``C = diag(1, -1, -1)`` the facing pose (identity when the subject looks into
the camera; the avatar turns to its own left when the subject turns to theirs), and position
(0, 0, 0): receivers apply the local rotation of the head bone; the avatar keeps its own neck
offset. ``"both"`` sends both messages; ``"none"`` neither. Quaternions are (x, y, z, w), the
order VMC sends Unity's ``Quaternion`` in.

Lost frames: ``cam_from_head=None`` (or a non-finite one) sends no pose message and non-finite
weights send the last finite values again, so a receiver holds the last pose and expression —
the same "hold the last" rule as the file exports (``track/export.py``).

Send errors: ``send_frame`` returns False when the kernel refused any of the frame's datagrams
(``torchface.stream.net.UdpTarget``); such a frame is counted in ``send_errors``, not in
``frames_sent``. Destinations are parsed by ``torchface.stream.net.parse_host_port``.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import numpy as np

from torchface.errors import MissingExtraError, ShapeError, TorchfaceError
from torchface.models.names import ARKIT52, mapping_for
from torchface.stream.net import UdpTarget

log = logging.getLogger(__name__)

DEFAULT_PORT = 39539
MAX_DATAGRAM = 8192
"""Bytes per bundle: python-osc's server (socketserver's ``max_packet_size``) reads at most 8192
bytes of a datagram and drops a longer one; an ARKit frame (52 + 8 values) is about 3.5 kB."""
NAME_MODES = ("arkit", "rig")
HEAD_MODES = ("bone", "root", "both", "none")
PERFECT_SYNC: tuple[str, ...] = tuple(n[0].upper() + n[1:] for n in ARKIT52)
"""The 52 ARKit names as Perfect Sync blendshape clips name them (PascalCase)."""
VRM_PRESETS: tuple[str, ...] = ("Blink", "Blink_L", "Blink_R", "A", "I", "U", "E", "O")

F_UNITY = np.diag([1.0, -1.0, 1.0])  # OpenCV camera -> Unity world (camera looks along +z)
S_UNITY = np.diag([-1.0, 1.0, 1.0])  # head model frame -> Unity avatar frame
C_FACING = np.diag([1.0, -1.0, -1.0])  # rotation of a head facing the camera (look_at_head)


class VmcError(TorchfaceError):
    """Bad VMC sender option (a bad destination is ``torchface.stream.net.DestinationError``)."""


def vrm_presets(arkit: np.ndarray) -> dict[str, float]:
    """VRM 0.x preset values from ARKit weights (52,) in ``ARKIT52`` order, each in [0, 1].

    Blinks split into a shared and a one-sided part, so a receiver that adds ``Blink`` and
    ``Blink_L`` on the left eye gets exactly ``eyeBlinkLeft``:

    - ``Blink = min(eyeBlinkLeft, eyeBlinkRight)``, ``Blink_L = eyeBlinkLeft - Blink``,
      ``Blink_R = eyeBlinkRight - Blink``.

    Vowels from the jaw and the lip shapes, with ``open = jawOpen``,
    ``wide = mean(mouthStretchLeft, mouthStretchRight, mouthSmileLeft, mouthSmileRight)``:

    - ``A = open * (1 - max(mouthFunnel, mouthPucker, wide))`` (open, unshaped lips);
    - ``I = wide * (1 - open)`` (spread, nearly closed); ``E = wide * open`` (spread and open);
    - ``U = mouthPucker``; ``O = mouthFunnel``.

    >>> a = np.zeros(52); a[ARKIT52.index("jawOpen")] = 0.8; a[ARKIT52.index("eyeBlinkLeft")] = 1.0
    >>> {k: round(v, 3) for k, v in vrm_presets(a).items()}
    {'Blink': 0.0, 'Blink_L': 1.0, 'Blink_R': 0.0, 'A': 0.8, 'I': 0.0, 'U': 0.0, 'E': 0.0, 'O': 0.0}
    """
    a = np.clip(np.asarray(arkit, dtype=np.float64), 0.0, 1.0)
    if a.shape != (len(ARKIT52),):
        raise ShapeError(f"arkit weights: expected shape ({len(ARKIT52)},), got {a.shape}")
    g = {n: float(a[i]) for i, n in enumerate(ARKIT52)}
    blink = min(g["eyeBlinkLeft"], g["eyeBlinkRight"])
    open_ = g["jawOpen"]
    wide = (g["mouthStretchLeft"] + g["mouthStretchRight"] + g["mouthSmileLeft"] + g["mouthSmileRight"]) / 4
    shaped = max(g["mouthFunnel"], g["mouthPucker"], wide)
    return {
        "Blink": blink,
        "Blink_L": g["eyeBlinkLeft"] - blink,
        "Blink_R": g["eyeBlinkRight"] - blink,
        "A": open_ * (1.0 - shaped),
        "I": wide * (1.0 - open_),
        "U": g["mouthPucker"],
        "E": wide * open_,
        "O": g["mouthFunnel"],
    }


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (3, 3) (Shepperd's method)."""
    from torchface.sensors.tum import matrix_to_quat_xyzw

    return matrix_to_quat_xyzw(R[None])[0]


def unity_root_pose(cam_from_head: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), quaternion xyzw (4,)) of the head in the Unity world: ``F t``, ``F R S``."""
    R, t = cam_from_head[:3, :3], cam_from_head[:3, 3]
    return F_UNITY @ t, _quat_xyzw(F_UNITY @ R @ S_UNITY)


def unity_head_rotation(cam_from_head: np.ndarray) -> np.ndarray:
    """Quaternion xyzw (4,) of the head bone relative to facing the camera: ``S (C R) S``."""
    R = cam_from_head[:3, :3]
    return _quat_xyzw(S_UNITY @ C_FACING @ R @ S_UNITY)


def _osc_template(address: str, *args: Any) -> bytes:
    """The OSC message ``address args`` encoded by python-osc (float args as OSC float32)."""
    from pythonosc.osc_message_builder import OscMessageBuilder

    b = OscMessageBuilder(address=address)
    for a in args:
        b.add_arg(a, OscMessageBuilder.ARG_TYPE_FLOAT if isinstance(a, float) else None)
    return bytes(b.build().dgram)


def _floats(values: Any) -> bytes:
    """OSC float32 arguments: big-endian IEEE 754."""
    return np.asarray(values, dtype=">f4").tobytes()


_BUNDLE_HEAD = b"#bundle\x00" + (1).to_bytes(8, "big")  # timetag 1 = "immediately"


class VmcSender:
    """Send tracked frames to a VMC receiver at ``host:port`` (module docstring for the messages).

    rig_names: the rig's shape names, the order of ``send_frame``'s weights
    names: ``"arkit"`` (Perfect Sync names, mapped) or ``"rig"`` (the rig's own)
    vrm_presets: also send Blink, Blink_L, Blink_R, A, I, U, E, O
    head: ``"bone" | "root" | "both" | "none"``

    Messages are encoded by python-osc once, as templates; per frame only their float32
    arguments are packed (python-osc's builder costs ~0.1 ms a message, 65 a frame). The UDP
    socket is opened here (no traffic until ``send_frame``); ``close()`` closes it. Usable as a
    context manager.
    """

    def __init__(
        self,
        host: str,
        port: int,
        rig_names: Sequence[str],
        *,
        names: str = "arkit",
        vrm_presets: bool = True,
        head: str = "bone",
    ) -> None:
        if names not in NAME_MODES:
            raise VmcError(f"names: expected one of {NAME_MODES}, got {names!r}")
        if head not in HEAD_MODES:
            raise VmcError(f"head: expected one of {HEAD_MODES}, got {head!r}")
        try:
            import pythonosc  # noqa: F401
        except ImportError:
            raise MissingExtraError("pythonosc", "stream", "VMC streaming") from None

        self.rig_names = tuple(str(n) for n in rig_names)
        self.names_mode = names
        self.send_presets = bool(vrm_presets)
        self.head = head
        self.host, self.port = str(host), int(port)
        mapping = mapping_for(list(self.rig_names))
        self._to_arkit = mapping.to_arkit.numpy()  # (52, m)
        if mapping.unmatched:
            log.info("VMC: rig shapes without an ARKit name (not in the ARKit stream): %s", mapping.unmatched)
        self.shape_names: tuple[str, ...] = PERFECT_SYNC if names == "arkit" else self.rig_names
        val_names = self.shape_names + (VRM_PRESETS if self.send_presets else ())
        # templates: everything but the trailing float32 argument(s)
        self._val = [_osc_template("/VMC/Ext/Blend/Val", n, 0.0)[:-4] for n in val_names]
        self._ok = _osc_template("/VMC/Ext/OK", 1)
        self._time = _osc_template("/VMC/Ext/T", 0.0)[:-4]
        self._root = _osc_template("/VMC/Ext/Root/Pos", "root", *([0.0] * 7))[:-28]
        self._bone = _osc_template("/VMC/Ext/Bone/Pos", "Head", *([0.0] * 7))[:-28]
        self._apply = _osc_template("/VMC/Ext/Blend/Apply")
        self._last = np.zeros(len(self.rig_names))
        self.target = UdpTarget(self.host, self.port, "VMC")
        self.frames_sent = 0
        self.send_errors = 0

    def __enter__(self) -> VmcSender:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def messages(
        self, weights: np.ndarray, cam_from_head: np.ndarray | None, timestamp: float
    ) -> list[bytes]:
        """The frame's OSC messages (encoded bytes) in send order."""
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (len(self.rig_names),):
            raise ShapeError(f"weights: expected shape ({len(self.rig_names)},) in rig order, got {w.shape}")
        if np.isfinite(w).all():
            self._last = np.clip(w, 0.0, 1.0)
        w = self._last  # a lost frame repeats the last finite weights
        out = [self._ok, self._time + _floats([timestamp])]
        if cam_from_head is not None:
            P = np.asarray(cam_from_head, dtype=np.float64)
            if P.shape != (4, 4):
                raise ShapeError(f"cam_from_head: expected shape (4, 4), got {P.shape}")
            if np.isfinite(P).all() and self.head != "none":
                if self.head in ("root", "both"):
                    pos, q = unity_root_pose(P)
                    out.append(self._root + _floats(np.concatenate([pos, q])))
                if self.head in ("bone", "both"):
                    q = unity_head_rotation(P)
                    out.append(self._bone + _floats(np.concatenate([np.zeros(3), q])))
        arkit = self._to_arkit @ w  # a[j] = sum_k to_arkit[j, k] * x[k]
        values = arkit if self.names_mode == "arkit" else w
        if self.send_presets:
            values = np.concatenate([values, list(vrm_presets(arkit).values())])
        packed = _floats(values)
        out.extend(t + packed[4 * i : 4 * i + 4] for i, t in enumerate(self._val))
        out.append(self._apply)
        return out

    def send_frame(self, weights: np.ndarray, cam_from_head: np.ndarray | None, timestamp: float) -> bool:
        """Send one frame: weights (m,) in ``rig_names`` order, cam_from_head (4, 4) or None.

        Returns True if the kernel took every datagram of the frame; False (the frame counted in
        ``send_errors``, the refusal logged by ``UdpTarget``) if it refused any.
        """
        if self.target.closed:
            raise VmcError("VMC sender is closed")
        datagrams: list[bytes] = []
        chunk: list[bytes] = []
        size = len(_BUNDLE_HEAD)
        for m in self.messages(weights, cam_from_head, timestamp):
            n = 4 + len(m)
            if chunk and size + n > MAX_DATAGRAM:
                datagrams.append(b"".join(chunk))
                chunk, size = [], len(_BUNDLE_HEAD)
            if not chunk:
                chunk.append(_BUNDLE_HEAD)
            chunk.append(len(m).to_bytes(4, "big") + m)
            size += n
        datagrams.append(b"".join(chunk))
        ok = all([self.target.send(d) for d in datagrams])  # a list: every datagram is tried
        if ok:
            self.frames_sent += 1
        else:
            self.send_errors += 1
        return ok

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self.target.close()
