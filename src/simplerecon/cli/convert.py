"""``simplerecon convert SCAN OUT --to scannet|generic``: write any readable capture in those layouts."""

from __future__ import annotations

import argparse
from pathlib import Path

from simplerecon.cli.options import add_format_option, add_quiet_option, show_progress
from simplerecon.core.errors import UserError
from simplerecon.core.paths import require_path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "convert",
        help="write any readable capture in the ScanNet exported layout or the generic folder layout",
        description="Read SCAN (any supported format) and write it under OUT/<scan> in the chosen layout: colour "
        "undistorted at the calibrated size, depth registered to it (uint16 mm), camera-to-world poses in OpenCV "
        "axes, metres.",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    p.add_argument("out", metavar="OUT", help="output root (the scan is written to OUT/<scan name>)")
    p.add_argument("--to", choices=("scannet", "generic"), default="generic", help="layout to write (default generic)")
    add_format_option(p)
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    require_path(args.scan, "scan folder", kind="dir")  # before torch loads: a wrong path is reported at once
    if Path(args.out).exists() and not Path(args.out).is_dir():
        raise UserError(f"{args.out}: exists and is not a folder (OUT is the output root)")
    # lazy: the data layer imports torch (keeps `simplerecon --help` fast)
    from simplerecon.data.convert import convert_scan
    from simplerecon.data.formats import load_scan

    scan = load_scan(args.scan, format=args.format)
    out = convert_scan(scan, args.out, to=args.to, progress=show_progress(args))
    print(f"{len(scan)} frames of {scan.name} ({scan.format}) written as {args.to}: {out}")
    return 0
