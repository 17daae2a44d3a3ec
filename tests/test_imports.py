"""The layering of the repository: ``torchface/`` is the library and imports neither pipeline;
``track/`` (the tracking CLI and I/O) never imports ``train/``; ``train/`` may import both.

Every Python file is parsed (nothing is imported), so a lazy import inside a function counts as
much as one at the top, and so does ``importlib.import_module("train.x")`` with a literal name.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def imported_packages(source: str, filename: str = "<string>") -> set[str]:
    """The top-level package of every absolute import in ``source``."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and node.args:
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            arg = node.args[0]
            literal = isinstance(arg, ast.Constant) and isinstance(arg.value, str)
            if name in ("import_module", "__import__") and literal:
                found.add(str(arg.value).split(".")[0])
    return found


def _files(package: str) -> list[Path]:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"no Python files under {package}/"
    return files


@pytest.mark.parametrize(("package", "forbidden"), [("track", {"train"}), ("torchface", {"track", "train"})])
def test_package_does_not_import(package: str, forbidden: set[str]) -> None:
    bad = {
        str(f.relative_to(ROOT)): sorted(imported_packages(f.read_text(), str(f)) & forbidden)
        for f in _files(package)
    }
    assert not {k: v for k, v in bad.items() if v}


@pytest.mark.parametrize(
    "source",
    [
        "import train",
        "import os, train.prior as p",
        "from train.calibrate import scan",
        "def f():\n    from train import rig",
        "import importlib\nimportlib.import_module('train.demo')",
    ],
)
def test_every_form_of_import_is_seen(source: str) -> None:
    assert "train" in imported_packages(source)


def test_relative_imports_and_look_alikes_are_not_counted() -> None:
    assert "train" not in imported_packages("from . import train\nimport trainer\nx = 'train'")
