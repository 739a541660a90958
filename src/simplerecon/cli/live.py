"""``simplerecon live SCAN [--every N]``: replay a scan frame by frame through the live reconstructor."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "live",
        help="replay a scan as a live stream: per-frame keyframes, depth, incremental fusion, latency",
        description="Feed the frames of SCAN one at a time, as a phone or robot would deliver them; updates the "
        "mesh every N keyframes and reports p50/p95 latency of depth and fusion.",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default outputs/live/<scan>)")
    p.add_argument("--every", type=int, default=10, metavar="N", help="update the mesh every N keyframes (10)")
    p.add_argument("--weights", default=None, metavar="PATH", help="model weights (default: the shipped model)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for torch (default: torch's, 1 when the machine is busy)",
    )
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--fuser", choices=("torch", "open3d"), default="torch")
    p.add_argument("--voxel-size", type=float, default=0.04, metavar="M")
    p.add_argument("--max-depth", type=float, default=3.0, metavar="M")
    p.add_argument("--no-feature-cache", action="store_true", help="recompute matching features (for comparison)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from simplerecon.core.errors import ScanError, UserError
    from simplerecon.data.formats import load_scan
    from simplerecon.pipeline.live import LiveReconstructor
    from simplerecon.pipeline.reconstruct import (
        check_output_dir,
        configure_threads,
        depth_file_stem,
        drop_bad_poses,
        format_table,
        load_pipeline_model,
    )

    configure_threads(args.threads)
    if args.every < 0:
        raise UserError(f"--every must be >= 0, got {args.every}")
    scan = drop_bad_poses(load_scan(args.scan))
    out = check_output_dir(args.out or Path("outputs") / "live" / depth_file_stem(scan.name))
    model = load_pipeline_model(args.weights, args.device)
    try:
        live = LiveReconstructor(
            model,
            voxel_size=args.voxel_size,
            max_depth=args.max_depth,
            fuser=args.fuser,
            device=args.device,
            mesh_every=args.every,
            use_feature_cache=not args.no_feature_cache,
        )
    except ValueError as e:
        raise UserError(str(e)) from None
    prev_index = None
    for i, frame in enumerate(tqdm(scan.frames, desc=f"live {scan.name}", unit="frame")):
        idx = frame.index if frame.index is not None else i
        gap = 1 if prev_index is None else max(1, idx - prev_index)
        prev_index = idx
        try:
            img, K = frame.load_color()
        except ScanError as e:
            import warnings

            warnings.warn(f"frame {frame.frame_id} skipped: {e}")
            continue
        live.add_frame(img, K, frame.world_T_cam, frame_id=frame.frame_id, gap=gap)
    live.finish(out)
    lat = live.latency()
    rows = [{"stage": k, **lat[k]} for k in ("depth", "fusion", "mesh_update")]
    print(f"{lat['frames']} frames, {lat['keyframes']} keyframes, {lat['predicted']} depth maps")
    print(format_table(rows, ["stage", "n", "p50_ms", "p95_ms", "mean_ms"]))
    print(f"mesh: {out / 'mesh.ply'}\nlatency: {out / 'latency.json'}")
    return 0
