"""Shared plumbing of the three command-line tools (torchface, torchface-train, torchface-track).

Each tool is a thin argparse layer over library functions: this module gives them one way to
build parsers whose help reads well (``Parser``, ``HelpFormatter``), set up logging, show
progress, print JSON, and turn torchface's input errors into a one-line message and exit
status 2 instead of a traceback.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import shutil
import sys
import textwrap
from collections.abc import Callable, Sequence
from typing import Any

from torchface.errors import MissingExtraError, TorchfaceError

Handler = Callable[[argparse.Namespace], int | None]

# Help texts and module docstrings are written in reStructuredText for the code's readers; a
# terminal shows them as plain text: ``x`` and `x` become 'x', **x** and *x* lose their stars.
_RST_LITERAL = re.compile(r"(?s)``(.+?)``|(?<![\w`])`([^`\s][^`]*?)`(?![\w`])")
_RST_EMPHASIS = re.compile(r"(?<![\w*])\*\*?([^*\s][^*]*?)\*?\*(?![\w*])")


def plain_text(text: str) -> str:
    """``text`` with reStructuredText's inline markup turned into what a terminal can show.

    >>> plain_text("writes ``poses.txt`` (see `track.result`), **held** frames")
    "writes 'poses.txt' (see 'track.result'), held frames"
    """
    text = _RST_LITERAL.sub(lambda m: f"'{m.group(1) or m.group(2)}'", text)
    return _RST_EMPHASIS.sub(r"\1", text)


class HelpFormatter(argparse.HelpFormatter):
    """The help layout of every torchface command.

    - descriptions keep their paragraphs, bullet lists and ``::`` literal blocks (diagrams) as
      written, each paragraph re-wrapped to the terminal; argparse's own formatter runs them
      all together into one block;
    - an option's default is shown, ``(default: X)``, unless it has none (None), it is a flag,
      or its help already names it;
    - reStructuredText inline markup is shown as plain text (``plain_text``);
    - at most 100 columns, and options up to 30 columns wide keep their help on the same line.
    """

    def __init__(self, prog: str, indent_increment: int = 2, max_help_position: int = 32,
                 width: int | None = None) -> None:  # fmt: skip
        if width is None:
            width = min(shutil.get_terminal_size().columns, 100) - 2
        super().__init__(prog, indent_increment, max_help_position, width)

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        out: list[str] = []
        literal = False
        for block in re.split(r"\n\s*\n", textwrap.dedent(text).strip("\n")):
            lines = block.splitlines()
            if literal and lines and lines[0][:1].isspace():
                out.append("\n".join(indent + line.rstrip() for line in lines))
                continue
            literal = block.rstrip().endswith("::")
            if literal:  # "laid out as::" -> "laid out as:", a lone "::" disappears
                block = re.sub(r"\s*::\s*$", ":" if block.strip() != "::" else "", block.rstrip())
                if not block:
                    continue
            out.append(self._fill_paragraph(plain_text(block), width, indent))
        return "\n\n".join(out)

    @staticmethod
    def _fill_paragraph(block: str, width: int, indent: str) -> str:
        # a paragraph of "- item" lines is a list: one wrapped item each, hanging indent
        items: list[str] = []
        for line in block.splitlines():
            if line.lstrip().startswith("- ") or not items:
                items.append(line.strip())
            else:
                items[-1] += " " + line.strip()
        if len(items) > 1 or items[0].startswith("- "):
            head = [] if items[0].startswith("- ") else [items.pop(0)]
            wrapped = [_fill(h, width, indent, indent) for h in head]
            wrapped += [_fill(item, width, indent, indent + "  ") for item in items]
            return "\n".join(wrapped)
        return _fill(block, width, indent, indent)

    def _split_lines(self, text: str, width: int) -> list[str]:
        # never break at a hyphen: "torchface-track" or "--max-frames" split in two reads badly
        return textwrap.wrap(" ".join(plain_text(text).split()), width, break_on_hyphens=False)

    def _get_help_string(self, action: argparse.Action) -> str:
        help_text = action.help or ""
        default = action.default
        if (
            "%(default)" in help_text
            or default is None
            or default is argparse.SUPPRESS
            or action.nargs == 0  # flags: store_true, count, help
        ):
            return help_text
        shown = " ".join(str(d) for d in default) if isinstance(default, list | tuple) else str(default)
        if re.search(r"\bdefault:?\s+'?" + re.escape(shown) + r"\b", help_text):
            return help_text
        return f"{help_text} (default: %(default)s)" if help_text else "default: %(default)s"


def _fill(text: str, width: int, first: str, rest: str) -> str:
    return textwrap.fill(" ".join(text.split()), width, initial_indent=first, subsequent_indent=rest,
                         break_on_hyphens=False)  # fmt: skip


class _SubParsers(argparse._SubParsersAction):  # type: ignore[type-arg]
    """Subcommands whose own help page starts with their one-line help when they have no
    description, and which may be declared lazily (``add_lazy_parser``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._loaders: dict[str, Callable[[argparse.ArgumentParser], None]] = {}

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        if kwargs.get("description") is None and kwargs.get("help"):
            kwargs["description"] = kwargs["help"]
        return super().add_parser(name, **kwargs)

    def add_lazy_parser(
        self, name: str, loader: Callable[[argparse.ArgumentParser], None], **kwargs: Any
    ) -> argparse.ArgumentParser:
        """A subcommand listed (name, help) at once, whose options ``loader(parser)`` declares
        only when the command is chosen: a command's module (and torch, with it) is imported
        for that command alone, so ``--help`` and the other commands start fast."""
        parser = self.add_parser(name, **kwargs)
        self._loaders[name] = loader
        return parser

    def load_all(self) -> None:
        """Declare every lazy subcommand's options now (to inspect the whole parser)."""
        for name in list(self._loaders):
            self._loaders.pop(name)(self._name_parser_map[name])

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace,
                 values: Any, option_string: str | None = None) -> None:  # fmt: skip
        loader = self._loaders.pop(values[0], None) if values else None
        if loader is not None:
            loader(self._name_parser_map[values[0]])
        super().__call__(parser, namespace, values, option_string)


def add_lazy_command(
    sub: Any, name: str, loader: Callable[[argparse.ArgumentParser], None], **kwargs: Any
) -> argparse.ArgumentParser:
    """``sub.add_lazy_parser`` for the subcommands of a ``Parser`` (``_SubParsers.add_lazy_parser``)."""
    if not isinstance(sub, _SubParsers):
        raise TypeError("lazy subcommands need the subparsers of a torchface.cli_common.Parser")
    return sub.add_lazy_parser(name, loader, **kwargs)


def load_all_commands(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``parser`` with every lazily declared subcommand loaded, at every level."""
    for action in parser._actions:
        if isinstance(action, _SubParsers):
            action.load_all()
            for child in action.choices.values():
                load_all_commands(child)
    return parser


class Parser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` with torchface's ``HelpFormatter``, inherited by its subcommands.

    ``add_subparsers`` makes its subcommands of the same class (argparse's default), so one
    ``Parser`` at the top gives every level the same help layout.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _SubParsers)


def add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")


def add_adapt_flag(p: argparse.ArgumentParser) -> None:
    """``--adapt`` / ``--no-adapt``: the tracker's ``adapt.enabled`` (``track_overrides``)."""
    p.add_argument(
        "--adapt",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="adapt the rig to the person while tracking (default: on, configs/track.yaml's adapt); "
        "--no-adapt for a rig that must not change",
    )


def track_overrides(args: argparse.Namespace) -> list[str]:
    """The tracker config overrides of ``--set KEY=VALUE`` and ``--adapt`` / ``--no-adapt``."""
    overrides = list(args.set or [])
    if getattr(args, "adapt", None) is not None:
        overrides.append(f"adapt.enabled={'true' if args.adapt else 'false'}")
    return overrides


def print_json(obj: Any) -> None:
    json.dump(obj, sys.stdout, indent=2, sort_keys=False, default=str)
    sys.stdout.write("\n")


class Progress:
    """A tqdm bar usable as a ``progress(done, total)`` callback; silent when stderr is no TTY."""

    def __init__(self, desc: str) -> None:
        from tqdm import tqdm

        self._bar = tqdm(desc=desc, unit="it", disable=None, leave=False)

    def __call__(self, done: int, total: int) -> None:
        if self._bar.total != total:
            self._bar.reset(total=total)
        self._bar.n = done
        self._bar.refresh()

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_cli(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse ``argv``, set up logging, call the chosen handler, map input errors to exit 2."""
    args = parser.parse_args(argv)
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    handler: Handler | None = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except (TorchfaceError, MissingExtraError, FileNotFoundError, KeyError) as e:
        msg = e.args[0] if isinstance(e, KeyError) and e.args else e
        print(f"{parser.prog}: error: {msg}", file=sys.stderr)
        return 2
    except OSError as e:  # a path that cannot be written or read: say which, no traceback
        where = f"{e.filename}: " if e.filename else ""
        print(f"{parser.prog}: error: {where}{e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130
