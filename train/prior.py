"""Stage "fit prior": an MPPCA over windows of n+1 frames fitted on an animation corpus.

``run(cfg)`` loads the takes (``train/corpus.py``), holds out whole takes, optionally searches
a small (K, q, n) grid by held-out log-likelihood, fits the prior by EM (in-process or on Dask),
evaluates it, and writes the prior file, a JSON report and a PNG picture. ``evaluate`` is what
``torchface-train prior-eval`` prints.

Log-likelihoods are in nats. ``ll_per_frame`` is the mean log-density of the windows (one
window per frame that has n frames of history); it depends on D = (n+1) m, so across different
n compare ``cond_ll_per_frame``, the mean of ``log p(x_t | x_{t-n..t-1})`` (the exact
conditional: window density minus the MPPCA marginal of the history).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from torchface.config import ConfigError, load, ranged, ranged_items
from torchface.errors import TorchfaceError
from torchface.io.atomic import atomic_path, atomic_write_text
from torchface.models.names import ARKIT52, mirror_name
from torchface.priors.mppca import Floors, MPPCAParams, fit_em, log_density, responsibilities, split_chunks
from torchface.priors.prior_file import Prior, save_prior
from train.corpus import Corpus, load_corpus, side_columns, split_by_take, with_sides_apart

log = logging.getLogger(__name__)

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "prior.yaml"
SIDES_APART = ("eyeBlink",)
"""Shape stems whose left and right the prior learns apart (``train.corpus.with_sides_apart``):
the lids' blinks, which real takes move together nearly always (configs/prior.yaml: what it measured)."""


@dataclass
class SearchConfig:
    """Grid searched by held-out conditional log-likelihood per frame when ``enabled``."""

    enabled: bool = False
    K: list[int] = ranged_items(lambda: [1, 2, 4], 1, 256, max_items=16)
    q: list[int] = ranged_items(lambda: [32, 64, 96], 1, 4096, max_items=16)
    n: list[int] = ranged_items(lambda: [1, 2, 3], 0, 30, max_items=16)

    def __post_init__(self) -> None:
        for name, low in (("K", 1), ("q", 1), ("n", 0)):
            v = getattr(self, name)
            if not (v and all(isinstance(x, int) and x >= low for x in v)):
                raise ConfigError(f"{name}: expected a non-empty list of integers >= {low}, got {v!r}")


@dataclass
class PriorConfig:
    """Settings of the prior stage (``configs/prior.yaml`` documents each)."""

    corpus: list[str] = field(default_factory=list)
    out: str | None = None
    report: str | None = None
    rig: str | None = None
    missing: Literal["error", "zero"] = "error"
    fps: float = ranged(30.0, 0, 1000, lo_open=True)
    max_gap_s: float = ranged(0.5, 0, 3600, lo_open=True)
    holdout: str | list[str] = "auto"
    n: int = ranged(2, 0, 30)
    K: int = ranged(1, 1, 256)
    q: int = ranged(96, 1, 4096)
    max_iter: int = ranged(200, 1, 100_000)
    tol: float = ranged(1e-5, 0, 1, lo_open=True)
    sigma2_floor_rel: float = ranged(1e-3, 0, 1, lo_open=True)
    pi_floor: float = ranged(1e-4, 0, 1, hi_open=True)
    seed: int = ranged(0, 0, 4_294_967_295)
    chunk_size: int = ranged(4096, 1, 10_000_000)
    dask: str | None = None
    plot_shapes: list[str] = field(default_factory=lambda: ["jawOpen", "eyeBlinkLeft", "mouthSmileLeft"])
    sides_apart: list[str] = field(default_factory=lambda: list(SIDES_APART))
    sides_copies: int = ranged(2, 0, 16)
    search: SearchConfig = field(default_factory=SearchConfig)

    def __post_init__(self) -> None:
        lows = (("n", 0), ("K", 1), ("q", 1), ("max_iter", 1), ("chunk_size", 1), ("sides_copies", 0))
        for name, low in lows:
            if not getattr(self, name) >= low:
                raise ConfigError(f"{name}: expected an integer >= {low}, got {getattr(self, name)!r}")
        for name in ("fps", "max_gap_s", "tol"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name}: expected > 0, got {getattr(self, name)!r}")
        if not self.K * self.pi_floor < 1:  # K weights at the floor would leave no mass to share
            raise ConfigError(f"pi_floor: expected < 1/K = {1 / self.K:.4g}, got {self.pi_floor!r}")


def load_config(
    path: str | os.PathLike[str] | None = None, overrides: Mapping[str, Any] | None = None
) -> PriorConfig:
    """A ``PriorConfig`` from YAML (``path``; None = the repository's ``configs/prior.yaml`` if
    present, else the defaults) with ``overrides`` (dotted keys such as ``search.K``; None values
    ignored) applied on top."""
    if path is None and DEFAULT_CONFIG.exists():
        path = DEFAULT_CONFIG
    return load(PriorConfig, path, {k: v for k, v in (overrides or {}).items() if v is not None})


# ----------------------------------------------------------------------------------------- evaluation


def side_correlation(prior: Prior, stem: str) -> float | None:
    """How much the prior ties the two sides of shape ``stem`` (e.g. ``eyeBlink``): the
    correlation of the current frame's left and right given the history, per component from its
    dense covariance (``C_xx - C_xh C_hh^-1 C_hx``), averaged with the mixing weights; None when
    the prior lacks either side. 0.93 for the lids of a prior fitted on real takes alone."""
    from torchface.priors.mppca import dense_covariances

    cols = side_columns(prior.names, [stem])
    if not cols:
        return None
    R = cols[0]
    L = prior.names.index(mirror_name(prior.names[R]) or "")
    m, n = len(prior.names), prior.n
    C = dense_covariances(prior.params)
    cur, hist = slice(n * m, (n + 1) * m), slice(0, n * m)
    Cc = C[:, cur, cur]
    if n:
        Cc = Cc - C[:, cur, hist] @ torch.linalg.solve(C[:, hist, hist], C[:, hist, cur])
    corr = Cc[:, L, R] / (Cc[:, L, L] * Cc[:, R, R]).sqrt()
    return float((prior.params.pi * corr).sum())


def conditional_log_density(params: MPPCAParams, Y: torch.Tensor, n: int, m: int) -> torch.Tensor:
    """log p(x_t | history) = log p(window) - log p(history) under the exact marginal. -> (N,)"""
    ll = log_density(params, Y)
    if n == 0:
        return ll
    h = n * m
    return ll - log_density(params.marginal(range(h)), Y[:, :h])


def evaluate(prior: Prior, corpus: Corpus) -> dict[str, Any]:
    """Log-likelihood of ``corpus`` (already at the prior's names and fps) under ``prior``.

    Returns frames, windows, ll_per_frame (mean window log-density, nats), cond_ll_per_frame,
    skipped (rows the readers skipped), skipped_rows (their descriptions), per_take.
    """
    if tuple(corpus.names) != tuple(prior.names):
        raise TorchfaceError("evaluate: the corpus is mapped onto other names than the prior's")
    n, m = prior.n, len(prior.names)
    per_take = {}
    tot_ll = tot_cll = 0.0
    tot_w = 0
    for t in corpus.takes:
        Y = torch.from_numpy(t.windows(n))
        if Y.shape[0]:
            ll = float(log_density(prior.params, Y).sum())
            cll = float(conditional_log_density(prior.params, Y, n, m).sum())
        else:
            ll = cll = 0.0
        w = int(Y.shape[0])
        tot_ll, tot_cll, tot_w = tot_ll + ll, tot_cll + cll, tot_w + w
        per_take[t.name] = {
            "frames": t.frames,
            "windows": w,
            "ll_per_frame": ll / w if w else None,
            "cond_ll_per_frame": cll / w if w else None,
            "skipped": len(t.skipped),
            "source_fps": t.source_fps,
            "missing": list(t.missing),
        }
    skipped = corpus.skipped
    return {
        "frames": corpus.frames,
        "windows": tot_w,
        "ll_per_frame": tot_ll / tot_w if tot_w else None,
        "cond_ll_per_frame": tot_cll / tot_w if tot_w else None,
        "skipped": len(skipped),
        "skipped_rows": [str(s) for s in skipped[:50]],
        "per_take": per_take,
        "n": n,
        "fps": prior.fps,
        "K": prior.params.K,
        "q": prior.params.q,
    }


# ----------------------------------------------------------------------------------------- fitting


@dataclass
class PriorReport:
    """What ``run`` did and wrote."""

    prior_path: str
    report_path: str
    picture_path: str | None
    K: int
    q: int
    n: int
    train: dict[str, Any]
    heldout: dict[str, Any] | None
    fit_s: float
    em: dict[str, Any]
    search: list[dict[str, Any]]
    timings_s: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@contextmanager
def _stage(timings: dict[str, float], name: str) -> Iterator[None]:
    t0 = time.perf_counter()
    yield
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    log.info("stage %s: %.2f s", name, time.perf_counter() - t0)


Fitter = Callable[..., tuple[MPPCAParams, Any]]


def _make_fitter(cfg: PriorConfig, client: Any, progress: Callable[[int, int], None] | None) -> Fitter:
    floors = Floors(sigma2_rel=cfg.sigma2_floor_rel, pi=cfg.pi_floor)

    def fit(Y: torch.Tensor, K: int, q: int, show: bool = False) -> tuple[MPPCAParams, Any]:
        chunks: Sequence[Any] | None = None
        map_fn = None
        if client is not None:
            from train.dask_setup import scatter_chunks, stats_map

            chunks = scatter_chunks(client, split_chunks(Y, cfg.chunk_size))
            map_fn = stats_map(client)
        return fit_em(
            Y,
            K,
            q,
            max_iter=cfg.max_iter,
            tol=cfg.tol,
            floors=floors,
            seed=cfg.seed,
            chunk_size=cfg.chunk_size,
            chunks=chunks,
            map_fn=map_fn,
            progress=progress if show else None,
        )

    return fit


def _check_fit_sizes(Y: torch.Tensor, K: int, q: int, what: str) -> None:
    if Y.shape[0] < K:
        raise TorchfaceError(f"{what}: {Y.shape[0]} windows, fewer than K={K} components")
    if q >= Y.shape[1]:
        raise TorchfaceError(f"{what}: q={q} must be below D={Y.shape[1]}")


def run(cfg: PriorConfig, progress: Callable[[int, int], None] | None = None) -> PriorReport:
    """Fit, evaluate and write the prior (module docstring). ``progress(it, max_iter)`` per EM step."""
    if not cfg.corpus:
        raise ConfigError("config key 'corpus': no take files given")
    if not cfg.out:
        raise ConfigError("config key 'out': no prior file given")
    timings: dict[str, float] = {}
    with _stage(timings, "load"):
        names: tuple[str, ...] = ARKIT52
        if cfg.rig:
            from torchface.models import open_rig

            names = tuple(open_rig(cfg.rig).names)
        corpus = load_corpus(cfg.corpus, names, cfg.fps, cfg.missing, cfg.max_gap_s)
        train, held = split_by_take(corpus, cfg.holdout)
        fit_on = with_sides_apart(train, cfg.sides_apart, cfg.sides_copies)  # evaluated on train
    log.info("train takes %s, held-out takes %s", [t.name for t in train.takes], [t.name for t in held.takes])

    client_ctx: Any = nullcontext(None)
    if cfg.dask:
        from train.dask_setup import dask_client

        client_ctx = dask_client(cfg.dask)
    search_rows: list[dict[str, Any]] = []
    K, q, n = cfg.K, cfg.q, cfg.n
    with client_ctx as client:
        fit = _make_fitter(cfg, client, progress)
        if cfg.search.enabled:
            if not held.takes:
                raise ConfigError(
                    "config key 'search': the search needs a held-out take (give two or more takes)"
                )
            with _stage(timings, "search"):
                for Ks, qs, ns in itertools.product(cfg.search.K, cfg.search.q, cfg.search.n):
                    Ytr = fit_on.windows(ns)
                    if Ytr.shape[0] < Ks or qs >= Ytr.shape[1]:
                        continue
                    t0 = time.perf_counter()
                    params, hist = fit(Ytr, Ks, qs)
                    dt = time.perf_counter() - t0
                    pr = Prior(params, ns, names, cfg.fps)
                    ev = evaluate(pr, held)
                    if not ev["windows"]:  # held-out takes shorter than n + 1 frames: no score
                        log.info("search: K=%d q=%d n=%d has no held-out window; skipped", Ks, qs, ns)
                        continue
                    row = {
                        "K": Ks,
                        "q": qs,
                        "n": ns,
                        "heldout_ll_per_frame": ev["ll_per_frame"],
                        "heldout_cond_ll_per_frame": ev["cond_ll_per_frame"],
                        "train_ll_per_frame": hist.loglik[-1],
                        "iterations": hist.iterations,
                        "fit_s": dt,
                    }
                    log.info("search %s", row)
                    search_rows.append(row)
            if not search_rows:
                raise ConfigError(
                    "config key 'search': no grid point fits the data "
                    "(or every held-out take is shorter than n + 1 frames)"
                )
            best = max(search_rows, key=lambda r: r["heldout_cond_ll_per_frame"])
            K, q, n = best["K"], best["q"], best["n"]
            log.info("search: best K=%d q=%d n=%d", K, q, n)
        with _stage(timings, "fit"):
            Y = fit_on.windows(n)
            _check_fit_sizes(Y, K, q, "train windows")
            t0 = time.perf_counter()
            params, hist = fit(Y, K, q, show=True)
            fit_s = time.perf_counter() - t0
    prior = Prior(params, n, names, cfg.fps)
    with _stage(timings, "evaluate"):
        ev_train = evaluate(prior, train)
        ev_held = evaluate(prior, held) if held.takes else None
        usage = _usage(prior, held if held.takes else train)
    out = Path(cfg.out)
    report_path = Path(cfg.report) if cfg.report else out.with_suffix(".report.json")
    picture_path = report_path.with_suffix(".png")
    prior.summary = {
        "K": K,
        "q": q,
        "n": n,
        "fps": cfg.fps,
        "train_takes": [t.name for t in train.takes],
        "heldout_takes": [t.name for t in held.takes],
        "train_ll_per_frame": ev_train["ll_per_frame"],
        "heldout_ll_per_frame": ev_held["ll_per_frame"] if ev_held else None,
        "heldout_cond_ll_per_frame": ev_held["cond_ll_per_frame"] if ev_held else None,
        "em": hist.summary(),
        "seed": cfg.seed,
        "side_correlation": {s: side_correlation(prior, s) for s in ("eyeBlink", "eyeSquint", "browDown")},
    }
    with _stage(timings, "write"):
        # an earlier run's report never sits beside this run's prior (a kill between the writes
        # leaves the prior alone: whole, and its summary inside it); each file is atomic
        for stale in (report_path, picture_path):
            stale.unlink(missing_ok=True)
        save_prior(out, prior)
        pic = _picture(
            picture_path, prior, train, held, hist.loglik, ev_train, ev_held, usage, cfg, hist.converged
        )
    report = PriorReport(
        prior_path=str(out),
        report_path=str(report_path),
        picture_path=str(pic) if pic else None,
        K=K,
        q=q,
        n=n,
        train=ev_train,
        heldout=ev_held,
        fit_s=fit_s,
        em={**hist.summary(), "loglik": hist.loglik, "component_usage": usage},
        search=search_rows,
        timings_s=timings,
    )
    doc = {"config": dataclasses.asdict(cfg), **report.to_dict()}
    atomic_write_text(report_path, json.dumps(doc, indent=2, default=str))
    log.info("wrote %s, %s and %s", out, report_path, pic)
    return report


def _usage(prior: Prior, corpus: Corpus) -> dict[str, list[float]]:
    """Mixing weights and the mean responsibility of each component on ``corpus``."""
    Y = corpus.windows(prior.n)
    resp = responsibilities(prior.params, Y).mean(0) if Y.shape[0] else torch.zeros(prior.params.K)
    return {"pi": prior.params.pi.tolist(), "responsibility": resp.tolist()}


# ----------------------------------------------------------------------------------------- picture


def _picture(
    path: Path,
    prior: Prior,
    train: Corpus,
    held: Corpus,
    loglik: list[float],
    ev_train: dict[str, Any],
    ev_held: dict[str, Any] | None,
    usage: dict[str, list[float]],
    cfg: PriorConfig,
    converged: bool = False,
) -> Path | None:
    """Write the report PNG (``report_figure``); None, with a warning, without matplotlib."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        log.warning("matplotlib is not installed (pip install 'torchface[plots]'): no report picture")
        return None
    fig = report_figure(prior, train, held, loglik, ev_train, ev_held, usage, cfg, converged)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=90)
    return path


def report_figure(
    prior: Prior,
    train: Corpus,
    held: Corpus,
    loglik: list[float],
    ev_train: dict[str, Any],
    ev_held: dict[str, Any] | None,
    usage: dict[str, list[float]],
    cfg: PriorConfig,
    converged: bool = False,
) -> Any:
    """The report's matplotlib Figure: EM trace, ll per take, component usage, sampled vs real.

    Each panel has to say something for any fit: the EM trace of a fit that stopped after two
    iterations (or converged at once) states its gain in words, on an axis without an offset; a
    single component (K=1) has no usage to compare, so its panel shows how that Gaussian spends
    its variance (the q latent directions against the isotropic noise).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    names = list(prior.names)
    shapes = [s for s in cfg.plot_shapes if s in names][:3]
    source = held if held.takes else train
    seg = max((s for t in source.takes for s in t.segments), key=len)
    if not shapes:
        var = seg.var(0)
        shapes = [names[i] for i in np.argsort(-var)[:3]]
    T = min(len(seg), int(10 * prior.fps))
    wp = prior.window_prior()
    g = torch.Generator().manual_seed(cfg.seed)
    start = torch.from_numpy(seg[: prior.n])
    sampled = wp.sample(T - prior.n, start, g).numpy()
    sampled = np.concatenate([seg[: prior.n], sampled])

    fig = Figure(figsize=(13, 7.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3)
    _em_panel(axes[0, 0], loglik, cfg, converged)
    ax = axes[0, 1]
    labels, vals, colors = [], [], []
    for ev, c in ((ev_train, "C0"), (ev_held, "C3")):
        if ev is None:
            continue
        for name, d in ev["per_take"].items():
            if d["cond_ll_per_frame"] is not None:
                labels.append(name)
                vals.append(d["cond_ll_per_frame"])
                colors.append(c)
    ax.barh(range(len(vals)), vals, color=colors)
    ax.set_yticks(range(len(vals)), labels, fontsize=8)
    ax.set(title="log p(x_t | history) per take (blue train, red held-out)", xlabel="nats / frame")
    _components_panel(axes[0, 2], prior, usage, "held-out" if held.takes else "train")
    t = np.arange(T) / prior.fps
    what = (
        f"{'held-out' if held.takes else 'train'} take {source.takes[0].name}"
        if len(source.takes) == 1
        else ""
    )
    given = {0: "no frame", 1: "the first frame"}.get(prior.n, f"the first {prior.n} frames")
    for j, s in enumerate(shapes):
        ax = axes[1, j]
        i = names.index(s)
        ax.plot(t, seg[:T, i], color="k", lw=1, label=f"real ({what or 'longest segment'})")
        ax.plot(t, sampled[:, i], color="C1", lw=1, label=f"sampled ({given} given)")
        ax.set(title=f"{s}: real vs sampled", xlabel="time (s)", ylabel="weight", ylim=(-0.02, 1.02))
        ax.legend(fontsize=8, loc="upper right")
    for ax in axes[1, len(shapes) :]:
        ax.set_axis_off()
    return fig


def _em_panel(ax: Any, loglik: list[float], cfg: PriorConfig, converged: bool) -> None:
    """The EM trace, its x axis in whole iterations, its y axis in plain nats (no 1e-7 offset),
    at least one nat tall so that a converged fit reads as flat rather than as noise, and the
    start, end and gain written out."""
    from matplotlib.ticker import MaxNLocator, ScalarFormatter

    its = np.arange(len(loglik))
    ax.plot(its, loglik, "o-" if len(loglik) <= 20 else "-", color="C0", ms=4)
    ax.set(title="EM: mean log-likelihood (train)", xlabel="EM iteration", ylabel="nats / window")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fmt = ScalarFormatter(useOffset=False)
    fmt.set_scientific(False)
    ax.yaxis.set_major_formatter(fmt)
    if not loglik:
        ax.text(0.5, 0.5, "no EM iterations recorded", ha="center", va="center", transform=ax.transAxes)
        return
    lo, hi = min(loglik), max(loglik)
    if hi - lo < 1.0:
        mid = (hi + lo) / 2
        ax.set_ylim(mid - 0.5, mid + 0.5)
    gain = loglik[-1] - loglik[0]
    steps = len(loglik) - 1
    last = loglik[-1] - loglik[-2] if steps else 0.0
    note = (
        f"start {loglik[0]:.3f}, end {loglik[-1]:.3f} nats/window\n"
        f"gain {gain:+.3g} over {steps} iteration{'s' * (steps != 1)} (max_iter {cfg.max_iter});\n"
        f"last step {last:+.2g}; "
        + ("converged (relative tol " + f"{cfg.tol:g})" if converged else "stopped at max_iter")
    )
    ax.text(0.97, 0.05, note, ha="right", va="bottom", fontsize=8, transform=ax.transAxes,
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})  # fmt: skip


def _components_panel(ax: Any, prior: Prior, usage: dict[str, list[float]], on: str) -> None:
    """K > 1: each component's weight (pi) and its mean responsibility on the evaluated takes;
    K = 1 (usage is 1 and 1, nothing to see): the variance of the latent directions (the
    eigenvalues of W^T W) against the noise the model leaves to sigma^2 (D sigma^2 in all)."""
    from matplotlib.ticker import MaxNLocator

    p = prior.params
    K, q, D = p.K, p.q, p.D
    if K > 1:
        k = np.arange(K)
        ax.bar(k - 0.2, usage["pi"], 0.4, label="pi (fitted on train)")
        ax.bar(k + 0.2, usage["responsibility"], 0.4, label=f"mean responsibility ({on})")
        ax.set_xticks(k, [str(i + 1) for i in k])
        ax.set(
            title=f"component usage (K={K}, q={q}, n={prior.n})",
            xlabel="component",
            ylabel="share of windows",
        )
        ax.set_ylim(0, max(1.0, *usage["pi"], *usage["responsibility"]) * 1.05)
        ax.legend(fontsize=8)
        return
    # lam[i] = i-th eigenvalue of W^T W: the variance the i-th latent direction adds
    lam = np.sort(np.linalg.eigvalsh((p.W[0].T @ p.W[0]).double().numpy()))[::-1]
    noise = float(p.sigma2[0]) * D
    vals = [*lam.tolist(), noise]
    labels = [f"latent {i + 1}" for i in range(q)] + [f"noise\nD σ² (D={D})"]
    ax.bar(range(len(vals)), vals, color=["C0"] * q + ["0.6"])
    ax.set_xticks(range(len(vals)), labels, fontsize=8 if q <= 8 else 6, rotation=0 if q <= 8 else 90)
    if q > 8:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    share = float(lam.sum() / (lam.sum() + noise)) if lam.sum() + noise > 0 else 0.0
    ax.set(
        title=f"K=1 (q={q}, n={prior.n}): variance by direction", ylabel="variance (weight²)",
        xlabel=f"the latent directions hold {share:.0%} of it",
    )  # fmt: skip
