"""``simplerecon export OUT.onnx|OUT.pt2 [--weights W] [--views N] [--precision fp32|fp16]``: the depth network
as an ONNX graph or a ``torch.export`` program (graph contract in :mod:`simplerecon.model.export`)."""

from __future__ import annotations

import argparse
from pathlib import Path

from simplerecon.core.errors import UserError
from simplerecon.core.paths import check_weights_arg

__all__ = ["add_parser", "run"]

PRECISIONS = ("fp32", "fp16")  # simplerecon.model.export.PRECISIONS (not imported: it loads torch)


def _size(s: str) -> tuple[int, int]:
    """argparse type: ``WIDTHxHEIGHT``."""
    try:
        w, h = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 512x384, got {s!r}") from None
    return w, h


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``export`` command to the ``simplerecon`` sub-command parsers; returns its parser."""
    p = subparsers.add_parser(
        "export",
        help="export the depth network to ONNX (.onnx) or a torch.export program (.pt2)",
        description="Export the depth network (the shipped model by default). Inputs: images [1, V, 3, H, W] "
        "(ImageNet-normalised), K [1, V, 4, 4] (intrinsics at H x W), world_T_cam [1, V, 4, 4] (camera-to-world, "
        "metres), reference view first, sources in ascending pose distance; outputs depth [1, 1, H/2, W/2] "
        "(metres), log_depth, argmax_depth and (metadata-MLP models) mask. V is fixed at export. The model "
        "configuration is stored in the file; `reconstruct --runtime onnxruntime` and "
        "simplerecon.model.runtimes.OnnxDepthModel run it.",
    )
    p.add_argument("out", help="output file: NAME.onnx (ONNX, opset 18) or NAME.pt2 (torch.export program)")
    p.add_argument(
        "--weights",
        metavar="PATH",
        default=None,
        help="project checkpoint, official SimpleRecon .ckpt, or a preset name (random weights) "
        "(default: the shipped model)",
    )
    p.add_argument(
        "--views",
        type=int,
        default=None,
        metavar="N",
        help="views per tuple, reference included (default: the model's, 8; metadata-MLP models take only theirs)",
    )
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help="weights and compute (default fp32)")
    p.add_argument(
        "--size",
        type=_size,
        default=None,
        metavar="WxH",
        help="input size in pixels, multiples of 32 (default: the model's)",
    )
    p.add_argument(
        "--no-optimize",
        action="store_true",
        help="ONNX: skip the graph optimiser (faster export, more nodes; runtimes optimise on load anyway)",
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Export the network and print what was written; returns the exit code.

    Raises :class:`UserError` for a bad output name, views, size, weights or a missing ONNX package.
    """
    out = Path(args.out)
    if out.suffix.lower() not in (".onnx", ".pt2"):
        raise UserError(f"{out}: the output must end in .onnx (ONNX) or .pt2 (torch.export program)")
    if out.is_dir():
        raise UserError(f"{out}: is a folder; give a file name ending in {out.suffix}")
    if args.size is not None:
        w, h = args.size
        if w <= 0 or h <= 0 or w % 32 or h % 32:
            raise UserError(f"--size {w}x{h}: width and height must be positive multiples of 32")
    check_weights_arg(args.weights)  # before torch loads: a wrong path is reported at once
    # lazy: torch and the model load only when the command runs, so `simplerecon --help` stays fast
    from simplerecon.model.export import export_onnx, export_program, trace_program
    from simplerecon.pipeline.weights import load_pipeline_model  # lazy: as above

    model = load_pipeline_model(args.weights, "cpu")
    if args.size is not None:
        model.set_image_size(*args.size)
    program = trace_program(model, args.views, args.precision)
    if out.suffix.lower() == ".onnx":
        export_onnx(model, out, program=program, optimize=not args.no_optimize)
    else:
        export_program(model, out, program=program)
    cfg = model.config
    views = args.views or cfg.num_views
    print(
        f"{out}: {cfg.name} model, {cfg.image_width}x{cfg.image_height}, {views} views, {args.precision}, "
        f"{out.stat().st_size / 1e6:.1f} MB; inputs images [1, {views}, 3, {cfg.image_height}, {cfg.image_width}], "
        f"K [1, {views}, 4, 4], world_T_cam [1, {views}, 4, 4]; output depth [1, 1, {cfg.image_height // 2}, "
        f"{cfg.image_width // 2}] (metres)"
    )
    return 0
