"""Dask for both pipelines: one client setup for ``--dask local`` and ``--dask tcp://HOST:PORT``.

Prior fitting (``train/dask_setup.py``: E-step chunks on the workers) and batch tracking
(``track/many.py``: one recording per task) both get their client here, so the address forms,
the local cluster's shape and the error messages are the same everywhere.

Dask is an optional extra, imported lazily; its absence raises an error naming
``pip install 'torchface[dask]'``. A remote scheduler's workers must have torchface installed
and see the same paths (a shared filesystem): tasks carry paths, not data.

Network: a local cluster is reachable from this machine only. Every Dask node starts an HTTP
server (health, metrics, an HTML page of its workers, logs and paths) whether a dashboard is
asked for or not, and left to itself binds it to every interface (8787 for the scheduler, a
random port per worker; an in-process cluster's nodes have no TCP address to bind beside). So
the scheduler, nannies and workers listen on 127.0.0.1 only (threads talk ``inproc://``, with
no listener of their own), their HTTP servers on 127.0.0.1 with no routes (no dashboard, no
pages). ``tcp://HOST:PORT`` connects to a scheduler the user runs, on the network they chose;
this client opens no listener.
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


LOOPBACK = "127.0.0.1"

# No HTTP routes on a local cluster's nodes: their servers still listen (on LOOPBACK), serving 404
_NO_HTTP: dict[str, list[str]] = {
    "distributed.scheduler.http.routes": [],
    "distributed.worker.http.routes": [],
}


def local_cluster(n_workers: int = 2, processes: bool = False) -> Any:
    """A ``SpecCluster`` of ``n_workers`` single-threaded workers on this machine, every listener
    on 127.0.0.1 (module docstring); threads in this process unless ``processes``. Close it."""
    import dask

    dd = import_distributed()
    # the spec LocalCluster would build, with every address given: LocalCluster binds each
    # node's HTTP server to all interfaces and has no way to pass a worker's HTTP address
    # without turning its dashboard on
    protocol = "tcp://" if processes else "inproc://"
    host = LOOPBACK if processes else None
    http = f"{LOOPBACK}:0"
    scheduler = {
        "cls": dd.Scheduler,
        "options": {
            "host": host,
            "port": 0,
            "protocol": protocol,
            "dashboard": False,
            "dashboard_address": http,
        },
    }
    worker = {
        "cls": dd.Nanny if processes else dd.Worker,
        "options": {
            "host": host,
            "protocol": protocol,
            "nthreads": 1,
            "dashboard": False,
            "dashboard_address": http,
        },
    }
    with dask.config.set({**_QUIET_WORKERS, **_NO_HTTP}):
        cluster = dd.SpecCluster(
            scheduler=scheduler, workers={i: worker for i in range(n_workers)}, silence_logs=logging.WARN
        )
    log.info("dask: local cluster with %d worker(s)%s on %s", n_workers, " (processes)" if processes else "",
             LOOPBACK)  # fmt: skip
    return cluster


@contextlib.contextmanager
def dask_client(address: str, n_workers: int = 2, processes: bool = False) -> Iterator[Any]:
    """A ``dask.distributed.Client``, closed (with its cluster) on exit.

    address: "local" starts a cluster on this machine (``local_cluster``: ``n_workers``
        single-threaded workers, threads in this process unless ``processes``, reachable from
        127.0.0.1 only); "tcp://HOST:PORT" connects to a running scheduler (the user's choice
        of network).
    """
    check_address(address)
    dd = import_distributed()
    if address == "local":
        cluster = local_cluster(n_workers, processes)
        try:
            client = dd.Client(cluster)
        except BaseException:
            cluster.close()
            raise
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
