"""Checks of the paths a user names, importing nothing heavy.

The command line runs these before it imports torch, so a wrong path is reported in a fraction of a
second even on a busy machine; the library layers call the same functions, so a path has one check
and one message wherever it is given.

* :func:`require_path` -- a path that must exist (optionally a file, or a folder).
* :func:`scan_arg_paths` -- the folders named by scan arguments (folders, dataset roots, ``.txt`` lists).
* :func:`check_weights_arg` -- a ``--weights`` value that names a file must exist.
* :func:`user_cache_dir` -- the package's cache folder, ``$XDG_CACHE_HOME/simplerecon``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Literal

from simplerecon.core.errors import UserError

__all__ = ["WEIGHTS_SUFFIXES", "check_weights_arg", "require_path", "scan_arg_paths", "user_cache_dir"]

#: File endings of weights files (project safetensors/json, official and training checkpoints, torch pickles).
WEIGHTS_SUFFIXES = (".safetensors", ".json", ".ckpt", ".pt", ".pth")


def require_path(
    path: str | os.PathLike, what: str, kind: Literal["any", "file", "dir"] = "any", option: str | None = None
) -> Path:
    """``path`` as a :class:`Path` if it exists (and is a ``kind``); else :class:`UserError`.

    ``what`` names the thing in the message, e.g. ``"scan folder"`` gives ``"<path>: scan folder not
    found"``; ``option`` (e.g. ``"--gt"``) is put in front of the path when the flag is the clearer name.
    """
    p = Path(path)
    where = f"{option} {p}" if option else str(p)
    if not p.exists():
        raise UserError(f"{where}: {what} not found")
    if kind == "dir" and not p.is_dir():
        raise UserError(f"{where}: not a folder (expected a {what})")
    if kind == "file" and not p.is_file():
        raise UserError(f"{where}: is a folder (expected a {what})")
    return p


def scan_arg_paths(args: Sequence[str | os.PathLike]) -> list[Path]:
    """The folders scan arguments name, each checked to exist; no layout detection (that needs the readers).

    An argument is a folder (a scan or a dataset root) or a ``.txt`` file listing one such folder per
    line (relative paths are relative to the file; ``#`` comments allowed; lists may name lists).
    Raises :class:`UserError` naming the first missing path, a file that is no list, or an empty list.
    """
    out: list[Path] = []
    for a in args:
        p = require_path(a, "scan folder")
        if p.is_file() and p.suffix == ".txt":
            lines = [ln.split("#", 1)[0].strip() for ln in p.read_text().splitlines()]
            sub = [q if Path(q).is_absolute() else str(p.parent / q) for q in lines if q]
            if not sub:
                raise UserError(f"{p}: scan list is empty")
            out += scan_arg_paths(sub)
        elif not p.is_dir():
            raise UserError(f"{p}: not a scan folder, dataset root or .txt list of scans")
        else:
            out.append(p)
    return out


def check_weights_arg(weights: str | os.PathLike | None) -> None:
    """Raise :class:`UserError` if ``weights`` names a file (a folder separator or a weights file ending)
    that does not exist.

    A bare name (published weights, a preset) is left to the model loader, which knows the names;
    None (the shipped model) passes.
    """
    if weights is None:
        return
    s = str(weights)
    looks_like_file = os.sep in s or "/" in s or s.lower().endswith(WEIGHTS_SUFFIXES)
    if looks_like_file and not Path(s).exists():
        raise UserError(f"{s}: weights file not found (see `simplerecon weights list` for the published names)")


def user_cache_dir(*parts: str) -> Path:
    """``$XDG_CACHE_HOME/simplerecon/<parts>`` (``~/.cache/simplerecon/...`` when the variable is unset):
    the one root of the package's caches (fetched weights, exported networks, compiled kernels, demo data)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base, "simplerecon", *parts)
