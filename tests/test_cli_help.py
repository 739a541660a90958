"""``--help`` of every command: plain text (no reST markup from the docstrings it reuses), documented defaults."""

from __future__ import annotations

import argparse
import re

from simplerecon.cli import build_parser, plain_text

_MARKUP = re.compile(r"``|:[a-z]+:`|\w::$", re.MULTILINE)


def _parsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    """prog -> parser for ``parser`` and every sub-command parser below it."""
    out = {parser.prog: parser}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                out.update(_parsers(sub))
    return out


def _flat(text: str) -> str:
    return " ".join(text.split())  # argparse wraps at spaces, wherever the terminal width puts them


def test_plain_text_strips_literals_roles_and_literal_blocks():
    text = "The ``simplerecon`` command reads a :class:`~simplerecon.data.scan.Scan` (:func:`load_scan`).\nExamples::"
    assert plain_text(text) == "The simplerecon command reads a Scan (load_scan).\nExamples:"
    assert plain_text("`simplerecon weights list` and a::b") == "`simplerecon weights list` and a::b"


def test_no_help_text_shows_rest_markup():
    parsers = _parsers(build_parser())
    # the root, 12 commands, evaluate depth|mesh, weights list|fetch|convert|info
    assert len(parsers) == 19, sorted(parsers)
    for prog, p in parsers.items():
        found = _MARKUP.findall(p.format_help())
        assert not found, f"{prog} --help shows {found}"
    train = parsers["simplerecon train"].format_help()
    assert "simplerecon train: train a depth model" in train and "\nExamples:\n" in train
    assert "resumes from OUT/checkpoints/last.ckpt." in _flat(train)
    assert "The simplerecon console command." in parsers["simplerecon"].format_help()


def test_reconstruct_out_is_optional_with_a_default_like_live():
    parser = build_parser()
    assert parser.parse_args(["reconstruct", "scan"]).out is None  # resolved by the run, from the scan's name
    assert parser.parse_args(["live", "scan"]).out is None
    parsers = _parsers(parser)
    rec = _flat(parsers["simplerecon reconstruct"].format_help())
    assert "--out DIR output folder (default outputs/reconstruct/<scan>; with several scans " in rec
    assert "outputs/reconstruct, one sub-folder per scan)" in rec
    assert "--out DIR output folder (default outputs/live/<scan>)" in _flat(parsers["simplerecon live"].format_help())
