"""``simplerecon tuples SCAN --type default|dense|offline|dense_offline|train --out FILE``."""

from __future__ import annotations

import argparse
import sys
import warnings

from simplerecon.cli.options import add_format_option
from simplerecon.core.errors import FrameDroppedWarning, UserError
from simplerecon.core.paths import require_path

TYPES = ("default", "dense", "offline", "dense_offline", "train")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tuples",
        help="write a keyframe tuple file (scan ref src1 ... src7) for one scan or a dataset root",
        description=(
            "Choose reference/source frame tuples with the DeepVideoMVS rules and write them in the "
            "official tuple file format. SCAN is one scan folder or a folder holding several scans."
        ),
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder (ScanNet, SensReader, 7-Scenes, generic) or dataset root")
    p.add_argument("--type", dest="kind", choices=TYPES, default="default", help="tuple type (default: %(default)s)")
    p.add_argument("--out", required=True, metavar="FILE", help="tuple file to write")
    add_format_option(p)
    p.add_argument("--num-sources", type=int, default=7, help="source frames per tuple (default: %(default)s)")
    p.add_argument(
        "--seed", type=int, default=42, help="seed for filling short tuples / shuffling (default: %(default)s)"
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if args.num_sources < 1:
        raise UserError(f"--num-sources must be >= 1, got {args.num_sources}")
    root = require_path(args.scan, "scan folder", kind="dir")  # before torch loads: reported at once
    # lazy: the data layer imports torch; importing it here keeps `simplerecon --help` fast
    from simplerecon.data.formats import detect_format, list_scans, load_scan
    from simplerecon.data.tuples import make_tuples, write_tuples  # lazy: as above

    if args.format == "auto" and root.is_dir() and detect_format(root) is None:
        paths = list_scans(root)
        if not paths:
            load_scan(root)  # raises the unknown-layout ScanError naming the path
    else:
        paths = [root]
    tuples = []
    for p in paths:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", FrameDroppedWarning)
            scan = load_scan(p, args.format)
        del caught  # summarised below instead of one warning per frame
        for fid, reason in scan.dropped[:3]:
            print(f"warning: {scan.name}: frame {fid} dropped: {reason}", file=sys.stderr)
        t = make_tuples(scan, args.kind, num_sources=args.num_sources, seed=args.seed)
        extra = f", {len(scan.dropped)} frames dropped" if scan.dropped else ""
        print(f"{scan.name}: {len(scan)} frames, {len(t)} {args.kind} tuples{extra}")
        tuples.extend(t)
    out = write_tuples(args.out, tuples)
    print(f"wrote {len(tuples)} tuples to {out}")
    return 0
