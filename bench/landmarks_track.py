"""Expression tracking with and without the landmark term, on synthetic takes a landmark model can
read (issue 18's figures).

Takes (Kinect v1 depth and colour noise, 640x480, the head at 0.75 m moving +-25 degrees yaw and
+-15 pitch, as ``bench/track.py``), rendered with ``torchface.synth.appearance``'s procedural
face (lips, brows, lash lines, eyeballs, a dark mouth) on a rig without a texture and with its own
texture on the default rig (``SynthConfig(appearance="auto")``):

- ``rom``: three 150-frame segments of ``alex_rom_3`` (from 15, 60 and 105 s);
- ``winks``: two segments (from 37.5 and 82.5 s) of the same take with its blinks replaced by
  independent left and right lid events (``torchface.synth.winks``, seed 1), every other shape
  kept;
- sets: ``ict`` and ``default`` (each tracked with the exact rig that rendered it), and
  ``ict-person``: a person drawn from the ICT kit's identity modes (coefficients ~ N(0, 1), seed
  7, procedural colours of person 7) tracked with the ICT template (the rig differs from the
  person; the truth's meshes are the person's);
- ``ict-solid`` (not run by default): the exact ICT rig with the eyeballs and the mouth interior
  in depth too (``SynthConfig(solid_look=True)``), as a Kinect sees a face (measured: the
  figures differ from ``ict``'s by a few hundredths).

The animation prior is fitted on the other takes (``alex_rom_4``, ``jmtechart_myslate_3``), as
in ``bench/track.py`` (the template's prior for ``ict-person``).

Landmarks: our landmarker (``torchface.landmarks.landmarker.open_landmarker``, its ``track``
over the frames in order) on the rendered colour frames, cached beside each take
(``landmarks.npz``); never the ground truth. Variants (``--variants``): ``without`` (the default
config, no landmarks in the frames) and ``with`` (the same takes, the frames carrying the cached
landmarks, ``expression.landmarks.enabled=true``). Both detect the face with the landmark model
(``detect.method=landmarks``: see ``BASE_OVERRIDES``). ``with`` rows are left out, with a note,
while the landmark runtime or the term is not on this branch.

Figures per row (pooled over the set's takes, ``track.evaluate.evaluate_many``): face vertex
error (head frame, mm) median / p95 and median around the eyes and the mouth, ARKit weight MAE
(all 52), correlation with the truth of eyeBlinkLeft/Right, jawOpen, mouthSmileLeft/Right and
browInnerUp where the truth moves (std >= 0.05 over the pooled takes; blank where it does not),
the frames with landmarks, and the tracking rate. A second table gives the term's gain (with -
without) per set.

Takes, landmarks, priors and results are cached under ``--work``.

    .venv/bin/python bench/landmarks_track.py [--quick] [--sets ict,default,ict-person]
        [--variants without,with] [--frames 150] [--work DIR]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import report  # noqa: E402
from bench.track import DRIVE, KEYS, prior_for, rig_spec  # noqa: E402
from torchface.models.rig import Rig  # noqa: E402

ROM_STARTS_S = (15.0, 60.0, 105.0)
WINK_STARTS_S = (37.5, 82.5)
WINK_SEED = 1
PERSON_SEED = 7
MOVES = 0.05  # a key shape's correlation counts where its truth's std reaches this
LANDMARKS_FILE = "landmarks.npz"
SETS = ("ict", "default", "ict-person", "ict-solid")
DEFAULT_SETS = ("ict", "default", "ict-person")
VARIANTS = ("without", "with")
# the same detection in both variants, the landmark model's (the "without" frames carry no
# landmarks: the detector runs the model itself): on these renders the Haar cascade's box
# started ICP 35 degrees off on the ICT rig, a lock the tracker never left (rotation error 34.8
# degrees median over 90 frames), and the depth-only detector (depth_heads) finds no head in a
# face mask without a neck (the default rig's first 10 frames lost); detection is
# bench/detection.py's subject, the expression fit this one's
BASE_OVERRIDES = ["detect.method=landmarks"]
WITH_OVERRIDES = [*BASE_OVERRIDES, "expression.landmarks.enabled=true"]
WITHOUT_OVERRIDES = [*BASE_OVERRIDES, "expression.landmarks.enabled=false"]  # where the config has the term


@dataclass
class TakeSet:
    """The takes of one set: the rig to track with (spec, rig), the truth's rig, the prior."""

    name: str
    spec: str
    rig: Rig
    truth_rig: Rig | None
    prior: Path
    takes: dict[str, list[Path]]  # "rom" / "winks" -> sequence folders


def wink_take(work: Path) -> Path:
    """``alex_rom_3`` with winks (made once)."""
    from torchface.synth.winks import write_wink_take

    out = work / f"{DRIVE.stem}_winks{WINK_SEED}.csv"
    if not out.is_file():
        write_wink_take(DRIVE, out, seed=WINK_SEED)
    return out


def sequence(
    rig: Rig, name: str, work: Path, frames: int, start_s: float, drive: Path, person: int,
    solid: bool = False,
) -> Path:  # fmt: skip
    """A take of ``rig`` rendered with the landmark-readable appearance (cached); ``solid``: its
    eyeballs and mouth interior in depth too."""
    from torchface.synth.sequence import SynthConfig, synthesize

    out = work / f"seq_{name}_{drive.stem}_{frames}_at{start_s:g}"
    if not (out / "synth.json").is_file():
        cfg = SynthConfig(
            frames=frames, weights=drive, start_s=start_s, seed=3, yaw_deg=25.0, pitch_deg=15.0,
            noise="kinect", appearance="auto", person=person, solid_look=solid, overwrite=True,
        )  # fmt: skip
        t0 = time.perf_counter()
        synthesize(rig, out, cfg)
        print(f"  synthesised {out.name} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def person_rig(template: Rig, work: Path) -> tuple[str, Rig]:
    """The person of ``ict-person``: the template with identity coefficients ~ N(0, 1) (seed
    ``PERSON_SEED``), saved once."""
    from torchface.models import open_rig
    from torchface.models.rig import save_rig

    path = work / f"ict_person{PERSON_SEED}.npz"
    if not path.is_file():
        if template.identity is None or not len(template.identity):
            raise SystemExit("ict-person: the ICT rig has no identity modes")
        g = torch.Generator().manual_seed(PERSON_SEED)
        coeffs = torch.randn(len(template.identity), generator=g, dtype=template.neutral.dtype)
        person = template.with_identity(coeffs)
        save_rig(replace(person, meta={**person.meta, "name": f"ict-person{PERSON_SEED}"}), path)
    return str(path), open_rig(path)


def take_sets(names: list[str], work: Path, frames: int, quick: bool) -> list[TakeSet]:
    rom = ROM_STARTS_S[1:2] if quick else ROM_STARTS_S
    winks_at = WINK_STARTS_S[:1] if quick else WINK_STARTS_S
    winks = wink_take(work)
    sets = []
    for name in names:
        base = "ict" if name.startswith("ict") else name
        got = rig_spec(base, work)
        if got is None:
            continue
        spec, rig = got
        prior = prior_for(spec, base, work)
        truth, truth_rig, person = rig, None, 0
        if name == "ict-person":
            _, truth = person_rig(rig, work)
            truth_rig, person = truth, PERSON_SEED
        solid = name == "ict-solid"
        takes = {
            "rom": [sequence(truth, name, work, frames, t, DRIVE, person, solid) for t in rom],
            "winks": [sequence(truth, name, work, frames, t, winks, person, solid) for t in winks_at],
        }
        sets.append(TakeSet(name, spec, rig, truth_rig, prior, takes))
    return sets


# ------------------------------------------------------------------------------- landmarks
def our_landmarker() -> Callable[[], Any] | None:
    """How to open our landmark runtime (checked by opening it once), or None with the reason
    printed while it is not on this branch or does not open."""
    try:
        from torchface.landmarks.landmarker import open_landmarker
    except ImportError as e:
        print(f"no landmark runtime on this branch ({e}): 'with' rows left out")
        return None
    try:
        lm = open_landmarker()
    except (ImportError, ValueError) as e:  # the extra is missing, or the bundle
        print(f"the landmark runtime does not open ({e}): 'with' rows left out")
        return None
    if hasattr(lm, "close"):
        lm.close()
    return open_landmarker  # type: ignore[no-any-return]


def landmarks_for(seq: Path, open_landmarker: Callable[[], Any]) -> Path:
    """``seq/landmarks.npz``: our landmarker run over the take's colour frames in order (its
    ``track``: the ROI from the previous frame), made once. points (T, 478, 2) px (NaN where no
    face was found), confidence (T, 478), presence (T,), found (T,) bool, times (T,)."""
    from torchface.io.atomic import atomic_write_bytes
    from torchface.landmarks.types import LANDMARK_COUNT
    from torchface.sensors.sources import open_source

    out = seq / LANDMARKS_FILE
    if out.is_file():
        return out
    pts, conf, pres, found, times = [], [], [], [], []
    t0 = time.perf_counter()
    landmarker = open_landmarker()  # a fresh one per take: track() keeps the previous frame's ROI
    src = open_source(str(seq))
    try:
        for frame in src:
            if frame.color is None:
                raise SystemExit(f"{seq}: frame at {frame.timestamp:.3f} s has no colour image")
            lm = landmarker.track(np.ascontiguousarray(frame.color))
            times.append(frame.timestamp)
            found.append(lm is not None)
            pts.append(np.full((LANDMARK_COUNT, 2), np.nan) if lm is None else lm.points)
            conf.append(np.zeros(LANDMARK_COUNT) if lm is None else lm.confidence)
            pres.append(0.0 if lm is None else lm.presence)
    finally:
        src.close()
        if hasattr(landmarker, "close"):
            landmarker.close()
    import io

    buf = io.BytesIO()
    np.savez(buf, points=np.array(pts), confidence=np.array(conf), presence=np.array(pres),
             found=np.array(found), times=np.array(times))  # fmt: skip
    atomic_write_bytes(out, buf.getvalue())
    n, ms = len(times), 1e3 * (time.perf_counter() - t0) / max(len(times), 1)
    print(f"  landmarks of {seq.name}: {sum(found)}/{n} frames, {ms:.0f} ms/frame", flush=True)
    return out


class WithLandmarks:
    """A frame source whose frames carry the cached landmarks of their timestamps."""

    def __init__(self, source: Any, cache: Path) -> None:
        from torchface.landmarks.types import Landmarks

        self._src = source
        z = np.load(cache)
        self._by_time: dict[float, Any] = {}
        for t, ok, p, c, s in zip(z["times"], z["found"], z["points"], z["confidence"], z["presence"]):
            self._by_time[round(float(t), 6)] = Landmarks(p, c, float(s)) if ok else None
        self.found = int(z["found"].sum())

    def __iter__(self) -> Iterator[Any]:
        for frame in self._src:
            yield replace(frame, landmarks=self._by_time.get(round(float(frame.timestamp), 6)))

    def __getattr__(self, name: str) -> Any:
        return getattr(self._src, name)


# -------------------------------------------------------------------------------- tracking
def track_take(ts: TakeSet, seq: Path, out: Path, overrides: list[str], marks: Path | None) -> list[Any]:
    """Track ``seq`` as ``track.batch.run`` does (one thread, the same result files), the frames
    carrying the cached landmarks ``marks`` when given."""
    from torchface.sensors.prefetch import PrefetchSource
    from torchface.sensors.sources import open_source
    from torchface.tracking.config import load_config
    from torchface.tracking.tracker import open_tracker
    from track.outputs import ResultWriter
    from track.rig_record import rig_identity

    cfg = load_config(None, overrides)
    t0 = time.perf_counter()
    tracker = open_tracker(ts.spec, str(ts.prior), cfg)
    if marks is not None:  # the term needs the rig's landmark embedding (stored or made once)
        from torchface.landmarks.embedding import embedding_for
        from torchface.tracking.tracker import Tracker

        rig = tracker.rig
        tracker = Tracker(rig, cfg, prior=tracker.prior, embedding=embedding_for(ts.rig))
    source: Any = open_source(str(seq))
    if marks is not None:
        source = WithLandmarks(source, marks)
    src = PrefetchSource(source)
    results = []
    try:
        with ResultWriter(
            out, list(tracker.rig.names), str(seq), ts.spec, str(ts.prior), cfg, rig_identity(tracker.rig)
        ) as writer:
            for frame in src:
                r = tracker.process(frame)
                results.append(r)
                writer.write(r)
        writer.finish(fps=30.0, wall_s=time.perf_counter() - t0)
    finally:
        src.close()
    return results


def truth_std(seqs: list[Path]) -> dict[str, float]:
    """The pooled truth's std of each key shape."""
    from torchface.io.livelink import read_livelink_csv
    from torchface.models.names import ARKIT52

    w = np.concatenate([read_livelink_csv(s / "weights_gt.csv").weights for s in seqs])
    return {k: float(w[:, ARKIT52.index(k)].std()) for k in KEYS}


def row_for(ts: TakeSet, takes: str, variant: str, work: Path, landmarker: Any) -> dict[str, Any]:
    from track.evaluate import evaluate_many

    torch.set_num_threads(1)
    seqs = ts.takes[takes]
    use = variant == "with"
    pairs, results, found = [], [], 0
    for k, seq in enumerate(seqs):
        marks = landmarks_for(seq, landmarker) if use else None
        if marks is not None:
            found += int(np.load(marks)["found"].sum())
        out = work / "out" / f"{ts.name}_{takes}_{variant}_{k}"
        results += track_take(ts, seq, out, WITH_OVERRIDES if use else without_overrides(), marks)
        pairs.append((out, seq))
    ev = evaluate_many(pairs, ts.rig, ts.truth_rig)
    std = truth_std(seqs)
    tracking = [r for r in results if r.status == "tracking"]
    totals = torch.tensor([r.timings_ms["total"] for r in tracking] or [float("nan")])
    reg = ev["region_vertex_mm"]
    row: dict[str, Any] = {
        "set": ts.name,
        "takes": takes,
        "variant": variant,
        "vert_med": ev["vertex_mm"]["median"],
        "vert_p95": ev["vertex_mm"]["p95"],
        "eyes_med": reg.get("eyes", {}).get("median"),
        "eyes_p95": reg.get("eyes", {}).get("p95"),
        "mouth_med": reg.get("mouth", {}).get("median"),
        "mouth_p95": reg.get("mouth", {}).get("p95"),
        "mae": ev["arkit_mae"],
    }
    for name, short in KEYS.items():
        c = ev["key_correlation"][name]
        row[short] = c if std[name] >= MOVES else None
    row.update(
        lm_frames=f"{found}/{ev['frames']}" if use else "",
        fps=1e3 / float(totals.median()),
        lost=ev["lost"],
    )
    row["_eval"] = ev
    row["_truth_std"] = std
    return row


def without_overrides() -> list[str]:
    """The term off, on a branch whose config has it (frames without landmarks skip it anyway)."""
    from torchface.tracking.config import load_config

    try:
        load_config(None, WITHOUT_OVERRIDES)
    except ValueError:
        return BASE_OVERRIDES
    return WITHOUT_OVERRIDES


GAIN_COLS = ("vert_med", "eyes_med", "mouth_med", "mae", *KEYS.values())


def gains(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """with - without per set and takes (lower is better for errors, higher for correlations)."""
    out = []
    by = {(r["set"], r["takes"], r["variant"]): r for r in rows}
    for (s, t, v), w in by.items():
        base = by.get((s, t, "without"))
        if v != "with" or base is None:
            continue
        g: dict[str, Any] = {"set": s, "takes": t}
        for c in GAIN_COLS:
            a, b = w.get(c), base.get(c)
            g[c] = None if a is None or b is None else a - b
        out.append(g)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="one rom and one wink segment of 90 frames per set")
    ap.add_argument("--frames", type=int, default=None, help="frames per take (default 150, quick 90)")
    ap.add_argument("--sets", default=",".join(DEFAULT_SETS), help=f"comma-separated, of {','.join(SETS)}")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="without, with, or both")
    ap.add_argument("--work", default="/tmp/torchface-bench-landmarks", help="cache of the takes")
    args = ap.parse_args()
    sets_wanted = args.sets.split(",")
    variants = args.variants.split(",")
    for name, allowed, what in ((sets_wanted, SETS, "--sets"), (variants, VARIANTS, "--variants")):
        bad = [n for n in name if n not in allowed]
        if bad:
            ap.error(f"{what}: unknown {bad}; expected some of {list(allowed)}")
    frames = args.frames or (90 if args.quick else 150)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    landmarker = None
    if "with" in variants:
        landmarker = our_landmarker()
        if landmarker is not None:
            from torchface.tracking.config import load_config

            try:
                load_config(None, WITH_OVERRIDES)
            except ValueError as e:
                print(f"no landmark term on this branch ({e}): 'with' rows left out")
                landmarker = None
        if landmarker is None:
            variants = [v for v in variants if v != "with"]
    t0 = time.perf_counter()
    sets = take_sets(sets_wanted, work, frames, args.quick)
    print(f"takes ready in {time.perf_counter() - t0:.0f} s", flush=True)
    rows: list[dict[str, Any]] = []
    extra: dict[str, Any] = {
        "frames": frames, "take": DRIVE.name, "rom_starts_s": [float(s.name.split("_at")[-1]) for s in
                                                               sets[0].takes["rom"]] if sets else [],
        "wink_starts_s": list(WINK_STARTS_S[:1] if args.quick else WINK_STARTS_S), "wink_seed": WINK_SEED,
        "person_seed": PERSON_SEED, "moves_std": MOVES, "evaluations": {}, "truth_std": {},
    }  # fmt: skip
    for ts in sets:
        for takes in ts.takes:
            for variant in variants:
                row = row_for(ts, takes, variant, work, landmarker)
                key = f"{ts.name}/{takes}/{variant}"
                extra["evaluations"][key] = row.pop("_eval")
                extra["truth_std"][key] = row.pop("_truth_std")
                rows.append(row)
                print(f"  {key}: vertex {row['vert_med']:.3f} mm, MAE {row['mae']:.3f}, "
                      f"blink {row['blinkL']} / {row['blinkR']}", flush=True)  # fmt: skip
    columns = [
        "set", "takes", "variant", "vert_med", "vert_p95", "eyes_med", "eyes_p95", "mouth_med", "mouth_p95",
        "mae", *KEYS.values(), "lm_frames", "fps", "lost",
    ]  # fmt: skip
    gain_rows = gains(rows)
    extra["gain"] = gain_rows
    name = "landmarks_track_quick" if args.quick else "landmarks_track"
    if args.variants != ",".join(VARIANTS) or args.sets != ",".join(DEFAULT_SETS):
        name += "_" + "_".join(sets_wanted + variants).replace("-", "")
    report(name, columns, rows, extra)
    if gain_rows:
        print("\nthe landmark term's gain (with - without):")
        cols = ("set", "takes", *GAIN_COLS)
        table = [[g[c] if isinstance(g[c], str) else "" if g[c] is None else f"{g[c]:+.3f}" for c in cols]
                 for g in gain_rows]  # fmt: skip
        widths = [max(len(c), *(len(r[k]) for r in table)) for k, c in enumerate(cols)]
        print("  ".join(c.ljust(w) for c, w in zip(cols, widths)))
        for r in table:
            print("  ".join(x.ljust(w) for x, w in zip(r, widths)))


if __name__ == "__main__":
    main()
