"""Flags shared by the commands that run the network, with defaults from the config dataclasses."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from simplerecon.fusion.config import BACKENDS, FusionConfig
from simplerecon.pipeline.config import PRECISIONS

__all__ = [
    "positive_float",
    "add_quiet_option",
    "show_progress",
    "bar_disable",
    "add_rerun_options",
    "default_out_dir",
    "add_export_option",
    "export_formats",
    "add_model_options",
    "add_fusion_options",
    "fusion_config",
    "prepare_cpu",
]


def positive_float(s: str) -> float:
    """argparse type: a number > 0."""
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {s!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {s}")
    return v


def add_quiet_option(p: argparse.ArgumentParser) -> None:
    """``--quiet``: no progress bar (there is none either when stderr is not a terminal)."""
    p.add_argument("--quiet", "-q", action="store_true", help="no progress bar (none either when not a terminal)")


def show_progress(args: argparse.Namespace) -> bool:
    """Whether progress bars may be drawn: ``--quiet`` was not given. The bars themselves stay quiet
    when stderr is not a terminal (tqdm's ``disable=None``, see :func:`bar_disable`)."""
    return not getattr(args, "quiet", False)


def bar_disable(progress: bool) -> bool | None:
    """tqdm's ``disable`` for a bar: True (off) without ``progress``, else None (on only in a terminal)."""
    return None if progress and sys.stderr is not None else True


#: Where ``live`` and ``reconstruct`` write without ``--out`` (relative to the working folder).
OUTPUTS_DIR = Path("outputs")


def default_out_dir(command: str, scan_name: str | None = None) -> Path:
    """The output folder of ``command`` without ``--out``: ``outputs/<command>``, or for one scan
    ``outputs/<command>/<scan>`` (the sub-folder name a run over several scans gives that scan)."""
    out = OUTPUTS_DIR / command
    if scan_name is None:
        return out
    from simplerecon.pipeline.outputs import depth_file_stem  # lazy: imports numpy (keeps --help fast)

    return out / depth_file_stem(scan_name)


def add_rerun_options(p: argparse.ArgumentParser) -> None:
    """``--rerun`` (spawn a Rerun viewer) and ``--rerun-save FILE.rrd`` (record, no viewer)."""
    g = p.add_argument_group("live view (needs the rerun extra: pip install 'simplerecon[rerun]')")
    g.add_argument(
        "--rerun",
        action="store_true",
        help="watch the reconstruction grow in the Rerun viewer: each keyframe's RGB, depth and camera, the mesh",
    )
    g.add_argument(
        "--rerun-save",
        metavar="FILE.rrd",
        default=None,
        help="record the same to FILE.rrd without a viewer (open later with `rerun FILE.rrd`)",
    )


def add_export_option(p: argparse.ArgumentParser, choices: tuple[str, ...], default: tuple[str, ...]) -> None:
    """``--export FORMAT`` (repeatable or comma-separated): mesh formats added to the default ones."""
    p.add_argument(
        "--export",
        action="append",
        default=[],
        metavar="FORMAT",
        help=f"also write the mesh as FORMAT ({', '.join(choices)}; repeatable or comma-separated); "
        f"mesh.ply and mesh.{' mesh.'.join(default)} are always written",
    )


def export_formats(args: argparse.Namespace, default: tuple[str, ...]) -> tuple[str, ...]:
    """The default mesh formats plus those of ``--export`` (in order, once each)."""
    extra = [f.strip().lower().lstrip(".") for v in args.export for f in v.split(",") if f.strip()]
    return tuple(dict.fromkeys([*default, *extra]))


#: Capture formats ``load_scan`` reads (a light copy of ``simplerecon.data.formats.FORMATS``' keys, for
#: --help without importing the readers; a test checks they agree).
SCAN_FORMATS = (
    "auto",
    "scannet",
    "sensreader",
    "sens",
    "7scenes",
    "nerfstudio",
    "colmap",
    "tum",
    "replica",
    "arkit",
    "arkitscenes",
    "vdr",
    "generic",
)


def add_format_option(p: argparse.ArgumentParser) -> None:
    """``--format``: the capture format (default: detected from the files)."""
    p.add_argument(
        "--format",
        default="auto",
        choices=SCAN_FORMATS,
        help="capture format of SCAN (default auto: detected from the files)",
    )


def add_model_options(p: argparse.ArgumentParser, devices: str = "cpu | cuda | cuda:N") -> None:
    """``--weights``, ``--device``, ``--threads``."""
    p.add_argument(
        "--weights",
        metavar="PATH|NAME",
        default=None,
        help="model: published weights fetched with `simplerecon weights fetch NAME` (see `simplerecon weights "
        "list`), a project checkpoint (.json/.safetensors) or an official SimpleRecon/DoubleTake .ckpt "
        "(default: the shipped model)",
    )
    p.add_argument("--device", default="cpu", help=f"{devices} (default cpu)")
    p.add_argument(
        "--threads",
        type=int,
        default=None,
        metavar="N",
        help="CPU threads for torch (default: torch's, 1 when the machine is busy)",
    )


def add_precision_option(p: argparse.ArgumentParser, default: str) -> None:
    """``--precision`` (the network's; "auto" picks bf16 only where the CPU and the weights allow it)."""
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default=default,
        help=f"network precision ({default}: bf16 with the cost volume and depth heads in fp32 on a CPU with "
        "native bf16 for weights whose bf16 accuracy was validated, else fp32; the choice is printed)",
    )


def report_precision(model, precision: str) -> None:
    """Print the precision the network runs in and why (models without a choice, e.g. exported, say nothing)."""
    resolve = getattr(model, "resolve_precision", None)
    if resolve is not None:
        choice = resolve(precision)
        print(f"precision: {choice.name} ({choice.reason})", flush=True)


def add_fusion_options(p: argparse.ArgumentParser, defaults: FusionConfig | None = None) -> None:
    """``--fuser``, ``--voxel-size``, ``--max-depth``, ``--trunc-voxels``, ``--confidence-ratio`` with
    ``defaults``' values."""
    d = defaults or FusionConfig()
    p.add_argument("--fuser", choices=BACKENDS, default=d.backend, help=f"TSDF backend (default {d.backend})")
    p.add_argument(
        "--voxel-size",
        type=positive_float,
        default=d.voxel_size,
        metavar="M",
        help=f"voxel size, metres ({d.voxel_size})",
    )
    p.add_argument(
        "--max-depth",
        type=positive_float,
        default=d.max_depth,
        metavar="M",
        help=f"fusion max depth, metres ({d.max_depth})",
    )
    p.add_argument(
        "--trunc-voxels",
        type=positive_float,
        default=d.trunc_voxels,
        metavar="N",
        help=f"TSDF truncation in voxels ({d.trunc_voxels:g}, i.e. {100 * d.trunc_voxels * d.voxel_size:g} cm at "
        f"{100 * d.voxel_size:g} cm voxels)",
    )
    p.add_argument(
        "--confidence-ratio",
        type=float,
        default=d.confidence_ratio,
        metavar="FRAC",
        help="confidence filter before fusion: do not fuse pixels whose cost-volume contrast (matching "
        f"evidence) is below FRAC x the run's median ({d.confidence_ratio:g}; 0: off)",
    )


def fusion_config(args: argparse.Namespace, base: FusionConfig | None = None) -> FusionConfig:
    """The :class:`FusionConfig` the fusion flags describe."""
    return (base or FusionConfig()).replace(
        backend=args.fuser,
        voxel_size=args.voxel_size,
        max_depth=args.max_depth,
        trunc_voxels=args.trunc_voxels,
        confidence_ratio=args.confidence_ratio,
    )


def prepare_cpu(threads: int | None) -> int:
    """The command line's explicit CPU tuning before running the network: the thread count
    (:func:`~simplerecon.core.runtime.configure_threads`) and glibc's allocator
    (:func:`~simplerecon.core.runtime.tune_cpu_allocator`). Returns the thread count."""
    from simplerecon.core.runtime import configure_threads, tune_cpu_allocator  # lazy: imports torch (--help)

    n = configure_threads(threads)
    tune_cpu_allocator()
    return n
