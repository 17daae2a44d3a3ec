"""Atomic output: a file appears whole under its name or not at all (temp file + fsync + rename).

The temporary file sits beside the output as ``.<stem>.<host>.<pid>.<random>.tmp<suffix>``. A
writer killed (``kill -9``, a crash) before its rename leaves it behind; the next write of the
same output removes such leftovers of writers that are gone (``remove_stale_temporaries``): a
process of this host that no longer runs, or any temporary older than ``STALE_AFTER_S``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import socket
import tempfile
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

from torchface.errors import TorchfaceError

log = logging.getLogger(__name__)

STALE_AFTER_S = 3600.0
"""A temporary this old is left over whatever wrote it (no atomic write takes an hour)."""

_HOST = f"{zlib.crc32(socket.gethostname().encode()) & 0xFFFFFF:06x}"  # short: names stay readable


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp creates 0600 files; outputs get the mode a plain open() would give them
_FILE_MODE = 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is fsynced and renamed onto ``path``.

    On an exception the temporary file is removed and an existing ``path`` is left untouched.
    The temporary name keeps the suffix, so writers that pick a format by suffix still work.
    """
    path = Path(path)
    if path.is_dir():
        raise TorchfaceError(f"{path}: is a directory; expected a file name to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)
    prefix = f".{path.stem}.{_HOST}.{os.getpid()}."
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=prefix, suffix=f".tmp{path.suffix}")
    os.fchmod(fd, _FILE_MODE)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # EPERM: it exists, run by another user
        return True
    return True


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporaries ``atomic_path`` left beside ``path`` whose writer is gone; returns them.

    A temporary of a live process (this one included: another thread may be writing) is kept.
    Temporaries of other hosts (a shared folder) and of older versions (no pid in the name) are
    removed only once older than ``STALE_AFTER_S``.
    """
    path = Path(path)
    stem, suffix = re.escape(path.stem), re.escape(f".tmp{path.suffix}")
    ours = re.compile(rf"^\.{stem}\.([0-9a-f]{{6}})\.(\d+)\.[a-z0-9_]+{suffix}$")
    older = re.compile(rf"^\.{stem}\.[a-z0-9_]{{8}}{suffix}$")  # before the pid was in the name
    removed: list[Path] = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    now = time.time()
    for e in entries:
        m = ours.match(e.name)
        if m is None and older.match(e.name) is None:
            continue
        try:
            old = now - e.stat(follow_symlinks=False).st_mtime > STALE_AFTER_S
        except OSError:
            continue
        dead = m is not None and m.group(1) == _HOST and not _alive(int(m.group(2)))
        if dead or old:
            with contextlib.suppress(OSError):
                os.unlink(e.path)
                removed.append(Path(e.path))
    if removed:
        log.info("%s: removed %d temporary file(s) left by killed writers", path, len(removed))
    return removed
