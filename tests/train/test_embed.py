"""``torchface-train embed`` and the embedding ``train rig`` writes beside a user rig."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from tests._landmarks import VIEWS, ProjectingDetector, dome_rig, random_surface_points, view_images
from torchface.landmarks import embedding as E
from torchface.landmarks.types import LANDMARK_COUNT, Landmarks
from torchface.models.rig import Rig, load_rig, save_rig
from train import embed
from train.cli import main


def _dome_and_detector() -> tuple[Rig, ProjectingDetector]:
    rig = dome_rig()
    tri, bary = random_surface_points(rig, LANDMARK_COUNT)
    F, V = rig.triangles.numpy(), rig.neutral.numpy()
    return rig, ProjectingDetector(rig, np.einsum("kj,kjc->kc", bary, V[F[tri]]), VIEWS)


def test_write_beside_then_embedding_for_finds_it(tmp_path, monkeypatch) -> None:
    rig, det = _dome_and_detector()
    monkeypatch.setattr(E, "DEFAULT_VIEWS", VIEWS)
    monkeypatch.setattr(E, "render_views", lambda rig, views, *a: view_images(len(views)))
    rig_path = save_rig(rig, tmp_path / "user.npz")
    rep = embed.write_beside(rig, rig_path, det)
    assert rep is not None and rep["landmarks"] == 468
    assert (tmp_path / "user.landmarks.npz").is_file()

    def none(rgb: np.ndarray) -> Landmarks | None:
        raise AssertionError("stored beside the rig: nothing to detect")

    emb = E.embedding_for(load_rig(rig_path), none)
    assert len(emb.ids) == 468


def test_write_beside_without_a_face_logs_and_writes_nothing(tmp_path, monkeypatch, caplog) -> None:
    rig, _ = _dome_and_detector()
    monkeypatch.setattr(E, "render_views", lambda rig, views, *a: view_images(len(views)))
    with caplog.at_level(logging.WARNING):
        assert embed.write_beside(rig, tmp_path / "user.npz", lambda rgb: None) is None
    assert "no landmark embedding" in caplog.text and "found a face in 0" in caplog.text
    assert not (tmp_path / "user.landmarks.npz").exists()


def test_cli_default_rig_needs_out(capsys) -> None:
    assert main(["embed", "--rig", "default"]) != 0
    assert "give --out" in capsys.readouterr().err


def test_cli_bad_detector_spec(tmp_path, capsys) -> None:
    rig, _ = _dome_and_detector()
    rig_path = save_rig(rig, tmp_path / "user.npz")
    assert main(["embed", "--rig", str(rig_path), "--detector", "nonsense"]) != 0
    assert "expected MODULE:FACTORY" in capsys.readouterr().err
    with pytest.raises(E.EmbeddingError, match="No module named"):
        E.detector_from_spec("no_such_module_xyz:make")
