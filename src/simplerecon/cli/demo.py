"""``simplerecon demo [--out DIR] [--frames N]``: the built-in end-to-end demo with an HTML report."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo",
        help="built-in demo: synthetic room -> depth -> mesh -> report.html",
        description="Render (once, cached) a synthetic room, run the shipped model, fuse, score against the "
        "ground truth and write DIR/report.html.",
    )
    p.add_argument("--out", default="outputs/demo", metavar="DIR", help="output folder (default outputs/demo)")
    p.add_argument("--frames", type=int, default=None, metavar="N", help="frames of the synthetic scan (60)")
    p.add_argument("--size", default=None, metavar="WxH", help="rendered resolution (default 320x240)")
    p.add_argument("--weights", default=None, metavar="PATH", help="model weights (default: the shipped model)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for torch (default: torch's, 1 when the machine is busy)",
    )
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from simplerecon.core.errors import UserError
    from simplerecon.pipeline.demo import DEMO_FRAMES, DEMO_SIZE, run_demo
    from simplerecon.pipeline.reconstruct import configure_threads, format_table

    configure_threads(args.threads)
    size = DEMO_SIZE
    if args.size:
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
            assert w >= 32 and h >= 32
            size = (w, h)
        except (ValueError, AssertionError):
            raise UserError(f"--size {args.size}: expected WIDTHxHEIGHT, e.g. 320x240") from None
    out = run_demo(args.out, n_frames=args.frames or DEMO_FRAMES, weights=args.weights, size=size, device=args.device)
    res = out["result"]
    print(format_table([res.summary_row()]))
    print(f"demo finished in {out['time']:.0f} s")
    print(f"report: {out['report'].resolve()}")
    return 0
