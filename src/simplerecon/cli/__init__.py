"""The ``simplerecon`` console command.

Each subcommand lives in its own module that defines ``add_parser(subparsers)``; the parser
it adds sets ``func`` (called with the parsed namespace, returning an exit code). Command modules import
only argparse and config dataclasses at the top and the heavy layers inside ``func``, so
``simplerecon --help`` does not import torch. Errors of the package's hierarchy
(:class:`~simplerecon.core.errors.SimpleReconError`) become one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import re
import sys

from simplerecon.core.errors import SimpleReconError, UserError


def _busy_at_start() -> bool:
    """Whether the 1-minute load average already fills the usable cores (True where it cannot be read)."""
    try:
        return os.getloadavg()[0] >= max(1, len(os.sched_getaffinity(0)))
    except (OSError, AttributeError):
        return True


# Before torch is imported: with busy-waiting OpenMP threads a shared or oversubscribed CPU runs the
# network 10-30x slower, so a busy machine gets passive waiting. On an idle one OpenMP's default is kept:
# passive waiting costs inference nothing measurable there but makes the many small operations of a
# training step (reconstruct --adapt, train) 1.6x slower (1.94 against 1.22 s per adaptation step).
if _busy_at_start():
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__all__ = ["COMMANDS", "HelpParser", "UserError", "build_parser", "main", "plain_text"]

# name -> module; order is the order of ``--help``.
COMMANDS: dict[str, str] = {
    "demo": "simplerecon.cli.demo",
    "info": "simplerecon.cli.info",
    "convert": "simplerecon.cli.convert",
    "pose": "simplerecon.cli.pose",
    "reconstruct": "simplerecon.cli.reconstruct",
    "live": "simplerecon.cli.live",
    "synth": "simplerecon.cli.synth",
    "tuples": "simplerecon.cli.tuples",
    "evaluate": "simplerecon.cli.evaluate",
    "train": "simplerecon.cli.train",
    "weights": "simplerecon.cli.weights",
    "export": "simplerecon.cli.export",
}


# reST markup of the docstrings that help texts reuse: ``literal``, :role:`~dotted.Name`, a literal-block "::"
_ROLE = re.compile(r":[a-z]+:`~?(?:[\w.]*\.)?([^`]+)`")
_LITERAL = re.compile(r"``([^`]+)``")
_BLOCK = re.compile(r"(\w)::$", re.MULTILINE)


def plain_text(text: str) -> str:
    """``text`` without reST markup: ``x`` -> x, :class:`~a.B` -> B, a line ending in "Examples::" -> "Examples:"."""
    return _BLOCK.sub(r"\1:", _LITERAL.sub(r"\1", _ROLE.sub(r"\1", text)))


class _PlainTextMixin:
    """Help formatter part that strips reST markup before the text is wrapped (see :func:`plain_text`)."""

    def _format_text(self, text: str) -> str:
        return super()._format_text(plain_text(text))  # type: ignore[misc]  (argparse.HelpFormatter's)

    def _expand_help(self, action: argparse.Action) -> str:
        return plain_text(super()._expand_help(action))  # type: ignore[misc]


class HelpParser(argparse.ArgumentParser):
    """ArgumentParser whose help shows no reST markup, whatever formatter class a command picks.

    Sub-command parsers are made with the class of their parent, so every ``simplerecon`` parser is one.
    """

    def __init__(self, *args, formatter_class: type[argparse.HelpFormatter] = argparse.HelpFormatter, **kwargs):
        plain = type(f"Plain{formatter_class.__name__}", (_PlainTextMixin, formatter_class), {})
        super().__init__(*args, formatter_class=plain, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    """The ``simplerecon`` parser with every built sub-command (imports no heavy layer)."""
    parser = HelpParser(prog="simplerecon", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS.values():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as e:
            if e.name == module:  # command not built in this version
                continue
            raise
        mod.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except (SimpleReconError, FileNotFoundError, NotADirectoryError, PermissionError) as e:
        print(f"simplerecon {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; outputs written so far are kept and the run can be resumed", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
