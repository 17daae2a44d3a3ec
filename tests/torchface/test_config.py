"""torchface.config: dataclasses filled from YAML by annotation, dotted overrides, errors naming the key."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest
import yaml

from torchface.config import ConfigError, apply_overrides, as_dict, fill, load, parse_override, read_yaml
from torchface.errors import TorchfaceError


@dataclass(frozen=True)
class Leaf:
    flag: bool = False
    count: int = 1
    scale: float = 1.0
    label: str = "a"
    note: str | None = None
    mode: Literal["fast", "slow"] = "fast"
    names: tuple[str, ...] = ("x",)
    size: tuple[int, int] = (2, 3)
    levels: list[float] = field(default_factory=lambda: [1.0])
    gains: dict[str, float] = field(default_factory=dict)
    where: Path = Path("out")
    maybe: Path | None = None
    which: str | list[str] = "auto"
    anything: Any = None

    def __post_init__(self) -> None:
        if self.count < 0:
            raise TorchfaceError(f"count: expected >= 0, got {self.count}")


@dataclass(frozen=True)
class Item:
    name: str
    weight: float = 1.0


@dataclass(frozen=True)
class Top:
    title: str = "t"
    # a factory whose instance differs from Leaf(): a partial section keeps count=7
    leaf: Leaf = field(default_factory=lambda: Leaf(count=7))
    items: list[Item] = field(default_factory=list)
    extra: Leaf | None = None


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("flag", True, True),
        ("count", 4, 4),
        ("scale", 2, 2.0),  # an int where a float is expected is converted
        ("scale", 0.25, 0.25),
        ("label", "b", "b"),
        ("note", None, None),
        ("note", "n", "n"),
        ("mode", "slow", "slow"),
        ("names", ["p", "q"], ("p", "q")),
        ("size", [4, 5], (4, 5)),
        ("levels", [3, 1.5], [3.0, 1.5]),
        ("gains", {"jaw": 1, 2: 0.5}, {"jaw": 1.0, "2": 0.5}),
        ("where", "a/b.json", Path("a/b.json")),
        ("maybe", None, None),
        ("maybe", "m.npz", Path("m.npz")),
        ("which", "auto", "auto"),
        ("which", ["t1", "t2"], ["t1", "t2"]),
        ("anything", {"free": [1]}, {"free": [1]}),
    ],
)
def test_each_type_is_accepted(key: str, value: Any, expected: Any) -> None:
    got = getattr(fill(Top, {"leaf": {key: value}}).leaf, key)
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize(
    ("key", "value", "words"),
    [
        ("flag", 1, "true or false"),
        ("flag", "yes", "true or false"),
        ("count", True, "an integer"),
        ("count", 2.5, "an integer"),
        ("scale", "big", "a number"),
        ("scale", False, "a number"),
        ("scale", float("nan"), "a finite number"),
        ("label", 3, "a string"),
        ("note", 3, "a string"),
        ("mode", "medium", "one of ['fast', 'slow']"),
        ("names", "p", "a list of strings"),
        ("size", [1, 2, 3], "a list of 2 items"),
        ("levels", {"a": 1}, "a list of numbers"),
        ("gains", [1.0], "a mapping of name: a number"),
        ("where", 5, "a path"),
        ("which", 3, "a string or a list of strings"),
    ],
)
def test_a_wrong_type_names_the_dotted_key(key: str, value: Any, words: str) -> None:
    with pytest.raises(ConfigError) as e:
        fill(Top, {"leaf": {key: value}})
    assert str(e.value).startswith(f"leaf.{key}: expected ") and words in str(e.value), str(e.value)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"leaf": {"names": ["p", 3]}}, "leaf.names[1]: expected a string, got 3"),
        ({"leaf": {"gains": {"jaw": "x"}}}, "leaf.gains.jaw: expected a number, got 'x'"),
        ({"items": [{"name": "a"}, {"weight": 2.0}]}, "items[1].name: missing"),
        (
            {"items": [{"name": "a", "wieght": 2.0}]},
            "items[0].wieght: unknown key; allowed here: ['name', 'weight']",
        ),
        ({"leaf": [1]}, "leaf: expected a section (a mapping of ['flag', 'count'"),
        ({"extra": {"count": "x"}}, "extra.count: expected an integer"),
    ],
)
def test_nested_errors_name_the_full_key(data: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError) as e:
        fill(Top, data)
    assert message in str(e.value)


def test_unknown_keys_list_the_allowed_ones() -> None:
    with pytest.raises(ConfigError) as e:
        fill(Top, {"leaf": {"cout": 3}})
    assert str(e.value).startswith("leaf.cout: unknown key; allowed here: ['flag', 'count', 'scale'")
    with pytest.raises(
        ConfigError, match=r"^titel: unknown key; allowed here: \['title', 'leaf', 'items', 'extra'\]$"
    ):
        fill(Top, {"titel": "x"})


def test_nested_sections_keep_their_parents_defaults() -> None:
    t = fill(Top, {"leaf": {"scale": 3.0}, "items": [{"name": "a"}, {"name": "b", "weight": 0.5}]})
    assert t.leaf == Leaf(count=7, scale=3.0)  # not Leaf()'s count=1
    assert t.items == [Item("a"), Item("b", 0.5)] and t.extra is None
    assert fill(Top, {"leaf": None}).leaf == Leaf(count=7)  # an empty YAML section: the defaults
    assert fill(Top, {"extra": {}}).extra == Leaf()  # an optional section given: the class defaults
    assert fill(Top, {"extra": None}).extra is None
    assert fill(Top, {"title": "u"}, base=Top(leaf=Leaf(count=9))).leaf.count == 9


def test_a_range_check_in_post_init_names_the_file_and_section(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("leaf:\n  count: -2\n")
    with pytest.raises(ConfigError) as e:
        load(Top, p)
    assert str(e.value) == f"{p}: leaf.count: expected >= 0, got -2"


@dataclass(frozen=True)
class SelfNaming:
    level: int = 0

    def __post_init__(self) -> None:
        if self.level < 0:
            raise TorchfaceError(f"inner.level: expected >= 0, got {self.level}")


@dataclass(frozen=True)
class Outer:
    inner: SelfNaming = field(default_factory=SelfNaming)


@dataclass(frozen=True)
class Outest:
    outer: Outer = field(default_factory=Outer)


def test_a_post_init_message_that_names_its_section_is_not_prefixed_twice() -> None:
    with pytest.raises(ConfigError, match=r"^outer\.inner\.level: expected >= 0, got -1$"):
        fill(Outest, {"outer": {"inner": {"level": -1}}})


def test_overrides_nested_new_section_and_parsed_values(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("title: file\n")  # no leaf section in the file: the override creates it
    t = load(Top, p, ["leaf.count=4", "leaf.names=[a, b]", "leaf.note=null", "leaf.label='5'", "title=over"])
    assert (t.title, t.leaf.count, t.leaf.names, t.leaf.note, t.leaf.label) == (
        "over",
        4,
        ("a", "b"),
        None,
        "5",
    )
    assert t.leaf.scale == 1.0 and load(Top, p).leaf == Leaf(count=7)
    t2 = load(Top, None, {"leaf.levels": [2.0], "leaf.mode": "slow"})  # a mapping of typed values
    assert t2.leaf.levels == [2.0] and t2.leaf.mode == "slow"
    # an override replaces one key of a section, keeping the file's others
    p.write_text("leaf:\n  count: 3\n  scale: 2.0\n")
    assert load(Top, p, ["leaf.scale=5"]).leaf == Leaf(count=3, scale=5.0)


def test_an_error_is_blamed_on_the_file_or_on_the_overrides(tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("leaf:\n  count: 3\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(p))} \+ overrides: leaf\.count: expected >= 0"):
        load(Top, p, ["leaf.count=-1"])
    p.write_text("leaf:\n  count: -3\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(p))}: leaf\.count: expected >= 0"):
        load(Top, p, ["leaf.scale=2"])
    assert load(Top, p, ["leaf.count=0"]).leaf.count == 0  # an override may repair the file


@pytest.mark.parametrize(
    ("overrides", "words"),
    [
        (["leaf.count"], "expected KEY=VALUE"),
        (["=3"], "expected KEY=VALUE"),
        (["leaf..count=3"], "expected a dotted key"),
        (["title=x", "title.sub=3"], "title: a value, not a section"),
        (["title.sub=3"], "title: expected a string, got {'sub': 3}"),
        (["leaf.count=many"], "leaf.count: expected an integer, got 'many'"),
        (["leaf.nope=1"], "leaf.nope: unknown key; allowed here:"),
        (["section.key=1"], "section: unknown key; allowed here: ['title'"),
    ],
)
def test_bad_overrides(overrides: list[str], words: str) -> None:
    with pytest.raises(ConfigError) as e:
        load(Top, None, overrides)
    assert words in str(e.value)


def test_parse_override_and_apply_do_not_touch_the_input() -> None:
    assert parse_override(" a.b = [1, 2] ") == ("a.b", [1, 2])
    assert parse_override("a=x=y") == ("a", "x=y")
    assert parse_override("a=") == ("a", "")
    data = {"leaf": {"count": 1}}
    out = apply_overrides(data, ["leaf.count=2", "leaf.sub.deep=3"])
    assert out == {"leaf": {"count": 2, "sub": {"deep": 3}}} and data == {"leaf": {"count": 1}}
    assert apply_overrides(data, "leaf.count=5") == {"leaf": {"count": 5}}


@pytest.mark.parametrize(
    ("text", "words"),
    [
        (None, "cannot read the file"),
        ("leaf:\n  count: [1, 2\n", "not valid YAML at line"),
        ("- 1\n- 2\n", "expected a mapping of keys at the top, got list"),
        ("leaf:\n  count: x\n", "leaf.count: expected an integer, got 'x'"),
    ],
    ids=["missing", "invalid", "not-a-mapping", "bad-value"],
)
def test_file_errors_name_the_file(tmp_path: Path, text: str | None, words: str) -> None:
    p = tmp_path / "c.yaml"
    if text is not None:
        p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load(Top, p)
    assert str(e.value).startswith(f"{p}: ") and words in str(e.value), str(e.value)


def test_an_empty_file_gives_the_defaults_and_the_error_class_is_chosen(tmp_path: Path) -> None:
    p = tmp_path / "empty.yaml"
    p.write_text("# nothing\n")
    assert read_yaml(p) == {} and load(Top, p) == Top()

    class MyError(ConfigError):
        pass

    with pytest.raises(MyError, match="leaf.count"):
        load(Top, None, ["leaf.count=x"], error=MyError)
    with pytest.raises(MyError, match="cannot read"):
        load(Top, tmp_path / "absent.yaml", error=MyError)
    with pytest.raises(MyError, match=r"leaf\.count: expected >= 0"):  # from __post_init__, re-typed
        load(Top, None, ["leaf.count=-1"], error=MyError)


def test_an_unsupported_annotation_is_a_programming_error() -> None:
    @dataclass
    class Odd:
        z: complex = 0j

    with pytest.raises(TypeError, match="z"):
        fill(Odd, {"z": 1})


def _round_trip(cls: type[Any], cfg: Any, tmp_path: Path) -> None:
    d = as_dict(cfg)
    assert json.loads(json.dumps(d)) == d  # plain data: dicts, lists, str, numbers, bools, None
    assert fill(cls, d) == cfg
    p = tmp_path / "round.yaml"
    p.write_text(yaml.safe_dump(d))
    assert load(cls, p) == cfg


def test_round_trip_of_the_leaf_types(tmp_path: Path) -> None:
    cfg = fill(Top, {"leaf": {"maybe": "m", "names": ["p"], "gains": {"a": 0.5}}, "items": [{"name": "i"}]})
    _round_trip(Top, cfg, tmp_path)
    assert as_dict(cfg)["leaf"]["where"] == "out" and as_dict(cfg)["leaf"]["names"] == ["p"]


@pytest.mark.parametrize("changed", [False, True], ids=["defaults", "changed"])
def test_round_trip_track_prior_rig(changed: bool, tmp_path: Path) -> None:
    from track.config import TrackConfig
    from track.config import load_config as load_track
    from train.prior import PriorConfig
    from train.prior import load_config as load_prior_cfg
    from train.rig import RigConfig
    from train.rig import load_config as load_rig_cfg

    track = [
        "rigid.icp.normals=data",
        "expression.weights={jawOpen: 0.5}",
        "expression.solver.texture_regions=[a]",
    ]
    prior = {"holdout": ["t1"], "search.enabled": True, "search.K": [3], "corpus": ["a.csv"]}
    rig = {"nonrigid.stiffness": [5.0], "protocol": "p.yaml", "ebfr.alternations": 2}
    t = load_track(None, track if changed else [])
    p = load_prior_cfg(None, prior if changed else None)
    r = load_rig_cfg(None, rig if changed else None)
    assert (t != TrackConfig(), p != PriorConfig(), r != RigConfig()) == (changed, changed, changed)
    _round_trip(TrackConfig, t, tmp_path)
    _round_trip(PriorConfig, p, tmp_path)
    _round_trip(RigConfig, r, tmp_path)
