"""The prior stage end to end: config, run(), the CLI's prior and prior-eval, the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import make_tiny_rig
from tests.train.test_corpus import smooth_take
from torchface.io.livelink import write_livelink_csv
from torchface.models.names import ARKIT52
from torchface.models.rig import save_rig
from torchface.priors.prior_file import load_prior
from train.cli import main
from train.prior import ConfigError, PriorConfig, SearchConfig, load_config, run, side_correlation


@pytest.fixture(scope="module")
def takes(tmp_path_factory) -> list[Path]:
    d = tmp_path_factory.mktemp("corpus")
    out = []
    for i, fps in enumerate((30.0, 60.0, 30.0)):
        T = int(6 * fps)
        out.append(
            write_livelink_csv(d / f"take{i}.csv", None, smooth_take(T, fps, seed=i), ARKIT52, fps=fps)
        )
    return out


def small_cfg(takes, tmp_path, **kw) -> PriorConfig:
    base = dict(corpus=[str(p) for p in takes], out=str(tmp_path / "prior.npz"), K=2, q=2, n=1, max_iter=15)
    base.update(kw)
    return load_config(None, base)


def test_run_writes_prior_report_and_picture(takes, tmp_path) -> None:
    rep = run(small_cfg(takes, tmp_path, report=str(tmp_path / "r.json")))
    prior = load_prior(rep.prior_path, rig_names=ARKIT52)
    assert (prior.n, prior.params.K, prior.params.q, prior.fps) == (1, 2, 2, 30.0)
    doc = json.loads(Path(rep.report_path).read_text())
    assert doc["heldout"]["per_take"].keys() == {"take2"}
    assert set(doc["train"]["per_take"]) == {"take0", "take1"}
    assert doc["heldout"]["windows"] == 180 - 1
    assert set(doc["timings_s"]) >= {"load", "fit", "evaluate", "write"}
    assert Path(rep.picture_path).read_bytes()[:4] == b"\x89PNG"
    diffs = [b - a for a, b in zip(doc["em"]["loglik"], doc["em"]["loglik"][1:])]
    assert min(diffs) > -1e-8


def test_search_picks_a_grid_point(takes, tmp_path) -> None:
    cfg = small_cfg(takes, tmp_path)
    cfg.search = SearchConfig(enabled=True, K=[1, 2], q=[2], n=[0, 1])
    rep = run(cfg)
    assert len(rep.search) == 4
    best = max(rep.search, key=lambda r: r["heldout_cond_ll_per_frame"])
    assert (rep.K, rep.q, rep.n) == (best["K"], best["q"], best["n"])


def test_cli_prior_and_prior_eval_json(takes, tmp_path, capsys) -> None:
    out = tmp_path / "p.npz"
    argv = ["prior", "--corpus", *map(str, takes), "--out", str(out), "-K", "2", "-q", "2", "-n", "1"]
    assert main([*argv, "--max-iter", "10"]) == 0
    assert "held-out ll/frame" in capsys.readouterr().out
    assert out.exists() and out.with_suffix(".report.json").exists()
    assert main(["prior-eval", "--prior", str(out), "--corpus", str(takes[2]), "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    for key in ("frames", "windows", "ll_per_frame", "skipped"):
        assert key in ev, key
    assert ev["frames"] == 180 and ev["windows"] == 179 and ev["skipped"] == 0
    assert isinstance(ev["ll_per_frame"], float)


def test_prior_eval_against_a_rig_with_other_names_names_them(takes, tmp_path, capsys) -> None:
    out = tmp_path / "p.npz"
    assert (
        main(
            [
                "prior",
                "--corpus",
                *map(str, takes),
                "--out",
                str(out),
                "-K",
                "1",
                "-q",
                "2",
                "-n",
                "0",
                "--max-iter",
                "3",
            ]
        )
        == 0
    )
    rig = save_rig(make_tiny_rig(), tmp_path / "tiny.npz")
    capsys.readouterr()
    assert main(["prior-eval", "--prior", str(out), "--corpus", str(takes[0]), "--rig", str(rig)]) == 2
    err = capsys.readouterr().err
    assert "p.npz" in err and "names extra in the rig: ['eyeBlink_L', 'browInnerUp_R']" in err


def test_fit_for_a_rig_uses_its_names(takes, tmp_path, capsys) -> None:
    rig = save_rig(make_tiny_rig(), tmp_path / "tiny.npz")  # jawOpen, eyeBlink_L, browInnerUp_R
    out = tmp_path / "r.npz"
    argv = [
        "prior",
        "--corpus",
        *map(str, takes),
        "--out",
        str(out),
        "--rig",
        str(rig),
        "-K",
        "1",
        "-q",
        "1",
        "-n",
        "1",
    ]
    assert main(argv) == 0  # every tiny-rig shape has an ARKit source in the takes
    assert load_prior(out, rig_names=("jawOpen", "eyeBlink_L", "browInnerUp_R")).names[1] == "eyeBlink_L"


@pytest.mark.parametrize(
    ("overrides", "expect"),
    [
        ({"Kay": 3}, r"Kay: unknown key; allowed here: \['corpus'"),
        ({"K": "eight"}, "K: expected an integer"),
        ({"missing": "skip"}, r"missing: expected one of \['error', 'zero'\]"),
        ({"search.K": [0]}, r"search.K\[0\]: expected an integer in \[1, 256\], got 0"),
        ({"search.K": []}, r"search.K: expected a non-empty list of integers >= 1"),
        ({"search.depth": 2}, r"search.depth: unknown key; allowed here: \['enabled'"),
        ({"tol": True}, "tol: expected a number"),
    ],
    ids=["unknown", "type", "choice", "grid", "empty-grid", "nested-unknown", "bool"],
)
def test_config_errors_name_key_and_allowed(overrides, expect) -> None:
    with pytest.raises(ConfigError, match=expect):
        load_config(None, overrides)


def test_shipped_config_loads() -> None:
    cfg = load_config(Path(__file__).resolve().parents[2] / "configs" / "prior.yaml")
    assert cfg.n >= 1 and cfg.K >= 1 and cfg.q >= 1 and cfg.fps == 30.0


def test_bad_config_file_via_cli(takes, tmp_path, capsys) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("K: 4\nlatent: 3\n")
    assert (
        main(["prior", "--corpus", str(takes[0]), "--out", str(tmp_path / "x.npz"), "--config", str(bad)])
        == 2
    )
    assert f"{bad}: latent: unknown key" in capsys.readouterr().err


@pytest.mark.parametrize("key, value", [("n", -3), ("K", 0), ("q", 0), ("fps", 0.0)])
def test_config_ranges_name_the_key(key: str, value: object) -> None:
    with pytest.raises(ConfigError, match=key):
        load_config(None, {key: value})


def test_missing_policies_are_the_corpus_readers() -> None:
    import typing

    from train.corpus import MISSING_POLICIES

    assert typing.get_args(typing.get_type_hints(PriorConfig)["missing"]) == MISSING_POLICIES


@pytest.fixture
def figures(monkeypatch) -> list:
    """The report figures ``run`` draws (it writes them as PNG; the test reads their panels)."""
    import train.prior as prior_module

    drawn: list = []
    draw = prior_module.report_figure

    def keep(*args, **kwargs):
        drawn.append(draw(*args, **kwargs))
        return drawn[-1]

    monkeypatch.setattr(prior_module, "report_figure", keep)
    return drawn


def _texts(ax) -> str:
    return " ".join(t.get_text() for t in ax.texts)


def test_report_picture_of_a_two_iteration_single_component_fit(takes, tmp_path, figures) -> None:
    rep = run(small_cfg(takes, tmp_path, K=1, q=2, max_iter=2))
    assert Path(rep.picture_path).read_bytes()[:4] == b"\x89PNG"
    (fig,) = figures  # drawn: run saved it as PNG
    em, _, comp, *samples = fig.axes
    # the EM trace: no offset axis (the "+1.6655e1" of a flat line), at least a nat tall, words
    assert em.yaxis.get_major_formatter().get_offset() == ""
    lo, hi = em.get_ylim()
    assert hi - lo >= 1.0 - 1e-9
    assert "gain" in _texts(em) and f"over {rep.em['iterations']} iteration" in _texts(em)
    ticks = [t.get_text().replace("\u2212", "-") for t in em.get_xticklabels()]
    assert ticks and all(float(t).is_integer() for t in ticks if t)
    # K=1: not an empty usage chart but the one Gaussian's variance: q latent bars and the noise
    assert len(comp.patches) == 2 + 1
    labels = [t.get_text() for t in comp.get_xticklabels()]
    assert labels[:2] == ["latent 1", "latent 2"] and labels[2].startswith("noise")
    heights = [p.get_height() for p in comp.patches]
    assert all(h > 0 for h in heights)
    assert "%" in comp.get_xlabel()
    for ax in samples:
        assert ax.get_ylabel() == "weight" and ax.get_xlabel() == "time (s)"
        assert ax.get_legend() is not None


def test_report_picture_of_a_mixture(takes, tmp_path, figures) -> None:
    rep = run(small_cfg(takes, tmp_path, K=3, q=2, max_iter=3))
    (fig,) = figures  # drawn: run saved it as PNG
    comp = fig.axes[2]
    assert len(comp.patches) == 2 * 3  # pi and the mean responsibility of each component
    assert [t.get_text() for t in comp.get_xticklabels()] == ["1", "2", "3"]
    pis = [p.get_height() for p in comp.patches[:3]]
    assert pis == pytest.approx(rep.em["component_usage"]["pi"])
    assert comp.get_ylabel() and comp.get_legend() is not None


def test_a_rerun_after_a_kill_leaves_no_temporaries_and_no_old_report(takes, tmp_path, monkeypatch) -> None:
    import os
    import subprocess
    import sys

    from torchface.io import atomic

    cfg = small_cfg(takes, tmp_path, report=str(tmp_path / "r.json"))
    run(cfg)
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    leftover = tmp_path / f".prior.{atomic._HOST}.{int(dead.stdout)}.abcd1234.tmp.npz"  # a killed save
    leftover.write_bytes(b"PK half a zip")
    # the second run dies between the prior and its report: the first run's report must not stay
    import train.prior as stage

    def boom(*a, **k):  # noqa: ANN002, ANN003
        raise KeyboardInterrupt

    monkeypatch.setattr(stage, "_picture", boom)
    with pytest.raises(KeyboardInterrupt):
        run(cfg)
    assert load_prior(tmp_path / "prior.npz", rig_names=ARKIT52).params.K == 2
    assert not (tmp_path / "r.json").exists() and not leftover.exists()
    assert not [p for p in os.listdir(tmp_path) if ".tmp" in p]


def test_prior_eval_on_takes_shorter_than_a_window(takes, tmp_path, capsys) -> None:
    from tests.torchface.priors.test_mppca import random_params
    from torchface.priors.prior_file import Prior, save_prior

    out = save_prior(tmp_path / "p.npz", Prior(random_params(2, 3 * 52, 2, seed=0), 2, ARKIT52, 30.0))
    short = write_livelink_csv(tmp_path / "short.csv", None, smooth_take(2, 30.0, seed=9), ARKIT52)
    assert main(["prior-eval", "--prior", str(out), "--corpus", str(short)]) == 2
    err = capsys.readouterr().err
    assert "no take is longer than one window of n+1 = 3 frames" in err and "short.csv (2 frames)" in err
    assert "Traceback" not in err
    # with one long take beside it, the short one is reported, not a crash
    assert main(["prior-eval", "--prior", str(out), "--corpus", str(short), str(takes[2])]) == 0
    assert "short: 0 windows, ll/frame n/a (shorter than one window)" in capsys.readouterr().out


def test_search_skips_window_sizes_the_held_out_take_is_too_short_for(takes, tmp_path) -> None:
    short = write_livelink_csv(tmp_path / "short.csv", None, smooth_take(3, 30.0, seed=4), ARKIT52)
    cfg = small_cfg([takes[0], short], tmp_path, max_iter=3)
    cfg.search = SearchConfig(enabled=True, K=[1], q=[1], n=[0, 3])
    rep = run(cfg)
    assert [r["n"] for r in rep.search] == [0] and rep.n == 0  # n=3: no window of 4 frames in 3


def lid_correlation_given_history(prior) -> float:
    """Correlation of the current frame's eyeBlinkLeft and eyeBlinkRight given the history."""
    import torch

    from torchface.priors.mppca import dense_covariances

    m, n = len(prior.names), prior.n
    C = dense_covariances(prior.params)[0]
    cur, hist = slice(n * m, (n + 1) * m), slice(0, n * m)
    Cc = C[cur, cur] - C[cur, hist] @ torch.linalg.solve(C[hist, hist], C[hist, cur])
    L, R = prior.names.index("eyeBlinkLeft"), prior.names.index("eyeBlinkRight")
    return float(Cc[L, R] / (Cc[L, L] * Cc[R, R]).sqrt())


def test_a_prior_fitted_with_sides_apart_lets_one_lid_move_alone(tmp_path) -> None:
    # a corpus whose lids always blink together: the prior fitted on it alone ties them; with
    # the right lid taken from other times of the take the current frames' lids are nearly
    # independent (what a wink needs), and sides_copies 0 is the plain fit
    from tests.train.test_corpus import blink_take

    path = write_livelink_csv(tmp_path / "lids.csv", None, blink_take(900, seed=6), ARKIT52, fps=30)
    corr = {}
    for copies in (0, 3):
        out = tmp_path / f"p{copies}.npz"
        run(load_config(None, dict(corpus=[str(path)], out=str(out), K=1, q=24, n=1, max_iter=30,
                                   holdout=[], sides_apart=["eyeBlink"], sides_copies=copies)))  # fmt: skip
        prior = load_prior(out)
        corr[copies] = lid_correlation_given_history(prior)
        assert side_correlation(prior, "eyeBlink") == pytest.approx(corr[copies], abs=1e-9)
        assert prior.summary["side_correlation"]["eyeBlink"] == pytest.approx(corr[copies], abs=1e-9)
    assert corr[0] > 0.9
    assert side_correlation(prior, "jawOpen") is None  # no sides
    assert abs(corr[3]) < 0.4  # 0.31 here (a quarter of the windows coupled, and a small latent)
