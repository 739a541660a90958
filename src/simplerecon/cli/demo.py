"""``simplerecon demo [--out DIR] [--frames N]``: the built-in end-to-end demo with an HTML report."""

from __future__ import annotations

import argparse
from pathlib import Path

from simplerecon.cli.options import (
    add_export_option,
    add_model_options,
    add_quiet_option,
    export_formats,
    prepare_cpu,
    show_progress,
)
from simplerecon.core.paths import check_weights_arg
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
    # before torch loads: a wrong flag or path is reported at once
    DemoConfig(frames=args.frames, size=args.size).validate()
    check_weights_arg(args.weights)
    from simplerecon.pipeline.demo import run_demo  # lazy: imports torch (keeps `simplerecon --help` fast)
    from simplerecon.pipeline.reconstruct import SUMMARY_LEGEND  # lazy: as above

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
    print(f"({SUMMARY_LEGEND})")
    t = out["times"]
    print(
        f"demo finished in {out['time']:.0f} s: model {t['model']:.1f} s, room {t['scene']:.1f} s "
        f"(rendered once, then cached), reconstruction {t['reconstruct']:.1f} s (the report's total time), "
        f"report {t['report']:.1f} s"
    )
    print(f"report: {out['report'].resolve()}  (open in a browser)")
    if res.mesh_path is not None:
        print(f"mesh: {Path(res.mesh_path).resolve()}")
    print(f"depth maps: {(Path(res.out_dir) / 'depth').resolve()}  (<frame>.png uint16 mm, <frame>.npz metres)")
    return 0
