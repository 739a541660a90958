"""``simplerecon weights list|fetch|convert|info``: the published weights, one command away.

* ``list`` -- the known checkpoints: architecture preset, training data, published scores, size,
  licence, and whether each is in the local cache.
* ``fetch NAME|URL [--to DIR] [--accept-licence]`` -- download (resumable, verified, atomic) into the
  cache; the stored path is the last line printed.
* ``convert CKPT OUT.safetensors`` -- a pickle checkpoint to the project's safetensors format, once.
* ``info FILE`` -- architecture, parameter count, image size and source metadata of a weights file.
"""

from __future__ import annotations

import argparse
import sys

from simplerecon.core.errors import UserError
from simplerecon.core.paths import check_weights_arg
from simplerecon.core.tables import format_table

__all__ = ["add_parser"]


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "weights",
        help="published weights: list, fetch (download into the cache), convert to safetensors, info",
        description="The published SimpleRecon checkpoints. `fetch` stores them in ~/.cache/simplerecon/weights "
        "(honouring XDG_CACHE_HOME, or SIMPLERECON_WEIGHTS_DIR); `--weights NAME` of reconstruct, live and demo "
        "then loads a fetched name. The official weights are for non-commercial use only.",
    )
    sub = p.add_subparsers(dest="weights_command", metavar="ACTION")
    ls = sub.add_parser("list", help="the known checkpoints, their scores, licence and cache state")
    ls.add_argument("--markdown", action="store_true", help="print a Markdown table")
    fe = sub.add_parser("fetch", help="download a published checkpoint (NAME) or any checkpoint URL")
    fe.add_argument("source", metavar="NAME|URL", help="a name of `simplerecon weights list`, or a URL")
    fe.add_argument("--to", metavar="DIR", default=None, help="store in DIR instead of the cache")
    fe.add_argument(
        "--accept-licence",
        "--accept-license",
        dest="accept_licence",
        action="store_true",
        help="accept the weights' non-commercial licence (asked interactively on a terminal otherwise)",
    )
    fe.add_argument("--quiet", action="store_true", help="no progress bar")
    co = sub.add_parser("convert", help="a pickle checkpoint -> the project's safetensors format")
    co.add_argument("checkpoint", metavar="CKPT", help="checkpoint file (or fetched weights name)")
    co.add_argument("out", metavar="OUT.safetensors", help="output file")
    inf = sub.add_parser("info", help="architecture, parameter count and source of a weights file")
    inf.add_argument("file", metavar="FILE", help=".safetensors or .ckpt file (or fetched weights name)")
    p.set_defaults(func=run, markdown=False)
    return p


def run(args: argparse.Namespace) -> int:
    """Dispatch to the action (``list`` when none is given)."""
    actions = {"list": run_list, "fetch": run_fetch, "convert": run_convert, "info": run_info}
    return actions[args.weights_command or "list"](args)


def _scores(entry) -> str:
    s = entry.scores
    if not s:
        return "-"
    return (
        f"AbsDiff {s['abs_diff']:.4f}  SqRel {s['sq_rel']:.4f}  d<1.05 {s['delta_105']:.2f}  "
        f"Chamfer {s['chamfer_cm']:.2f}cm  F {s['fscore']:.3f}"
    )


def _size(n: int | None) -> str:
    return "unknown" if n is None else f"{n / 1e6:.1f} MB"


def run_list(args: argparse.Namespace) -> int:
    # lazy: the model package imports torch; `simplerecon --help` must not
    from simplerecon.model import registry

    rows = []
    for e in registry.REGISTRY.values():
        cached = registry.cached_file(e.name)
        size, _ = registry.expected_hash(e)
        if size is None and cached is not None and cached.suffix == ".ckpt":
            size = cached.stat().st_size
        rows.append(
            {
                "name": e.name,
                "preset": e.preset,
                "scores (ScanNetv2 test)": _scores(e),
                "size": _size(size),
                "licence": "non-commercial" if e.non_commercial else e.licence,
                "cached": "yes" if cached else "no",
            }
        )
    print(format_table(rows, markdown=args.markdown))
    print()
    for e in registry.REGISTRY.values():
        print(f"{e.name}: {e.title}. Trained on {e.training_data}; scores: {e.scores_source}; source {e.source}")
        print(f"  download: {registry.entry_url(e)}  ({e.licence})")
    print()
    print(
        "The official weights are licensed for NON-COMMERCIAL use only (SimpleRecon / DoubleTake licences); "
        "`simplerecon weights fetch NAME --accept-licence` downloads one into "
        f"{registry.weights_dir()}"
    )
    return 0


def _ask_licence(entry) -> bool:
    """Ask on the terminal whether the user accepts ``entry``'s licence."""
    print(f"{entry.name}: {entry.licence}\n  terms: {entry.licence_url}", file=sys.stderr)
    try:
        answer = input("Do you accept these terms? [y/N] ")
    except EOFError:
        return False
    return answer.strip().lower() in ("y", "yes")


def run_fetch(args: argparse.Namespace) -> int:
    # lazy: the pipeline imports torch; `simplerecon --help` must not
    from simplerecon.model import registry
    from simplerecon.pipeline.weights import fetch_weights

    accept = args.accept_licence
    entry = registry.REGISTRY.get(args.source)
    if entry is not None and not accept and not registry.licence_accepted(entry):
        if not sys.stdin.isatty():
            raise UserError(
                f"{entry.name}: {entry.licence} ({entry.licence_url}); pass --accept-licence to accept it and download"
            )
        if not _ask_licence(entry):
            raise UserError(f"{entry.name}: licence not accepted; nothing downloaded")
        accept = True
    res = fetch_weights(args.source, args.to, accept_licence=accept, progress=not args.quiet)
    state = "downloaded" if res.downloaded else "already present, verified"
    print(f"{state}: {res.size / 1e6:.1f} MB, sha256 {res.sha256}", file=sys.stderr)
    print(res.path)
    return 0


def run_convert(args: argparse.Namespace) -> int:
    if not args.out.endswith(".safetensors"):
        raise UserError(f"{args.out}: the output name must end in .safetensors")
    check_weights_arg(args.checkpoint)  # before torch loads: a wrong path is reported at once
    # lazy: the model package imports torch; `simplerecon --help` must not
    from simplerecon.model.checkpoints import convert_checkpoint

    print(convert_checkpoint(args.checkpoint, args.out))
    return 0


def run_info(args: argparse.Namespace) -> int:
    check_weights_arg(args.file)  # before torch loads: a wrong path is reported at once
    # lazy: the model package imports torch; `simplerecon --help` must not
    from simplerecon.model.checkpoints import describe_checkpoint

    d = describe_checkpoint(args.file)
    width = max(len(k) for k in d)
    for k, v in d.items():
        if k == "parameters":
            v = f"{v:,} ({v / 1e6:.2f} M)"
        elif k == "file_size":
            v = f"{v:,} bytes"
        print(f"{k.ljust(width)}  {v}")
    return 0
