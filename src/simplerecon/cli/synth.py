"""``simplerecon synth OUT --scenes N --frames M --seed S``: write N synthetic scans to OUT/<scene>/."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from simplerecon.cli.options import add_quiet_option, bar_disable, show_progress
from simplerecon.core.errors import SimpleReconError, UserError


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add the ``synth`` command to the ``simplerecon`` sub-command parsers; returns its parser."""
    p = subparsers.add_parser(
        "synth",
        help="generate synthetic indoor RGB-D scans (ScanNet layout)",
        description="Render procedurally generated rooms into OUT/synth_<seed>/ in the ScanNetv2 exported layout. "
        "Re-running the same command resumes an interrupted run without redoing finished frames.",
    )
    p.add_argument("out", help="output folder (one sub-folder per scene)")
    p.add_argument("--scenes", type=int, default=1, help="number of scenes (seeds S, S+1, ...; default 1)")
    p.add_argument("--frames", type=int, default=300, help="frames per scene (default 300)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first scene (default 0)")
    p.add_argument("--width", type=int, default=640, help="image width in pixels (default 640)")
    p.add_argument("--height", type=int, default=480, help="image height in pixels (default 480)")
    p.add_argument(
        "--focal", type=float, default=None, help="focal length in pixels at 640x480 (default ScanNet 577.87)"
    )
    p.add_argument("--workers", type=int, default=0, help="processes (default: number of CPU cores)")
    p.add_argument("--backend", choices=["auto", "gl", "raycast"], default="auto", help="renderer (default auto)")
    p.add_argument("--jpeg-quality", type=int, default=90, help="JPEG quality (default 90)")
    p.add_argument(
        "--generator",
        choices=["rooms", "studio"],
        default="rooms",
        help="scene generator: rooms = furnished rooms (GL or ray cast, for training); studio = an independently "
        "written second generator (open-plan studios, ray cast, own textures, shading and camera paths; "
        "OUT/studio_<seed>/; --style, --paths, --rooms, --objects, --focal, --backend and --workers do not apply), to check that a model "
        "generalises across generators (default rooms)",
    )
    p.add_argument(
        "--style",
        choices=["base", "wide"],
        default="base",
        help="camera variety: base = one ScanNet-like sharp camera; wide = per-scene field of view (45-75 deg), "
        "principal point, glossy materials, motion blur, defocus, JPEG quality 60-95 and stronger exposure drift (default base)",
    )
    p.add_argument(
        "--paths",
        choices=["walk", "varied"],
        default="walk",
        help="camera motion: walk = a walk at chest height looking 0.5-5 m away; varied = per-scene height "
        "(0.6-1.9 m), closer approaches, close-ups within 1.2 m, pitch up to 80 deg down and step size (default walk)",
    )
    p.add_argument(
        "--rooms",
        choices=["standard", "large"],
        default="standard",
        help="room size: standard = 3-8 m across; large = open-plan spaces and halls 5-12 m across (default standard)",
    )
    p.add_argument(
        "--objects",
        choices=["standard", "thin"],
        default="standard",
        help="furniture: standard; thin = standard plus 2-8 thin structures per room (bicycles, bar stools, coat "
        "stands, wire racks, slatted screens: rods, spokes and wires a few pixels wide) (default standard)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar (same as --quiet)")
    add_quiet_option(p)
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    """Generate the scans of ``simplerecon synth`` and print their folders; returns the exit code.

    Raises :class:`UserError` for bad options, an unusable output folder or no working renderer.
    """
    # before the data layer loads: a wrong flag or output path is reported at once
    if args.scenes < 1:
        raise UserError(f"--scenes must be >= 1, got {args.scenes}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if args.generator == "studio":
        return _run_studio(args)
    # lazy: the data layer (numpy, torch) and tqdm load only when the command runs, so `simplerecon --help` stays fast
    from tqdm import tqdm

    from simplerecon.data.synthetic import SCANNET_FOCAL_640, SynthConfig, run_jobs  # lazy: as above

    workers = args.workers if args.workers > 0 else (os.cpu_count() or 1)
    cfgs = [
        SynthConfig(
            args.seed + k,
            args.frames,
            args.width,
            args.height,
            args.focal or SCANNET_FOCAL_640,
            args.backend,
            256,
            args.jpeg_quality,
            args.style,
            args.paths,
            args.rooms,
            args.objects,
        ).validate()
        for k in range(args.scenes)
    ]
    total = sum(c.n_frames for c in cfgs)
    with tqdm(
        total=total, unit="frame", disable=bar_disable(show_progress(args) and not args.no_progress), desc="synth"
    ) as bar:
        try:
            dirs = run_jobs(cfgs, out, workers=min(workers, total), progress=bar.update)
        except SimpleReconError:  # bad settings, an output folder written by something else, ...
            raise
        except (RuntimeError, ValueError) as e:  # no renderer available
            raise UserError(str(e)) from None
    for d in dirs:
        print(d)
    return 0


def _run_studio(args: argparse.Namespace) -> int:
    """The ``--generator studio`` branch: one scene after another, one folder per seed."""
    # lazy: open3d and the generator load only when the command runs
    from simplerecon.data.synthetic.studio import generate_studio_scan

    out = Path(args.out)  # (checked by run)
    for seed in range(args.seed, args.seed + args.scenes):
        print(generate_studio_scan(out, seed, args.frames, args.width, args.height, jpeg_quality=args.jpeg_quality))
    return 0
