"""Dask for both pipelines: one client setup for ``--dask local`` and ``--dask tcp://HOST:PORT``.

Prior fitting (``train/dask_setup.py``: E-step chunks on the workers) and batch tracking
(``track/many.py``: one recording per task) both get their client here, so the address forms,
the local cluster's shape and the error messages are the same everywhere.

Dask is an optional extra, imported lazily; its absence raises an error naming
``pip install 'torchface[dask]'``. A remote scheduler's workers must have torchface installed
and see the same paths (a shared filesystem): tasks carry paths, not data.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from typing import Any

from torchface.errors import MissingExtraError, TorchfaceError

log = logging.getLogger(__name__)


def import_distributed() -> Any:
    """``dask.distributed``, or ``MissingExtraError`` naming the extra."""
    try:
        import dask.distributed as dd
    except ImportError:
        raise MissingExtraError("dask.distributed", "dask", "Distributed work (--dask)") from None
    return dd


def check_address(address: str) -> str:
    if address != "local" and not address.startswith(("tcp://", "tls://")):
        raise TorchfaceError(f"dask: expected 'local' or 'tcp://HOST:PORT', got {address!r}")
    return address


# A local cluster's workers without the housekeeping that competes with a task for the GIL
# and the allocator (there is no dashboard to feed): the event-loop tick every 20 ms, the
# statistical profiler every 10 ms, and the nanny's 64 KiB malloc trim threshold, which makes
# glibc return (and fault back) torch's buffers. Measured on bench/batch.py's archive: a
# recording 6.5 -> 5.8 s in a worker (a plain pool process: 4.6 s).
_QUIET_WORKERS = {
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.profile.enabled": False,
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": 1 << 30,
}


@contextlib.contextmanager
def dask_client(address: str, n_workers: int = 2, processes: bool = False) -> Iterator[Any]:
    """A ``dask.distributed.Client``, closed (with its cluster) on exit.

    address: "local" starts a LocalCluster on this machine (``n_workers`` single-threaded
        workers, threads in this process unless ``processes``); "tcp://HOST:PORT" connects to
        a running scheduler.
    """
    check_address(address)
    dd = import_distributed()
    if address == "local":
        import dask

        with dask.config.set(_QUIET_WORKERS):
            cluster = dd.LocalCluster(
                n_workers=n_workers,
                threads_per_worker=1,
                processes=processes,
                dashboard_address=None,
            )
        client = dd.Client(cluster)
        log.info("dask: local cluster with %d worker(s)%s", n_workers, " (processes)" if processes else "")
        try:
            yield client
        finally:
            client.close()
            cluster.close()
        return
    try:
        client = dd.Client(address, timeout="10s")
    except OSError as e:
        raise TorchfaceError(f"dask: cannot reach the scheduler at {address}: {e}") from None
    log.info("dask: connected to %s", address)
    try:
        yield client
    finally:
        client.close()
