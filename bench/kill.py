"""Kill test of the writers: ``kill -9`` at random moments of batch, live --record, capture and
prior fitting; then what is on disk is checked, and the command is run again.

    python bench/kill.py [--kills 32] [--forked-kills 40] [--seed 0] [--frames 40]
                         [--commands batch,live,capture,prior]

Each command runs in a child process (``python -m bench.kill child ...``) that prints ``W <n>``
once its n-th frame is written (batch: ``track.batch.run``'s progress; live: a sink after the
result files' writer; capture: its progress after each recorded frame; prior: an EM step). The
child is killed with SIGKILL after a random delay drawn over its measured run time. Then:

- frames written: the last ``W`` the child printed (a lower bound of what it wrote);
- frames readable: of those, the frames ``load_result`` (batch, live) or ``RecordingSource``
  (capture, and live's recording) gives back with their pose and weights equal to an
  uninterrupted reference run's (a capture frame: its colour and depth decode; a prior: the
  file loads, or is absent);
- partial outputs: files at a final path (``poses.txt``, ``weights.csv``, ``weights_rig.csv``,
  ``diagnostics.json``, the prior and its report) that are not whole; temporaries of killed
  atomic writes are counted apart (``tmp_left``: allowed after a kill, gone after the re-run);
- re-run ok: the same command run again into the same output (batch through ``run_many``'s
  resume) finishes with the reference's result and leaves no marker, stream or temporary.

Two more rows kill the writers alone in a forked child (no fresh interpreter, no tracker: cheap
enough for many kills): ``writer`` streams synthetic frames through ``ResultWriter``, ``atomic``
rewrites a prior file with ``save_prior``; each is killed after a random frame (or during its
start) and checked the same way.

Writes ``bench/results/kill.json``. ``tests/bench/test_kill.py`` runs a few seeded kills.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # run as a script, bench/ comes first: its track.py is not track/
COMMANDS = ("batch", "live", "capture", "prior")
TRACK_SETTINGS: list[str] = []  # the tracker as configured (configs/track.yaml)
FINAL_RESULT = ("poses.txt", "weights.csv", "weights_rig.csv", "diagnostics.json")


# --------------------------------------------------------------------------------------- children
def _emit(n: int) -> None:
    sys.stdout.write(f"W {n}\n")
    sys.stdout.flush()


def child(command: str, args: dict[str, Any]) -> None:
    """Run one command, printing ``W <n>`` per written frame (module docstring)."""
    if command == "batch":
        from torchface.tracking.config import load_config
        from track.batch import BatchConfig, run

        cfg = BatchConfig(
            args["source"], args["rig"], Path(args["out"]), track=load_config(None, TRACK_SETTINGS)
        )
        run(cfg, progress=lambda done, total: _emit(done))
    elif command == "live":
        from torchface.tracking.config import load_config
        from track.live import LiveConfig
        from track.live import run as live

        class Count:
            n = 0

            def __call__(self, result: Any, frame: Any) -> None:
                self.n += 1
                _emit(self.n)

            def close(self) -> None:
                pass

        live_cfg = LiveConfig(args["source"], args["rig"], out=Path(args["out"]), record=Path(args["record"]),
                              track=load_config(None, TRACK_SETTINGS), record_fsync=False)  # fmt: skip
        live(live_cfg, sinks=[Count()])
    elif command == "capture":
        from track.capture import CaptureConfig
        from track.capture import run as capture

        capture(CaptureConfig(args["source"], Path(args["out"]), overwrite=True, fsync=False),
                progress=lambda n, total: _emit(n))  # fmt: skip
    elif command == "prior":
        from train.prior import run as fit

        fit(_prior_config(args), progress=lambda it, total: _emit(it))
    else:
        raise SystemExit(f"unknown command {command!r}")


def _prior_config(args: dict[str, Any]) -> Any:
    from train.prior import PriorConfig

    return PriorConfig(corpus=list(args["corpus"]), out=args["out"], K=2, q=8, n=2, max_iter=args["iters"],
                       tol=1e-12)  # fmt: skip


# --------------------------------------------------------------------------------------- set-up
@dataclass
class Setup:
    root: Path
    source: str
    rig: str
    corpus: list[str]
    prior_iters: int
    reference: dict[str, Any] = field(default_factory=dict)
    timeline: dict[str, tuple[float, float]] = field(default_factory=dict)  # first W, end (s)
    frames_total: dict[str, int] = field(default_factory=dict)  # the last W of a whole run


def prepare(root: Path, frames: int, seed: int, rig: str = "default", scale: float = 0.5) -> Setup:
    """A synthetic take (rec: layout) of ``rig`` at ``scale`` x Kinect resolution, a synthetic
    corpus of three 20 s takes."""
    from torchface.geometry.camera import Intrinsics
    from torchface.io.livelink import write_weights
    from torchface.models import open_rig
    from torchface.synth.animation import generate_take
    from torchface.synth.sequence import SynthConfig, synthesize

    root.mkdir(parents=True, exist_ok=True)
    take = root / "take"
    if not take.exists():
        synthesize(open_rig(rig), take, SynthConfig(frames=frames, format="rec", seed=seed,
                   intrinsics=Intrinsics.kinect_v1().scaled(scale)))  # fmt: skip
    corpus = []
    for k in range(3):
        t, w = generate_take(20.0, fps=30.0, seed=seed + k)
        corpus.append(str(write_weights(root / f"corpus{k}.npz", t, w)))
    return Setup(root, f"rec:{take}", rig, corpus, prior_iters=30)


def _args(s: Setup, command: str, out: Path, tag: str) -> dict[str, Any]:
    if command == "prior":
        return {"corpus": s.corpus, "out": str(out / "prior.npz"), "iters": s.prior_iters}
    a: dict[str, Any] = {"source": s.source, "rig": s.rig, "out": str(out)}
    if command == "live":
        a["record"] = str(out.parent / f"{out.name}-rec{tag}")
    return a


def _spawn(command: str, args: dict[str, Any]) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "bench.kill", "child", command, json.dumps(args)]
    return subprocess.Popen(
        cmd, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )


def _run_to_end(command: str, args: dict[str, Any]) -> tuple[float, float, int]:
    """(time of the first W, end time, last W) of an uninterrupted child run."""
    t0 = time.monotonic()
    p = _spawn(command, args)
    first, last = None, 0
    assert p.stdout is not None
    for line in p.stdout:
        if line.startswith("W "):
            first = first if first is not None else time.monotonic() - t0
            last = int(line.split()[1])
    if p.wait() != 0:
        raise RuntimeError(f"{command}: the reference run failed (exit {p.returncode})")
    return first or 0.0, time.monotonic() - t0, last


def _kill_at(
    command: str, args: dict[str, Any], delay: float | None, after: int | None = None
) -> tuple[int, bool]:
    """Start the child and SIGKILL it ``delay`` s after its start, or as soon as it printed
    ``W <after>``; returns (the last W it printed, whether it had exited before the kill)."""
    p = _spawn(command, args)
    assert p.stdout is not None
    counts: list[int] = []
    if after is not None:
        for line in p.stdout:  # blocks per line: the kill follows the frame's W at once
            if line.startswith("W ") and len(line.split()) == 2:
                counts.append(int(line.split()[1]))
                if counts[-1] >= after:
                    break
    else:
        os.set_blocking(p.stdout.fileno(), False)
        time.sleep(delay or 0.0)
    exited = p.poll() is not None
    if not exited:
        p.send_signal(signal.SIGKILL)
    p.wait()
    os.set_blocking(p.stdout.fileno(), True)
    text = p.stdout.read() or ""
    counts += [int(x.split()[1]) for x in text.splitlines() if x.startswith("W ") and len(x.split()) == 2]
    return (max(counts) if counts else 0), exited


# --------------------------------------------------------------------------------------- checks
def _temporaries(d: Path) -> list[Path]:
    return [p for p in d.rglob(".*") if ".tmp" in p.name] if d.exists() else []


def _result_frames(res: Any) -> list[tuple[str, np.ndarray, np.ndarray]]:
    return [(res.status[k], res.cam_from_head[k], res.weights[k]) for k in range(res.frames)]


def _same_frame(a: tuple[str, np.ndarray, np.ndarray], b: tuple[str, np.ndarray, np.ndarray]) -> bool:
    if a[0] != b[0]:
        return False
    if a[0] == "lost":
        return bool(np.isnan(a[1]).all() and np.isnan(b[1]).all())
    return bool(np.allclose(a[1], b[1], atol=1e-6) and np.allclose(a[2], b[2], atol=2e-6))


def _check_result(out: Path, ref: list[Any], written: int) -> tuple[int, int]:
    """(frames readable of those written, partial outputs at final paths) of a result folder."""
    from track.result import load_result

    partial = 0
    if not out.exists() or not any(out.iterdir()):
        return 0, 0
    try:
        res = load_result(out)
    except Exception:  # noqa: BLE001 -- a folder the reader refuses counts as unreadable
        return 0, 1
    got = _result_frames(res)
    readable = sum(1 for k in range(min(written, len(got))) if _same_frame(got[k], ref[k]))
    # a final name holds a whole file: either of a finished run or renamed whole by finish()
    for name in FINAL_RESULT:
        p = out / name
        if not p.exists():
            continue
        if name == "diagnostics.json":
            try:
                ok = len(json.loads(p.read_text())["per_frame"]) == len(ref)
            except (ValueError, KeyError):
                ok = False
        else:
            rows = [x for x in p.read_text().splitlines()[1:] if x and not x.startswith("#")]
            ok = len(rows) == sum(1 for f in ref if f[0] != "lost") and p.read_text().endswith("\n")
        partial += not ok
    return readable, partial


def _check_recording(rec: Path, written: int) -> tuple[int, int]:
    """(frames of the recording that decode, frames listed that do not)."""
    from torchface.errors import TorchfaceError
    from torchface.sensors.recording import RecordingSource

    if not (rec / "recording.json").exists():
        return 0, 0
    try:
        src = RecordingSource(rec)
    except TorchfaceError:  # a recording killed before its first frame has nothing to read
        return 0, int(written > 0)
    good = bad = 0
    try:
        for f in src:
            ok = f.color is not None and f.depth is not None and np.isfinite(f.depth).all()
            good, bad = good + int(ok), bad + int(not ok)
    finally:
        src.close()
    # a frame skipped as unreadable (not the torn last index line a kill leaves) is a partial one
    bad += sum(1 for s in src.skipped if not str(s.reason).startswith("truncated last index line"))
    return good, bad


def _check_prior(out: Path) -> tuple[int, int]:
    """(1 if the prior loads, partial outputs at its final paths)."""
    from torchface.priors.prior_file import load_prior

    partial, loads = 0, 0
    p = out / "prior.npz"
    if p.exists():
        try:
            load_prior(p)
            loads = 1
        except Exception:  # noqa: BLE001
            partial += 1
    rep = out / "prior.report.json"
    if rep.exists():
        try:
            json.loads(rep.read_text())
        except ValueError:
            partial += 1
    return loads, partial


# ------------------------------------------------------------------------- forked writer kills
# The writers alone, without a tracker or a fresh interpreter: a forked child (torch already
# imported, no torch threads used by the writer's tiny operations) streams synthetic frames
# through ResultWriter, or rewrites a prior file atomically, and is killed after a random frame
# or at a random moment. Cheap enough for many kills and for the tests.
WRITER_NAMES = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight", "eyeLookInLeft", "mouthSmileLeft"]


def synthetic_frame(i: int) -> Any:
    """A FrameResult with a pose and weights that are a function of ``i`` (every 7th lost)."""
    import torch
    from scipy.spatial.transform import Rotation

    from torchface.geometry.transforms import Rigid
    from torchface.tracking.tracker import FrameResult

    rng = np.random.default_rng(i)
    lost = i % 7 == 5
    R = Rotation.from_rotvec(rng.normal(0, 0.2, 3)).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    pose = (
        None
        if lost
        else Rigid(torch.from_numpy(R), torch.tensor([0.01 * i, -0.02, 0.7], dtype=torch.float64))
    )
    w = None if lost else torch.tensor(rng.uniform(0, 1, len(WRITER_NAMES)), dtype=torch.float32)
    return FrameResult(index=i, timestamp=1000.0 + i / 30, status="lost" if lost else "tracking",
                       cam_from_head=pose, cam_from_head_raw=pose, weights=w, rmse_m=0.001,
                       inlier_ratio=0.9, iterations=2, converged=not lost)  # fmt: skip


def _synthetic_prior(i: int) -> Any:
    import torch

    from torchface.priors.mppca import MPPCAParams
    from torchface.priors.prior_file import Prior

    g = torch.Generator().manual_seed(i)
    m, n, K, q = len(WRITER_NAMES), 1, 2, 3
    D = m * (n + 1)
    f64 = torch.float64
    params = MPPCAParams(pi=torch.full((K,), 1.0 / K, dtype=f64), mu=torch.rand(K, D, generator=g, dtype=f64),
                         W=torch.rand(K, D, q, generator=g, dtype=f64) * 0.1,
                         sigma2=torch.full((K,), 0.01, dtype=f64))  # fmt: skip
    return Prior(params, n, tuple(WRITER_NAMES), 30.0)


def _forked(command: str, out: Path, frames: int, wfd: int, pace_s: float) -> None:
    """The child's work: never returns (os._exit)."""
    code = 0
    try:
        if command == "writer":
            from torchface.tracking.config import TrackConfig
            from track.outputs import ResultWriter

            w = ResultWriter(out, WRITER_NAMES, "synthetic", "synthetic", None, TrackConfig())
            for i in range(frames):
                w.write(synthetic_frame(i))
                os.write(wfd, f"W {i + 1}\n".encode())
                time.sleep(pace_s)
            w.finish(fps=30.0, wall_s=0.0)
            os.write(wfd, b"END\n")
        else:  # atomic: the prior file rewritten again and again, as a fit's last step is
            from torchface.priors.prior_file import save_prior

            for i in range(frames):
                save_prior(out / "prior.npz", _synthetic_prior(i))
                os.write(wfd, f"W {i + 1}\n".encode())
    except BaseException:  # noqa: BLE001 -- the parent sees the exit code
        code = 3
    os._exit(code)


def forked_kill(
    command: str, out: Path, frames: int, rng: random.Random, pace_s: float = 0.002
) -> dict[str, Any]:
    """One forked child killed after a random frame (or at a random moment): what it left."""
    r, wfd = os.pipe()
    pid = os.fork()
    if pid == 0:
        os.close(r)
        _forked(command, out, frames, wfd, pace_s)
    os.close(wfd)
    after = rng.randint(0, frames)  # 0: a kill during the writer's start
    seen, buf = 0, b""
    with os.fdopen(r, "rb", buffering=0) as pipe:
        if after == 0:
            time.sleep(rng.uniform(0.0, 0.01))
        while after and seen < after:
            chunk = pipe.read(64)
            if not chunk:
                break
            buf += chunk
            seen = max([seen, *(int(x.split()[1]) for x in buf.decode().splitlines() if x.startswith("W "))])
        os.kill(pid, signal.SIGKILL)
        _, status = os.waitpid(pid, 0)
        rest = pipe.read() or b""
    text = (buf + rest).decode(errors="replace")
    written = max(
        [0, *(int(x.split()[1]) for x in text.splitlines() if x.startswith("W ") and len(x.split()) == 2)]
    )
    return {"written": written, "exited": "END" in text or os.WIFEXITED(status)}


def forked_rounds(
    root: Path, command: str, kills: int, rng: random.Random, frames: int = 40
) -> dict[str, Any]:
    """``kills`` forked kills of ``command`` (``writer`` or ``atomic``), each checked and re-run."""
    from track.result import load_result

    ref = [synthetic_frame(i) for i in range(frames)]
    ref_frames: list[tuple[str, np.ndarray, np.ndarray]] = []
    for r in ref:
        if r.cam_from_head is None or r.weights is None:
            ref_frames.append(("lost", np.full((4, 4), np.nan), np.full(len(WRITER_NAMES), np.nan)))
            continue
        P = np.eye(4)
        P[:3, :3], P[:3, 3] = r.cam_from_head.rotation.numpy(), r.cam_from_head.translation.numpy()
        ref_frames.append((r.status, P, r.weights.double().numpy()))
    counts = ("kills", "exited_before_kill", "frames_written", "frames_readable", "partial_outputs",
              "tmp_left", "rerun_ok", "rec_frames", "rec_unreadable")  # fmt: skip
    row: dict[str, Any] = {"command": f"{command} (forked)", **dict.fromkeys(counts, 0)}
    for k in range(kills):
        out = root / f"{command}-{k}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        got = forked_kill(command, out, frames, rng)
        row["kills"] += 1
        row["exited_before_kill"] += int(got["exited"])
        # a prior is one output however often it was rewritten: 1 if it is there
        row["frames_written"] += got["written"] if command == "writer" else int((out / "prior.npz").exists())
        if command == "writer":
            readable, partial = _check_result(out, ref_frames, got["written"])
            row["frames_readable"] += readable
            row["partial_outputs"] += partial
            row["tmp_left"] += len(_temporaries(out))
            # the re-run: the whole take written again into the same folder, then resume says done
            from torchface.tracking.config import TrackConfig
            from track.outputs import ResultWriter

            w = ResultWriter(out, WRITER_NAMES, "synthetic", "synthetic", None, TrackConfig())
            for r in ref:
                w.write(r)
            w.finish(fps=30.0, wall_s=0.0)
            res = load_result(out)
            same = res.complete and all(_same_frame(a, b) for a, b in zip(_result_frames(res), ref_frames))
            row["rerun_ok"] += int(same and len(res.times) == frames and not _temporaries(out))
        else:
            loads, partial = _check_prior(out)
            row["frames_readable"] += loads
            row["partial_outputs"] += partial
            row["tmp_left"] += len(_temporaries(out))
            from torchface.priors.prior_file import save_prior

            save_prior(out / "prior.npz", _synthetic_prior(0))
            row["rerun_ok"] += int(_check_prior(out) == (1, 0) and not _temporaries(out))
    return row


# --------------------------------------------------------------------------------------- runs
def _rerun(s: Setup, command: str, out: Path, tag: str) -> bool:
    """The command again into the same output, uninterrupted; whether it gives the reference."""
    from torchface.tracking.config import load_config

    if command == "batch":
        from track.batch import BatchConfig
        from track.many import run_many
        from track.result import load_result

        cfg = BatchConfig(s.source, s.rig, out.parent, track=load_config(None, TRACK_SETTINGS))
        (job,) = run_many(cfg, [s.source], workers=1)  # resume: redo an incomplete result
        res = load_result(out)
        same = res.complete and len(res.times) == len(s.reference[command])
        same = same and all(_same_frame(a, b) for a, b in zip(_result_frames(res), s.reference[command]))
        leftovers = [p for p in out.iterdir() if p.name.endswith((".partial", ".jsonl")) or
                     p.name == "incomplete.json"]  # fmt: skip
        return bool(job.status in ("done", "skipped") and same and not leftovers and not _temporaries(out))
    if command == "live":
        from track.live import LiveConfig
        from track.live import run as live
        from track.result import load_result

        rec = out.parent / f"{out.name}-rec{tag}-again"
        live(LiveConfig(s.source, s.rig, out=out, record=rec, track=load_config(None, TRACK_SETTINGS),
                        record_fsync=False))  # fmt: skip
        res = load_result(out)
        same = res.complete and all(
            _same_frame(a, b) for a, b in zip(_result_frames(res), s.reference[command])
        )
        good, bad = _check_recording(rec, 0)
        return bool(same and len(res.times) == len(s.reference[command]) and bad == 0 and
                    good == len(s.reference[command]) and not _temporaries(out))  # fmt: skip
    if command == "capture":
        from track.capture import CaptureConfig
        from track.capture import run as capture

        r = capture(CaptureConfig(s.source, out, overwrite=True, fsync=False))
        good, bad = _check_recording(out, r.frames)
        return bool(r.frames == s.reference[command] and good == r.frames and bad == 0)
    from train.prior import run as fit

    fit(_prior_config(_args(s, "prior", out, tag)))
    loads, partial = _check_prior(out)
    return bool(loads and not partial and not _temporaries(out))


def references(s: Setup, commands: tuple[str, ...]) -> None:
    """One uninterrupted child run per command: its output and timeline."""
    from track.result import load_result

    for command in commands:
        out = s.root / f"ref-{command}" / ("take" if command == "batch" else "out")
        shutil.rmtree(out.parent, ignore_errors=True)
        first, end, last = _run_to_end(command, _args(s, command, out, "ref"))
        s.timeline[command] = (first, end)
        s.frames_total[command] = last
        if command in ("batch", "live"):
            s.reference[command] = _result_frames(load_result(out))
        elif command == "capture":
            s.reference[command] = last
        else:
            s.reference[command] = None


def kill_rounds(s: Setup, command: str, kills: int, rng: random.Random) -> dict[str, Any]:
    """``kills`` kills of ``command`` at random moments, each followed by the checks and a re-run."""
    first, end = s.timeline[command]
    counts = ("kills", "exited_before_kill", "frames_written", "frames_readable", "partial_outputs",
              "tmp_left", "rerun_ok", "rec_frames", "rec_unreadable")  # fmt: skip
    row: dict[str, Any] = {"command": command, **dict.fromkeys(counts, 0)}
    for k in range(kills):
        out = s.root / f"{command}-{k}" / ("take" if command == "batch" else "out")
        shutil.rmtree(out.parent, ignore_errors=True)
        if k % 3 == 2:  # a kill of a re-run into a finished result (the old result must not pass)
            first_end = _run_to_end(command, _args(s, command, out, f"{k}-first"))
            del first_end
        # every other kill at a random moment (half-way through the start-up to just after the
        # end), the others right after a random frame's W (certainly mid-write)
        total = s.frames_total[command]
        a = _args(s, command, out, str(k))
        if k % 2 == 0 or total < 2:
            written, exited = _kill_at(command, a, rng.uniform(0.5 * first, end * 1.02))
        else:
            written, exited = _kill_at(command, a, None, rng.randint(1, total - 1))
        row["kills"] += 1
        row["exited_before_kill"] += exited
        if command in ("batch", "live"):
            readable, partial = _check_result(out, s.reference[command], written)
            if command == "live":
                g, b = _check_recording(out.parent / f"{out.name}-rec{k}", 0)
                row["rec_frames"] += g
                row["rec_unreadable"] += b
        elif command == "capture":
            readable, partial = _check_recording(out, written)
            readable = min(readable, written)
        else:
            readable, partial = _check_prior(out)
            written = 1 if (out / "prior.npz").exists() else 0
        row["frames_written"] += written
        row["frames_readable"] += readable
        row["partial_outputs"] += partial
        row["tmp_left"] += len(_temporaries(out.parent))
        row["rerun_ok"] += _rerun(s, command, out, str(k))
    return row


def run_kills(
    root: Path, commands: tuple[str, ...], kills: int, seed: int, frames: int, rig: str = "default",
    scale: float = 0.5, say: Callable[[str], None] = print,
) -> list[dict[str, Any]]:  # fmt: skip
    """The whole kill test: set-up, references, ``kills`` kills spread over ``commands``."""
    s = prepare(root, frames, seed, rig, scale)
    references(s, commands)
    say(
        "timelines (first frame written, end; s): "
        + ", ".join(f"{c} {a:.1f}/{b:.1f}" for c, (a, b) in s.timeline.items())
    )
    rng = random.Random(seed)
    per = [kills // len(commands) + (i < kills % len(commands)) for i in range(len(commands))]
    rows = []
    for command, n in zip(commands, per):
        rows.append(kill_rounds(s, command, n, rng))
        say(f"{command}: {rows[-1]}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kills", type=int, default=32, help="kills of the real commands, spread over them")
    ap.add_argument(
        "--forked-kills", type=int, default=40, help="kills of each forked writer (writer, atomic)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--commands", default=",".join(COMMANDS))
    ap.add_argument("--keep", default=None, help="work folder to keep (default: a temporary one)")
    a = ap.parse_args()
    commands = tuple(c for c in a.commands.split(",") if c)
    from bench._common import report

    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="torchface-kill-"))
    try:
        rng = random.Random(a.seed)
        rows = [forked_rounds(work / "forked", c, a.forked_kills, rng) for c in ("writer", "atomic")]
        for r in rows:
            print(f"{r['command']}: {r}", flush=True)
        if commands and a.kills:
            rows += run_kills(work, commands, a.kills, a.seed, a.frames)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    cols = ["command", "kills", "exited_before_kill", "frames_written", "frames_readable", "partial_outputs",
            "tmp_left", "rerun_ok", "rec_frames", "rec_unreadable"]  # fmt: skip
    report("kill", cols, rows, {"seed": a.seed, "frames": a.frames, "settings": TRACK_SETTINGS})


if __name__ == "__main__":
    if len(sys.argv) >= 4 and sys.argv[1] == "child":
        child(sys.argv[2], json.loads(sys.argv[3]))
    else:
        main()
