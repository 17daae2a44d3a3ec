"""Kinect-class USB devices through pyusb: listing, access permissions, motor tilt and LED.

Known devices (``KNOWN``), vendor Microsoft 0x045e:

- Kinect v1 (Xbox 360, model 1414): camera 0x02ae, motor 0x02b0 (tilt, LED, accelerometer),
  audio 0x02ad;
- Kinect for Windows v1 (model 1517): camera 0x02bf, audio 0x02be (and 0x02c3); it has no
  separate motor device (libfreenect drives its LED/tilt through the audio device's firmware,
  which this module does not do);
- Kinect v2 / Xbox One (listed only: libfreenect does not drive it): 0x02c4, 0x02d8.

Motor protocol (libfreenect ``tilt.c``, vendor requests to the motor device, recipient device):

- tilt: ``bmRequestType 0x40, bRequest 0x31, wValue = 2 * degrees`` (half-degree units, the
  signed 16-bit value sent as uint16), ``wIndex 0``, no data; degrees clamped to [-31, 31];
- LED: ``bmRequestType 0x40, bRequest 0x06, wValue = option`` (``LED_MODES``), ``wIndex 0``.

Access: a device is opened through its node ``/dev/bus/usb/BBB/DDD``; this user may open it when
the node's mode bits allow read and write for them (owner, group or other; root always).
``udev_rule()`` is the rule that grants it (``MODE="0660", GROUP="plugdev"`` plus ``uaccess``
for the logged-in user).
"""

from __future__ import annotations

import grp
import os
import stat
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from torchface.errors import MissingExtraError, TorchfaceError

VENDOR_MICROSOFT = 0x045E
PID_CAMERA, PID_MOTOR, PID_AUDIO = 0x02AE, 0x02B0, 0x02AD

# (vendor, product) -> (model, part, driven by this project)
KNOWN: dict[tuple[int, int], tuple[str, str, bool]] = {
    (VENDOR_MICROSOFT, PID_CAMERA): ("Kinect v1", "camera", True),
    (VENDOR_MICROSOFT, PID_MOTOR): ("Kinect v1", "motor", True),
    (VENDOR_MICROSOFT, PID_AUDIO): ("Kinect v1", "audio", False),
    (VENDOR_MICROSOFT, 0x02BF): ("Kinect for Windows v1", "camera", True),
    (VENDOR_MICROSOFT, 0x02BE): ("Kinect for Windows v1", "audio", False),
    (VENDOR_MICROSOFT, 0x02C3): ("Kinect for Windows v1", "audio", False),
    (VENDOR_MICROSOFT, 0x02C4): ("Kinect v2 (Xbox One)", "camera", False),
    (VENDOR_MICROSOFT, 0x02D8): ("Kinect v2 (Xbox One)", "hub", False),
}

REQUEST_OUT_VENDOR_DEVICE = 0x40  # host-to-device | vendor | recipient device
REQUEST_SET_TILT = 0x31
REQUEST_SET_LED = 0x06
MAX_TILT_DEG = 31

# libfreenect's freenect_led_options (5 is a second blink-green code in the firmware)
LED_MODES: dict[str, int] = {
    "off": 0,
    "green": 1,
    "red": 2,
    "yellow": 3,
    "blink-green": 4,
    "blink-red-yellow": 6,
}

USB_ROOT = Path("/dev/bus/usb")


class DeviceError(TorchfaceError):
    """A device is absent, cannot be opened or refused a request; the message says what to do."""


@dataclass(frozen=True)
class ControlRequest:
    """One USB control transfer: the setup packet's fields and the data stage."""

    bmRequestType: int
    bRequest: int
    wValue: int
    wIndex: int
    data: bytes = b""


def tilt_request(degrees: float) -> ControlRequest:
    """The tilt transfer for ``degrees`` (clamped to +-31; up is positive).

    >>> tilt_request(10).wValue, tilt_request(-31).wValue, tilt_request(99).wValue
    (20, 65474, 62)
    """
    d = float(degrees)
    if d != d:
        raise DeviceError("tilt: degrees is NaN")
    d = max(-MAX_TILT_DEG, min(MAX_TILT_DEG, d))
    units = int(round(2 * d))  # libfreenect: "the control input looks like 2*desired_degrees"
    return ControlRequest(REQUEST_OUT_VENDOR_DEVICE, REQUEST_SET_TILT, units & 0xFFFF, 0)


def led_request(mode: str) -> ControlRequest:
    """The LED transfer for ``mode`` (a key of ``LED_MODES``)."""
    if mode not in LED_MODES:
        raise DeviceError(f"led: expected one of {sorted(LED_MODES)}, got {mode!r}")
    return ControlRequest(REQUEST_OUT_VENDOR_DEVICE, REQUEST_SET_LED, LED_MODES[mode], 0)


def udev_rule(group: str = "plugdev") -> str:
    """The udev rules file that lets ``group`` (and the logged-in user) open every known device."""
    lines = [
        "# /etc/udev/rules.d/51-torchface-kinect.rules -- then: sudo udevadm control --reload-rules "
        "&& sudo udevadm trigger",
        f"# and add yourself to the group: sudo usermod -aG {group} $USER (log in again)",
    ]
    for (vid, pid), (model, part, _) in KNOWN.items():
        lines.append(f"# {model} {part}")
        lines.append(
            f'SUBSYSTEM=="usb", ATTR{{idVendor}}=="{vid:04x}", ATTR{{idProduct}}=="{pid:04x}", '
            f'MODE="0660", GROUP="{group}", TAG+="uaccess"'
        )
    return "\n".join(lines) + "\n"


def may_open(
    node: str | os.PathLike[str], uid: int | None = None, gids: list[int] | None = None
) -> bool | None:
    """Whether a user (default: this process) may read and write the device node; None if it
    does not exist. Judged from the node's owner, group and mode bits (root may always)."""
    try:
        st = os.stat(node)
    except FileNotFoundError:
        return None
    uid = os.geteuid() if uid is None else uid
    gids = ([os.getegid(), *os.getgroups()]) if gids is None else gids
    if uid == 0:
        return True
    rw = stat.S_IRUSR | stat.S_IWUSR
    if st.st_uid == uid:
        return st.st_mode & rw == rw
    rw = stat.S_IRGRP | stat.S_IWGRP
    if st.st_gid in gids:
        return st.st_mode & rw == rw
    rw = stat.S_IROTH | stat.S_IWOTH
    return st.st_mode & rw == rw


@dataclass(frozen=True)
class DeviceInfo:
    bus: int | None
    address: int | None
    vendor_id: str
    product_id: str
    model: str
    part: str
    supported: bool
    node: str | None
    accessible: bool | None  # None: node not found (not Linux, or no /dev/bus/usb)
    group: str | None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _usb() -> Any:
    try:
        import usb.core
    except ImportError:
        raise MissingExtraError("usb", "kinect", "listing and driving Kinect devices") from None
    return usb.core


def _find(backend: Any = None, product: int | None = None) -> list[Any]:
    core = _usb()

    def known(d: Any) -> bool:
        key = (int(d.idVendor), int(d.idProduct))
        return key in KNOWN and (product is None or key[1] == product)

    try:
        found = core.find(find_all=True, backend=backend, custom_match=known)
    except core.NoBackendError:
        raise DeviceError("pyusb found no USB backend (libusb-1.0): apt-get install libusb-1.0-0") from None
    return list(found)


def list_devices(backend: Any = None, usb_root: str | os.PathLike[str] = USB_ROOT) -> list[DeviceInfo]:
    """Known Kinect-class devices on the bus, with whether this user may open each.

    backend: a pyusb backend (default: pyusb's choice, libusb-1.0); usb_root: where device
    nodes live (``/dev/bus/usb``).
    """
    out = []
    for d in _find(backend):
        model, part, supported = KNOWN[(int(d.idVendor), int(d.idProduct))]
        node = None
        access = None
        group = None
        if d.bus is not None and d.address is not None:
            p = Path(usb_root) / f"{d.bus:03d}" / f"{d.address:03d}"
            node = str(p)
            access = may_open(p)
            if access is not None:
                try:
                    group = grp.getgrgid(p.stat().st_gid).gr_name
                except KeyError:
                    group = str(p.stat().st_gid)
        out.append(
            DeviceInfo(
                d.bus,
                d.address,
                f"{int(d.idVendor):04x}",
                f"{int(d.idProduct):04x}",
                model,
                part,
                supported,
                node,
                access,
                group,
            )  # fmt: skip
        )
    return out


def _send(req: ControlRequest, backend: Any = None, index: int = 0) -> None:
    motors = _find(backend, PID_MOTOR)
    if not motors:
        raise DeviceError(
            f"no Kinect v1 motor (USB {VENDOR_MICROSOFT:04x}:{PID_MOTOR:04x}) found; is the Kinect plugged "
            "in and powered (its own mains adapter)? `torchface devices` lists what is there"
        )
    if not 0 <= index < len(motors):
        raise DeviceError(f"motor {index}: only {len(motors)} Kinect motor device(s) found")
    dev = motors[index]
    core = _usb()
    try:
        dev.ctrl_transfer(req.bmRequestType, req.bRequest, req.wValue, req.wIndex, req.data)
    except core.USBError as e:
        hint = ""
        if getattr(e, "errno", None) in (13, 1) or "Access denied" in str(e):
            hint = "; this user may not open the device: install the udev rule `torchface devices` prints"
        raise DeviceError(
            f"Kinect motor (bus {dev.bus}, address {dev.address}): control request "
            f"0x{req.bRequest:02x} failed: {e}{hint}"
        ) from None


def set_tilt(degrees: float, backend: Any = None, index: int = 0) -> ControlRequest:
    """Tilt the Kinect v1 (motor ``index``) to ``degrees`` (clamped to +-31); returns the request."""
    req = tilt_request(degrees)
    _send(req, backend, index)
    return req


def set_led(mode: str, backend: Any = None, index: int = 0) -> ControlRequest:
    """Set the Kinect v1's LED to ``mode`` (``LED_MODES``); returns the request."""
    req = led_request(mode)
    _send(req, backend, index)
    return req


def check_camera(index: int = 0, backend: Any = None, usb_root: str | os.PathLike[str] = USB_ROOT) -> None:
    """Raise ``DeviceError`` saying what to do when Kinect camera ``index`` cannot be opened:
    none on the bus, fewer than ``index + 1``, or this user may not open its device node.

    Checked from the bus (pyusb) before libfreenect is started, so that the user gets one
    message instead of libfreenect's. Returns quietly when it cannot tell (no pyusb, no USB
    backend, no device nodes): libfreenect has the last word then.
    """
    try:
        found = list_devices(backend, usb_root)
    except (MissingExtraError, DeviceError):
        return
    cams = [d for d in found if d.part == "camera" and d.supported]
    if not cams:
        others = sorted({f"{d.model} {d.part}" for d in found})
        seen = f" (there is: {', '.join(others)})" if others else ""
        raise DeviceError(
            f"Kinect {index}: no Kinect v1 camera on the USB bus{seen}. Is it plugged in, and powered by "
            "its own mains adapter (USB alone does not run it)? `torchface devices` lists what is there"
        )
    if not 0 <= index < len(cams):
        raise DeviceError(f"Kinect {index}: only {len(cams)} Kinect camera(s) on the USB bus (from 0)")
    cam = cams[index]
    if cam.accessible is False:
        raise DeviceError(
            f"Kinect {index} ({cam.model} camera, {cam.node}, group {cam.group}): this user may not open it. "
            "`torchface devices` prints the udev rule that grants access"
        )
