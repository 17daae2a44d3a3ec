"""The file readers' fuzz targets: short runs find no failure, and the classifier can tell one."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.fuzz_targets import files
from torchface.errors import TorchfaceError


@pytest.mark.parametrize("target", sorted(files.TARGETS))
def test_short_fuzz_run_has_no_failure(target) -> None:
    counts = files.TARGETS[target](100, 11)
    assert counts["clean_error"] + counts["handled"] + counts["failure"] == 100
    assert counts["failure"] == 0, counts["failures"][:5]
    assert counts["clean_error"] > 0, counts  # the mutations do reach the checks


def test_targets_are_found_by_the_harness() -> None:
    from bench.fuzz import targets

    found = targets()
    assert {"rig", "prior", "corpus_csv", "corpus_npz", "corpus_json"} <= set(found)
    # the harness calls a target with n=1, one seed at a time
    one = files.fuzz_corpus_npz(1, 5)
    assert one["clean_error"] + one["handled"] == 1 and one["failures"] == []


def test_classifier_counts_what_a_naive_reader_does_as_failures(tmp_path, monkeypatch) -> None:
    """np.load-style reading of a crafted archive is a failure; a clean error naming it is not."""
    path = tmp_path / "x.npz"
    raw = files.npy_member((3,), "|O", pickle.dumps([1, 2, 3]))
    path.write_bytes(files.npz_bytes({"x": raw}))

    def naive(p: Path) -> object:
        with np.load(p, allow_pickle=False) as z:
            return z["x"]

    def nameless(p: Path) -> object:
        raise TorchfaceError("something is wrong")

    def named(p: Path) -> object:
        raise TorchfaceError(f"{p}: something is wrong")

    ok = lambda r: None  # noqa: E731
    assert files.classify(naive, path, ok, "object")[0] == "failure"
    assert files.classify(nameless, path, ok, "nameless") == (
        "failure",
        "nameless: error does not name the file: something is wrong",
    )
    assert files.classify(named, path, ok, "named") == ("clean_error", "")
    assert files.classify(lambda p: 1, path, ok, "fine") == ("handled", "")
    assert files.classify(lambda p: 1, path, lambda r: "wrong", "silent") == ("failure", "silent: wrong")
    monkeypatch.setattr(files, "MAX_ALLOC_BYTES", 1 << 20)
    huge = lambda p: np.ones(4 << 20, dtype=np.uint8)  # noqa: E731
    assert files.classify(huge, path, ok, "allocates") == ("failure", "allocates: allocated 4 MiB")


def test_sanity_checks_catch_silently_wrong_results() -> None:
    from tests.conftest import make_tiny_rig
    from tests.torchface.priors.test_mppca import random_params
    from torchface.priors.prior_file import Prior

    rig = make_tiny_rig()
    assert files.sane_rig(rig) is None
    object.__setattr__(rig, "neutral", rig.neutral * 1000)
    assert "across accepted" in str(files.sane_rig(rig))
    prior = Prior(random_params(2, 4, 1, seed=0), 1, ("a", "b"), 30.0)
    assert files.sane_prior(prior) is None
    prior.params.sigma2[0] = -1.0
    assert files.sane_prior(prior) == "sigma2 <= 0 accepted"
    prior.params.sigma2[0] = 1.0
    prior.params.mu[0, 0] = torch.nan
    assert files.sane_prior(prior) == "non-finite mu accepted"
