"""``simplerecon live SCAN [--every N] [--realtime [FPS]]``: replay a scan frame by frame through the live
reconstructor, as fast as it goes or, with ``--realtime``, at the capture's own pace
(:mod:`simplerecon.pipeline.realtime`)."""

from __future__ import annotations

import argparse
import warnings

from tqdm import tqdm

from simplerecon.cli.options import (
    add_export_option,
    add_format_option,
    add_fusion_options,
    add_model_options,
    add_precision_option,
    add_quiet_option,
    add_rerun_options,
    bar_disable,
    default_out_dir,
    export_formats,
    fusion_config,
    prepare_cpu,
    report_precision,
    show_progress,
)
from simplerecon.core.errors import ScanError
from simplerecon.core.paths import check_weights_arg, require_path
from simplerecon.core.tables import format_table
from simplerecon.pipeline.config import MESH_EXPORTS, LiveConfig
from simplerecon.pipeline.realtime import DEFAULT_FPS, TIMESTAMP_FORMATS, RealtimeReplay, check_fps, replay_frames

#: Dropped keyframe ids printed at the end of a real-time replay (latency.json lists them all).
_SHOW_DROPPED = 20


def add_parser(subparsers) -> argparse.ArgumentParser:
    d = LiveConfig()
    p = subparsers.add_parser(
        "live",
        help="replay a scan as a live stream: per-frame keyframes, depth, incremental fusion, latency",
        description="Feed the frames of SCAN one at a time, as a phone or robot would deliver them; updates the "
        "mesh every N keyframes and reports p50/p95 latency of depth and fusion.",
    )
    p.add_argument("scan", metavar="SCAN", help="scan folder")
    p.add_argument(
        "--out", default=None, metavar="DIR", help=f"output folder (default {default_out_dir('live')}/<scan>)"
    )
    p.add_argument(
        "--every",
        type=int,
        default=d.mesh_every,
        metavar="N",
        help=f"update the mesh every N keyframes ({d.mesh_every})",
    )
    add_model_options(p, devices="cpu | cuda")
    add_precision_option(p, d.precision)
    add_format_option(p)
    add_fusion_options(p, d.fusion)
    p.add_argument("--no-feature-cache", action="store_true", help="recompute matching features (for comparison)")
    p.add_argument(
        "--workers",
        type=int,
        default=d.workers,
        metavar="N",
        help=f"keyframes predicted at the same time in worker threads ({d.workers}); with N > 1 the "
        "intra-op threads are split between them (--threads T gives each max(1, T // N))",
    )
    p.add_argument(
        "--realtime",
        nargs="?",
        const=f"{DEFAULT_FPS:g}",
        default=None,
        metavar="FPS",
        help="replay at the capture's pace: frames arrive on a clock (the capture's timestamps where the format "
        f"has them: {', '.join(TIMESTAMP_FORMATS)}; else FPS frames per second, default {DEFAULT_FPS:g}); when "
        "depth is busy the newest keyframe is taken and older waiting ones are dropped; prints keyframe lag "
        "(p50/p95/max) and the dropped keyframes, also in latency.json (without FPS, write it after SCAN)",
    )
    p.add_argument("--color", action="store_true", help="fuse colour into the mesh")
    add_export_option(p, MESH_EXPORTS, d.exports)
    add_rerun_options(p)
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def config_from_args(args: argparse.Namespace) -> LiveConfig:
    """The :class:`LiveConfig` the flags describe (validated)."""
    return LiveConfig(
        fusion=fusion_config(args),
        device=args.device,
        mesh_every=args.every,
        use_feature_cache=not args.no_feature_cache,
        color=args.color,
        exports=export_formats(args, LiveConfig().exports),
        rerun=args.rerun,
        rerun_save=args.rerun_save,
        workers=args.workers,
        precision=args.precision,
    ).validate()


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    fps = None if args.realtime is None else check_fps(args.realtime)  # before torch loads, like the path
    require_path(args.scan, "scan folder", kind="dir")  # before torch loads: a wrong path is reported at once
    check_weights_arg(args.weights)
    # lazy: the heavy layers (torch) load only when the command runs, so `simplerecon --help` stays fast
    from simplerecon.data.checks import warn_conventions
    from simplerecon.data.formats import load_scan
    from simplerecon.pipeline.live import LiveReconstructor
    from simplerecon.pipeline.outputs import output_folder
    from simplerecon.pipeline.reconstruct import drop_bad_poses
    from simplerecon.pipeline.scale import ensure_metric
    from simplerecon.pipeline.weights import load_pipeline_model

    threads = prepare_cpu(args.threads)
    if cfg.workers > 1:
        prepare_cpu(max(1, threads // cfg.workers))  # each worker gets its share of the cores
    scan = drop_bad_poses(load_scan(args.scan, format=args.format))
    warn_conventions(scan)  # before any network work
    model = load_pipeline_model(args.weights, args.device)
    scan, _ = ensure_metric(model, scan, precision=cfg.precision, progress=show_progress(args))  # non-metric poses
    report_precision(model, cfg.precision)
    with output_folder(args.out or default_out_dir("live", scan.name)) as out:
        live = LiveReconstructor(model, cfg, name=scan.name)
        try:
            stats = None if fps is None else _replay_realtime(scan, live, fps, show_progress(args))
            if stats is None:
                _replay(scan, live, show_progress(args))
        finally:
            live.finish(out)
    lat = live.latency()
    rows = [{"stage": k, **lat[k]} for k in ("depth", "fusion", "mesh_update")]
    print(f"{lat['frames']} frames, {lat['keyframes']} keyframes, {lat['predicted']} depth maps")
    print(format_table(rows, ["stage", "n", "p50_ms", "p95_ms", "mean_ms"]))
    if stats is not None:
        print(stats.line())
        if stats.dropped:
            shown = ", ".join(str(i) for i in stats.dropped[:_SHOW_DROPPED])
            more = f" and {len(stats.dropped) - _SHOW_DROPPED} more" if len(stats.dropped) > _SHOW_DROPPED else ""
            print(f"dropped keyframes: {shown}{more} (all in latency.json; the mesh is made from the kept ones)")
    print(f"mesh: {out / 'mesh.ply'}")
    for fmt in cfg.exports:
        print(f"mesh: {out / f'mesh.{fmt}'}")
    if cfg.rerun_save:
        print(f"rerun recording: {cfg.rerun_save}")
    print(f"latency: {out / 'latency.json'}")
    return 0


def _replay_realtime(scan, live, fps: float, progress: bool = True):
    """Replay ``scan`` through ``live`` on the capture's clock (:class:`RealtimeReplay`); returns its stats."""
    frames, clock = replay_frames(scan, live.size, fps)
    with tqdm(
        total=len(frames), desc=f"live {scan.name} ({clock})", unit="frame", disable=bar_disable(progress)
    ) as bar:
        return RealtimeReplay(live, on_frame=lambda _r: bar.update()).run(frames, clock, warm_up=True)


def _replay(scan, live, progress: bool = True) -> None:
    """Offer every frame of ``scan`` to ``live`` in capture order, with the gaps of dropped frames.

    Frames are loaded at the network's input size with the scan's own resize filter, exactly as
    ``reconstruct`` loads them, so both modes give the same depth for the same keyframe and sources.
    """
    prev_index = None
    for i, frame in enumerate(tqdm(scan.frames, desc=f"live {scan.name}", unit="frame", disable=bar_disable(progress))):
        idx = frame.index if frame.index is not None else i
        gap = 1 if prev_index is None else max(1, idx - prev_index)
        prev_index = idx
        try:
            # decoded only if the frame becomes a keyframe (most frames are not)
            live.add_frame(
                lambda f=frame: f.load_color(live.size)[0],
                frame.K_at(live.size),
                frame.world_T_cam,
                frame_id=frame.frame_id,
                gap=gap,
            )
        except ScanError as e:
            warnings.warn(f"frame {frame.frame_id} skipped: {e}", stacklevel=2)
