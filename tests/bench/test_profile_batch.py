"""bench/profile_batch.py's reading of a py-spy profile: every sample to its thread and activity."""

from __future__ import annotations

from pathlib import Path

from bench.profile_batch import summarise

MAIN = "thread (7): MainThread;<module> (track/cli.py:1);run (track/batch.py:120)"
READER = "thread (9): frame-reader;PrefetchSource._read (torchface/sensors/prefetch.py:180)"


def test_samples_are_sorted_by_thread_and_activity(tmp_path: Path) -> None:
    raw = tmp_path / "profile.txt"
    raw.write_text(
        "\n".join(
            [
                f"{MAIN};Tracker.process (torchface/tracking/tracker.py:200);fit (x.py:1) 30",
                f"{MAIN};Tracker.process (torchface/tracking/tracker.py:200) 5",
                f"{MAIN};PrefetchSource._deliver (torchface/sensors/prefetch.py:1);_Channel.get (p.py:83) 2",
                f"{MAIN};ResultWriter.write (track/outputs.py:250) 1",
                f"{MAIN};IndexedSource.__iter__ (torchface/sensors/recording.py:1);"
                "RecordingSource._decode (torchface/sensors/recording.py:925) 4",
                f"{READER};IndexedSource.__iter__ (r.py:1);read_color (torchface/sensors/_images.py:194) 7",
                "thread (7): MainThread;<module> (track/cli.py:1);_find_and_load (<frozen>:1) 9",
                "thread (7): MainThread;run (track/batch.py:120);open_tracker (tracker.py:1) 3",
            ]
        )
        + "\n"
    )
    got = summarise(raw)
    assert got == {
        ("MainThread", "track"): 35,
        ("MainThread", "wait for a frame"): 2,
        ("MainThread", "write results"): 1,
        ("MainThread", "decode"): 4,
        ("frame-reader", "decode"): 7,
        ("MainThread", "start-up and finish"): 9,
        ("MainThread", "set-up"): 3,
    }
