"""``torchface-track export``: CSV / GLB / USD / VMC from a tracking result, each read back by its
real consumer (our corpus loader, the Khronos glTF validator and pygltflib, pxr, a python-osc
server), lost frames held, retargeting with a report."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._faces import head_pose
from tests._shared import shared_data
from torchface.io.table import write_weights_table
from torchface.models import open_rig
from torchface.models.rig import Rig, save_rig
from torchface.sensors.tum import matrix_to_quat_xyzw, quat_xyzw_to_matrix
from track.export import ExportConfig, ExportError, hold_lost, run
from track.result import load_result

# OpenCV camera axes (y down, z forward) -> glTF/USD camera axes (y up, looking along -z)
C_CAMERA = np.diag([1.0, -1.0, -1.0])
LOST = (0, 4, 5)  # lost frames: one before the first tracked frame, two in the middle
T = 9


def small_arkit_rig() -> Rig:
    """The default rig cut down to its first 400 vertices' triangles (all 52 ARKit shapes, UVs,
    texture): the real shapes and names, a file small enough to validate quickly."""
    rig = open_rig("default")
    tris = rig.triangles
    keep_t = (tris < 400).all(dim=1)
    return Rig(
        neutral=rig.neutral[:400].clone(),
        deltas=rig.deltas[:, :400].clone(),
        triangles=tris[keep_t].clone(),
        names=rig.names,
        regions={k: v[:400].clone() for k, v in rig.regions.items()},
        uvs=None if rig.uvs is None else rig.uvs[:400].clone(),
        texture=None if rig.texture is None else rig.texture[:64, :64].clone(),
        meta={"name": "default-cut"},
    )


def write_result(out: Path, names: tuple[str, ...], seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tracking result folder in batch's layout (poses.txt, weights_rig.csv, diagnostics.json)
    with varied weights and head poses; frames in ``LOST`` have no pose. Returns the (T, 4, 4)
    poses and (T, m) weights written (NaN where lost)."""
    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    times = 100.0 + np.arange(T) / 30.0
    W = np.round(rng.uniform(0, 1, (T, len(names))), 6)
    P = np.zeros((T, 4, 4))
    for k in range(T):
        pose = head_pose(25 * math.sin(k / 3), 10 * math.cos(k / 2), 5.0 * k, (0.02 * k, -0.01, 0.7))
        P[k, :3, :3] = pose.rotation.numpy()
        P[k, :3, 3] = pose.translation.numpy()
        P[k, 3, 3] = 1
    posed = [k for k in range(T) if k not in LOST]
    q = matrix_to_quat_xyzw(P[:, :3, :3])
    lines = [f"{times[k]:.6f} " + " ".join(f"{v:.9f}" for v in (*P[k, :3, 3], *q[k])) for k in posed]
    (out / "poses.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(lines) + "\n")
    write_weights_table(out / "weights_rig.csv", times[posed], W[posed], names)
    per_frame = [
        {"index": k, "timestamp": float(times[k]), "status": "lost" if k in LOST else "tracking"}
        for k in range(T)
    ]
    diag = {"format": "torchface-track-diagnostics", "frames": T, "per_frame": per_frame}
    (out / "diagnostics.json").write_text(json.dumps(diag))
    # what load_result gives back (poses rounded to 9 decimals through the quaternion)
    P[:, :3, :3] = quat_xyzw_to_matrix(np.round(q, 9))
    P[:, :3, 3] = np.round(P[:, :3, 3], 9)
    P[list(LOST)] = np.nan
    W[list(LOST)] = np.nan
    return P, W


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("export")
    rig = small_arkit_rig()
    rig_path = save_rig(rig, root / "rig.npz")
    P, W = write_result(root / "result", rig.names)
    return {"root": root, "rig": rig, "rig_path": str(rig_path), "result": root / "result", "P": P, "W": W}


def held(a: np.ndarray) -> np.ndarray:
    """Reference for the hold rule, by a plain loop: frame k takes the last tracked frame <= k,
    or the first tracked frame before any."""
    first = next(k for k in range(T) if k not in LOST)
    out, last = a.copy(), first
    for k in range(T):
        if k not in LOST:
            last = k
        out[k] = a[last]
    return out


def cfg(setup: dict, fmt: str, out: str, **kw) -> ExportConfig:
    return ExportConfig(result=setup["result"], rig=setup["rig_path"], format=fmt, out=out, **kw)


def test_hold_lost_matches_a_loop(setup: dict) -> None:
    r = load_result(setup["result"])
    (w, p), held_frames = hold_lost(r.has_pose, r.weights, r.cam_from_head)
    assert held_frames == list(LOST)
    np.testing.assert_allclose(w, held(setup["W"]), atol=1e-9)
    np.testing.assert_allclose(p, held(setup["P"]), atol=1e-9)
    with pytest.raises(ExportError, match="no tracked frame"):
        hold_lost(np.zeros(3, bool), np.zeros((3, 2)))


# -------------------------------------------------------------------------------------------- CSV
def test_csv_reads_back_through_the_corpus_loader(setup: dict) -> None:
    from torchface.io.livelink import read_livelink_csv
    from torchface.models.names import ARKIT52
    from train.corpus import load_take

    out = setup["root"] / "take.csv"
    res = run(cfg(setup, "csv", str(out), report=setup["root"] / "csv.json"))
    assert res.held == list(LOST) and res.frames == T
    take = load_take(out, names=setup["rig"].names, fps=30.0)  # the rig is ARKit-named
    assert take.frames == T and not take.skipped and take.missing == ()
    np.testing.assert_allclose(take.segments[0], held(setup["W"]), atol=1e-6)
    raw = read_livelink_csv(out)
    assert raw.timecode_fps == 60 and raw.start_s == pytest.approx(100.0, abs=1e-3)
    # head rotation: the app's rotator angles of the pose (radians); eyes from the gaze shapes
    from torchface.io.livelink import LIVELINK_EXTRA, eye_yaw_pitch_roll, head_rotation

    angles = np.stack([raw.extra["HeadYaw"], raw.extra["HeadPitch"], raw.extra["HeadRoll"]], axis=1)
    np.testing.assert_allclose(head_rotation(angles), held(setup["P"])[:, :3, :3], atol=1e-6)
    eyes = np.stack([raw.extra[n] for n in LIVELINK_EXTRA[3:]], axis=1)
    np.testing.assert_allclose(eyes, eye_yaw_pitch_roll(raw.weights), atol=1e-9)
    assert list(raw.names) == list(ARKIT52)
    report = json.loads((setup["root"] / "csv.json").read_text())
    assert report["held_frames"] == list(LOST) and report["lost_frames"] == "hold"


def test_a_head_facing_the_camera_has_identity_rotation() -> None:
    from track.export import head_trs

    pose = head_pose(0.0, 0.0, 0.0, (0.1, 0.0, 0.75))
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = pose.rotation.numpy(), pose.translation.numpy()
    tr, q = head_trs(P[None])
    np.testing.assert_allclose(tr[0], [0.1, 0.0, -0.75], atol=1e-12)
    np.testing.assert_allclose(np.abs(q[0]), [0, 0, 0, 1], atol=1e-12)


def test_head_yaw_sign_is_the_apps(setup: dict) -> None:
    from track.export import head_euler

    P = np.eye(4)[None].repeat(2, 0)
    for k, yaw in enumerate((0.0, 20.0)):
        pose = head_pose(yaw, 0.0, 0.0)  # turned toward the subject's own left
        P[k, :3, :3] = pose.rotation.numpy()
    e = head_euler(P)
    # the app's yaw is positive toward the subject's right
    np.testing.assert_allclose(e["HeadYaw"], [0.0, -math.radians(20.0)], atol=1e-9)
    np.testing.assert_allclose(e["HeadPitch"], 0.0, atol=1e-9)


def test_csv_header_is_live_link_faces(setup: dict) -> None:
    takes = sorted(shared_data("arkit-takes").glob("*.csv"))
    out = setup["root"] / "layout.csv"
    run(cfg(setup, "csv", str(out)))
    ours = out.read_text().splitlines()
    for t in takes:
        with open(t, encoding="utf-8-sig") as f:
            assert ours[0] == f.readline().rstrip("\r\n"), t
    first = ours[1].split(",")
    assert first[1] == "61" and len(first) == 63


# -------------------------------------------------------------------------------------------- GLB
def validator_script() -> tuple[str, Path]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("the glTF validator needs Node.js (node not on PATH)")
    cache = Path(os.environ.get("TORCHFACE_CACHE_DIR") or Path.home() / ".cache" / "torchface")
    pkg = cache / "node" / "node_modules" / "gltf-validator"
    if not (pkg / "package.json").is_file():
        pytest.skip(
            f"gltf-validator is not installed in {pkg.parent}: "
            f"npm install --prefix {cache / 'node'} gltf-validator (scripts/setup.sh --dev does it)"
        )
    return node, pkg


def validate_glb(path: Path) -> dict:
    node, pkg = validator_script()
    js = (
        "const v = require(process.argv[1]); const fs = require('fs');"
        "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[2])), {maxIssues: 100})"
        ".then(r => console.log(JSON.stringify(r)), e => { console.error(String(e)); process.exit(3); });"
    )
    p = subprocess.run([node, "-e", js, str(pkg), str(path)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def sample_glb(path: Path, time_index: int) -> np.ndarray:
    """Vertices of the GLB's mesh at keyframe ``time_index``, in the scene frame, computed with
    pygltflib (an independent reader): morph targets blended, then the head node's TRS."""
    from scipy.spatial.transform import Rotation

    pygltflib = pytest.importorskip("pygltflib", reason="the independent glTF reader is a dev dependency")
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def acc(i: int) -> np.ndarray:
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        n = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "VEC2": 2}[a.type]
        dt = {5126: np.float32, 5125: np.uint32}[a.componentType]
        off = (v.byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(blob, dtype=dt, count=a.count * n, offset=off).reshape(a.count, n).squeeze()

    prim = g.meshes[0].primitives[0]
    base = acc(prim.attributes.POSITION).astype(np.float64)
    deltas = np.stack([acc(t["POSITION"] if isinstance(t, dict) else t.POSITION) for t in prim.targets])
    anim = g.animations[0]
    by_path = {ch.target.path: anim.samplers[ch.sampler] for ch in anim.channels}
    m = len(prim.targets)
    w = acc(by_path["weights"].output).reshape(-1, m)[time_index].astype(np.float64)
    t = acc(by_path["translation"].output)[time_index].astype(np.float64)
    q = acc(by_path["rotation"].output)[time_index].astype(np.float64)
    v = base + np.einsum("k,kvc->vc", w, deltas)
    head = [n for n in g.nodes if n.name == "head"][0]
    assert head.children == [1] and g.nodes[1].mesh == 0
    return v @ Rotation.from_quat(q).as_matrix().T + t


def test_glb_is_valid_and_animates_the_tracked_mesh(setup: dict) -> None:
    from torchface.io.gltf import read_glb_summary

    out = setup["root"] / "take.glb"
    run(cfg(setup, "glb", str(out)))
    report = validate_glb(out)
    issues = report["issues"]
    assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0]
    s = read_glb_summary(out)
    assert s["target_names"] == list(setup["rig"].names) and s["frames"] == T and s["has_texture"]
    assert ("face", "weights") in s["animation_paths"] and ("head", "rotation") in s["animation_paths"]
    rig, W, P = setup["rig"], held(setup["W"]), held(setup["P"])
    for k in (0, 3, 5, 8):
        mesh = rig.evaluate(torch.tensor(W[k])).double().numpy()  # (V, 3) model frame
        cam = mesh @ P[k, :3, :3].T + P[k, :3, 3]  # the tracked mesh in the OpenCV camera frame
        np.testing.assert_allclose(sample_glb(out, k), cam @ C_CAMERA.T, atol=2e-6)


# -------------------------------------------------------------------------------------------- USD
def test_usd_gives_back_weights_and_pose_at_each_sample(setup: dict) -> None:
    pytest.importorskip("pxr", reason="USD export needs the 'usd' extra (usd-core)")
    from scipy.spatial.transform import Rotation

    from torchface.io.usd import read_usd_animation

    out = setup["root"] / "take.usdc"
    run(cfg(setup, "usd", str(out)))
    take = read_usd_animation(out)
    assert take.fps == pytest.approx(30.0, rel=1e-6)
    np.testing.assert_allclose(take.time_codes, np.arange(T), atol=1e-6)
    np.testing.assert_allclose(take.weights, held(setup["W"]), atol=1e-6)
    P = held(setup["P"])
    # the head joint: C @ cam_from_head (the tracking camera with USD's camera axes)
    np.testing.assert_allclose(take.translations, P[:, :3, 3] @ C_CAMERA.T, atol=1e-6)
    R = Rotation.from_quat(take.rotations_xyzw).as_matrix()
    np.testing.assert_allclose(R, np.einsum("ij,tjk->tik", C_CAMERA, P[:, :3, :3]), atol=1e-6)


# -------------------------------------------------------------------------------------------- VMC
def test_vmc_replay_sends_every_frame(setup: dict) -> None:
    pytest.importorskip("pythonosc", reason="VMC needs the 'stream' extra (python-osc)")
    from pythonosc.dispatcher import Dispatcher
    from pythonosc.osc_server import BlockingOSCUDPServer

    got: list[tuple] = []
    d = Dispatcher()
    d.set_default_handler(lambda addr, *args: got.append((addr, args)))
    server = BlockingOSCUDPServer(("127.0.0.1", 0), d)
    th = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    th.start()
    try:
        port = server.server_address[1]
        res = run(cfg(setup, "vmc", f"127.0.0.1:{port}", vmc_names="rig"))
        deadline = 100
        while sum(a == "/VMC/Ext/Blend/Apply" for a, _ in got) < T and deadline:
            threading.Event().wait(0.05)
            deadline -= 1
    finally:
        server.shutdown()
        server.server_close()
    assert res.frames == T
    applies = [i for i, (a, _) in enumerate(got) if a == "/VMC/Ext/Blend/Apply"]
    assert len(applies) == T
    W = held(setup["W"])
    starts = [0] + [i + 1 for i in applies[:-1]]
    for k, (s, e) in enumerate(zip(starts, applies)):
        vals = {args[0]: args[1] for a, args in got[s:e] if a == "/VMC/Ext/Blend/Val"}
        np.testing.assert_allclose([vals[n] for n in setup["rig"].names], W[k], atol=1e-6)


# --------------------------------------------------------------------------------- retarget + CLI
def test_retarget_onto_a_rig_with_other_names(setup: dict, capsys: pytest.CaptureFixture[str]) -> None:
    from torchface.io.gltf import read_accessor, read_glb
    from track.cli import main

    src = setup["rig"]
    # an ICT-style target: _L/_R names, a split browInnerUp, one shape no ARKit name reaches
    names = ("eyeBlink_L", "eyeBlink_R", "jawOpen", "browInnerUp_L", "browInnerUp_R", "cheekRaiser_L")
    target = replace(
        src,
        names=names,
        deltas=torch.stack([src.deltas[src.index(n)] if n in src.names else src.deltas[0] for n in names]),
        meta={"name": "ict-like"},
    )
    tpath = save_rig(target, setup["root"] / "ict_like.npz")
    out, rep = setup["root"] / "retarget.glb", setup["root"] / "retarget.json"
    code = main(["export", "--result", str(setup["result"]), "--rig", setup["rig_path"], "--format", "glb",
                 "--out", str(out), "--target-rig", str(tpath), "--report", str(rep)])  # fmt: skip
    assert code == 0
    printed = capsys.readouterr().out
    assert "cheekRaiser_L" in printed and "unmatched source shapes" in printed
    report = json.loads(rep.read_text())["retarget"]
    assert report["missing_target"] == ["cheekRaiser_L"]
    assert "mouthSmileLeft" in report["unmatched_source"] and "browInnerUp" not in report["unmatched_source"]
    doc, blob = read_glb(out)
    ch = [c for c in doc["animations"][0]["channels"] if c["target"]["path"] == "weights"][0]
    w = read_accessor(doc, blob, doc["animations"][0]["samplers"][ch["sampler"]]["output"]).reshape(T, -1)
    W = held(setup["W"])
    col = {n: W[:, src.index(n)] for n in ("eyeBlinkLeft", "eyeBlinkRight", "jawOpen", "browInnerUp")}
    expect = np.stack([col["eyeBlinkLeft"], col["eyeBlinkRight"], col["jawOpen"], col["browInnerUp"],
                       col["browInnerUp"], np.zeros(T)], axis=1)  # fmt: skip
    np.testing.assert_allclose(w, expect, atol=1e-6)


def test_cli_errors_are_one_line(setup: dict, capsys: pytest.CaptureFixture[str]) -> None:
    from track.cli import main

    other = save_rig(replace(setup["rig"], names=tuple(f"s{k}" for k in range(52))), setup["root"] / "o.npz")
    code = main(["export", "--result", str(setup["result"]), "--rig", str(other), "--format", "csv",
                 "--out", str(setup["root"] / "x.csv")])  # fmt: skip
    assert code == 2 and "shapes differ from the result" in capsys.readouterr().err
    code = main(["export", "--result", str(setup["root"] / "nope"), "--rig", "default", "--format", "csv",
                 "--out", str(setup["root"] / "x.csv")])  # fmt: skip
    assert code == 2 and "no such tracking result folder" in capsys.readouterr().err
    code = main(["export", "--result", str(setup["result"]), "--rig", setup["rig_path"], "--format", "glb",
                 "--out", str(setup["root"] / "x.gltf")])  # fmt: skip
    assert code == 2 and "must end in .glb" in capsys.readouterr().err
    assert not (setup["root"] / "x.csv").exists()


# ---------------------------------------------------------------------------- a real tracked take
@pytest.fixture(scope="module")
def tracked(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A result written by ``track.batch.run`` on rendered frames (one lost frame: no depth)."""
    from torchface.render.offscreen import import_pyrender

    try:
        import_pyrender()
    except ImportError as e:
        pytest.skip(f"rendering needs the 'render' extra: {e}")
    from tests._faces import make_face_rig, render_frames
    from torchface.sensors.tum import TumWriter
    from torchface.tracking.config import load_config
    from track.batch import BatchConfig
    from track.batch import run as track

    root = tmp_path_factory.mktemp("tracked")
    rig = make_face_rig()
    rig_path = save_rig(rig, root / "face.npz")
    frames = render_frames(rig, [head_pose(8 * math.sin(i / 3), 0.0, 0.0) for i in range(6)], wall_m=None)
    with TumWriter(root / "rec", frames[0].intrinsics) as w:
        for i, f in enumerate(frames):
            w.write(replace(f, depth=np.zeros_like(f.depth)) if i == 3 else f, timestamp=10.0 + f.timestamp)
    track(BatchConfig(source=f"tum:{root / 'rec'}", rig=str(rig_path), out=root / "out",
                      track=load_config(None, ["expression.fit=false"])))  # fmt: skip
    return root / "out", rig_path


@pytest.mark.parametrize("fmt", ["csv", "glb", "usda"])
def test_exports_of_a_real_tracked_take(tracked: tuple[Path, Path], tmp_path: Path, fmt: str) -> None:
    from track.cli import main

    result, rig_path = tracked
    r = load_result(result)
    assert "lost" in r.status
    out = tmp_path / f"take.{fmt}"
    rep = tmp_path / "report.json"
    code = main(["export", "--result", str(result), "--rig", str(rig_path), "--format", fmt[:3],
                 "--out", str(out), "--report", str(rep)])  # fmt: skip
    assert code == 0 and out.is_file()
    report = json.loads(rep.read_text())
    assert report["held_frames"] == [k for k, s in enumerate(r.status) if s == "lost"]
    (w, p), _ = hold_lost(r.has_pose, r.weights, r.cam_from_head)
    if fmt == "csv":
        from train.corpus import load_take

        take = load_take(out, names=r.names, fps=r.fps)
        np.testing.assert_allclose(take.segments[0], w, atol=1e-6)
    elif fmt == "glb":
        assert validate_glb(out)["issues"]["numErrors"] == 0
        rig = open_rig(str(rig_path))
        for k in range(r.frames):
            cam = rig.evaluate(torch.tensor(w[k])).double().numpy() @ p[k, :3, :3].T + p[k, :3, 3]
            np.testing.assert_allclose(sample_glb(out, k), cam @ C_CAMERA.T, atol=2e-6)
    else:
        from torchface.io.usd import read_usd_animation

        usd = read_usd_animation(out)
        np.testing.assert_allclose(usd.weights, w, atol=1e-6)
        np.testing.assert_allclose(usd.translations, p[:, :3, 3] @ C_CAMERA.T, atol=1e-6)


def test_the_result_records_its_rig_and_refuses_another(
    tracked: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A rig of the same shape names but another face (the template instead of a user's rig) is
    refused, by the command line in one line saying what to do; the tracked rig loaded in
    another dtype is the same rig; ``--target-rig`` still exports onto another rig."""
    from track.cli import main
    from track.rig_record import rig_identity

    result, rig_path = tracked
    rig = open_rig(str(rig_path))
    recorded = load_result(result).meta["rig_identity"]
    assert recorded == rig_identity(rig) == rig_identity(rig.to(torch.float64))
    assert recorded["vertices"] == rig.num_vertices and recorded["shapes"] == rig.num_shapes
    other = save_rig(replace(rig, neutral=rig.neutral * 1.05), tmp_path / "other.npz")
    with pytest.raises(ExportError, match=r"not the rig .* was tracked with.*sha256.*--target-rig"):
        run(ExportConfig(result=result, rig=str(other), format="csv", out=str(tmp_path / "x.csv")))
    code = main(["export", "--result", str(result), "--rig", str(other), "--format", "csv",
                 "--out", str(tmp_path / "x.csv")])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and "was tracked with" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "x.csv").exists()
    ok = run(ExportConfig(result=result, rig=str(rig_path), format="csv", out=str(tmp_path / "y.csv"),
                          target_rig=str(other)))  # fmt: skip
    assert ok.report["rig_checked"] is True and ok.report["retarget"]["exact"] == rig.num_shapes


def test_a_result_without_a_rig_record_exports_with_a_warning(setup: dict, caplog) -> None:
    import logging

    with caplog.at_level(logging.WARNING, logger="track.rig_record"):
        res = run(cfg(setup, "csv", str(setup["root"] / "old.csv")))
    assert res.report["rig_checked"] is False
    assert "does not record its rig" in caplog.text


def test_vmc_realtime_replay_keeps_the_takes_pace(setup: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """--realtime waits until each frame's time since the first (a fake clock: no wall time)."""
    import track.export as export

    class Clock:
        now = 0.0

        @staticmethod
        def monotonic() -> float:
            return Clock.now

        @staticmethod
        def sleep(s: float) -> None:
            Clock.now += s

    monkeypatch.setattr(export, "time", Clock)
    sent: list[tuple[int, float]] = []
    run(
        cfg(setup, "vmc", "127.0.0.1:9", realtime=True),
        progress=lambda done, total: sent.append((done, Clock.now)),
    )
    assert [d for d, _ in sent] == list(range(1, T + 1))
    np.testing.assert_allclose([t for _, t in sent], np.arange(T) / 30.0, atol=1e-6)


# ------------------------------------------------------------------------------------ Live Link
class FakeClock:
    """Replaces export's ``time``: sleeping advances the clock, no wall time passes."""

    def __init__(self) -> None:
        self.now = 0.0

    def monotonic(self) -> float:
        return self.now

    def sleep(self, s: float) -> None:
        self.now += s


def test_livelink_replay_matches_the_csv_export(setup: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every packet, decoded by decoders that share nothing with the sender, carries the CSV
    export's row of the same frame (the 61 values by name, its timecode as the frame time), sent
    at the take's pace (a fake clock)."""
    import track.export as export
    from tests._livelink import EAR_FACE_BLEND_SHAPE, Receiver, decode_pylivelinkface, decode_unreal
    from torchface.io.livelink import parse_timecode

    clock = FakeClock()
    monkeypatch.setattr(export, "time", clock)
    csv_path = setup["root"] / "replay.csv"
    run(cfg(setup, "csv", str(csv_path)))
    rx = Receiver()
    sent_at: list[float] = []
    try:
        res = run(
            cfg(setup, "livelink", f"127.0.0.1:{rx.port}", subject="Replay"),
            progress=lambda done, total: sent_at.append(clock.now),
        )
        data = rx.drain(T, timeout_s=2.0)
    finally:
        rx.close()
    assert res.frames == T and len(data) == T and res.report["frames_sent"] == T
    np.testing.assert_allclose(sent_at, np.arange(T) / 30.0, atol=1e-9)
    rows = csv_path.read_text().splitlines()
    header = rows[0].split(",")
    decoders = [decode_unreal]
    if importlib.util.find_spec("pylivelinkface") is not None:
        decoders.append(decode_pylivelinkface)
    for decode in decoders:
        for k, d in enumerate(data):
            p = decode(d)
            assert (p.version, p.subject) == (6, "Replay") and list(p.values) == EAR_FACE_BLEND_SHAPE
            cells = rows[k + 1].split(",")
            h, m, s, f = parse_timecode(cells[0])
            assert p.frame + p.sub_frame == pytest.approx(((h * 60 + m) * 60 + s) * 60 + f, abs=1.1e-3)
            row = dict(zip(header[2:], map(float, cells[2:])))
            np.testing.assert_allclose([p.values[n] for n in EAR_FACE_BLEND_SHAPE],
                                       [row[n] for n in EAR_FACE_BLEND_SHAPE], atol=2e-6)  # fmt: skip


@pytest.mark.parametrize("fmt", ["vmc", "livelink"])
def test_a_refused_replay_is_an_error(setup: dict, fmt: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import track.export as export
    from torchface.stream.net import DestinationError

    if fmt == "vmc":
        pytest.importorskip("pythonosc", reason="VMC needs the 'stream' extra (python-osc)")
    monkeypatch.setattr(export, "time", FakeClock())
    with pytest.raises(ExportError, match=rf"refused {T} of {T} frames"):
        run(cfg(setup, fmt, "255.255.255.255:9"))  # broadcast without SO_BROADCAST: EACCES
    with pytest.raises(DestinationError, match="--out '127.0.0.1:3_9'"):  # before reading the result
        run(replace(cfg(setup, fmt, "127.0.0.1:3_9"), result=setup["root"] / "no-such-result"))


# ------------------------------------------------------------------------------- incomplete results
def test_an_incomplete_result_is_refused_unless_allowed(setup: dict) -> None:
    from torchface.tracking.config import TrackConfig
    from torchface.tracking.tracker import FrameResult
    from track.outputs import ResultWriter

    folder = setup["root"] / "killed"
    names = list(setup["rig"].names)
    w = ResultWriter(folder, names, "tum:x", setup["rig_path"], None, TrackConfig())
    for k in range(3):  # a run killed after three frames: never finished
        pose = head_pose(5.0 * k)
        w.write(FrameResult(index=k, timestamp=10.0 + k / 30, status="tracking", cam_from_head=pose,
                            cam_from_head_raw=pose, weights=torch.full((len(names),), 0.1 * k),
                            rmse_m=0.001, inlier_ratio=0.9, iterations=2, converged=True))  # fmt: skip
    w.close()
    out = setup["root"] / "killed.csv"
    c = ExportConfig(result=folder, rig=setup["rig_path"], format="csv", out=str(out))
    with pytest.raises(ExportError, match=r"killed: an incomplete result.*3 frame\(s\).*--allow-incomplete"):
        run(c)
    assert not out.exists()
    res = run(replace(c, allow_incomplete=True, report=setup["root"] / "killed.json"))
    assert res.frames == 3 and res.report["complete"] is False
    from torchface.io.livelink import read_livelink_csv

    assert len(read_livelink_csv(out)) == 3


def test_the_trackers_weights_csv_and_exports_csv_are_one_file(setup: dict) -> None:
    # the same frames, written by the tracker's ResultWriter and by export --format csv: frames
    # lost before the first lock and in the middle, full-precision weights and poses
    from torchface.io.livelink import read_livelink_csv
    from torchface.tracking.config import TrackConfig
    from torchface.tracking.tracker import FrameResult
    from track.outputs import ResultWriter

    folder = setup["root"] / "both"
    names = list(setup["rig"].names)
    rng = np.random.default_rng(5)
    lost = {0, 1, 4, 5}
    w = ResultWriter(folder, names, "tum:x", setup["rig_path"], None, TrackConfig())
    for k in range(9):
        pose = None if k in lost else head_pose(8.0 * k - 20, 3.0 * k, -2.0 * k)
        weights = None if k in lost else torch.from_numpy(rng.uniform(0, 1, len(names)))
        w.write(FrameResult(index=k, timestamp=3600.5 + k / 30, status="lost" if k in lost else "tracking",
                            cam_from_head=pose, cam_from_head_raw=pose, weights=weights, rmse_m=0.001,
                            inlier_ratio=0.9, iterations=2, converged=k not in lost))  # fmt: skip
    outputs = w.finish(fps=30.0, wall_s=1.0)
    exported = setup["root"] / "both.csv"
    run(ExportConfig(result=folder, rig=setup["rig_path"], format="csv", out=str(exported)))
    assert outputs.weights.read_bytes() == exported.read_bytes()
    take = read_livelink_csv(outputs.weights)
    assert len(take) == 9  # a row a frame, as the app writes at its frame rate
    # lost frames hold the last tracked values (the first tracked frame's before it)
    np.testing.assert_array_equal(take.weights[0], take.weights[2])
    np.testing.assert_array_equal(take.weights[1], take.weights[2])
    np.testing.assert_array_equal(take.weights[4], take.weights[3])
    np.testing.assert_array_equal(take.weights[5], take.weights[3])
    assert not np.array_equal(take.weights[6], take.weights[3])
    assert np.ptp(take.extra["HeadYaw"]) > 0.5 and np.ptp(take.extra["LeftEyeYaw"]) > 0.1
