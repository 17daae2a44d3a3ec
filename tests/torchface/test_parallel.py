"""torchface.parallel: a local cluster listens on loopback only and serves no HTTP pages."""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest

from torchface.errors import TorchfaceError

pytest.importorskip("dask.distributed", reason="the dask extra is not installed")

from torchface.parallel import LOOPBACK, dask_client  # noqa: E402


def _status(url: str) -> int:
    try:
        with urllib.request.urlopen(url, timeout=5) as r:
            return int(r.status)
    except urllib.error.HTTPError as e:
        return int(e.code)


def test_local_cluster_is_on_loopback_without_pages() -> None:
    with dask_client("local", n_workers=1) as client:
        assert client.submit(sum, [1, 2]).result() == 3
        scheduler = client.cluster.scheduler
        worker = next(iter(client.cluster.workers.values()))
        for node in (scheduler, worker):
            server = node.http_server
            assert server.address == LOOPBACK, node
            # the pages Dask serves by default (its workers, their logs and paths): none here
            for page in ("/info/main/workers.html", "/health", "/json/identity.json", "/metrics"):
                assert _status(f"http://{LOOPBACK}:{server.port}{page}") == 404, page


def test_remote_address_must_be_tcp() -> None:
    with pytest.raises(TorchfaceError, match="expected 'local'"), dask_client("0.0.0.0:8786"):
        pass
