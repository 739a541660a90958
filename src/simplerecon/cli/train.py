"""``simplerecon train``: train a depth model on scans with ground-truth depth, unlabelled posed captures, or both.

Examples::

    simplerecon train --data data_cache/synth_train --val-data data_cache/synth_test --out runs/lite
    simplerecon train --data D --preset hero --steps 110000 --devices 2 --strategy ddp --out runs/hero
    simplerecon train --data D --out runs/lite --set data.batch_size=4 --set optim.lr_steps=[7000,8000]
    simplerecon train --data-config scannet --data scans/ --train-tuples train_eight_view_deepvmvs.txt \\
        --preset hero --out runs/hero
    simplerecon train --init-weights src/simplerecon/weights/default.safetensors --image-size 256x192 \\
        --data data_cache/synth_train --self-supervised my_scans/ --steps 2000 --out runs/mine

``--self-supervised SCAN...`` adds posed captures without depth (any format ``reconstruct`` reads): their
tuples train through the photometric reprojection loss (SSIM + L1 of the sources warped through the
predicted depth, minimum over sources, auto-masking) and edge-aware smoothness, mixed into the batches with
the labelled tuples of ``--data`` (or alone without it). No depth file of theirs is read.

Running the same command again resumes from ``OUT/checkpoints/last.ckpt``. ``--export CKPT``
only writes the model of a checkpoint in the project format (``--to PATH``); ``--export A B C``
writes the average of their weights (snapshots of one run).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
from pathlib import Path
from typing import Any

from simplerecon.cli.options import add_quiet_option
from simplerecon.core.errors import ConfigError, UserError
from simplerecon.core.paths import require_path
from simplerecon.training.config import (
    TrainConfig,
    apply_overrides,
    config_from_dict,
    data_config_names,
    load_data_config,
)

#: top-level modules of the ``train`` extra (and of what it pulls in): missing, the command says what to install
_TRAIN_EXTRA_MODULES = frozenset(
    {"pytorch_lightning", "lightning_fabric", "lightning_utilities", "torchmetrics", "tensorboard", "tensorboardX"}
)
_INSTALL_TRAIN = "pip install 'simplerecon[train]'"

#: flag (argparse dest) -> the config key it sets; a flag not given (None, or an empty string) keeps the config's value
_FLAG_KEYS = {
    "data": "data.train_root",
    "self_supervised": "data.selfsup_scans",
    "val_data": "data.val_root",
    "train_tuples": "data.train_tuples",
    "val_tuples": "data.val_tuples",
    "batch_size": "data.batch_size",
    "num_workers": "data.num_workers",
    "cache_dir": "data.cache_dir",
    "preset": "model.preset",
    "init_weights": "model.init_weights",
    "out": "out_dir",
    "steps": "optim.max_steps",
    "max_minutes": "optim.max_minutes",
    "lr": "optim.lr",
    "val_interval": "val_interval",
    "val_batches": "val_batches",
    "accelerator": "accelerator",
    "num_nodes": "num_nodes",
    "strategy": "strategy",
    "precision": "precision",
    "threads": "threads",
    "seed": "seed",
}


def _add_model_options(p: argparse.ArgumentParser, d: TrainConfig) -> None:
    """The model flags of ``train``: preset, input size, plane sweep, initial weights."""
    p.add_argument(
        "--preset",
        choices=["lite", "hero", "dot_product"],
        help=f"model preset (default: the --config file's, else {d.model.preset})",
    )
    p.add_argument("--image-size", help="network input WxH, multiples of 32 (default: the preset's)")
    p.add_argument("--planes", type=int, help="cost-volume depth planes (default: the preset's)")
    p.add_argument("--max-depth", type=float, help="depth of the farthest plane, metres (default: the preset's)")
    p.add_argument(
        "--no-imagenet-init", action="store_true", help="lite preset: start the image prior from random weights"
    )
    p.add_argument(
        "--init-weights",
        metavar="PATH",
        help="start a new run from these model weights (e.g. the shipped default.safetensors); fresh optimiser",
    )


def add_parser(subparsers) -> argparse.ArgumentParser:
    d = TrainConfig()  # every default shown below comes from the config dataclasses
    p = subparsers.add_parser(
        "train",
        help="train a depth model (Lightning; CPU, GPU, multi-GPU)",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[2:]),
    )
    add_quiet_option(p)
    p.add_argument("--data", help="folder of training scans (one sub-folder per scan)")
    p.add_argument(
        "--self-supervised",
        nargs="+",
        metavar="SCAN",
        help="posed captures without depth (scan folders or folders of scans) trained self-supervised, "
        "mixed with --data",
    )
    p.add_argument("--val-data", help="folder of held-out validation scans")
    p.add_argument("--train-tuples", help="tuple file for training (default: DVMVS train crawl of every scan)")
    p.add_argument("--val-tuples", help="tuple file for validation (default: keyframe test tuples)")
    _add_model_options(p, d)
    p.add_argument("--out", help="run folder (checkpoints, tensorboard, exported model)")
    p.add_argument("--steps", type=int, help=f"optimisation steps (default {d.optim.max_steps})")
    p.add_argument(
        "--max-minutes",
        type=float,
        help="wall-clock budget of this call in minutes: stop (last.ckpt written, one more validation) after the "
        f"step at which it is spent (default {d.optim.max_minutes:g}: none)",
    )
    p.add_argument("--lr", type=float, help=f"AdamW learning rate (default {d.optim.lr:g})")
    p.add_argument(
        "--lr-steps",
        help=f"comma-separated steps where the LR is multiplied by lr_gamma ({d.optim.lr_gamma:g}) "
        f"(default {','.join(str(s) for s in d.optim.lr_steps)})",
    )
    p.add_argument("--batch-size", type=int, help=f"per process (default {d.data.batch_size})")
    p.add_argument("--num-workers", type=int, help=f"DataLoader workers per process (default {d.data.num_workers})")
    p.add_argument("--cache-dir", help="folder for resized frames (default: in memory)")
    p.add_argument("--val-interval", type=int, help=f"validate every N steps (default {d.val_interval})")
    p.add_argument("--val-batches", type=int, help=f"batches per validation (default {d.val_batches})")
    p.add_argument("--accelerator", help=f"cpu | gpu | auto (default {d.accelerator})")
    p.add_argument("--devices", help=f"devices per node, e.g. 2 or auto (default {d.devices})")
    p.add_argument("--num-nodes", type=int, help=f"nodes for DDP (default {d.num_nodes})")
    p.add_argument("--strategy", help=f"Lightning strategy, e.g. ddp (default {d.strategy})")
    p.add_argument("--precision", help=f"Lightning precision (default {d.precision}: 16-mixed on GPU, 32-true on CPU)")
    p.add_argument("--threads", type=int, help=f"torch CPU threads per process (default {d.threads}: torch's own)")
    p.add_argument("--seed", type=int, help=f"random seed (default {d.seed})")
    p.add_argument("--config", help="JSON config to start from (e.g. OUT/config.json)")
    p.add_argument(
        "--data-config",
        metavar="NAME|FILE",
        help=f"data settings: a shipped config ({', '.join(data_config_names())}) or a JSON file of data.* "
        "fields; applied after --config, before the other flags",
    )
    p.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="any config value, dotted key, JSON value"
    )
    p.add_argument("--fresh", action="store_true", help="do not resume from OUT/checkpoints/last.ckpt")
    p.add_argument("--resume", help="checkpoint to resume from (default: OUT/checkpoints/last.ckpt if present)")
    p.add_argument(
        "--export",
        metavar="CKPT",
        nargs="+",
        help="only export this checkpoint in the project format (several, or weights files: their average)",
    )
    p.add_argument("--to", help="with --export: output .safetensors file or folder")
    p.add_argument(
        "--validate", metavar="CKPT", help="only report validation losses and depth metrics of CKPT on --val-data"
    )
    p.add_argument("--half", action="store_true", help="with --export: store float16 weights (half the size)")
    p.set_defaults(func=run)
    return p


def _base_config(path: str | None) -> TrainConfig:
    """The ``--config`` file's config (flat files of older versions too), else the defaults."""
    if not path:
        return TrainConfig()
    p = require_path(path, "config file", kind="file")
    try:
        return config_from_dict(json.loads(p.read_text()))
    except json.JSONDecodeError as e:
        raise UserError(f"{p}: not valid JSON ({e})") from None


def _assign(cfg: TrainConfig, key: str, value: Any) -> None:
    *sections, name = key.split(".")
    obj: Any = cfg
    for s in sections:
        obj = getattr(obj, s)
    setattr(obj, name, value)


def _apply_flags(cfg: TrainConfig, args: argparse.Namespace) -> None:
    """Set the config values that flags were given for."""
    for dest, key in _FLAG_KEYS.items():
        v = getattr(args, dest)
        if v is not None and v != "":
            _assign(cfg, key, v)
    if args.image_size:
        try:
            w, h = (int(x) for x in args.image_size.lower().split("x"))
        except ValueError:
            raise UserError(f"--image-size must look like 256x192, got {args.image_size!r}") from None
        cfg.data.image_width, cfg.data.image_height = w, h
    if args.lr_steps:
        try:
            cfg.optim.lr_steps = [int(s) for s in args.lr_steps.split(",") if s.strip()]
        except ValueError:
            raise UserError(f"--lr-steps must be comma-separated integers, got {args.lr_steps!r}") from None
    if args.planes is not None:
        cfg.model.model_overrides["num_planes"] = args.planes
    if args.max_depth is not None:
        cfg.model.model_overrides["max_depth"] = args.max_depth
    if args.devices is not None:
        cfg.devices = int(args.devices) if args.devices.isdigit() else args.devices
    if args.no_imagenet_init:
        cfg.model.init_imagenet = False


def _check_folders(cfg: TrainConfig, args: argparse.Namespace, need_train_data: bool) -> None:
    if need_train_data and not cfg.data.train_root and not cfg.data.selfsup_scans:
        raise UserError("--data or --self-supervised is required (a folder of training scans)")
    for scan in cfg.data.selfsup_scans or []:
        require_path(scan, "self-supervised scan folder", kind="dir", option="--self-supervised")
    if cfg.data.train_root:
        require_path(cfg.data.train_root, "training data folder", kind="dir")
    if cfg.data.val_root:
        require_path(cfg.data.val_root, "validation data folder", kind="dir")
    if not args.out and not args.config:
        raise UserError("--out is required (the run folder)")


def build_config(args: argparse.Namespace, need_train_data: bool = True) -> TrainConfig:
    """TrainConfig from the parsed arguments (``--config`` file, ``--data-config``, then flags, then ``--set``).
    ``need_train_data=False`` (``--validate``): only the validation data is required."""
    try:
        cfg = _base_config(args.config)
        if args.data_config:
            for k, v in load_data_config(args.data_config).items():
                setattr(cfg.data, k, v)
        _apply_flags(cfg, args)
        apply_overrides(cfg, args.set)
        _check_folders(cfg, args, need_train_data)
        return cfg.validate()
    except ConfigError as e:
        raise UserError(str(e)) from None


def _missing_extra(e: ModuleNotFoundError) -> UserError | None:
    """The one-line error for a module of the ``train`` extra that is not installed, else None."""
    missing = (e.name or "").partition(".")[0]
    if missing not in _TRAIN_EXTRA_MODULES:
        return None
    return UserError(f"training needs the `train` extra ({missing} is not installed): {_INSTALL_TRAIN}")


def _import_training():
    """``simplerecon.training.train``, or a :class:`UserError` saying which extra to install."""
    try:
        # (torch and the optional `train` extra, pytorch_lightning, are imported only by this command)
        # lazy: keeps `simplerecon --help` fast and working without the `train` extra
        from simplerecon.training import train as training
    except ModuleNotFoundError as e:
        err = _missing_extra(e)
        if err is None:
            raise
        raise err from None
    return training


def _check_tensorboard() -> None:
    """Training logs to TensorBoard: without ``tensorboard`` (part of the ``train`` extra), say what to install."""
    for name in ("tensorboard", "tensorboardX"):
        try:
            if importlib.util.find_spec(name) is not None:
                return
        except (ImportError, ValueError):  # (ValueError: blocked in sys.modules)
            pass
    raise UserError(f"training needs the `train` extra (tensorboard is not installed): {_INSTALL_TRAIN}")


def _check_checkpoint_args(args: argparse.Namespace) -> None:
    """The checkpoint files the flags name exist (checked before torch and Lightning load)."""
    for ckpt in args.export or []:
        require_path(ckpt, "checkpoint", kind="file")
    if args.validate:
        require_path(args.validate, "checkpoint", kind="file")
    if args.resume and not args.fresh:
        require_path(args.resume, "checkpoint to resume from", kind="file")


def run(args: argparse.Namespace) -> int:
    # Flags, config and paths first: torch and Lightning take seconds to import on a busy machine.
    _check_checkpoint_args(args)
    if args.export:
        if not args.to:
            raise UserError("--export needs --to (output .safetensors file or folder)")
        training = _import_training()
        try:
            out = training.export_checkpoint(args.export, args.to, half=args.half)
        except ValueError as e:
            raise UserError(str(e)) from None
        print(f"wrote {out}")
        return 0
    if args.validate:
        if not args.out:
            args.out = str(Path(args.validate).parent)
        cfg = build_config(args, need_train_data=False)
        if not cfg.data.val_root:
            raise UserError("--validate needs --val-data (a folder of validation scans)")
        training = _import_training()
        try:
            metrics = training.validate(cfg, args.validate)
        except ValueError as e:
            raise UserError(str(e)) from None
        print(json.dumps(metrics, indent=2, sort_keys=True))
        return 0
    cfg = build_config(args)
    if cfg.model.init_weights:
        require_path(cfg.model.init_weights, "init weights file")  # (a folder holding model.safetensors too)
    training = _import_training()
    _check_tensorboard()
    resume = None if args.fresh else (args.resume or "auto")
    try:
        trainer = training.train(cfg, resume=resume, **({"enable_progress_bar": False} if args.quiet else {}))
    except ValueError as e:  # bad configuration detected while building the model
        raise UserError(str(e)) from None
    except training.TrainingStopped as e:
        print(str(e))
        return 143  # 128 + SIGTERM, as a shell reports a job ended by it
    if trainer.is_global_zero:
        print(f"trained {trainer.global_step} steps; run folder {cfg.out_dir}")
    return 0
