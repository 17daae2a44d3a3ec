"""The README's promises about the repository: paths that exist, the udev rule it ships, the
extras the first set-up command installs, no citation of a file that is not there."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from torchface.sensors.devices import PID_AUDIO, PID_CAMERA, PID_MOTOR, VENDOR_MICROSOFT, udev_rule

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    start = README.index(f"\n## {title}")
    end = README.find("\n## ", start + 1)
    return README[start : end if end > 0 else None]


def _setup_value(name: str) -> str:
    m = re.search(rf"^{name}=(\"[^\"]*\"|\([^)]*\))", (ROOT / "scripts/setup.sh").read_text(), re.M)
    assert m, f"scripts/setup.sh sets no {name}"
    return m.group(1).strip('"()')


def test_the_shipped_udev_rule_is_the_one_torchface_devices_prints() -> None:
    shipped = (ROOT / "configs/udev/51-torchface-kinect.rules").read_text()
    assert shipped == udev_rule()
    for pid in (PID_CAMERA, PID_MOTOR, PID_AUDIO):
        rule = f'ATTR{{idVendor}}=="{VENDOR_MICROSOFT:04x}", ATTR{{idProduct}}=="{pid:04x}"'
        assert rule in shipped
    assert "configs/udev/51-torchface-kinect.rules /etc/udev/rules.d/" in _section("A real Kinect v1")


def test_layout_names_only_what_exists() -> None:
    layout = _section("Layout")
    paths = [p for p in re.findall(r"`([\w./-]+/|[\w-]+/[\w./-]+)`", layout) if not p.startswith("~")]
    assert "configs/udev/" in paths and "torchface/" in paths
    for p in paths:
        # folders of the library are named relative to torchface/ ("geometry/", "registration/")
        assert (ROOT / p).exists() or (ROOT / "torchface" / p).exists(), (
            f"Layout names {p}, not in the repository"
        )


def test_what_is_here_names_only_code_that_exists() -> None:
    table = _section("What is here")
    for row in (r for r in table.splitlines() if r.startswith("|") and "---" not in r):
        code = row.rstrip("|").rsplit("|", 1)[-1]
        for p in re.findall(r"`([^`]+)`", code):
            assert (ROOT / p).exists(), f"'What is here' names {p}"


def test_pyproject_cites_only_files_and_sections_that_exist() -> None:
    text = (ROOT / "pyproject.toml").read_text()
    for doc in set(re.findall(r"\b([\w/-]+\.md)\b", text)):
        assert (ROOT / doc).exists(), f"pyproject.toml cites {doc}"
    for section in re.findall(r'README\.md, "([^"]+)"', text):
        assert f"## {section}" in README
        assert "PyOpenGL" in _section(section)


@pytest.mark.parametrize(
    "extra", ["render", "video", "plots", "detect", "usd", "stream", "kinect", "landmarks"]
)
def test_the_first_command_installs_every_runtime_extra(extra: str) -> None:
    assert extra in _setup_value("extras").split(",")
    assert f"`{extra}`" in _section("Set-up: the two commands")


def test_the_kinect_binding_can_be_built_by_the_first_command() -> None:
    apt = _setup_value("apt_pkgs").split()
    assert {"libfreenect-dev", "gcc", "python3-dev"} <= set(apt)
