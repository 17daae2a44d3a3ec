"""Atomic outputs: whole or absent, with the permissions a plain open() would give."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path, atomic_write_text


def test_outputs_get_the_umask_mode_not_mkstemps_0600(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        import importlib

        import torchface.io.atomic as atomic

        importlib.reload(atomic)  # the mode is read from the umask at import
        p = atomic.atomic_write_text(tmp_path / "a.txt", "x")
        assert stat.S_IMODE(p.stat().st_mode) == 0o644
    finally:
        os.umask(old)
        importlib.reload(atomic)


def test_a_failed_write_leaves_nothing_and_a_directory_is_refused(tmp_path: Path) -> None:
    target = tmp_path / "b.bin"
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("crash while writing")
    assert not target.exists() and not list(tmp_path.iterdir())
    with pytest.raises(TorchfaceError, match="is a directory"):
        atomic_write_text(tmp_path, "x")


def test_temporaries_of_killed_writers_are_removed_by_the_next_write(tmp_path: Path) -> None:
    import subprocess
    import sys

    from torchface.io import atomic

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    dead_pid = int(gone.stdout)
    host = atomic._HOST
    dead = tmp_path / f".weights_rig.{host}.{dead_pid}.abcd1234.tmp.csv"
    live = tmp_path / f".weights_rig.{host}.{os.getpid()}.efgh5678.tmp.csv"  # this process: kept
    other_host = tmp_path / f".weights_rig.000000.{dead_pid}.ijkl9012.tmp.csv"  # cannot tell: kept
    other_file = tmp_path / f".weights.{host}.{dead_pid}.mnop3456.tmp.csv"  # another output's: kept
    legacy_old = tmp_path / ".weights_rig.qrst7890.tmp.csv"
    for p in (dead, live, other_host, other_file, legacy_old):
        p.write_text("half a file")
    an_hour_ago = os.stat(legacy_old).st_mtime - atomic.STALE_AFTER_S - 10
    os.utime(legacy_old, (an_hour_ago, an_hour_ago))
    atomic_write_text(tmp_path / "weights_rig.csv", "whole")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted(["weights_rig.csv", live.name, other_host.name, other_file.name])
    assert (tmp_path / "weights_rig.csv").read_text() == "whole"
