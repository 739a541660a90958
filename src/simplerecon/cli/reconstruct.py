"""``simplerecon reconstruct SCAN [SCAN ...] [--out DIR]``: depth maps, mesh and scores for scans."""

from __future__ import annotations

import argparse
from pathlib import Path

from simplerecon.cli.options import (
    add_export_option,
    add_format_option,
    add_fusion_options,
    add_model_options,
    add_precision_option,
    add_quiet_option,
    add_rerun_options,
    default_out_dir,
    export_formats,
    fusion_config,
    prepare_cpu,
    report_precision,
    show_progress,
)
from simplerecon.cli.pose import add_pose_options, known_distance, pose_config, print_pose_summary
from simplerecon.core.errors import UserError
from simplerecon.core.paths import check_weights_arg, scan_arg_paths
from simplerecon.core.tables import format_table
from simplerecon.evaluation.protocols import PROTOCOLS
from simplerecon.pipeline.config import DEPTH_SOURCES, MESH_EXPORTS, RUNTIMES, TUPLE_CHOICES, ReconstructConfig
from simplerecon.selfsup.config import AdaptConfig
from simplerecon.sfm.config import is_video


def add_parser(subparsers) -> argparse.ArgumentParser:
    d = ReconstructConfig()
    p = subparsers.add_parser(
        "reconstruct",
        help="posed RGB scan(s) -> depth maps, TSDF mesh, scores",
        description=(
            "Predict depth for the keyframes of a scan, fuse them into a mesh and, when the scan has GT depth "
            "or a GT mesh, score them. Writes DIR/mesh.ply, DIR/mesh.glb and DIR/report.html (open it in a "
            "browser: interactive 3D viewer, depth strips, metrics, latency; works offline). SCAN is a scan "
            "folder, a dataset root holding many scans, or a .txt file listing scans; with several scans each "
            "gets DIR/<scan>/ and DIR/scores.json combines them. "
            "Re-running with the same --out resumes from the depth maps already written."
        ),
    )
    p.add_argument(
        "scans",
        nargs="+",
        metavar="SCAN",
        help="scan folder, dataset root, or .txt list of scans; or one video file or folder of photos without "
        "poses (posed first, as `simplerecon pose` does, into DIR/scan)",
    )
    p.add_argument(
        "--out",
        default=None,
        metavar="DIR",
        help=f"output folder (default {default_out_dir('reconstruct')}/<scan>; with several scans "
        f"{default_out_dir('reconstruct')}, one sub-folder per scan)",
    )
    add_model_options(p)
    add_precision_option(p, d.precision)
    add_format_option(p)
    p.add_argument(
        "--tuples",
        default=d.tuples,
        metavar="TYPE|FILE",
        help=f"{' | '.join(TUPLE_CHOICES)} (chosen from the poses), or a tuple file (default {d.tuples})",
    )
    add_fusion_options(p, d.fusion)
    _add_consistency_options(p, d)
    p.add_argument("--color", action="store_true", help="fuse colour into the mesh")
    p.add_argument("--points", action="store_true", help="also write points.ply (point-cloud fusion)")
    p.add_argument("--video", action="store_true", help="also write depth.mp4")
    add_export_option(p, MESH_EXPORTS, d.exports)
    p.add_argument("--no-report", action="store_true", help="do not write report.html")
    p.add_argument("--no-eval", action="store_true", help="do not score against GT")
    p.add_argument("--no-resume", action="store_true", help="recompute depth maps even if present")
    _add_scoring_options(p, d)
    _add_adapt_options(p)
    add_pose_options(p)
    p.add_argument(
        "--runtime",
        choices=RUNTIMES,
        default=d.runtime,
        help="where the depth network runs: torch, or onnxruntime / openvino on the CPU (the network is exported "
        "once per weights and cached)",
    )
    p.add_argument("--workers", type=int, default=1, metavar="N", help="local worker processes for many scans")
    p.add_argument(
        "--gpus",
        default=None,
        metavar="LIST",
        help="comma-separated CUDA devices for the workers, e.g. 0,1,2,3 (implies --device cuda)",
    )
    add_rerun_options(p)
    p.add_argument(
        "--rerun-mesh-every",
        type=int,
        default=d.rerun_mesh_every,
        metavar="N",
        help=f"with --rerun/--rerun-save: log the growing mesh every N keyframes ({d.rerun_mesh_every}; 0: at the end)",
    )
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def _add_consistency_options(p: argparse.ArgumentParser, d: ReconstructConfig) -> None:
    """``--consistency-views``, ``--consistency-tol``, ``--consistency-min-views`` (FusionConfig defaults)."""
    f = d.fusion
    p.add_argument(
        "--consistency-views",
        type=int,
        default=f.consistency_views,
        metavar="K",
        help="multi-view consistency filter before fusion: compare each keyframe's depth with its K nearest "
        f"keyframes (before and after it) and drop the pixels they do not confirm ({f.consistency_views}; 0: off)",
    )
    p.add_argument(
        "--consistency-tol",
        type=float,
        default=f.consistency_tol,
        metavar="FRAC",
        help=f"relative depth tolerance of the consistency filter ({f.consistency_tol:g} = "
        f"{100 * f.consistency_tol:g} %%)",
    )
    p.add_argument(
        "--consistency-min-views",
        type=int,
        default=f.consistency_min_views,
        metavar="N",
        help=f"neighbours that must confirm a pixel (fewer where fewer neighbours see it) ({f.consistency_min_views})",
    )


def _add_adapt_options(p: argparse.ArgumentParser) -> None:
    """``--adapt``, ``--adapt-steps``, ``--save-adapted`` (AdaptConfig defaults)."""
    a = AdaptConfig()
    p.add_argument(
        "--adapt",
        action="store_true",
        help="before predicting, fine-tune a copy of the network on the scan's own frames and poses "
        "(self-supervised: photometric, smoothness and multi-view consistency losses; "
        f"{a.epochs:g} passes over the keyframes, at least {a.min_steps} steps; reads no depth). "
        "The loss before and after goes in the report",
    )
    p.add_argument(
        "--adapt-steps",
        type=int,
        default=None,
        metavar="N",
        help="adaptation steps (implies --adapt; default: from the number of keyframes)",
    )
    p.add_argument(
        "--save-adapted",
        default=None,
        metavar="FILE",
        help="with --adapt: write the adapted weights to FILE.safetensors ({scan} is replaced by the scan's "
        "name), for `live --weights FILE` or a re-run",
    )


def adapt_config(args: argparse.Namespace) -> AdaptConfig | None:
    """The adaptation the flags ask for (None: none)."""
    if args.adapt_steps is not None:
        if args.adapt_steps < 0:
            raise UserError(f"--adapt-steps must be >= 0, got {args.adapt_steps}")
        return AdaptConfig(steps=args.adapt_steps) if args.adapt_steps > 0 else None
    return AdaptConfig() if args.adapt else None


def _add_scoring_options(p: argparse.ArgumentParser, d: ReconstructConfig) -> None:
    """``--mesh-eval-points``, ``--mesh-protocol``, ``--cull-gt``, ``--depth-source``, ``--flip-average``."""
    p.add_argument(
        "--mesh-eval-points",
        type=int,
        default=d.mesh_eval_points,
        metavar="N",
        help=f"points sampled on the mesh for mesh metrics ({d.mesh_eval_points})",
    )
    p.add_argument(
        "--mesh-protocol",
        choices=PROTOCOLS,
        default=d.mesh_protocol,
        help=f"mesh metric protocol (default {d.mesh_protocol})",
    )
    p.add_argument(
        "--cull-gt",
        action="store_true",
        help="mesh completion/recall only on the GT surface the cameras saw within --max-depth (for whole-room "
        "synthetic or Replica GT meshes; off: the published protocols)",
    )
    p.add_argument(
        "--depth-source",
        choices=DEPTH_SOURCES,
        default=d.depth_source,
        help="gt: fuse the scan's GT depth (same keyframes, model output size) instead of "
        "predictions, to score the upper bound of fusion + protocol",
    )
    p.add_argument(
        "--flip-average",
        action="store_true",
        help="test-time augmentation: also predict each keyframe mirrored left-right and average "
        "the two depths (twice the network work)",
    )


def config_from_args(args: argparse.Namespace) -> ReconstructConfig:
    """The :class:`ReconstructConfig` the flags describe (validated)."""
    return ReconstructConfig(
        tuples=args.tuples,
        scan_format=args.format,
        runtime=args.runtime,
        precision=args.precision,
        fusion=fusion_config(args).replace(
            consistency_views=args.consistency_views,
            consistency_tol=args.consistency_tol,
            consistency_min_views=args.consistency_min_views,
        ),
        device=args.device,
        color=args.color,
        points=args.points,
        video=args.video,
        evaluate=not args.no_eval,
        mesh_eval_points=args.mesh_eval_points,
        mesh_protocol=args.mesh_protocol,
        cull_gt=args.cull_gt,
        resume=not args.no_resume,
        depth_source=args.depth_source,
        flip_average=args.flip_average,
        exports=export_formats(args, ReconstructConfig().exports),
        report=not args.no_report,
        rerun=args.rerun,
        rerun_save=args.rerun_save,
        rerun_mesh_every=args.rerun_mesh_every,
        progress=show_progress(args),
        adapt=adapt_config(args),
        save_adapted=args.save_adapted,
    ).validate()


def check_args(args: argparse.Namespace) -> tuple[ReconstructConfig, list[str] | None]:
    """The run's config and CUDA devices (``--gpus``), after checking every flag and input path.

    Imports nothing heavy: a wrong path or flag is reported before torch loads (seconds on a busy machine).
    """
    if args.workers < 1:
        raise UserError(f"--workers must be >= 1, got {args.workers}")
    devices = None
    if args.gpus:
        devices = [f"cuda:{g.strip()}" for g in args.gpus.split(",") if g.strip()]
        args.device = "cuda"
    if args.device != "cpu" and not args.device.startswith("cuda"):
        raise UserError(f"--device {args.device}: use cpu, cuda or cuda:N")
    cfg = config_from_args(args)
    if not _video_arg(args.scans):
        scan_arg_paths(args.scans)
    pose_config(args)  # the pose flags are checked here too, before the model loads
    known_distance(args)
    if cfg.tuples not in TUPLE_CHOICES and not Path(cfg.tuples).is_file():
        # the same message as the pipeline's own check (plan_tuples), here before the model loads
        raise UserError(f"--tuples {cfg.tuples}: not one of {', '.join(TUPLE_CHOICES)} and no such tuple file")
    check_weights_arg(args.weights)
    return cfg, devices


def run(args: argparse.Namespace) -> int:
    cfg, devices = check_args(args)
    # lazy: the heavy layers (torch) load only when the command runs, so `simplerecon --help` stays fast
    from simplerecon.core.io import atomic_write_json
    from simplerecon.pipeline.many import dist_env, expand_scan_args, reconstruct_many
    from simplerecon.pipeline.posing import needs_pose
    from simplerecon.pipeline.reconstruct import SUMMARY_LEGEND, Reconstructor
    from simplerecon.pipeline.weights import load_pipeline_model, with_runtime

    if args.workers == 1:
        prepare_cpu(args.threads)
    scans = [Path(args.scans[0])] if needs_pose(args.scans[0]) else expand_scan_args(args.scans)
    _, world, _ = dist_env()
    if cfg.rerun_save and "{scan}" not in cfg.rerun_save and (len(scans) > 1 or world > 1):
        p = Path(cfg.rerun_save)  # one recording per scan
        cfg = cfg.replace(rerun_save=str(p.with_name(f"{p.stem}-{{scan}}{p.suffix}")))
    if cfg.save_adapted and "{scan}" not in cfg.save_adapted and (len(scans) > 1 or world > 1):
        p = Path(cfg.save_adapted)  # one weights file per scan
        cfg = cfg.replace(save_adapted=str(p.with_name(f"{p.stem}-{{scan}}{p.suffix}")))
    if len(scans) == 1 and world == 1 and len(args.scans) == 1:
        model = load_pipeline_model(args.weights, args.device)
        scan, out, scale = _single_scan(args, scans[0], model, cfg)
        model = with_runtime(model, cfg.runtime, args.threads)
        report_precision(model, cfg.precision)
        res = Reconstructor(model, cfg).run(scan, out)
        if scale is not None:
            atomic_write_json(out / "scale.json", scale)
        print(format_table([res.summary_row()]))
        print(f"({SUMMARY_LEGEND})")
        print(f"finished in {res.total_time:.1f} s")
        _print_outputs(res)
        return 0
    out = args.out or default_out_dir("reconstruct")  # each scan in <out>/<scan>, as with one scan
    result = reconstruct_many(scans, out, weights=args.weights, workers=args.workers, devices=devices, config=cfg)
    if "table" in result:
        print(result["table"])
        print(f"combined scores: {out}/scores.json")
    return 1 if result.get("errors") else 0


def _video_arg(scans: list[str]) -> bool:
    """One scan argument that is a video file (checked without the heavy layers)."""
    return len(scans) == 1 and is_video(scans[0])


def _single_scan(args: argparse.Namespace, path: Path, model, cfg: ReconstructConfig):
    """The scan to reconstruct, its output folder and the scale record (None: the poses were metric).

    A video or photo folder is posed first into ``<out>/scan``; a scan whose poses are not metric gets
    ``--scale`` or the network's estimate."""
    from simplerecon.data.formats import load_scan  # lazy: loads torch; keeps the command line fast
    from simplerecon.pipeline.posing import needs_pose, pose_capture  # lazy: loads torch; keeps the command line fast
    from simplerecon.pipeline.scale import ensure_metric  # lazy: loads torch; keeps the command line fast

    if needs_pose(path):
        out = Path(args.out or default_out_dir("reconstruct", path.stem))
        res = pose_capture(
            path, out / "scan", pose_config(args), scale=args.scale, known_distance=known_distance(args),
            model=model, precision=cfg.precision, progress=cfg.progress, verbose=args.verbose,
        )  # fmt: skip
        print_pose_summary(res)
        return load_scan(out / "scan", format="colmap"), out, res.scale
    if args.known_distance is not None:
        raise UserError("--known-distance applies to a video or photo folder that is posed first")
    scan = load_scan(path, format=cfg.scan_format)
    scan, scale = ensure_metric(model, scan, args.scale, precision=cfg.precision, progress=cfg.progress)
    return scan, Path(args.out or default_out_dir("reconstruct", scan.name)), scale


def _print_outputs(res) -> None:
    print(
        f"depth maps: {res.out_dir / 'depth'}  ({res.n_predicted} predicted, {res.n_resumed} resumed, "
        f"{res.n_skipped} skipped)"
    )
    print(f"mesh: {res.mesh_path}")
    if res.adaptation is not None:
        a = res.adaptation
        print(
            f"adaptation: {a['steps']} steps in {a['seconds']:.1f} s, self-supervised loss "
            f"{a['loss_before']:.4f} -> {a['loss_after']:.4f}"
            + (f"; adapted weights: {res.adapted_path}" if res.adapted_path is not None else "")
        )
    outputs = [("mesh", res.glb_path), ("mesh", res.obj_path), ("points", res.points_path)]
    outputs += [("video", res.video_path), ("rerun recording", res.rerun_path), ("report", res.report_path)]
    for label, p in outputs:
        if p is not None:
            print(f"{label}: {p}")
    if res.scores is not None:
        print(f"scores: {res.out_dir / 'scores.json'}")
