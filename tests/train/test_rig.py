"""The calibration stage (train/rig.py) end to end on a small synthetic user with constructed
fused scans (sampled from the user's true expression meshes, noisy, in the template frame), and
the config loader."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from tests.train.test_identity import sample_scan, small_rig
from torchface.models.rig import load_rig, save_rig
from torchface.synth.user import performed_weights, synthetic_user
from train.rig import RigConfigError, build_user_rig, load_config, render_comparison


def _scans(user, G: np.ndarray, seed: int) -> list[SimpleNamespace]:  # type: ignore[no-untyped-def]
    tri = user.triangles.numpy()
    out = []
    truth = user.to(torch.float64).evaluate(torch.from_numpy(G)).numpy()
    for e, v in enumerate(truth):
        p, n, c = sample_scan(v, tri, 6000, 0.0002, seed=seed + e)
        colors = np.clip(0.5 + 3 * p[:, [0, 1, 2]], 0, 1).astype(np.float32)  # a smooth colour ramp
        out.append(SimpleNamespace(label=f"e{e}", points=p, normals=n, colors=colors, confidence=c * 4))
    return out


@pytest.fixture(scope="module")
def built():  # type: ignore[no-untyped-def]
    template = small_rig()
    user, _ = synthetic_user(template, seed=5, identity_scale=1.0, scale_range=0.3)
    m = template.num_shapes
    G = np.zeros((7, m))
    G[1:5] = np.eye(m)
    G[5] = [0.5, 0.5, 0, 0]
    G[6] = [0, 0, 0.7, 0.7]
    P = performed_weights(G, seed=2, spurious=0)
    scans = _scans(user, P, seed=10)
    generic = {s.label: G[i] for i, s in enumerate(scans)}
    cfg = load_config(None, {"texture_size": 64})
    res = build_user_rig(template.to(torch.float64), scans, generic, cfg)
    return template, user, P, res


def test_user_rig_beats_the_template(built) -> None:  # type: ignore[no-untyped-def]
    template, user, P, res = built
    w = torch.from_numpy(P)
    truth = user.to(torch.float64).evaluate(w)
    front = truth[0, :, 2] > 0.03
    err_user = (res.rig.to(torch.float64).evaluate(w) - truth).norm(dim=-1)[:, front]
    err_tmpl = (template.to(torch.float64).evaluate(w) - truth).norm(dim=-1)[:, front]
    assert float(err_user.median()) < 1.0e-3
    assert float(err_user.median()) < 0.6 * float(err_tmpl.median())
    assert res.rig.names == template.names and torch.equal(res.rig.triangles, template.triangles)


def test_report_has_every_stage(built) -> None:  # type: ignore[no-untyped-def]
    _, _, _, res = built
    rep = res.report
    assert set(rep["timings_s"]) == {"identity_s", "weights_s", "nonrigid_s", "ebfr_s", "texture_s"}
    assert rep["identity"]["rms_mm"][-1] < 0.5
    assert set(rep["expressions"]) == {f"e{i}" for i in range(7)}
    assert all(v["nonrigid_rms_mm"][-1] < 0.5 for v in rep["expressions"].values())
    assert rep["ebfr"]["example_residual_mm"][-1] <= rep["ebfr"]["example_residual_mm"][0] + 1e-9


def test_texture_and_file_round_trip(built, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    template, _, _, res = built
    rig = res.rig
    assert rig.texture is not None and tuple(rig.texture.shape) == (64, 64, 3)
    path = save_rig(rig.to(torch.float32), tmp_path / "user.npz")
    back = load_rig(path)
    torch.testing.assert_close(back.deltas, rig.deltas.float())
    assert torch.equal(back.texture, rig.texture)
    png = render_comparison(template, back, ["jawOpen", "mouthSmileLeft"], tmp_path / "cmp.png")
    from PIL import Image

    assert Image.open(png).size == (3 * 200, 2 * 256)


def test_missing_neutral_and_unknown_keys(tmp_path: Path) -> None:
    template = small_rig()
    scan = SimpleNamespace(label="smile", points=np.zeros((100, 3)), normals=np.zeros((100, 3)))
    with pytest.raises(ValueError, match="neutral segment 'neutral'"):
        build_user_rig(template, [scan], {"smile": np.zeros(4)}, neutral="neutral")
    with pytest.raises(ValueError, match="no generic weights"):
        build_user_rig(template, [scan], {})
    bad = tmp_path / "bad.yaml"
    bad.write_text("ebfr:\n  betta: 1.0\n")
    with pytest.raises(RigConfigError, match="betta"):
        load_config(bad)
    with pytest.raises(RigConfigError, match="stiffness"):
        load_config(None, {"nonrigid.stiffness": "high"})


def test_cli_on_a_synthetic_capture(tmp_path: Path) -> None:
    """torchface-train rig on a rendered capture of a synthetic user of the default rig (Kinect
    noise, head turns); one segment is missing from the recording: reported, the rest used."""
    import json

    from torchface.models import open_rig
    from torchface.render.offscreen import import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"needs the 'render' extra ({e})")
    from torchface.calibration.protocol import load_protocol, script_for
    from torchface.synth.capture import CaptureSynthConfig, synthesize_capture
    from train.cli import main

    proto = tmp_path / "protocol.yaml"
    proto.write_text(
        "countdown_s: 0.5\nexpressions:\n"
        "  - {name: neutral, instruction: relax, weights: {}, hold_s: 1.0}\n"
        "  - {name: jaw_open, instruction: open, weights: {jawOpen: 1.0}, hold_s: 1.0}\n"
        "  - {name: smile, instruction: smile, weights: {mouthSmileLeft: 1.0}, hold_s: 1.0}\n"
        "  - {name: blink_left, instruction: blink, weights: {eyeBlinkLeft: 1.0}, hold_s: 1.0}\n"
    )
    protocol = load_protocol(proto)
    template = open_rig("default")
    user, _ = synthetic_user(template, seed=1, identity_scale=2.0)
    cap = tmp_path / "capture"
    synth = CaptureSynthConfig(
        fps=6, period_s=1.0, yaw_deg=10.0, pitch_deg=4.0, seed=2, color_format="jpg", frames={"blink_left": 0}
    )
    synthesize_capture(user, script_for(protocol, user.names), cap, synth)
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(
        "texture_size: 128\nnonrigid: {stiffness: [10.0], iterations: 2}\nebfr: {alternations: 2}\n"
        "min_expressions: 2\nlandmarks: false\n"  # the embedding: tests/train/test_embed.py
    )
    out, rep_path = tmp_path / "user.npz", tmp_path / "user.json"
    argv = ["rig", "--capture", f"rec:{cap}", "--template", "default", "--out", str(out)]
    argv += ["--config", str(cfg), "--protocol", str(proto), "--report", str(rep_path)]
    assert main(argv) == 0
    rig = load_rig(out)
    rep = json.loads(rep_path.read_text())
    assert rep["scans"] == ["neutral", "jaw_open", "smile"]
    assert any("blink_left" in p for p in rep["problems"])
    assert rep["landmark_embedding"] is None and not (tmp_path / "user.landmarks.npz").exists()
    assert Path(rep["picture"]).is_file() and rig.texture is not None
    G = torch.from_numpy(protocol.weights_for(template.names)[:3]).double()
    face = template.regions["face"]
    truth = user.to(torch.float64).evaluate(G)[:, face]
    # the capture's model frame may sit a little off the template's: compare after the rigid
    # alignment of the neutrals (Kabsch)
    a, b = rig.neutral.double()[face], user.neutral.double()[face]
    U, _, Vt = torch.linalg.svd((a - a.mean(0)).T @ (b - b.mean(0)))
    d = torch.sign(torch.linalg.det(U @ Vt))
    R = (U @ torch.diag(torch.tensor([1.0, 1.0, float(d)], dtype=torch.float64)) @ Vt).T
    t = b.mean(0) - R @ a.mean(0)
    mine = rig.to(torch.float64).evaluate(G)[:, face] @ R.T + t
    err_user = (mine - truth).norm(dim=-1).median()
    err_tmpl = (template.to(torch.float64).evaluate(G)[:, face] - truth).norm(dim=-1).median()
    print(
        f"median vertex error: user rig {float(err_user) * 1e3:.2f}, template {float(err_tmpl) * 1e3:.2f} mm"
    )
    # 6 frames per segment: the fused scans are too noisy for the bench's 1.5 mm (bench/calibrate.py)
    assert float(err_user) < 2.0e-3 and float(err_user) < 0.6 * float(err_tmpl)
    # a capture that gives too few expressions is refused, naming what is missing
    cfg.write_text(cfg.read_text().replace("min_expressions: 2", "min_expressions: 3"))
    out2 = tmp_path / "refused.npz"
    argv2 = [a if a != str(out) else str(out2) for a in argv]
    assert main(argv2) == 2 and not out2.exists()
