"""The prior file: round trip, and refusals that name the file and the differences."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from tests.torchface.priors.test_mppca import random_params
from torchface.errors import TorchfaceError
from torchface.priors.prior_file import Prior, PriorFileError, load_prior, save_prior

NAMES = ("jawOpen", "eyeBlinkLeft", "eyeBlinkRight")


@pytest.fixture
def prior() -> Prior:
    return Prior(random_params(2, 2 * len(NAMES), 2, seed=0), 1, NAMES, 30.0, {"heldout_ll_per_frame": 1.5})


def test_round_trip(tmp_path, prior) -> None:
    path = save_prior(tmp_path / "p.npz", prior)
    back = load_prior(path, rig_names=NAMES)
    assert back.names == NAMES and back.n == 1 and back.fps == 30.0
    assert back.summary == {"heldout_ll_per_frame": 1.5}
    for a, b in zip(
        (back.params.pi, back.params.mu, back.params.W, back.params.sigma2),
        (prior.params.pi, prior.params.mu, prior.params.W, prior.params.sigma2),
    ):
        assert torch.equal(a, b)
    with np.load(path, allow_pickle=False) as z:  # no pickles needed to read it
        assert str(z["format"]) == "torchface-prior" and int(z["version"]) == 1
    wp = back.window_prior(torch.float32)
    assert wp.mu.dtype == torch.float32


@pytest.mark.parametrize(
    ("rig", "expect"),
    [
        (("jawOpen", "eyeBlinkLeft"), "names missing in the rig: ['eyeBlinkRight']"),
        (NAMES + ("tongueOut",), "names extra in the rig: ['tongueOut']"),
        (
            ("eyeBlinkLeft", "jawOpen", "eyeBlinkRight"),
            "different order: jawOpen (prior 0, rig 1), eyeBlinkLeft (prior 1, rig 0)",
        ),
    ],
    ids=["missing", "extra", "order"],
)
def test_name_mismatch_names_the_differences(tmp_path, prior, rig, expect) -> None:
    path = save_prior(tmp_path / "p.npz", prior)
    with pytest.raises(PriorFileError) as e:
        load_prior(path, rig_names=rig)
    assert str(path) in str(e.value) and expect in str(e.value)
    assert isinstance(e.value, TorchfaceError)


def _rewrite(path, **changes) -> None:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    ("changes", "expect"),
    [
        ({"version": np.array(99)}, "version 99 is not supported"),
        ({"format": np.array("torchface-rig")}, "not a torchface prior"),
        ({"W": np.zeros((2, 5, 2))}, "inconsistent parameters"),
        ({"n": np.array(2)}, "header says"),
    ],
    ids=["version", "format", "shapes", "header"],
)
def test_bad_files_are_refused(tmp_path, prior, changes, expect) -> None:
    path = save_prior(tmp_path / "p.npz", prior)
    _rewrite(path, **changes)
    with pytest.raises(PriorFileError, match=expect):
        load_prior(path)


def test_not_a_prior_at_all(tmp_path) -> None:
    bad = tmp_path / "x.npz"
    bad.write_text("hello")
    with pytest.raises(PriorFileError, match="x.npz"):
        load_prior(bad)
    with pytest.raises(PriorFileError, match="no such prior file"):
        load_prior(tmp_path / "nope.npz")


# ---------------------------------------------------------------- damaged and hostile prior files
@pytest.fixture(scope="module")
def fitted_bytes(tmp_path_factory) -> bytes:
    """A prior fitted by EM on smooth windows (a real fit, not random parameters), as a file."""
    from tests.train.test_corpus import smooth_take
    from torchface.priors.mppca import fit_em
    from train.corpus import window_stack

    Y = torch.from_numpy(window_stack(smooth_take(200, 30.0, seed=1, m=len(NAMES)), 1))
    params, _ = fit_em(Y, 2, 2, max_iter=10, seed=0)
    path = tmp_path_factory.mktemp("prior") / "fitted.npz"
    return save_prior(path, Prior(params, 1, NAMES, 30.0, {"fit": "em"})).read_bytes()


@pytest.fixture
def fitted(tmp_path, fitted_bytes) -> Path:
    path = tmp_path / "fitted.npz"
    path.write_bytes(fitted_bytes)
    return path


def _replaced(fitted: Path, member: str, raw: bytes | None) -> Path:
    from bench.fuzz_targets.files import replace_member

    out = fitted.with_name("bad.npz")
    out.write_bytes(replace_member(fitted.read_bytes(), member, raw))
    return out


def _npy(arr) -> bytes:
    from bench.fuzz_targets.files import npy_of

    return npy_of(np.asarray(arr))


def _refused(path, match: str) -> None:
    with pytest.raises(PriorFileError, match=match) as e:
        load_prior(path, rig_names=NAMES)
    assert str(path) in str(e.value)


def test_fitted_prior_loads_and_evaluates(fitted) -> None:
    from torchface.priors.mppca import log_density

    prior = load_prior(fitted, rig_names=NAMES)
    assert prior.params.K == 2 and prior.summary == {"fit": "em"}
    assert bool(torch.isfinite(log_density(prior.params, torch.zeros(1, 6, dtype=torch.float64))).all())


@pytest.mark.parametrize("frac", [0.0, 0.1, 0.5, 0.8, 0.97, 0.999])
def test_truncated_prior(tmp_path, fitted, frac) -> None:
    data = fitted.read_bytes()
    bad = tmp_path / "cut.npz"
    bad.write_bytes(data[: int(len(data) * frac)])
    _refused(bad, "cut.npz: ")


def test_bad_crc_and_garbage(tmp_path, fitted) -> None:
    path = fitted
    data = bytearray(path.read_bytes())
    with np.load(path) as z:
        at = data.find(z["mu"].tobytes()[:16])
    data[at + 1] ^= 0x10
    bad = tmp_path / "crc.npz"
    bad.write_bytes(bytes(data))
    _refused(bad, "member 'mu': .*Bad CRC-32")
    bad.write_bytes(b"PK\x03\x04" + bytes(300))
    _refused(bad, "not a readable prior file")


@pytest.mark.parametrize(
    ("member", "value", "match"),
    [
        ("mu", np.full((2, 6), np.nan), "member 'mu': 12 NaN or infinite"),
        ("W", np.full((2, 6, 2), np.inf), "member 'W': 24 NaN or infinite"),
        ("sigma2", np.array([0.1, 0.0]), r"sigma2 must be > 0, got \[0.0\]"),
        ("sigma2", np.array([-1.0, 0.1]), "sigma2 must be > 0"),
        ("sigma2", np.array([np.nan, 0.1]), "member 'sigma2': 1 NaN"),
        ("pi", np.array([1.5, -0.5]), "pi must be >= 0 and sum to 1"),
        ("pi", np.array([0.2, 0.2]), r"pi must be >= 0 and sum to 1, got \[0.2, 0.2\] \(sum 0.4\)"),
        ("fps", np.array(0.0), "member 'fps': value 0.0 must be > 0"),
        ("fps", np.array(-30.0), "member 'fps': value -30.0 must be > 0"),
        ("fps", np.array(np.nan), "member 'fps': value nan is not finite"),
        ("fps", np.array("30"), "member 'fps': expected a integer or float array"),
        ("version", np.array("1"), "member 'version': expected a integer array"),
        ("version", np.array([1]), r"member 'version': expected shape \(\)"),
        ("n", np.array(-1), r"member 'n': value -1 outside"),
        ("K", np.array(0), r"member 'K': value 0 outside"),
        ("q", np.array(6), r"member 'q': value 6 outside \[0, 5\]"),
        ("K", np.array(3), r"expected shape \(3,\).*header says K=3"),
        ("W", np.zeros((2000, 6, 2)), r"member 'W': expected shape \(2, 6, 2\)"),
        ("names", np.array([1, 2, 3]), "member 'names': expected a string array"),
        ("names", np.array(["a", "a", "b"]), r"names must be distinct and non-empty \(repeated: \['a'\]\)"),
        ("report", np.array("{"), "member 'report': not valid JSON"),
        ("report", np.array("[1]"), "member 'report': expected a JSON object"),
        ("report", np.array("[" * 3000 + "]" * 3000), "member 'report': JSON nested too deeply"),
        ("window_order", np.array("newest_first"), "window order 'newest_first' is not supported"),
        ("mu", None, r"lacks the arrays \['mu'\]"),
    ],
)
def test_bad_values_are_refused_naming_them(tmp_path, fitted, member, value, match) -> None:
    _refused(_replaced(fitted, member, None if value is None else _npy(value)), match)


@pytest.mark.parametrize("member", ["mu", "names", "report"])
def test_prior_object_arrays_are_never_unpickled(tmp_path, fitted, member) -> None:
    import pickle

    from bench.fuzz_targets.files import npy_member

    _refused(_replaced(fitted, member, npy_member((2,), "|O", pickle.dumps([1, 2]))), "Python objects")


def test_huge_claimed_loadings_refused_before_allocating(tmp_path, fitted) -> None:
    from bench.fuzz_targets.files import npy_member

    _refused(_replaced(fitted, "W", npy_member((2, 6, 10**8), "<f8", bytes(192))), "member 'W'")


def test_prior_eval_cli_on_damaged_prior_exits_2_naming_the_file(tmp_path, fitted, capsys) -> None:
    from train.cli import main

    bad = tmp_path / "bad.npz"
    bad.write_bytes(fitted.read_bytes()[:500])
    take = tmp_path / "t.npz"
    np.savez(take, names=np.array(NAMES), times=np.arange(5) / 30, weights=np.zeros((5, 3)), fps=30.0)
    assert main(["prior-eval", "--prior", str(bad), "--corpus", str(take)]) == 2
    err = capsys.readouterr().err
    assert "bad.npz" in err and "Traceback" not in err
