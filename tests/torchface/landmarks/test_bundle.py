"""The landmark model bundle: found in the documented order, verified by sha256, members read,
fetched into the cache from the first source with the right file, and every failure named."""

from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import pytest

from tests._shared import shared_data
from torchface.landmarks import bundle as B


@pytest.fixture()
def real() -> Path:
    return shared_data("mediapipe", "face_landmarker.task")


@pytest.fixture(autouse=True)
def isolated(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """No user's environment or cache leaks in: an empty cache under tmp_path."""
    monkeypatch.delenv(B.ENV_VAR, raising=False)
    monkeypatch.setenv("TORCHFACE_CACHE_DIR", str(tmp_path / "cache"))


def test_the_shared_bundle_verifies_and_has_the_models(real: Path) -> None:
    assert B.verify(real) == real
    got = B.read_members(real, (B.DETECTOR_MEMBER, B.LANDMARKS_MEMBER))
    assert got[B.DETECTOR_MEMBER][4:8] == b"TFL3" and got[B.LANDMARKS_MEMBER][4:8] == b"TFL3"


def test_a_changed_byte_is_a_sha_mismatch_naming_file_and_hash(real: Path, tmp_path: Path) -> None:
    bad = tmp_path / "face_landmarker.task"
    data = bytearray(real.read_bytes())
    data[len(data) // 2] ^= 0xFF
    bad.write_bytes(bytes(data))
    with pytest.raises(B.BundleError) as e:
        B.verify(bad)
    assert str(bad) in str(e.value) and B.BUNDLE_SHA256 in str(e.value)
    with pytest.raises(B.BundleError, match=B.BUNDLE_SHA256):
        B.find_bundle(bad)


def test_corrupt_or_incomplete_zip_is_named(tmp_path: Path, real: Path) -> None:
    junk = tmp_path / "junk.task"
    junk.write_bytes(b"not a zip at all" * 100)
    with pytest.raises(B.BundleError, match=r"junk.task.*not a readable zip"):
        B.read_members(junk, (B.DETECTOR_MEMBER,))
    partial = tmp_path / "partial.task"
    with zipfile.ZipFile(partial, "w") as z:
        z.writestr(B.DETECTOR_MEMBER, b"x")
    with pytest.raises(B.BundleError, match=r"partial.task.*no member face_landmarks_detector.tflite"):
        B.read_members(partial, (B.DETECTOR_MEMBER, B.LANDMARKS_MEMBER))


def test_corrupt_bundle_at_open_is_a_clear_error(tmp_path: Path) -> None:
    pytest.importorskip("ai_edge_litert", reason="the landmarks extra (ai-edge-litert) is not installed")
    from torchface.landmarks.landmarker import open_landmarker

    junk = tmp_path / "junk.task"
    junk.write_bytes(b"\0" * 1000)
    with pytest.raises(B.BundleError, match="sha256"):
        open_landmarker(junk)
    with pytest.raises(B.BundleError, match="not a readable zip"):
        open_landmarker(junk, check_sha=False)
    broken = tmp_path / "broken.task"
    with zipfile.ZipFile(broken, "w") as z:
        z.writestr(B.DETECTOR_MEMBER, b"garbage, not a flatbuffer")
        z.writestr(B.LANDMARKS_MEMBER, b"garbage")
    with pytest.raises(B.TorchfaceError, match="face_detector.tflite"):
        open_landmarker(broken, check_sha=False)


def test_search_order_env_then_cache_then_shared(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, real: Path
) -> None:
    # nothing in the cache: the shared development copy
    assert B.find_bundle() == B.shared_path()
    # the cache wins over the shared copy
    cached = B.cache_path()
    cached.parent.mkdir(parents=True)
    shutil.copyfile(real, cached)
    assert B.find_bundle() == cached
    # the environment wins over both, and a missing file it names is an error naming the variable
    mine = tmp_path / "mine.task"
    shutil.copyfile(real, mine)
    monkeypatch.setenv(B.ENV_VAR, str(mine))
    assert B.find_bundle() == mine
    monkeypatch.setenv(B.ENV_VAR, str(tmp_path / "absent.task"))
    with pytest.raises(B.BundleError, match=r"TORCHFACE_LANDMARK_MODEL=.*absent.task"):
        B.find_bundle()


def test_nothing_found_lists_the_places_and_the_fix(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(B, "shared_path", lambda: tmp_path / "no-shared" / B.BUNDLE_NAME)
    with pytest.raises(B.BundleError) as e:
        B.find_bundle()
    msg = str(e.value)
    assert str(B.cache_path()) in msg and "no-shared" in msg and "torchface.landmarks.bundle fetch" in msg


def test_fetch_copies_verifies_and_keeps_a_good_copy(real: Path) -> None:
    dest = B.fetch()
    assert dest == B.cache_path() and B.sha256_of(dest) == B.BUNDLE_SHA256
    mtime = dest.stat().st_mtime_ns
    assert B.fetch() == dest and dest.stat().st_mtime_ns == mtime  # kept, not fetched again
    # a damaged cached copy is replaced
    dest.write_bytes(b"truncated")
    assert B.sha256_of(B.fetch()) == B.BUNDLE_SHA256


def test_fetch_skips_a_source_with_the_wrong_file(
    monkeypatch: pytest.MonkeyPatch, real: Path, tmp_path: Path
) -> None:
    tried: list[str] = []

    def wrong(tmp: Path) -> Path:
        tried.append("wrong")
        (tmp / "x.task").write_bytes(b"an older version")
        return tmp / "x.task"

    def offline(tmp: Path) -> Path:
        tried.append("offline")
        raise OSError("network unreachable")

    def good(tmp: Path) -> Path:
        tried.append("good")
        return Path(shutil.copyfile(real, tmp / "g.task"))

    monkeypatch.setattr(B, "_SOURCES", (("wrong", wrong), ("offline", offline), ("good", good)))
    out = B.fetch(tmp_path / "out" / "f.task")
    assert tried == ["wrong", "offline", "good"] and B.sha256_of(out) == B.BUNDLE_SHA256
    assert [p.name for p in out.parent.iterdir()] == ["f.task"]  # no temporaries left

    monkeypatch.setattr(B, "_SOURCES", (("wrong", wrong), ("offline", offline)))
    with pytest.raises(B.BundleError, match=r"wrong: .*sha256.*offline: network unreachable"):
        B.fetch(tmp_path / "none.task")
    assert not (tmp_path / "none.task").exists()


def test_cli_fetch_is_tolerant_in_setup(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def offline(tmp: Path) -> Path:
        raise OSError("unreachable")

    monkeypatch.setattr(B, "_SOURCES", (("offline", offline),))
    assert B.main(["fetch", "--dest", str(tmp_path / "a.task")]) == 1
    assert "error: could not get" in capsys.readouterr().err
    assert B.main(["fetch", "--tolerant", "--dest", str(tmp_path / "a.task")]) == 0
    assert "warning:" in capsys.readouterr().err
