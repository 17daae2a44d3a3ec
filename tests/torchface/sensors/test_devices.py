"""Kinect USB devices through the real pyusb stack, on a test backend (``usb.backend.IBackend``).

The backend presents fake device descriptors and records the control transfers pyusb hands it;
the expected setup packets are written out from libfreenect's documented protocol (tilt.c:
bmRequestType 0x40, bRequest 0x31, wValue = 2 * degrees as int16; LED: 0x40, 0x06, option).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

usb_backend = pytest.importorskip("usb.backend", reason="pyusb is not installed (the 'kinect' extra)")
import usb.core  # noqa: E402

from torchface.sensors import devices  # noqa: E402
from torchface.sensors.devices import (  # noqa: E402
    DeviceError,
    check_camera,
    list_devices,
    may_open,
    set_led,
    set_tilt,
    udev_rule,
)


def _descriptor(vid: int, pid: int, bus: int, address: int) -> SimpleNamespace:
    return SimpleNamespace(
        bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0, bDeviceProtocol=0,
        bMaxPacketSize0=64, idVendor=vid, idProduct=pid, bcdDevice=0x0100, iManufacturer=0, iProduct=0,
        iSerialNumber=0, bNumConfigurations=1, address=address, bus=bus, port_number=1, port_numbers=(1,),
        speed=3,
    )  # fmt: skip


class RecordingBackend(usb_backend.IBackend):
    """Presents ``devices`` (vid, pid, bus, address) and records every control transfer."""

    def __init__(self, devs: list[tuple[int, int, int, int]], fail: Exception | None = None) -> None:
        super().__init__()
        self.devs = devs
        self.transfers: list[tuple[Any, ...]] = []
        self.opened: list[int] = []
        self.fail = fail

    def enumerate_devices(self) -> Any:
        return iter(range(len(self.devs)))

    def get_device_descriptor(self, dev: int) -> SimpleNamespace:
        return _descriptor(*self.devs[dev])

    def get_configuration_descriptor(self, dev: int, config: int) -> SimpleNamespace:
        return SimpleNamespace(
            bLength=9, bDescriptorType=2, wTotalLength=18, bNumInterfaces=1, bConfigurationValue=1,
            iConfiguration=0, bmAttributes=0xC0, bMaxPower=50, extra_descriptors=b"",
        )  # fmt: skip

    def open_device(self, dev: int) -> int:
        self.opened.append(dev)
        return dev

    def close_device(self, dev_handle: int) -> None:
        pass

    def ctrl_transfer(self, dev_handle: int, bmRequestType: int, bRequest: int, wValue: int, wIndex: int,
                      data: Any, timeout: int) -> int:  # fmt: skip
        if self.fail is not None:
            raise self.fail
        self.transfers.append((dev_handle, bmRequestType, bRequest, wValue, wIndex, bytes(data)))
        return len(data)


KINECT = [(0x045E, 0x02AD, 1, 7), (0x045E, 0x02B0, 1, 5), (0x045E, 0x02AE, 1, 6), (0x046D, 0xC52B, 2, 3)]


@pytest.mark.parametrize(
    ("degrees", "wvalue"),
    [(0, 0), (10, 20), (-10, (-20) & 0xFFFF), (15.5, 31), (31, 62), (45, 62), (-31, (-62) & 0xFFFF),
     (-90, (-62) & 0xFFFF)],
)  # fmt: skip
def test_tilt_control_transfer_reaches_the_motor(degrees: float, wvalue: int) -> None:
    be = RecordingBackend(KINECT)
    set_tilt(degrees, backend=be)
    motor = 1  # the 02b0 device, not the camera or the audio part
    assert be.transfers == [(motor, 0x40, 0x31, wvalue, 0, b"")]
    # wValue as int16 is twice the clamped angle: libfreenect's half-degree units
    signed = wvalue - 0x10000 if wvalue >= 0x8000 else wvalue
    assert signed == round(2 * max(-31, min(31, degrees)))


@pytest.mark.parametrize(
    ("mode", "option"),
    [("off", 0), ("green", 1), ("red", 2), ("yellow", 3), ("blink-green", 4), ("blink-red-yellow", 6)],
)
def test_led_control_transfer(mode: str, option: int) -> None:
    be = RecordingBackend(KINECT)
    set_led(mode, backend=be)
    assert be.transfers == [(1, 0x40, 0x06, option, 0, b"")]


def test_led_modes_match_the_freenect_binding() -> None:
    freenect = pytest.importorskip("freenect")
    for name, value in devices.LED_MODES.items():
        assert getattr(freenect, "LED_" + name.upper().replace("-", "_")) == value


def test_bad_requests_and_missing_motor() -> None:
    with pytest.raises(DeviceError, match="blink-green"):
        set_led("purple", backend=RecordingBackend(KINECT))
    with pytest.raises(DeviceError, match="no Kinect v1 motor"):
        set_tilt(5, backend=RecordingBackend([(0x045E, 0x02AE, 1, 6)]))
    be = RecordingBackend(
        KINECT, fail=usb.core.USBError("Access denied (insufficient permissions)", errno=13)
    )
    with pytest.raises(DeviceError, match="udev rule"):
        set_tilt(5, backend=be)


def test_list_devices_and_permissions(tmp_path: Path) -> None:
    for bus, addr, mode in ((1, 5, 0o664), (1, 6, 0o666), (1, 7, 0o600)):
        node = tmp_path / f"{bus:03d}" / f"{addr:03d}"
        node.parent.mkdir(exist_ok=True)
        node.write_bytes(b"")
        node.chmod(mode)
    found = list_devices(backend=RecordingBackend(KINECT), usb_root=tmp_path)
    parts = {d.product_id: d for d in found}
    assert set(parts) == {"02ad", "02b0", "02ae"}  # the mouse (046d) is not listed
    assert parts["02b0"].part == "motor" and parts["02ae"].model == "Kinect v1"
    assert parts["02b0"].node == str(tmp_path / "001" / "005")
    json.dumps([d.as_dict() for d in found])
    # judged for another (non-root) user from the mode bits
    other, owner = 54321, os.stat(tmp_path / "001" / "005").st_uid
    assert may_open(tmp_path / "001" / "005", uid=other, gids=[]) is False  # 0664: other may only read
    assert may_open(tmp_path / "001" / "006", uid=other, gids=[]) is True  # 0666
    assert may_open(tmp_path / "001" / "007", uid=other, gids=[]) is False  # 0600
    if owner != 0:
        assert may_open(tmp_path / "001" / "007", uid=owner, gids=[]) is True
    gid = os.stat(tmp_path / "001" / "005").st_gid
    assert may_open(tmp_path / "001" / "005", uid=other, gids=[gid]) is True  # 0664: the group may write
    assert may_open(tmp_path / "009" / "009") is None


def test_udev_rule_names_every_known_device() -> None:
    rule = udev_rule()
    for vid, pid in devices.KNOWN:
        assert f'ATTR{{idVendor}}=="{vid:04x}", ATTR{{idProduct}}=="{pid:04x}"' in rule
    assert 'MODE="0660"' in rule and "udevadm" in rule


def test_devices_cli_json(capsys: pytest.CaptureFixture[str]) -> None:
    # the CLI on this machine's real USB stack (no Kinect here in CI: an empty list is valid)
    from torchface.cli import main

    try:
        usb.core.find()
    except usb.core.NoBackendError:
        pytest.skip("no libusb backend on this machine")
    assert main(["devices", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert isinstance(out["devices"], list) and out["actions"] == []


def _nodes(root: Path, devs: list[tuple[int, int, int, int]], mode: int = 0o666) -> Path:
    for _, _, bus, addr in devs:
        node = root / f"{bus:03d}" / f"{addr:03d}"
        node.parent.mkdir(parents=True, exist_ok=True)
        node.touch()
        node.chmod(mode)
    return root


@pytest.mark.parametrize(
    ("devs", "index", "match"),
    [
        ([], 0, r"no Kinect v1 camera on the USB bus\. Is it plugged in"),
        (KINECT[:2], 0, r"no Kinect v1 camera on the USB bus \(there is: Kinect v1 audio, Kinect v1 motor\)"),
        (KINECT, 1, r"Kinect 1: only 1 Kinect camera"),
    ],
    ids=["nothing", "motor-only", "index"],
)
def test_check_camera_says_what_is_missing(tmp_path: Path, devs: list, index: int, match: str) -> None:
    with pytest.raises(DeviceError, match=match):
        check_camera(index, backend=RecordingBackend(devs), usb_root=_nodes(tmp_path, devs))


def test_check_camera_passes_a_camera_and_names_a_locked_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _nodes(tmp_path, KINECT)
    check_camera(0, backend=RecordingBackend(KINECT), usb_root=root)
    monkeypatch.setattr(
        devices, "may_open", lambda node, uid=None, gids=None: False
    )  # as a user without the rule
    with pytest.raises(
        DeviceError, match=r"Kinect 0 \(Kinect v1 camera, .*/001/006, .*may not open it.*udev rule"
    ):
        check_camera(0, backend=RecordingBackend(KINECT), usb_root=root)
