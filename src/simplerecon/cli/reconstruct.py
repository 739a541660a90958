"""``simplerecon reconstruct SCAN [SCAN ...] --out DIR``: depth maps, mesh and scores for scans."""

from __future__ import annotations

import argparse

from simplerecon.core.errors import UserError


def _positive_float(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {s}")
    return v


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "reconstruct",
        help="posed RGB scan(s) -> depth maps, TSDF mesh, scores",
        description=(
            "Predict depth for the keyframes of a scan, fuse them into a mesh and, when the scan has GT depth "
            "or a GT mesh, score them. SCAN is a scan folder, a dataset root holding many scans, or a .txt file "
            "listing scans; with several scans each gets DIR/<scan>/ and DIR/scores.json combines them. "
            "Re-running with the same --out resumes from the depth maps already written."
        ),
    )
    p.add_argument("scans", nargs="+", metavar="SCAN", help="scan folder, dataset root, or .txt list of scans")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--weights",
        metavar="PATH",
        default=None,
        help="model: project checkpoint (.json/.safetensors) or official SimpleRecon .ckpt "
        "(default: the shipped model)",
    )
    p.add_argument(
        "--tuples",
        default="default",
        metavar="TYPE|FILE",
        help="default | dense | offline | dense_offline (chosen from the poses), or a tuple file",
    )
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N (default cpu)")
    p.add_argument("--fuser", choices=("torch", "open3d"), default="torch", help="TSDF backend (default torch)")
    p.add_argument("--voxel-size", type=_positive_float, default=0.04, metavar="M", help="voxel size, metres (0.04)")
    p.add_argument("--max-depth", type=_positive_float, default=3.0, metavar="M", help="fusion max depth, metres (3.0)")
    p.add_argument(
        "--trunc-voxels",
        type=_positive_float,
        default=3.0,
        metavar="N",
        help="TSDF truncation in voxels (3.0, i.e. 12 cm at 4 cm voxels)",
    )
    p.add_argument("--color", action="store_true", help="fuse colour into the mesh")
    p.add_argument("--points", action="store_true", help="also write points.ply (point-cloud fusion)")
    p.add_argument("--video", action="store_true", help="also write depth.mp4")
    p.add_argument("--no-eval", action="store_true", help="do not score against GT")
    p.add_argument("--no-resume", action="store_true", help="recompute depth maps even if present")
    p.add_argument(
        "--mesh-eval-points",
        type=int,
        default=200_000,
        metavar="N",
        help="points sampled on the mesh for mesh metrics (200000)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for torch (default: torch's, 1 when the machine is busy)",
    )
    p.add_argument(
        "--mesh-protocol",
        choices=("transformerfusion", "doubletake", "atlas"),
        default="transformerfusion",
        help="mesh metric protocol (default transformerfusion)",
    )
    p.add_argument(
        "--depth-source",
        choices=("model", "gt"),
        default="model",
        help="gt: fuse the scan's GT depth (same keyframes, model output size) instead of "
        "predictions, to score the upper bound of fusion + protocol",
    )
    p.add_argument(
        "--flip-average",
        action="store_true",
        help="test-time augmentation: also predict each keyframe mirrored left-right and average "
        "the two depths (twice the network work)",
    )
    p.add_argument("--workers", type=int, default=1, metavar="N", help="local worker processes for many scans")
    p.add_argument(
        "--gpus",
        default=None,
        metavar="LIST",
        help="comma-separated CUDA devices for the workers, e.g. 0,1,2,3 (implies --device cuda)",
    )
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from simplerecon.pipeline.many import dist_env, expand_scan_args, reconstruct_many
    from simplerecon.pipeline.reconstruct import (
        configure_threads,
        format_table,
        load_pipeline_model,
        reconstruct_scan,
    )

    if args.workers == 1:
        configure_threads(args.threads)
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    devices = None
    if args.gpus:
        devices = [f"cuda:{g.strip()}" for g in args.gpus.split(",") if g.strip()]
        args.device = "cuda"
    if args.device != "cpu" and not args.device.startswith("cuda"):
        raise UserError(f"--device {args.device}: use cpu, cuda or cuda:N")
    scans = expand_scan_args(args.scans)
    kwargs = dict(
        tuples=args.tuples,
        fuser=args.fuser,
        voxel_size=args.voxel_size,
        max_depth=args.max_depth,
        trunc_voxels=args.trunc_voxels,
        color=args.color,
        points=args.points,
        video=args.video,
        evaluate=not args.no_eval,
        mesh_eval_points=args.mesh_eval_points,
        mesh_protocol=args.mesh_protocol,
        resume=not args.no_resume,
        depth_source=args.depth_source,
        flip_average=args.flip_average,
    )
    _, world, _ = dist_env()
    if len(scans) == 1 and world == 1 and len(args.scans) == 1:
        from simplerecon.data.formats import load_scan

        scan = load_scan(scans[0])
        model = load_pipeline_model(args.weights, args.device)
        res = reconstruct_scan(scan, args.out, model, device=args.device, **kwargs)
        print(format_table([res.summary_row()]))
        _print_outputs(res)
        return 0
    result = reconstruct_many(
        scans, args.out, weights=args.weights, device=args.device, workers=args.workers, devices=devices, **kwargs
    )
    if "table" in result:
        print(result["table"])
        print(f"combined scores: {args.out}/scores.json")
    return 1 if result.get("errors") else 0


def _print_outputs(res) -> None:
    print(
        f"depth maps: {res.out_dir / 'depth'}  ({res.n_predicted} predicted, {res.n_resumed} resumed, "
        f"{res.n_skipped} skipped)"
    )
    print(f"mesh: {res.mesh_path}")
    for label, p in (("points", res.points_path), ("video", res.video_path)):
        if p is not None:
            print(f"{label}: {p}")
    if res.scores is not None:
        print(f"scores: {res.out_dir / 'scores.json'}")
