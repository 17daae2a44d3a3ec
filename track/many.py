"""Batch tracking of many recordings: ``torchface-track batch --source A --source B ...`` or a folder.

Each recording is an isolated job tracked by ``track.batch.run`` into ``OUT/<name>/`` (``name``:
the recording folder's name, made unique). What a user of an archive relies on:

- Sources: each ``--source`` is a recording (any form ``open_source`` takes), a folder of
  recordings (its sub-folders that hold a recognised layout, in name order; the folder itself
  when it is one) or a text file listing sources, one per line (``#`` comments).
- Isolation: a job that fails (a corrupt recording, a missing file, a crash of its worker
  process) is reported by name with the reason; the others finish. ``run_many`` never raises
  for a bad recording; the CLI exits non-zero when any job failed.
- Resumable: a job whose output folder already holds a finished result for the same source,
  rig, prior, configuration, frame limit and tracker revision (``track.outputs.RESULTS_REVISION``;
  ``diagnostics.json`` and no ``incomplete.json`` marker) is skipped; a result of another
  configuration or revision, or one left incomplete by a killed run, is tracked again from its
  first frame (the tracker's state, its pose filter and prior window, is not on disk to resume).
- Where: local worker processes by default (``workers``, spawned, one torch thread each:
  measured faster than one after another, see ``bench/batch.py``), or a Dask cluster
  (``dask="local"`` or ``"tcp://HOST:PORT"``, one task per recording, client setup shared with
  prior fitting in ``torchface.parallel``). A remote cluster's workers must see the same paths.
- Not built: solving several recordings as one batched problem per time step. Measured
  (``bench/batching.py``): one batched expression fit over B recordings' frames is only 1.2-1.5x
  faster than B single fits, and ICP, image preparation and the pose filter stay per
  recording, so one batching process would run about 1.2x a serial tracker against about 1.9x
  for a process per core (``bench/batch.py``: 1.6x wall clock on 6 recordings of 90 frames,
  1.9x once the workers are up).
- Progress: a callback per finished job, and per frame of each running job from local worker
  processes (``JobProgress``); the CLI draws a bar per recording.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import queue
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from torchface.config import as_dict
from torchface.errors import TorchfaceError
from torchface.sensors.sources import UnknownSourceError, detect_format, parse_uri
from track.batch import BatchConfig
from track.outputs import DIAGNOSTICS, INCOMPLETE, POSES, RESULTS_REVISION, WEIGHTS, WEIGHTS_RIG

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class JobResult:
    """One recording's outcome: ``status`` is ``done``, ``skipped`` (finished before) or
    ``failed`` (``error`` says why)."""

    name: str
    source: str
    out: Path
    status: str
    frames: int = 0
    seconds: float = 0.0
    status_counts: dict[str, int] = field(default_factory=dict)
    error: str = ""

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0


# progress events from the jobs: (name, frames done, frames total)
JobProgress = Callable[[str, int, int], None]


def expand_sources(sources: Sequence[str]) -> list[str]:
    """The recordings named by ``sources`` (see the module docstring), in order, duplicates kept
    once. A path that is neither a recording, a folder of recordings nor a list file is an error
    naming it."""
    out: list[str] = []

    def add(s: str) -> None:
        if s not in out:
            out.append(s)

    for s in sources:
        p = Path(s).expanduser()
        try:
            parse_uri(s)
            add(s)
            continue
        except UnknownSourceError:
            pass
        if p.is_file():
            lines = [ln.split("#", 1)[0].strip() for ln in p.read_text().splitlines()]
            listed = [ln for ln in lines if ln]
            if not listed:
                raise TorchfaceError(f"{p}: a source list with no entries")
            for ln in listed:
                # relative paths are relative to the list file; scheme:PATH entries as given
                scheme, path = (ln.split(":", 1) + [""])[:2] if _has_scheme(ln) else ("", ln)
                full = path if Path(path).is_absolute() else str(p.parent / path)
                add(f"{scheme}:{full}" if scheme else full)
            continue
        if p.is_dir():
            subs = [d for d in sorted(p.iterdir()) if d.is_dir() and not d.name.startswith(".")]
            found = [str(d) for d in subs if _is_recording(d)]
            for d in subs:
                if str(d) not in found:
                    log.warning("%s: not a recording (no recording.json, rgb.txt or INDEX.txt); left out", d)
            if not found:
                raise TorchfaceError(f"{p}: neither a recording nor a folder holding recordings")
            for f in found:
                add(f)
            continue
        raise TorchfaceError(f"{s}: no such recording, folder or source list")
    return out


def _is_recording(d: Path) -> bool:
    try:
        detect_format(d)
    except UnknownSourceError:
        return False
    return True


def _has_scheme(s: str) -> bool:
    head = s.split(":", 1)[0]
    return ":" in s and len(head) > 1 and head.isalpha() and not Path(s).exists()


def output_names(sources: Sequence[str]) -> list[str]:
    """A folder name per source: its last path part (without a ``scheme:``), made unique."""
    names: list[str] = []
    for src in sources:
        base = Path(src.split(":", 1)[1] if _has_scheme(src) else src).name or "rec"
        name, k = base, 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return names


def finished(cfg: BatchConfig) -> bool:
    """Whether ``cfg.out`` holds a finished result of exactly this job."""
    out = Path(cfg.out)
    diag = out / DIAGNOSTICS
    if not diag.is_file() or (out / INCOMPLETE).exists():
        return False  # an incomplete result (a killed run) is tracked again from the start
    try:
        d = json.loads(diag.read_text())
    except (OSError, ValueError):
        return False
    same = (
        d.get("source") == str(cfg.source)
        and d.get("rig") == str(cfg.rig)
        and d.get("prior") == cfg.prior
        and d.get("config") == json.loads(json.dumps(as_dict(cfg.track)))
        and d.get("max_frames") == cfg.max_frames
        and d.get("results_revision") == RESULTS_REVISION
    )
    if not same:
        log.info("%s: an earlier result of other settings is there; tracking again", out)
    return same and all((out / n).is_file() for n in (POSES, WEIGHTS, WEIGHTS_RIG))


def _job(cfg: BatchConfig, name: str, events: Any = None) -> JobResult:
    """Track one recording; every failure becomes a ``failed`` result (never raises)."""
    from track.batch import run

    t0 = time.perf_counter()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if events is not None and (now - last[0] > 0.25 or done == total):
            last[0] = now
            events.put((name, done, total))

    try:
        res = run(cfg, progress=progress)
    except Exception as e:  # isolation: one recording's failure is reported, not raised
        if isinstance(e, TorchfaceError | OSError):
            why = str(e)
        else:
            why = f"{type(e).__name__}: {e}\n{traceback.format_exc(limit=4)}"
        return JobResult(name, str(cfg.source), Path(cfg.out), "failed", error=why,
                         seconds=time.perf_counter() - t0)  # fmt: skip
    return JobResult(name, str(cfg.source), Path(cfg.out), "done", res.frames,
                     time.perf_counter() - t0, dict(res.status_counts))  # fmt: skip


def run_many(
    cfg: BatchConfig,
    sources: Sequence[str],
    workers: int = 2,
    dask: str | None = None,
    resume: bool = True,
    on_job: Callable[[JobResult], None] | None = None,
    on_progress: JobProgress | None = None,
) -> list[JobResult]:
    """Track every recording of ``sources`` with ``cfg``'s settings into ``cfg.out/<name>/``;
    results in the order of the expanded sources. ``workers`` local processes (1: in this
    process), or ``dask`` (an address). ``resume``: skip finished jobs."""
    recordings = expand_sources(sources)
    if not recordings:
        raise TorchfaceError("no sources given")
    names = output_names(recordings)
    jobs = [(n, replace(cfg, source=s, out=Path(cfg.out) / n)) for s, n in zip(recordings, names)]
    results: dict[str, JobResult] = {}

    def record(r: JobResult) -> None:
        results[r.name] = r
        if r.status == "failed":
            log.error("%s (%s): failed: %s", r.name, r.source, r.error.splitlines()[0] if r.error else "")
        else:
            log.info("%s: %s, %d frames in %.1f s", r.name, r.status, r.frames, r.seconds)
        if on_job is not None:
            on_job(r)

    todo = []
    for n, c in jobs:
        if resume and finished(c):
            record(JobResult(n, str(c.source), Path(c.out), "skipped"))
        else:
            todo.append((n, c))
    if dask is not None:
        _on_dask(todo, dask, workers, record)
    elif workers <= 1 or len(todo) <= 1:
        for n, c in todo:
            record(_job(c, n, _Callback(on_progress)))
    else:
        _on_processes(todo, workers, record, on_progress)
    return [results[n] for n, _ in jobs]


class _Callback:
    """A queue-like sink calling the progress callback in this process."""

    def __init__(self, fn: JobProgress | None) -> None:
        self.fn = fn

    def put(self, event: tuple[str, int, int]) -> None:
        if self.fn is not None:
            self.fn(*event)


def _on_processes(
    todo: list[tuple[str, BatchConfig]],
    workers: int,
    record: Callable[[JobResult], None],
    on_progress: JobProgress | None,
) -> None:
    # spawn: a forked torch with threads already started can deadlock
    ctx = mp.get_context("spawn")
    caught = _pool_round(todo, workers, ctx, record, on_progress)
    # a worker that died (a segfault, the OOM killer) broke its pool and every job in it:
    # those go once more, each alone, so only the one that kills its worker fails
    for job in caught:
        for n, c in _pool_round([job], 1, ctx, record, on_progress):
            record(JobResult(n, str(c.source), Path(c.out), "failed",
                             error="its worker process died (killed or crashed)"))  # fmt: skip


_EVENTS: Any = None  # a worker process's progress queue (set by ``_start_worker``)


def _start_worker(events: Any) -> None:
    global _EVENTS
    _EVENTS = events


def _worker_job(cfg: BatchConfig, name: str) -> JobResult:
    return _job(cfg, name, _EVENTS)


def _pool_round(
    jobs: list[tuple[str, BatchConfig]],
    workers: int,
    ctx: Any,
    record: Callable[[JobResult], None],
    on_progress: JobProgress | None,
) -> list[tuple[str, BatchConfig]]:
    """Run ``jobs`` on a pool; returns the jobs lost to a broken pool."""
    lost = []
    finished: set[str] = set()
    # the workers inherit the progress queue at start (a manager process instead re-imports the
    # main module, torch included, before the pool starts: 2.5 s); one queue per pool, as a
    # worker killed inside a put leaves the queue's lock held for good
    events = ctx.Queue()
    try:
        with ProcessPoolExecutor(
            max_workers=min(workers, len(jobs)), mp_context=ctx, initializer=_start_worker, initargs=(events,)
        ) as ex:
            futures: dict[Future[JobResult], tuple[str, BatchConfig]] = {
                ex.submit(_worker_job, c, n): (n, c) for n, c in jobs
            }
            waiting = set(futures)
            while waiting:
                done, waiting = wait(waiting, timeout=0.2, return_when=FIRST_COMPLETED)
                _drain(events, on_progress, finished)
                for f in done:
                    try:
                        r = f.result()
                    except BrokenProcessPool:
                        lost.append(futures[f])
                        continue
                    finished.add(r.name)
                    record(r)
        _drain(events, on_progress, finished)
    finally:
        events.close()
    return lost


def _drain(events: Any, on_progress: JobProgress | None, finished: set[str]) -> None:
    """Pass on the queued progress events, but none of a job already reported finished (a
    worker's puts arrive asynchronously, possibly after its result)."""
    while True:
        try:
            ev = events.get_nowait()
        except (queue.Empty, OSError, EOFError, ValueError):  # ValueError: a closed queue
            return
        if on_progress is not None and ev[0] not in finished:
            on_progress(*ev)


def _on_dask(
    todo: list[tuple[str, BatchConfig]], address: str, workers: int, record: Callable[[JobResult], None]
) -> None:
    from torchface.parallel import dask_client, import_distributed

    dd = import_distributed()
    # processes: tracking holds the GIL most of the time, threads in one process would serialise
    with dask_client(address, n_workers=max(1, workers), processes=True) as client:
        futures = {client.submit(_job, c, n, pure=False): (n, c) for n, c in todo}
        for f in dd.as_completed(list(futures)):
            n, c = futures[f]
            try:
                record(f.result())
            except Exception as e:  # a worker lost with its task
                record(
                    JobResult(n, str(c.source), Path(c.out), "failed", error=f"dask: {type(e).__name__}: {e}")
                )
