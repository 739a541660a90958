"""``simplerecon info SCAN``: what a capture holds and whether its conventions look right."""

from __future__ import annotations

import argparse
import warnings

from simplerecon.cli.options import add_format_option
from simplerecon.core.paths import require_path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "info",
        help="what a capture holds: format, frames, resolutions, intrinsics, trajectory, warnings",
        description="Read SCAN as reconstruct would and print its format, frames, image and depth resolution, "
        "intrinsics, trajectory length and extent, median keyframe baseline, dropped frames with reasons and "
        "every warning (including convention checks: pose direction, camera axes, scale, orientation).",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    add_format_option(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    require_path(args.scan, "scan folder", kind="dir")  # before torch loads: a wrong path is reported at once
    # lazy: the data layer imports torch (keeps `simplerecon --help` fast)
    from simplerecon.data.checks import check_conventions
    from simplerecon.data.formats import load_scan
    from simplerecon.data.summary import summarize

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scan = load_scan(args.scan, format=args.format)
    info = summarize(scan)
    for key, value in info.items():
        print(f"{key + ':':<26}{value}")
    if scan.dropped:
        print(f"dropped frames ({len(scan.dropped)}):")
        for fid, reason in scan.dropped[:20]:
            print(f"  {fid}: {reason}")
        if len(scan.dropped) > 20:
            print(f"  ... {len(scan.dropped) - 20} more")
    found = [str(w.message) for w in caught if "dropped" not in str(w.message)] + check_conventions(scan)
    print(f"warnings ({len(found)}):" if found else "warnings: none")
    for msg in found:
        print(f"  {msg}")
    return 0
