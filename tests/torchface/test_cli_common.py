"""Every command's ``--help``: readable, complete, the same layout in all three tools."""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Iterator

import pytest

import torchface.cli
import track.cli
import train.cli
from torchface.cli_common import HelpFormatter, Parser, plain_text

TOOLS: dict[str, tuple[Callable[[], argparse.ArgumentParser], Callable[..., int]]] = {
    "torchface": (torchface.cli.build_parser, torchface.cli.main),
    "torchface-train": (train.cli.build_parser, train.cli.main),
    "torchface-track": (track.cli.build_parser, track.cli.main),
}


def _subcommands(parser: argparse.ArgumentParser) -> Iterator[tuple[str, argparse.ArgumentParser]]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def _walk(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for name, sub in _subcommands(parser):
        yield from _walk(sub, (*path, name))


CASES = [(tool, path) for tool, (build, _) in TOOLS.items() for path, _ in _walk(build())]


def _flat(text: str) -> str:
    return " ".join(text.split())


def test_the_walk_finds_every_tool_and_nested_commands() -> None:
    names = {" ".join((tool, *path)) for tool, path in CASES}
    for expected in ("torchface model info", "torchface synth", "torchface-train prior", "torchface-track qa",
                     "torchface-track live", "torchface-track export"):  # fmt: skip
        assert expected in names


@pytest.mark.parametrize(("tool", "path"), CASES, ids=[" ".join((t, *p)) for t, p in CASES])
def test_help(tool: str, path: tuple[str, ...], capsys: pytest.CaptureFixture[str]) -> None:
    build, main = TOOLS[tool]
    with pytest.raises(SystemExit) as exc:
        main([*path, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: {' '.join((tool, *path))}")
    assert "``" not in out, "raw reStructuredText literal in the help"

    parser = build()
    for name in path:
        parser = dict(_subcommands(parser))[name]
    assert isinstance(parser.formatter_class, type) and issubclass(parser.formatter_class, HelpFormatter)
    flat = _flat(out)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, child in action.choices.items():  # a line of its own in its parent's help
                line = re.search(rf"^\s+{re.escape(name)}\s+(\S.*(?:\n\s{{8,}}\S.*)*)", out, re.M)
                assert line, f"{name} not listed"
                # a command with --format: its line in the list names every format
                for fmt in (
                    next((a.choices for a in child._actions if "--format" in a.option_strings), None) or ()
                ):
                    assert fmt.lower() in line.group(1).lower(), f"{name}: the list leaves out {fmt}"
            continue
        what = "/".join(action.option_strings) or action.dest
        assert action.help and action.help is not argparse.SUPPRESS, f"{what}: no help"
        assert action.help.strip(), f"{what}: empty help"
        shown = _flat(parser._get_formatter()._format_action(action))
        assert shown in flat, f"{what}: not in the help as the formatter writes it"
        if action.default is not None and action.default is not argparse.SUPPRESS and action.nargs != 0:
            value = " ".join(map(str, action.default)) if isinstance(action.default, list) else action.default
            assert re.search(rf"default:? '?{re.escape(str(value))}\b", shown), f"{what}: default not shown"


def test_formatter_keeps_paragraphs_lists_and_diagrams() -> None:
    description = """First paragraph, ``literal`` and *emphasis*, long enough that it has to wrap onto the
next line when the terminal is only sixty columns wide, see `torchface-track qa`.

Laid out as::

    +-----+-----+
    | a   | b   |
    +-----+-----+

- item one, which is also quite long and so wraps with a hanging indent under its dash
- item two
"""
    narrow = lambda prog: HelpFormatter(prog, width=60)
    parser = Parser(prog="demo", description=description, formatter_class=narrow)
    out = parser.format_help()
    assert "    +-----+-----+\n    | a   | b   |\n    +-----+-----+" in out  # verbatim, not re-wrapped
    assert "Laid out as:\n\n" in out and "::" not in out
    assert "'literal' and emphasis" in out and "'torchface-track qa'" in out
    assert all(len(line) <= 60 for line in out.splitlines())
    lines = out.splitlines()
    one = lines.index(next(line for line in lines if line.startswith("- item one")))
    assert lines[one + 1].startswith("  ") and not lines[one + 1].startswith("   ")  # hanging indent
    assert lines[one + 2] == "- item two"
    # the paragraphs stay apart
    assert "\n\nLaid out as" in out


def test_defaults_shown_once() -> None:
    parser = Parser(prog="demo")
    parser.add_argument("--a", type=int, default=3, help="count")
    parser.add_argument("--b", type=int, default=1, help="threads (default 1)")
    parser.add_argument("--c", default=None, help="optional (default: the config's)")
    parser.add_argument("--flag", action="store_true", help="a flag")
    parser.add_argument("--pct", type=float, default=0.5, help="share, 50%% by default")
    out = _flat(parser.format_help())
    assert "count (default: 3)" in out
    assert "threads (default 1)" in out and "(default: 1)" not in out
    assert "optional (default: the config's)" in out and "None" not in out
    assert "a flag" in out and "a flag (default" not in out
    assert "share, 50% by default (default: 0.5)" in out


def test_subcommands_inherit_the_formatter_and_their_help_as_description() -> None:
    parser = Parser(prog="demo")
    sub = parser.add_subparsers(metavar="COMMAND")
    child = sub.add_parser("child", help="does the child thing")
    assert issubclass(child.formatter_class, HelpFormatter)  # type: ignore[arg-type]
    assert "does the child thing" in child.format_help()


@pytest.mark.parametrize(
    ("raw", "plain"),
    [
        ("``a`` and ``b c``", "'a' and 'b c'"),
        ("``spans\nlines``", "'spans\nlines'"),
        ("`role`", "'role'"),
        ("**bold** *it*", "bold it"),
        ("x * 100 and w_k * d_k", "x * 100 and w_k * d_k"),
        ("don't touch it's", "don't touch it's"),
    ],
)
def test_plain_text(raw: str, plain: str) -> None:
    assert plain_text(raw) == plain


@pytest.mark.parametrize("module", ["torchface.cli", "train.cli", "track.cli"])
def test_help_imports_neither_torch_nor_the_commands(module: str) -> None:
    """``--help`` must start fast: no torch, numpy or command module is imported for it."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        f"import sys\nfrom {module} import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
        "heavy = sorted(m for m in sys.modules"
        " if m.split('.')[0] in ('torch', 'numpy', 'kornia', 'scipy', 'cv2')"
        " or m in ('track.live', 'track.qa', 'track.capture', 'track.export', 'track.evaluate'))\n"
        "print('HEAVY', heavy)\n"
    )
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout and "HEAVY []" in out.stdout, out.stdout[-500:]


def test_a_lazy_command_is_declared_only_when_chosen() -> None:
    from torchface.cli_common import add_lazy_command, load_all_commands

    loaded: list[str] = []

    def loader(name: str) -> Callable[[argparse.ArgumentParser], None]:
        def declare(p: argparse.ArgumentParser) -> None:
            loaded.append(name)
            p.add_argument("--x", type=int, required=True, help="x")
            p.set_defaults(handler=name)

        return declare

    def build() -> argparse.ArgumentParser:
        parser = Parser(prog="demo")
        sub = parser.add_subparsers(metavar="COMMAND")
        for name in ("one", "two"):
            add_lazy_command(sub, name, loader(name), help=f"the {name} command")
        return parser

    parser = build()
    assert "the one command" in parser.format_help() and loaded == []
    args = parser.parse_args(["two", "--x", "3"])
    assert loaded == ["two"] and args.x == 3 and args.handler == "two"
    with pytest.raises(SystemExit):
        build().parse_args(["one"])  # its required option, declared when chosen, is enforced
    assert loaded == ["two", "one"]
    whole = load_all_commands(build())
    assert loaded == ["two", "one", "one", "two"]
    assert {n: any("--x" in a.option_strings for a in p._actions) for n, p in _subcommands(whole)} == {
        "one": True, "two": True,
    }  # fmt: skip
