"""The capture protocol: configs/capture.yaml loads, bad files name the key, weights map to rigs."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from torchface.calibration.protocol import DEFAULT_PROTOCOL, ProtocolError, load_protocol, protocol_from_dict
from torchface.models.names import ARKIT52


def small(**top: object) -> dict:
    d = {
        "countdown_s": 1.0,
        "expressions": [
            {"name": "neutral", "instruction": "relax", "hold_s": 2.0},
            {"name": "jaw_open", "instruction": "open", "weights": {"jawOpen": 1.0}, "hold_s": 1.5},
            {"name": "puff", "instruction": "puff", "weights": {"cheekPuff": 0.8}, "hold_s": 1.0},
        ],
    }
    d.update(top)
    return d


def test_default_protocol_covers_the_face() -> None:
    p = load_protocol()
    assert p.source == str(DEFAULT_PROTOCOL)
    assert 18 <= len(p) <= 26
    assert p.expressions[0].name == "neutral" and not p.expressions[0].weights
    used = {k for e in p.expressions for k in e.weights}
    assert used <= set(ARKIT52)
    for family in ("jawOpen", "mouthSmile", "mouthFrown", "mouthPucker", "mouthFunnel", "eyeBlinkLeft",
                   "eyeBlinkRight", "browInnerUp", "browDown", "cheekPuff", "mouthRoll", "noseSneer",
                   "mouthLeft", "mouthRight"):  # fmt: skip
        assert any(k.startswith(family) for k in used), family
    assert all(e.instruction and e.hold_s > 0 for e in p.expressions)
    assert p.countdown_s > 0 and p.head_turn.yaw_deg >= 15


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (lambda d: d.update(colour=1), "colour"),
        (lambda d: d["expressions"][1].update(hold=2), "expressions[1].hold: unknown key"),
        (lambda d: d["expressions"][1]["weights"].update(jawOpenWide=1.0), "weights.jawOpenWide"),
        (lambda d: d["expressions"][1]["weights"].update(jawOpen=1.5), "weights.jawOpen"),
        (lambda d: d["expressions"].reverse(), "must be 'neutral'"),
        (lambda d: d["expressions"][2].update(name="jaw_open"), "appears twice"),
        (lambda d: d.update(head_turn={"yaw": 3}), "head_turn.yaw"),
        (lambda d: d["expressions"][2].pop("instruction"), "expressions[2].instruction: missing"),
        (lambda d: d.update(countdown_s="soon"), "countdown_s"),
    ],
    ids=[
        "top",
        "expr-key",
        "arkit-name",
        "range",
        "neutral-first",
        "duplicate",
        "turn-key",
        "missing",
        "type",
    ],
)
def test_bad_protocol_names_the_key(edit, named: str, tmp_path) -> None:
    d = small()
    edit(d)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    assert named in str(e.value) and str(path) in str(e.value)


def test_unreadable_file(tmp_path) -> None:
    with pytest.raises(ProtocolError, match="cannot read"):
        load_protocol(tmp_path / "absent.yaml")


def test_weights_for_against_a_loop() -> None:
    p = protocol_from_dict(small())
    names = ["jawOpen", "cheekPuff_L", "cheekPuff_R", "cheekRaiser_L", "EyeBlinkLeft"]
    W = p.weights_for(names)
    ref = np.zeros((3, len(names)))
    for i, e in enumerate(p.expressions):  # naive: by hand from the name rules
        ref[i, 0] = e.weights.get("jawOpen", 0.0)
        ref[i, 1] = ref[i, 2] = e.weights.get("cheekPuff", 0.0)
        ref[i, 4] = e.weights.get("eyeBlinkLeft", 0.0)
    np.testing.assert_array_equal(W, ref)
    assert W[2, 1] == pytest.approx(0.8)
    # ARKit-named rig: the same matrix as the ARKit weights
    np.testing.assert_array_equal(p.weights_for(ARKIT52), p.arkit_weights())


def test_schedule_and_assignment() -> None:
    p = protocol_from_dict(small())
    s = p.schedule()
    assert [(x.name, x.start_s, x.end_s) for x in s] == [
        ("neutral", 1.0, 3.0), ("jaw_open", 4.0, 5.5), ("puff", 6.5, 7.5)
    ]  # fmt: skip
    assert p.duration_s == pytest.approx(7.5)
    t = np.array([0.0, 0.99, 1.0, 2.99, 3.0, 4.2, 5.6, 6.5, 7.49, 7.5, 9.0])
    assert p.assign(t) == [
        None,
        None,
        "neutral",
        "neutral",
        None,
        "jaw_open",
        None,
        "puff",
        "puff",
        None,
        None,
    ]


def test_text_is_stripped_and_empty_weights_are_none() -> None:
    from torchface.calibration.protocol import protocol_from_dict as from_dict

    p = from_dict(
        {"expressions": [{"name": " neutral ", "instruction": "Relax.\n", "weights": None, "hold_s": 2.0}]},
        source="t.yaml",
    )
    assert p.expressions[0].name == "neutral"
    assert p.expressions[0].instruction == "Relax."
    assert p.expressions[0].weights == {}


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (
            lambda d: d["expressions"][0].update(name="x" * 5000),
            "the first expression must be 'neutral', got 'xxx",
        ),
        (lambda d: d["expressions"][1].update(name="a b" * 3000), "use letters, digits, '_' and '-' only"),
        (lambda d: d["expressions"][1]["weights"].update({"y" * 5000: 1.0}), "not an ARKit blendshape name"),
        (lambda d: [e.update(name="n" * 3000) for e in d["expressions"][1:3]], "appears twice"),
        (lambda d: d["expressions"][1].update(hold_s=list(range(10_000))), "expected a number in (0, 600]"),
    ],
    ids=["neutral-first", "characters", "arkit-name", "duplicate", "range"],
)
def test_a_long_bad_value_gives_a_short_message(edit, named: str, tmp_path) -> None:
    d = small()
    edit(d)
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump(d))
    with pytest.raises(ProtocolError) as e:
        load_protocol(path)
    assert named in str(e.value) and len(str(e.value)) < len(str(path)) + 200, str(e.value)
