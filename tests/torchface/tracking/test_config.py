"""The tracker's configuration: YAML file, overrides and errors that name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from torchface.config import ConfigError
from torchface.tracking.config import DEFAULT_CONFIG, TrackConfig, load_config


def test_shipped_yaml_equals_the_defaults() -> None:
    assert load_config(DEFAULT_CONFIG) == TrackConfig()


def test_overrides_and_partial_sections(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("rigid:\n  init_icp:\n    huber_m: 0.002\nfilter:\n  window: 9\n")
    c = load_config(p, ["filter.strength=2", "detect.method=depth"])
    assert c.filter.window == 9 and c.filter.strength == 2.0 and c.detect.method == "depth"
    c2 = load_config(None, ["expression.solver.texture_regions=[mouth, brow_left]"])
    assert c2.expression.solver.texture_regions == ("mouth", "brow_left")
    # a partial section keeps its parent's defaults, not the bare IcpOptions ones
    assert (
        c.rigid.init_icp.huber_m == 0.002
        and c.rigid.init_icp.max_iterations == TrackConfig().rigid.init_icp.max_iterations
    )


@pytest.mark.parametrize(
    "override,words",
    [
        ("filter.windw=3", ["filter.windw", "window"]),
        ("rigid.icp.normals=foo", ["rigid.icp.normals", "model", "data"]),
        ("loss.max_rmse_m=-1", ["loss.max_rmse_m", "a number in (0, 1], got -1"]),
        ("rigid.max_points=abc", ["rigid.max_points", "integer"]),
        ("detect.method=yolo", ["detect.method", "haar"]),
        ("nonsense", ["KEY=VALUE"]),
        (  # issue 19: this ran forever
            "expression.solver.outer_iterations=100000000",
            ["expression.solver.outer_iterations: expected an integer in [1, 100], got 100000000"],
        ),
        (
            "filter.window=" + "[" * 100 + "]" * 100,
            ["override 'filter.window': nested deeper than 32 levels"],
        ),
        ("expression.solver.texture_regions=mouth", ["texture_regions", "expected a list"]),
        ("expression.solver.texture_regions=[mouth, 3]", ["texture_regions[1]", "string"]),
    ],
)
def test_bad_keys_and_values_name_the_key(override: str, words: list[str]) -> None:
    with pytest.raises(ConfigError) as e:
        load_config(None, [override])
    for w in words:
        assert w in str(e.value)


def _leaves(cls: type, prefix: str = "") -> list[tuple[str, object, dict]]:
    """(dotted key, annotation, field metadata) of every setting under ``cls``."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out += _leaves(tp, f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, tp, dict(f.metadata)))
    return out


def _bad_value(tp: object, meta: dict) -> object:
    import typing

    rng = meta.get("range")
    if tp in (int, float) and rng is not None:
        return rng.hi * 10 + 1 if rng.hi > 0 else rng.lo - 1
    if typing.get_origin(tp) is typing.Literal:
        return "nonsense"
    if tp is bool:
        return "maybe"
    if typing.get_origin(tp) in (tuple, list):
        return [[1]]
    if typing.get_origin(tp) is dict:
        return {"jawOpen": 2.0}
    raise AssertionError(f"no bad value for {tp}")


LEAVES = _leaves(TrackConfig)


@pytest.mark.parametrize(("key", "tp", "meta"), LEAVES, ids=[k for k, _, _ in LEAVES])
def test_every_setting_refuses_a_bad_value_naming_its_key(key: str, tp: object, meta: dict) -> None:
    bad = _bad_value(tp, meta)
    with pytest.raises(ConfigError) as e:
        load_config(None, {key: bad})
    assert str(e.value).startswith(key), (key, bad, str(e.value))
