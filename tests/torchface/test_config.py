"""torchface.config: dataclasses filled from YAML by annotation, dotted overrides, errors naming the key."""

from __future__ import annotations

import dataclasses
import json
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest
import yaml

from torchface.config import (
    MAX_BYTES,
    MAX_DEPTH,
    MAX_VALUES,
    ConfigError,
    Range,
    abbrev,
    apply_overrides,
    as_dict,
    fill,
    load,
    parse_override,
    ranged,
    read_yaml,
)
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
    from torchface.tracking.config import TrackConfig
    from torchface.tracking.config import load_config as load_track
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


# ------------------------------------------------------------------------------ bounded input
BOMB = (  # 440 bytes of YAML whose aliases expand to 9**9 (387 million) values
    'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    "b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
    "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n"
    "f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\ng: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\n"
    "h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\ni: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]\n"
    "leaf:\n  anything: *i\n"
)


@pytest.fixture(params=["libyaml", "python"])
def parser(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """The bounded loader on libyaml's events and on PyYAML's Python parser."""
    import torchface.config

    if request.param == "python":
        monkeypatch.setattr(torchface.config, "_CParser", None)
    elif torchface.config._CParser is None:
        pytest.skip("PyYAML without libyaml")
    return str(request.param)


def test_an_alias_bomb_is_refused_with_bounded_memory(tmp_path: Path, parser: str) -> None:
    import tracemalloc

    p = tmp_path / "bomb.yaml"
    p.write_text(BOMB)
    assert len(BOMB.encode()) <= 440
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError) as e:
            load(Top, p)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert str(e.value) == f"{p}: line 6, column 8: aliases expand to more than {MAX_VALUES} values"
    assert peak < 50e6, peak  # the old loader reached 3-4 GB


def test_aliases_within_the_bound_still_work(tmp_path: Path, parser: str) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("leaf:\n  levels: &l [1, 2]\nextra:\n  levels: *l\n")
    assert load(Top, p).extra == Leaf(levels=[1.0, 2.0])


@pytest.mark.parametrize(
    ("text", "words"),
    [
        # libyaml stops at its own bound, 1000 levels, while it scans ahead for a key
        ("leaf:\n  anything: " + "[" * 5000 + "]" * 5000 + "\n", "deeper than|exceeded maximum nesting"),
        ("leaf:\n  anything: " + "{a: " * 2000 + "1" + "}" * 2000 + "\n", f"deeper than {MAX_DEPTH} levels"),
        ("".join("  " * i + "a:\n" for i in range(300)), f"nested deeper than {MAX_DEPTH} levels"),
        ("leaf:\n  anything:\n    " + "- " * 5000 + "1\n", f"nested deeper than {MAX_DEPTH} levels"),
        ("leaf:\n  anything: &r [*r]\n", r"alias \*r inside the value it names \(a cycle\)"),
        # nesting by aliases: each level below the bound, together above it
        ("a: &a " + "[" * 20 + "]" * 20 + "\nb: " + "[" * 20 + "*a" + "]" * 20 + "\n", "deeper than"),
        ("leaf:\n  count: " + "9" * 6000 + "\n", "a value cannot be read: Exceeds the limit"),
        ("leaf:\n  anything: !!python/object:os.system ls\n", "could not determine a constructor"),
    ],
    ids=["flow-lists", "flow-maps", "block-maps", "block-lists", "cycle", "alias-depth", "digits", "tag"],
)
def test_deep_or_odd_yaml_is_a_short_clean_error(tmp_path: Path, text: str, words: str, parser: str) -> None:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load(Top, p)
    assert str(e.value).startswith(f"{p}: ") and re.search(words, str(e.value)), str(e.value)
    assert len(str(e.value)) < len(str(p)) + 200


def test_a_file_over_the_size_bound_is_refused_unread(tmp_path: Path) -> None:
    p = tmp_path / "big.yaml"
    p.write_text("title: " + "x" * MAX_BYTES + "\n")
    with pytest.raises(ConfigError, match=rf"larger than {MAX_BYTES} bytes"):
        load(Top, p)


DOUBLING = "[&a0 [1, 1], " + ", ".join(f"&a{i} [*a{i - 1}, *a{i - 1}]" for i in range(1, 40)) + "]"


@pytest.mark.parametrize(
    ("override", "words"),
    [
        # libyaml refuses it as YAML: the text, then not a list of numbers
        ("leaf.levels=" + "[" * 3000 + "]" * 3000, f"deeper than {MAX_DEPTH} levels|a list of numbers, got"),
        ("leaf.anything=" + DOUBLING, f"aliases expand to more than {MAX_VALUES} values"),
        ("leaf.anything=&r {a: *r}", "a cycle"),
        ("a." * 40 + "b=1", f"more than {MAX_DEPTH} dotted parts"),
    ],
    ids=["deep", "bomb", "cycle", "deep-key"],
)  # fmt: skip
def test_deep_or_bombing_overrides_are_a_clean_error(override: str, words: str, parser: str) -> None:
    with pytest.raises(ConfigError) as e:
        load(Top, None, [override])
    assert re.search(words, str(e.value)) and len(str(e.value)) < 200, str(e.value)


def test_deep_or_cyclic_python_overrides_are_a_clean_error() -> None:
    cyclic: list[Any] = []
    cyclic.append(cyclic)
    deep: list[Any] = []
    for _ in range(10_000):
        deep = [deep]
    for value in (cyclic, deep):
        with pytest.raises(ConfigError, match=rf"nested deeper than {MAX_DEPTH} levels"):
            load(Top, None, {"leaf.anything": value})
    with pytest.raises(ConfigError, match=rf"more than {MAX_VALUES} values"):
        load(Top, None, {"leaf.anything": [0] * (MAX_VALUES + 1)})


@pytest.mark.parametrize(
    ("data", "start"),
    [
        ({"leaf": {"count": "9" * 100_000}}, "leaf.count: expected an integer, got '999"),
        ({"leaf": {"scale": [1.5] * 50_000}}, "leaf.scale: expected a number, got [1.5, 1.5, 1.5, 1.5, ...]"),
        ({"leaf": {"mode": "fast" * 10_000}}, "leaf.mode: expected one of ['fast', 'slow'], got 'fastfast"),
        ({"leaf": {"x" * 10_000: 1}}, "leaf.xxxxxxxx"),
        ({"leaf": {"scale": 10**400}}, "leaf.scale: expected a finite number, got <an integer of about 401"),
        ({"leaf": [[[["deep"] * 10] * 10] * 10]}, "leaf: expected a section (a mapping of ['flag'"),
    ],
    ids=["long-string", "long-list", "long-choice", "long-key", "huge-float", "nested"],
)  # fmt: skip
def test_a_bad_value_is_shown_abbreviated(data: dict[str, Any], start: str) -> None:
    with pytest.raises(ConfigError) as e:
        fill(Top, data, source="c.yaml")
    msg = str(e.value)
    assert msg.startswith(f"c.yaml: {start}") and len(msg) <= 420, msg


def test_abbrev_bounds_any_value() -> None:
    nested: list[Any] = [1]
    for _ in range(5000):
        nested = [nested]
    for v in ("y" * 10**6, list(range(10**5)), nested, 10**10000, {i: "v" * 99 for i in range(99)}):
        assert 3 < len(abbrev(v)) <= 60
    assert abbrev(0.25) == "0.25" and abbrev("a") == "'a'" and abbrev(None) == "None"


# ------------------------------------------------------------------------------ ranges of the real configs
CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _roots() -> dict[str, type[Any]]:
    from torchface.calibration.protocol import _ProtocolFile
    from torchface.tracking.config import TrackConfig
    from train.prior import PriorConfig
    from train.rig import RigConfig

    return {"track": TrackConfig, "prior": PriorConfig, "rig": RigConfig, "capture": _ProtocolFile}


def _section(tp: Any) -> Any:
    """The dataclass a field holds (itself, in an optional, or as the items of a list), else None."""
    if typing.get_origin(tp) in (types.UnionType, typing.Union, list, tuple):
        return next((a for a in typing.get_args(tp) if dataclasses.is_dataclass(a)), None)
    return tp if dataclasses.is_dataclass(tp) else None


def _is_numeric(tp: Any) -> bool:
    if tp in (int, float):
        return True
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is dict:
        return _is_numeric(args[1])
    return origin in (list, tuple, types.UnionType, typing.Union) and any(
        _is_numeric(a) for a in args if a is not Ellipsis
    )


def _numeric_fields(root: Any) -> list[tuple[tuple[str, ...], Any, dataclasses.Field[Any]]]:
    """(path of field names from ``root``, its annotation, field) of every numeric field; a list
    of sections (the protocol's expressions) contributes its item's fields once."""
    out = []

    def visit(cls: Any, path: tuple[str, ...]) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if not f.init:
                continue
            sub = _section(hints[f.name])
            if sub is not None:
                visit(sub, (*path, f.name))
            elif _is_numeric(hints[f.name]):
                out.append(((*path, f.name), hints[f.name], f))

    visit(root, ())
    return out


ALL_NUMERIC = [(kind, *x) for kind, root in _roots().items() for x in _numeric_fields(root)]


def _data(kind: str, path: tuple[str, ...], tp: Any, value: Any) -> tuple[dict[str, Any], str]:
    """A config's data setting the field at ``path`` to ``value`` (as the item of a list or
    mapping field), and the dotted key an error names."""
    origin = typing.get_origin(tp)
    key = ".".join(path)
    if origin is dict:
        value, key = {"jawOpen": value}, f"{key}.jawOpen"
    elif origin in (list, tuple):
        value, key = [value], f"{key}[0]"
    if kind == "capture":  # the protocol's fields: on its first expression (or the file)
        expr: dict[str, Any] = {"name": "neutral", "instruction": "relax"}
        if path[0] == "expressions":
            expr[path[1]] = value
            return {"expressions": [expr]}, key.replace("expressions.", "expressions[0].", 1)
        data: dict[str, Any] = {"expressions": [expr]}
    else:
        data = {}
    d = data
    for p in path[:-1]:
        d = d.setdefault(p, {})
    d[path[-1]] = value
    return data, key


def _fill_kind(kind: str, data: dict[str, Any]) -> Any:
    from torchface.calibration.protocol import ProtocolError

    return fill(
        _roots()[kind], data, source=f"{kind}.yaml", error=ProtocolError if kind == "capture" else ConfigError
    )


def _outside(rng: Range, tp: Any, low: bool) -> float:
    end = rng.lo if low else rng.hi
    if int in (tp, *typing.get_args(tp)):
        return int(end) + (-1 if low else 1)
    open_ = rng.lo_open if low else rng.hi_open
    return end if open_ else math.nextafter(end, -math.inf if low else math.inf)


def _inside(rng: Range, tp: Any, low: bool) -> float:
    end = rng.lo if low else rng.hi
    if int in (tp, *typing.get_args(tp)):
        return int(end)
    open_ = rng.lo_open if low else rng.hi_open
    return math.nextafter(end, math.inf if low else -math.inf) if open_ else end


@pytest.mark.parametrize(
    ("kind", "path", "tp", "f"), ALL_NUMERIC, ids=[f"{k}:{'.'.join(p)}" for k, p, *_ in ALL_NUMERIC]
)
def test_every_numeric_setting_has_a_range_checked_at_its_ends(
    kind: str, path: tuple[str, ...], tp: Any, f: Any
) -> None:
    rng = f.metadata.get("range")
    assert isinstance(rng, Range), f"{kind}: {'.'.join(path)} has no range (ranged(...) in its dataclass)"
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    values = (
        default.values()
        if isinstance(default, dict)
        else default
        if isinstance(default, list | tuple)
        else [default]
    )
    assert all(v in rng for v in values), f"the default {default!r} is outside {rng}"
    for low in (True, False):
        bad = _outside(rng, tp, low)
        data, key = _data(kind, path, tp, bad)
        with pytest.raises(ConfigError) as e:
            _fill_kind(kind, data)
        what = "an integer" if int in (tp, *typing.get_args(tp)) else "a number"
        assert str(e.value) == f"{kind}.yaml: {key}: expected {what} in {rng}, got {abbrev(bad)}"
        good = _inside(rng, tp, low)
        data, key = _data(kind, path, tp, good)
        try:
            _fill_kind(kind, data)
        except ConfigError as e:  # a check across fields may refuse it (min < max), not the range
            assert f"{key}: expected {what} in" not in str(e), str(e)


def _key_lines(text: str, root: Any) -> list[tuple[int, Any, dataclasses.Field[Any]]]:
    """(line, class, field) of every key of a config text that names a dataclass field."""
    out = []

    def walk(node: Any, cls: Any) -> None:
        if not isinstance(node, yaml.MappingNode):
            return
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls)}
        for k, v in node.value:
            if k.value not in fields:
                continue
            out.append((k.start_mark.line, cls, fields[k.value]))
            sub = _section(hints[k.value])
            if sub is not None:
                for item in v.value if isinstance(v, yaml.SequenceNode) else [v]:
                    walk(item, sub)

    walk(yaml.compose(text), root)
    return out


_COMMENT_RANGE = re.compile(r"\s#\s*([\[(][^\])]*[\])])")


@pytest.mark.parametrize("kind", ["track", "prior", "rig", "capture"])
def test_the_shipped_yaml_documents_each_range_beside_its_key(kind: str) -> None:
    root = _roots()[kind]
    text = (CONFIGS / f"{kind}.yaml").read_text()
    lines = text.splitlines()
    documented = set()
    for line, cls, f in _key_lines(text, root):
        m = _COMMENT_RANGE.search(lines[line])
        rng = f.metadata.get("range")
        if m and m.group(1)[0] in "[(" and "," in m.group(1):
            assert rng is not None and m.group(1) == str(rng), (
                f"{kind}.yaml line {line + 1}: {lines[line]!r} vs {rng}"
            )
            documented.add((cls, f.name))
    # each numeric field of the config documented at least once (init_icp shares icp's keys)
    for path, _, f in _numeric_fields(root):
        cls = root
        for p in path[:-1]:
            cls = _section(typing.get_type_hints(cls)[p])
        assert (cls, f.name) in documented, (
            f"{kind}.yaml: {'.'.join(path)}: no '# {f.metadata['range']}' beside it"
        )


def test_all_shipped_configs_load() -> None:
    from torchface.calibration.protocol import load_protocol
    from torchface.tracking.config import TrackConfig
    from torchface.tracking.config import load_config as load_track
    from train.prior import PriorConfig
    from train.prior import load_config as load_prior_cfg
    from train.rig import RigConfig
    from train.rig import load_config as load_rig_cfg

    assert load_track(CONFIGS / "track.yaml") == TrackConfig()
    assert load_prior_cfg(CONFIGS / "prior.yaml") == PriorConfig()
    assert load_rig_cfg(CONFIGS / "rig.yaml") == RigConfig()
    protocol = load_protocol(CONFIGS / "capture.yaml")
    assert protocol.names[0] == "neutral" and len(protocol) == 23


@pytest.mark.parametrize(
    ("kind", "override", "message"),
    [
        ("track", "expression.solver.outer_iterations=100000000",
         "expression.solver.outer_iterations: expected an integer in [1, 100], got 100000000"),
        ("prior", "fps=1.0e12", "fps: expected a number in (0, 1000], got '1.0e12'"),
        ("prior", "pi_floor=2.0", "pi_floor: expected a number in [0, 1), got 2.0"),
        ("prior", "sigma2_floor_rel=-1e-3", "sigma2_floor_rel: expected a number in (0, 1], got '-1e-3'"),
        ("prior", "pi_floor=0.5", "pi_floor: expected < 1/K = 0.5, got 0.5"),  # across fields: K = 2 below
        ("track", "filter.strength=.nan", "filter.strength: expected a finite number, got nan"),
        ("track", "filter.strength=-.inf", "filter.strength: expected a finite number, got -inf"),
        ("track", "filter.strength=1e999", "filter.strength: expected a finite number, got '1e999'"),
        ("track", "rigid.max_points=true", "rigid.max_points: expected an integer in [50, 200000], got True"),
        ("track", "rigid.max_points=1500.0",
         "rigid.max_points: expected an integer in [50, 200000], got 1500.0"),
        ("track", "filter.strength=strong", "filter.strength: expected a number in (0, 1000], got 'strong'"),
        ("track", "detect.method=yolo",
         "detect.method: expected one of ['auto', 'landmarks', 'haar', 'depth', 'blob'], got 'yolo'"),
        ("track", "expression.weights={jawOpen: 1.5}",
         "expression.weights.jawOpen: expected a number in [0, 1], got 1.5"),
        ("rig", "nonrigid.stiffness=[1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17]",
         "nonrigid.stiffness: expected at most 16 items, got 17"),
        ("rig", "texture_size=" + "9" * 6000, "texture_size: expected an integer in [16, 8192], got '9999"),
    ],
    ids=lambda x: x if len(x) < 40 else x[:40],
)  # fmt: skip
def test_the_issues_settings_and_bad_values_are_refused(kind: str, override: str, message: str) -> None:
    from torchface.tracking.config import load_config as load_track
    from train.prior import load_config as load_prior_cfg
    from train.rig import load_config as load_rig_cfg

    p = CONFIGS / f"{kind}.yaml"
    with pytest.raises(TorchfaceError) as e:
        if kind == "track":
            load_track(p, [override])
        else:
            overrides = dict([parse_override(override)])
            if override.startswith("pi_floor=0.5"):
                overrides["K"] = 2
            (load_prior_cfg if kind == "prior" else load_rig_cfg)(p, overrides)
    assert str(e.value).startswith(f"{p} + overrides: {message}"), str(e.value)
    assert len(str(e.value)) < len(str(p)) + 120


def test_the_range_helpers() -> None:
    r = Range(0, 1, lo_open=True)
    assert 1 in r and 0.5 in r and 0 not in r and 1.5 not in r and True not in r and "0.5" not in r
    assert str(r) == "(0, 1]" and str(Range(1e-9, 1e6, hi_open=True)) == "[1e-9, 1e6)"
    assert str(Range(0, 4294967295)) == "[0, 4294967295]" and str(Range(0.5, 2.5)) == "[0.5, 2.5]"

    @dataclass(frozen=True)
    class R:
        n: int = ranged(3, 1, 5)

    assert fill(R, {"n": 5}) == R(5) and dataclasses.fields(R)[0].metadata["range"] == Range(1, 5)
    with pytest.raises(ConfigError, match=r"^n: expected an integer in \[1, 5\], got 6$"):
        fill(R, {"n": 6})


# ------------------------------------------------------------------------------ fuzzing
def test_fuzz_random_configs_and_overrides_give_a_config_or_a_clean_error(tmp_path: Path) -> None:
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    from bench.fuzz_targets.config import HypothesisDraw, make_case, run_case

    @settings(max_examples=200, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(st.data())
    def check(data: Any) -> None:
        outcome, what = run_case(make_case(HypothesisDraw(data)), tmp_path)
        assert outcome != "failure", what

    check()


def test_the_fuzz_target_for_the_long_run() -> None:
    from bench.fuzz_targets.config import fuzz_config

    counts = fuzz_config(40, seed=3)
    assert counts["failure"] == 0, counts["failures"]
    assert (
        counts["clean_error"] + counts["handled"] == 40
        and counts["clean_error"] > 0
        and counts["handled"] > 0
    )
    assert fuzz_config(5, seed=7) == fuzz_config(5, seed=7)  # reproducible per seed


def test_the_fuzz_target_counts_a_loaded_setting_outside_its_range_as_a_failure() -> None:
    from bench.fuzz_targets.config import _out_of_range
    from torchface.tracking.config import TrackConfig

    good = TrackConfig()
    assert _out_of_range(good) is None
    bad = dataclasses.replace(good, filter=dataclasses.replace(good.filter, strength=1e9))  # no range check
    assert _out_of_range(bad) == "filter.strength = 1000000000.0 loaded, outside (0, 1000]"


@pytest.mark.parametrize(
    ("text", "value"),
    [("1e-3", 1e-3), ("2E1", 20.0), ("+.5e1", 5.0), ("5.", 5.0), ("-3", -3.0)]
    + [(t, None) for t in (" 1", "1_0", "nan", "NaN", "infinity", "-inf", "0x10", "1e", "", "one")],
)
def test_a_string_is_a_number_only_when_written_as_a_decimal(text: str, value: float | None) -> None:
    # YAML 1.1 leaves 1e-3 (no dot) a string; float() would take far more than that
    if value is None:
        with pytest.raises(ConfigError, match=r"^leaf\.scale: expected a (finite )?number"):
            fill(Top, {"leaf": {"scale": text}})
    else:
        assert fill(Top, {"leaf": {"scale": text}}).leaf.scale == value
