"""``simplerecon pose INPUT OUT``: a video or a folder of photos -> a posed, metric scan folder (COLMAP)."""

from __future__ import annotations

import argparse
from pathlib import Path

from simplerecon.cli.options import add_model_options, add_quiet_option, positive_float, prepare_cpu, show_progress
from simplerecon.core.errors import UserError
from simplerecon.core.paths import check_weights_arg, require_path
from simplerecon.sfm.config import MAPPERS, MATCHERS, PoseConfig


def add_pose_options(p: argparse.ArgumentParser) -> None:
    """Sampling, registration and scale flags (PoseConfig defaults); shared with ``reconstruct``."""
    d = PoseConfig()
    g = p.add_argument_group("poses for a video or photo folder (pycolmap)")
    g.add_argument("--fps", type=positive_float, default=d.fps, help=f"video frames kept per second ({d.fps:g})")
    g.add_argument(
        "--max-frames", type=int, default=d.max_frames, metavar="N", help=f"at most N frames ({d.max_frames})"
    )
    g.add_argument(
        "--matcher",
        choices=MATCHERS,
        default=d.matcher,
        help=f"feature matching: sequential (video), exhaustive (small photo sets), auto: exhaustive up to "
        f"{d.exhaustive_max} frames ({d.matcher})",
    )
    g.add_argument(
        "--mapper",
        choices=MAPPERS,
        default=d.mapper,
        help=f"COLMAP mapper tried first ({d.mapper}; the other if it fails)",
    )
    g.add_argument(
        "--scale",
        type=positive_float,
        default=None,
        metavar="M",
        help="metres per pose unit, if known (default: estimated by the network)",
    )
    g.add_argument(
        "--known-distance",
        nargs=3,
        default=None,
        metavar=("FRAME_A", "FRAME_B", "METRES"),
        help="the true distance between the camera positions of two frames (names without extension)",
    )


def pose_config(args: argparse.Namespace) -> PoseConfig:
    return PoseConfig(fps=args.fps, max_frames=args.max_frames, matcher=args.matcher, mapper=args.mapper).validate()


def known_distance(args: argparse.Namespace) -> tuple[str, str, float] | None:
    if args.known_distance is None:
        return None
    a, b, m = args.known_distance
    try:
        metres = float(m)
    except ValueError:
        raise UserError(f"--known-distance: the distance must be a number of metres, got {m!r}") from None
    if not metres > 0:
        raise UserError(f"--known-distance: the distance must be > 0, got {metres}")
    return a, b, metres


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "pose",
        help="video or photo folder -> posed metric scan folder (COLMAP via pycolmap)",
        description=(
            "Sample the sharp frames of a video (or take a folder of photos), register them with COLMAP "
            "(pycolmap, CPU) and set the metric scale: --scale or --known-distance when given, else estimated by "
            "the depth network. OUT becomes a scan folder (images/, sparse/0/, scale.txt, pose.json) that "
            "`simplerecon reconstruct OUT` reads."
        ),
    )
    p.add_argument("input", metavar="INPUT", help="video file (mp4, mov, avi, ...) or folder of images")
    p.add_argument("out", metavar="OUT", help="scan folder to write")
    add_pose_options(p)
    add_model_options(p)
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    require_path(args.input, "video file or image folder")
    cfg, dist = pose_config(args), known_distance(args)
    check_weights_arg(args.weights)
    prepare_cpu(args.threads)
    from simplerecon.pipeline.posing import pose_capture  # lazy: loads torch; keeps the command line fast

    model = None
    if args.scale is None and dist is None:
        from simplerecon.pipeline.weights import load_pipeline_model  # lazy: loads torch; keeps the command line fast

        model = load_pipeline_model(args.weights, args.device)
    res = pose_capture(
        args.input, args.out, cfg, scale=args.scale, known_distance=dist, model=model,
        progress=show_progress(args), verbose=args.verbose,
    )  # fmt: skip
    print_pose_summary(res)
    print(f"next: simplerecon reconstruct {Path(args.out)}")
    return 0


def print_pose_summary(res) -> None:
    s, sc = res.sfm, res.scale
    print(
        f"registered {s.registered} of {s.frames} frames ({s.mapper} mapper; models {s.model_sizes}); camera "
        f"{s.camera_model} {', '.join(f'{v:.4g}' for v in s.camera_params)}"
    )
    spread = f" (spread {100 * sc['spread']:.1f} %)" if "spread" in sc else ""
    print(f"scale: {sc['scale']:.5g} m per model unit{spread}, {sc['method']}")
    for f in sc.get("fragments", []):
        fix = f"x{f['correction']:.3f} against the global model's"
        print(f"  fragment {f['model']} ({f['frames']} frames): scale estimated on its own, {fix}")
    print(f"scan folder: {res.scan_dir}  ({res.seconds:.1f} s)")
