"""``simplerecon demo [--out DIR] [--frames N]``: the built-in end-to-end demo with an HTML report."""

from __future__ import annotations

import argparse

from simplerecon.cli.options import (
    add_export_option,
    add_model_options,
    add_quiet_option,
    export_formats,
    prepare_cpu,
    show_progress,
)
from simplerecon.core.tables import format_table
from simplerecon.pipeline.config import MESH_EXPORTS, DemoConfig, ReconstructConfig


def add_parser(subparsers) -> argparse.ArgumentParser:
    d = DemoConfig()
    p = subparsers.add_parser(
        "demo",
        help="built-in demo: synthetic room -> depth -> mesh -> report.html",
        description="Render (once, cached) a synthetic room, run the shipped model, fuse, score against the "
        "ground truth and write DIR/report.html (interactive 3D viewer, depth strips, metrics, latency).",
    )
    p.add_argument("--out", default="outputs/demo", metavar="DIR", help="output folder (default outputs/demo)")
    p.add_argument(
        "--frames", type=int, default=d.frames, metavar="N", help=f"frames of the synthetic scan ({d.frames})"
    )
    p.add_argument(
        "--size",
        type=_size,
        default=d.size,
        metavar="WxH",
        help=f"rendered resolution (default {d.size[0]}x{d.size[1]})",
    )
    add_model_options(p, devices="cpu | cuda")
    add_export_option(p, MESH_EXPORTS, ReconstructConfig().exports)
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def _size(s: str) -> tuple[int, int]:
    """argparse type: WIDTHxHEIGHT, each at least 32 pixels."""
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {s!r}") from None
    if w < 32 or h < 32:
        raise argparse.ArgumentTypeError(f"{s}: width and height must be >= 32")
    return w, h


def run(args: argparse.Namespace) -> int:
    from simplerecon.pipeline.demo import run_demo  # lazy: imports torch (keeps `simplerecon --help` fast)

    prepare_cpu(args.threads)
    out = run_demo(
        args.out,
        n_frames=args.frames,
        weights=args.weights,
        size=args.size,
        device=args.device,
        progress=show_progress(args),
        exports=export_formats(args, ReconstructConfig().exports),
    )
    res = out["result"]
    print(format_table([res.summary_row()]))
    print(f"demo finished in {out['time']:.0f} s")
    print(f"report: {out['report'].resolve()}")
    return 0
