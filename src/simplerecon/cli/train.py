"""``simplerecon train``: train a depth model on scans with ground-truth depth.

Examples::

    simplerecon train --data data_cache/synth_train --val-data data_cache/synth_test --out runs/lite
    simplerecon train --data D --preset hero --steps 110000 --devices 2 --strategy ddp --out runs/hero
    simplerecon train --data D --out runs/lite --set data.batch_size=4 --set lr_steps=[7000,8000]
    simplerecon train --data-config scannet --data scans/ --train-tuples train_eight_view_deepvmvs.txt \
        --preset hero --out runs/hero

Running the same command again resumes from ``OUT/checkpoints/last.ckpt``. ``--export CKPT``
only writes the model of a checkpoint in the project format (``--to PATH``); ``--export A B C``
writes the average of their weights (snapshots of one run).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "train",
        help="train a depth model (Lightning; CPU, GPU, multi-GPU)",
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n".join(__doc__.splitlines()[2:]),
    )
    p.add_argument("--data", help="folder of training scans (one sub-folder per scan)")
    p.add_argument("--val-data", help="folder of held-out validation scans")
    p.add_argument("--train-tuples", help="tuple file for training (default: DVMVS train crawl of every scan)")
    p.add_argument("--val-tuples", help="tuple file for validation (default: keyframe test tuples)")
    p.add_argument(
        "--preset",
        choices=["lite", "hero", "dot_product"],
        help="model preset (default: the --config file's, else lite)",
    )
    p.add_argument("--out", help="run folder (checkpoints, tensorboard, exported model)")
    p.add_argument("--steps", type=int, help="optimisation steps (default 110000)")
    p.add_argument("--lr", type=float, help="AdamW learning rate (default 1e-4)")
    p.add_argument("--lr-steps", help="comma-separated steps where the LR drops 10x (default 70000,80000)")
    p.add_argument("--batch-size", type=int, help="per process (default 16)")
    p.add_argument("--image-size", help="network input WxH, multiples of 32 (default: the preset's)")
    p.add_argument("--planes", type=int, help="cost-volume depth planes (default: the preset's)")
    p.add_argument("--num-workers", type=int, help="DataLoader workers per process (default 2)")
    p.add_argument("--cache-dir", help="folder for resized frames (default: in memory)")
    p.add_argument("--val-interval", type=int, help="validate every N steps (default 1000)")
    p.add_argument("--val-batches", type=int, help="batches per validation (default 100)")
    p.add_argument("--accelerator", help="cpu | gpu | auto (default auto)")
    p.add_argument("--devices", help="devices per node, e.g. 2 or auto")
    p.add_argument("--num-nodes", type=int, help="nodes for DDP (default 1)")
    p.add_argument("--strategy", help="Lightning strategy, e.g. ddp (default auto)")
    p.add_argument("--precision", help="Lightning precision (default: 16-mixed on GPU, 32-true on CPU)")
    p.add_argument("--threads", type=int, help="torch CPU threads per process")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument(
        "--no-imagenet-init", action="store_true", help="lite preset: start the image prior from random weights"
    )
    p.add_argument(
        "--init-weights",
        metavar="PATH",
        help="start a new run from these model weights (e.g. the shipped default.safetensors); fresh optimiser",
    )
    p.add_argument("--config", help="JSON config to start from (e.g. OUT/config.json)")
    p.add_argument(
        "--data-config",
        metavar="NAME|FILE",
        help="data settings: a shipped config (scannet, 7scenes, synthetic) or a JSON file of data.* "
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
        help="only export this checkpoint in the project format (several: their weights averaged)",
    )
    p.add_argument("--to", help="with --export: output .safetensors file or folder")
    p.add_argument(
        "--validate", metavar="CKPT", help="only report validation losses and depth metrics of CKPT on --val-data"
    )
    p.add_argument("--half", action="store_true", help="with --export: store float16 weights (half the size)")
    p.set_defaults(func=run)
    return p


def build_config(args: argparse.Namespace, need_train_data: bool = True):
    """TrainConfig from the parsed arguments (``--config`` file, then flags, then ``--set``).
    ``need_train_data=False`` (``--validate``): only the validation data is required."""
    from simplerecon.core.errors import UserError
    from simplerecon.training.config import ConfigError, TrainConfig, apply_overrides, config_from_dict

    try:
        if args.config:
            path = Path(args.config)
            if not path.is_file():
                raise UserError(f"{path}: config file not found")
            try:
                cfg = config_from_dict(json.loads(path.read_text()))
            except json.JSONDecodeError as e:
                raise UserError(f"{path}: not valid JSON ({e})") from None
        else:
            cfg = TrainConfig()
        if args.data_config:
            from simplerecon.training.config import load_data_config

            for k, v in load_data_config(args.data_config).items():
                setattr(cfg.data, k, v)
        d = cfg.data
        if args.data:
            d.train_root = args.data
        if args.val_data:
            d.val_root = args.val_data
        if args.train_tuples:
            d.train_tuples = args.train_tuples
        if args.val_tuples:
            d.val_tuples = args.val_tuples
        if args.batch_size is not None:
            d.batch_size = args.batch_size
        if args.num_workers is not None:
            d.num_workers = args.num_workers
        if args.cache_dir:
            d.cache_dir = args.cache_dir
        if args.image_size:
            try:
                w, h = (int(x) for x in args.image_size.lower().split("x"))
            except ValueError:
                raise UserError(f"--image-size must look like 256x192, got {args.image_size!r}") from None
            d.image_width, d.image_height = w, h
        if args.preset:
            cfg.preset = args.preset
        if args.out:
            cfg.out_dir = args.out
        if args.steps is not None:
            cfg.max_steps = args.steps
        if args.lr is not None:
            cfg.lr = args.lr
        if args.lr_steps:
            try:
                cfg.lr_steps = [int(s) for s in args.lr_steps.split(",") if s.strip()]
            except ValueError:
                raise UserError(f"--lr-steps must be comma-separated integers, got {args.lr_steps!r}") from None
        if args.planes is not None:
            cfg.model_overrides["num_planes"] = args.planes
        for key in (
            "val_interval",
            "val_batches",
            "accelerator",
            "num_nodes",
            "strategy",
            "precision",
            "threads",
            "seed",
        ):
            v = getattr(args, key)
            if v is not None:
                setattr(cfg, key, v)
        if args.devices is not None:
            cfg.devices = int(args.devices) if args.devices.isdigit() else args.devices
        if args.no_imagenet_init:
            cfg.init_imagenet = False
        if args.init_weights:
            cfg.init_weights = args.init_weights
        apply_overrides(cfg, args.set)
        if need_train_data and not cfg.data.train_root:
            raise UserError("--data is required (a folder of training scans)")
        if cfg.data.train_root and not Path(cfg.data.train_root).is_dir():
            raise UserError(f"{cfg.data.train_root}: training data folder not found")
        if cfg.data.val_root and not Path(cfg.data.val_root).is_dir():
            raise UserError(f"{cfg.data.val_root}: validation data folder not found")
        if not args.out and not args.config:
            raise UserError("--out is required (the run folder)")
        return cfg.validate()
    except ConfigError as e:
        raise UserError(str(e)) from None


def run(args: argparse.Namespace) -> int:
    from simplerecon.core.errors import UserError

    if args.export:
        from simplerecon.training.train import export_checkpoint

        if not args.to:
            raise UserError("--export needs --to (output .safetensors file or folder)")
        try:
            out = export_checkpoint(args.export, args.to, half=args.half)
        except ValueError as e:
            raise UserError(str(e)) from None
        print(f"wrote {out}")
        return 0
    if args.validate:
        from simplerecon.training.train import validate

        if not args.out:
            args.out = str(Path(args.validate).parent)
        cfg = build_config(args, need_train_data=False)
        if not cfg.data.val_root:
            raise UserError("--validate needs --val-data (a folder of validation scans)")
        try:
            metrics = validate(cfg, args.validate)
        except ValueError as e:
            raise UserError(str(e)) from None
        print(json.dumps(metrics, indent=2, sort_keys=True))
        return 0
    cfg = build_config(args)
    from simplerecon.training.train import TrainingStopped, train

    resume = None if args.fresh else (args.resume or "auto")
    try:
        trainer = train(cfg, resume=resume)
    except ValueError as e:  # bad configuration detected while building the model
        raise UserError(str(e)) from None
    except TrainingStopped as e:
        print(str(e))
        return 143  # 128 + SIGTERM, as a shell reports a job ended by it
    if trainer.is_global_zero:
        print(f"trained {trainer.global_step} steps; run folder {cfg.out_dir}")
    return 0
