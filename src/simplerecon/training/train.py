"""Run a training job (:func:`train`) and export a checkpoint to the project model format (:func:`export_checkpoint`).

A run folder ``out_dir`` holds ``config.json``, ``checkpoints/{last,best}.ckpt``,
``tensorboard/`` and, after training, ``model.safetensors`` + ``model.json`` (the best checkpoint,
or the last one without validation, written by ``simplerecon.model.save_model``).
Re-running the same command resumes from ``checkpoints/last.ckpt`` (``resume="auto"``). A run
first removes the temporary files that writes killed mid-way (SIGKILL, power loss) left in the run
folder and in ``checkpoints/`` (``simplerecon.core.io.remove_stale_temp_files``).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from lightning_fabric.utilities.exceptions import MisconfigurationException
from pytorch_lightning.loggers import TensorBoardLogger
from pytorch_lightning.utilities.exceptions import SIGTERMException

from simplerecon.core.errors import CheckpointError, ConfigError
from simplerecon.core.io import remove_stale_temp_files
from simplerecon.model import save_model
from simplerecon.model.checkpoints import read_checkpoint
from simplerecon.training.config import TrainConfig, config_from_dict, save_config
from simplerecon.training.init import init_from_weights, state_on_sweep
from simplerecon.training.module import (
    AtomicCheckpointIO,
    DepthDataModule,
    DepthTrainingModule,
    SnapshotCheckpoints,
    build_model_for,
    make_callbacks,
    model_config_for,
)

__all__ = [
    "make_trainer",
    "progress_bar_enabled",
    "train",
    "TrainingStopped",
    "validate",
    "export_checkpoint",
    "average_checkpoints",
    "resolve_precision",
    "find_resume_checkpoint",
]

log = logging.getLogger(__name__)


def resolve_precision(cfg: TrainConfig) -> str:
    """Lightning precision: ``cfg.precision`` or, for "auto", 16-mixed on CUDA and 32-true on CPU."""
    if cfg.precision != "auto":
        return cfg.precision
    use_gpu = cfg.accelerator in ("gpu", "cuda") or (cfg.accelerator == "auto" and torch.cuda.is_available())
    return "16-mixed" if use_gpu else "32-true"


def progress_bar_enabled() -> bool:
    """Lightning's progress bar: on when stderr is a terminal; ``SIMPLERECON_PROGRESS=1`` forces it on
    (logs of a cluster job), ``SIMPLERECON_PROGRESS=0`` off (``simplerecon train --quiet``)."""
    env = os.environ.get("SIMPLERECON_PROGRESS", "").strip().lower()
    if env in ("0", "false", "no", "off"):
        return False
    if env:
        return True
    return bool(sys.stderr is not None and sys.stderr.isatty())


def make_trainer(
    cfg: TrainConfig,
    extra_callbacks: Sequence[Any] = (),
    logger: bool = True,
    started: float | None = None,
    **overrides: Any,
):
    """A ``pytorch_lightning.Trainer`` for ``cfg`` (step-based, validation every ``val_interval`` steps;
    ``optim.max_minutes`` counted from ``started``, a ``time.monotonic()`` value, else from the training loop's start)."""
    run = Path(cfg.out_dir)
    has_val = bool(cfg.data.val_root)
    kwargs: dict[str, Any] = dict(
        max_steps=cfg.optim.max_steps,
        max_epochs=-1,
        accelerator=cfg.accelerator,
        devices=cfg.devices,
        num_nodes=cfg.num_nodes,
        strategy=cfg.strategy,
        precision=resolve_precision(cfg),
        callbacks=[*make_callbacks(cfg, run / "checkpoints", lr_monitor=logger, started=started), *extra_callbacks],
        plugins=[AtomicCheckpointIO()],
        logger=TensorBoardLogger(str(run), name="tensorboard", version="") if logger else False,
        log_every_n_steps=max(1, cfg.log_every),
        val_check_interval=cfg.val_interval if has_val else None,
        check_val_every_n_epoch=None,
        limit_val_batches=cfg.val_batches if has_val else 0,
        num_sanity_val_steps=0,
        enable_progress_bar=progress_bar_enabled(),
        enable_model_summary=False,
        default_root_dir=str(run),
        benchmark=torch.cuda.is_available(),
        use_distributed_sampler=False,  # DepthDataModule shards with its own resumable sampler
    )
    kwargs.update(overrides)
    return pl.Trainer(**kwargs)


def find_resume_checkpoint(cfg: TrainConfig, resume: str | None) -> str | None:
    """Checkpoint to resume from: None/"none" = fresh, "auto" = ``out_dir/checkpoints/last.ckpt`` if present, else a path."""
    if resume in (None, "none", ""):
        return None
    if resume == "auto":
        p = Path(cfg.out_dir) / "checkpoints" / "last.ckpt"
        return str(p) if p.is_file() else None
    p = Path(resume)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: checkpoint to resume from not found")
    return str(p)


def _is_rank_zero() -> bool:
    """True unless this process was launched as another rank of a distributed run (torchrun, Lightning's
    ddp launcher, SLURM, LSF/JSM)."""
    keys = ("RANK", "LOCAL_RANK", "NODE_RANK", "GROUP_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK")
    return all(os.environ.get(k, "0") == "0" for k in keys)


def _move_earlier_checkpoints(ckpt_dir: Path) -> Path | None:
    """Before a fresh run: move an earlier run's best / last / snapshot checkpoints from ``ckpt_dir`` into
    ``ckpt_dir/earlier-<UTC time>/``, so the new run never exports or averages the old model. Returns it."""
    if not ckpt_dir.is_dir():
        return None
    old = [p for p in (ckpt_dir / "best.ckpt", ckpt_dir / "last.ckpt") if p.is_file()]
    old += sorted(ckpt_dir.glob(SnapshotCheckpoints.pattern))
    if not old:
        return None
    stamp = time.strftime("earlier-%Y%m%d-%H%M%S", time.gmtime())
    for i in range(1000):  # a new folder even for two fresh runs within one second
        dest = ckpt_dir / (stamp if i == 0 else f"{stamp}-{i}")
        try:
            dest.mkdir()
            break
        except FileExistsError:
            continue
    for p in old:
        try:
            p.replace(dest / p.name)
        except FileNotFoundError:  # moved meanwhile by another process of the same launch
            pass
    log.warning("fresh run: moved %d checkpoint(s) of an earlier run in %s to %s", len(old), ckpt_dir, dest)
    return dest


def _remove_orphans(run: Path, started: float) -> None:
    """Remove what writes killed mid-way left in ``run`` and ``run/checkpoints``: temporary files of dead
    writers of this host, and those of other hosts or older versions last written before ``started``
    (the start of this run, which alone writes there; a live writer keeps writing, so its file is newer)."""
    ckpt_dir = run / "checkpoints"
    for folder in (run, ckpt_dir):
        remove_stale_temp_files(folder, older_than=started)
    for p in ckpt_dir.glob(SnapshotCheckpoints.pattern + ".tmp") if ckpt_dir.is_dir() else ():
        if p.stat().st_mtime < started:  # (an older version's snapshot temporary name)
            p.unlink(missing_ok=True)


def _read_checkpoint(path: str | Path, what: str = "checkpoint") -> dict:
    """A training checkpoint read safely (``simplerecon.model.checkpoints.read_checkpoint``), or a
    :class:`CheckpointError` naming the file as an unreadable ``what`` (truncated, not a torch file, ...)."""
    try:
        return read_checkpoint(path)
    except CheckpointError as e:
        reason = str(e).removeprefix(f"{path}: ")
        raise CheckpointError(f"{path}: unreadable {what} ({reason})") from None


def _check_resume_checkpoint(ckpt: str | Path, model: torch.nn.Module) -> None:
    """Refuse, naming the file and the differing settings, a checkpoint that cannot continue ``model``:
    unreadable (e.g. cut off by a kill while written) or made for another architecture."""
    ck = _read_checkpoint(ckpt, "checkpoint to resume from")
    hint = "start over with --fresh, use another --out, or pick a snapshot with --resume"
    stored = ck.get("hyper_parameters", {}).get("config")
    if stored is None:
        raise ConfigError(f"{ckpt}: not a simplerecon training checkpoint (no config); {hint}")
    try:
        old = model_config_for(config_from_dict(stored))
    except (ValueError, TypeError) as e:
        log.warning("%s: cannot rebuild the stored model config (%s); not checked", ckpt, e)
        return
    new = getattr(model, "config", None)
    if old is not None and new is not None:
        # the input size may change (its buffers follow the config); the weights' shapes may not
        free = {"image_width", "image_height"}
        diff = [f"{name} {a!r} -> {b!r}" for name, a, b in old.differences(new, ignore=free)]
        if diff:
            raise ConfigError(f"{ckpt}: holds a model with other settings ({'; '.join(diff)}); {hint}")


class TrainingStopped(Exception):
    """The run was stopped by SIGTERM after ``step`` steps; ``checkpoint`` resumes it."""

    def __init__(self, step: int, checkpoint: Path):
        super().__init__(f"stopped by SIGTERM after step {step}; {checkpoint} written, run the same command to resume")
        self.step = step
        self.checkpoint = checkpoint


def train(
    cfg: TrainConfig,
    resume: str | None = "auto",
    extra_callbacks: Sequence[Any] = (),
    logger: bool = True,
    export: bool = True,
    **trainer_overrides: Any,
):
    """Train ``cfg`` (resuming per :func:`find_resume_checkpoint`); returns the Lightning trainer.

    A run with nothing to resume starts from ``cfg.model.init_weights`` when set (fresh optimiser); the
    checkpoints of an earlier run in the same folder are moved to ``checkpoints/earlier-<time>/`` first.
    A checkpoint to resume that is unreadable or holds another architecture is refused (ConfigError
    naming the file and the differing settings).

    After training, rank 0 exports the best checkpoint (or the last without validation) to
    ``out_dir/model.safetensors`` when ``export``. ``cfg.optim.max_minutes`` (> 0) ends the run like
    ``max_steps``, after the step at which that much time has passed since this call started. SIGTERM stops
    the run after the current step with ``last.ckpt`` written
    (:class:`~simplerecon.training.module.CheckpointOnSigterm`) and raises :class:`TrainingStopped`.
    """
    started, clock = time.time(), time.monotonic()  # (wall time for file ages; the clock for max_minutes)
    cfg.validate()
    if cfg.accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"accelerator {cfg.accelerator!r}: no CUDA device is visible to torch (use cpu or auto)")
    _set_threads(cfg)
    run = Path(cfg.out_dir)
    ckpt = find_resume_checkpoint(cfg, resume)
    if _is_rank_zero():
        _remove_orphans(run, started)
        if not ckpt:
            _move_earlier_checkpoints(run / "checkpoints")
    run.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run / "config.json")
    pl.seed_everything(cfg.seed, workers=True, verbose=False)
    module = DepthTrainingModule(cfg.to_dict())
    _start_weights(cfg, module, ckpt)
    dm = DepthDataModule(cfg, module.model.image_size)
    try:
        trainer = make_trainer(cfg, extra_callbacks, logger=logger, started=clock, **trainer_overrides)
    except MisconfigurationException as e:  # accelerator / devices / strategy Lightning cannot set up
        raise ConfigError(
            f"trainer settings (accelerator {cfg.accelerator!r}, devices {cfg.devices!r}, "
            f"strategy {cfg.strategy!r}): {e}"
        ) from None
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=ckpt)
    except SIGTERMException:
        raise TrainingStopped(int(trainer.global_step), run / "checkpoints" / "last.ckpt") from None
    if export and trainer.is_global_zero:
        best = run / "checkpoints" / "best.ckpt"
        src = best if best.is_file() else run / "checkpoints" / "last.ckpt"
        if src.is_file():
            export_checkpoint(src, run / "model.safetensors")
    return trainer


def _set_threads(cfg: TrainConfig) -> None:
    # Explicit, and only here: the training entry point sets torch's process-wide CPU thread count
    # from its config (``threads``; 0 keeps torch's default). Library code never changes it.
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)


def _start_weights(cfg: TrainConfig, module: DepthTrainingModule, ckpt: str | None) -> None:
    """Check the checkpoint to resume, or load ``cfg.model.init_weights`` into a new run's model."""
    if ckpt:
        _check_resume_checkpoint(ckpt, module.model)
        log.info("resuming from %s", ckpt)
    elif cfg.model.init_weights:
        init_from_weights(module.model, cfg.model.init_weights)
    elif getattr(getattr(module.model, "config", None), "image_encoder", None) != "efficientnet_lite0":
        log.warning(
            "preset %s: its image prior starts from random weights: offline ImageNet weights exist only "
            "for efficientnet_lite0 (the official runs start from ImageNet); --init-weights starts from a "
            "trained model instead",
            cfg.model.preset,
        )


def validate(cfg: TrainConfig, ckpt_path: str | Path) -> dict[str, float]:
    """Validation losses and depth metrics (``val/*``, ``val_metrics/*``) of a checkpoint on ``cfg.data.val_root``.

    The model architecture comes from the checkpoint's stored config; data settings from ``cfg``.
    """
    if not cfg.data.val_root:
        raise ConfigError("validation needs data.val_root (--val-data)")
    _set_threads(cfg)
    model, ck_cfg, ck = _model_from_checkpoint(ckpt_path)
    ck_cfg.data = cfg.data
    ck_cfg.val_batches = cfg.val_batches
    module = DepthTrainingModule(ck_cfg.to_dict(), model=model)
    dm = DepthDataModule(ck_cfg, model.image_size)
    trainer = pl.Trainer(
        accelerator=cfg.accelerator,
        devices=1,
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=cfg.val_batches,
        precision=resolve_precision(cfg),
    )
    trainer.validate(module, datamodule=dm, verbose=False)
    out = {k: float(v) for k, v in trainer.callback_metrics.items()}
    out["global_step"] = int(ck.get("global_step", 0))
    return out


def _model_from_checkpoint(ckpt_path: str | Path):
    ckpt_path = Path(ckpt_path)
    if not ckpt_path.is_file():
        raise FileNotFoundError(f"{ckpt_path}: checkpoint not found")
    ck = _read_checkpoint(ckpt_path)
    hp = ck.get("hyper_parameters", {})
    if "config" not in hp:
        raise CheckpointError(f"{ckpt_path}: not a simplerecon training checkpoint (no config in hyper_parameters)")
    cfg = config_from_dict(hp["config"])
    model = build_model_for(cfg)
    sd = {k[len("model.") :]: v for k, v in ck["state_dict"].items() if k.startswith("model.")}
    model.load_state_dict(sd)
    return model.eval(), cfg, ck


def _is_weights_file(path: Path) -> bool:
    """Model weights in the project format (what ``save_model`` writes), not a training checkpoint."""
    return path.suffix == ".safetensors" or path.is_dir()


def _model_to_average(path: Path):
    """(model, training config or None, checkpoint dict or None) of a training checkpoint or weights file."""
    if _is_weights_file(path):
        from simplerecon.model.checkpoints import load_model  # the project-format reader

        return load_model(path).eval(), None, None
    return _model_from_checkpoint(path)


def average_checkpoints(ckpt_paths: Sequence[str | Path]):
    """Uniform average of the model weights of several training checkpoints (or weights files).

    Snapshots of one run, or models fine-tuned from one common start together with that start
    (project-format ``.safetensors`` files and folders are read with ``load_model``; for
    those the returned config and checkpoint dict are None).

    Floating-point tensors (weights and BatchNorm running statistics) are averaged; integer buffers
    (``num_batches_tracked``) are taken from the last checkpoint. Averaging snapshots of the late, flat
    part of a run (stochastic weight averaging) usually generalises better than any one of them.
    A member whose depth sweep (plane count, depth range) differs from the first one's is resampled to the
    first one's sweep (e.g. the shipped 32-plane model averaged with a fine-tune extended to 37 planes: its
    new planes count as weight 0). Returns ``(model, config, last checkpoint dict)``. Raises
    :class:`CheckpointError` naming the file whose architecture otherwise differs from the first one's.
    """
    paths = [Path(p) for p in ckpt_paths]
    if not paths:
        raise ValueError("average_checkpoints needs at least one checkpoint")
    model, cfg, ck = _model_to_average(paths[0])
    if len(paths) == 1:
        return model, cfg, ck
    acc = {k: v.double().clone() if v.is_floating_point() else v.clone() for k, v in model.state_dict().items()}
    for p in paths[1:]:
        other, _, ck_p = _model_to_average(p)
        ck = ck_p if ck_p is not None else ck
        sd = state_on_sweep(other, model, p, f"{paths[0]}'s model", "first")  # (both DepthModels: they have a config)
        for k, v in sd.items():
            acc[k] = acc[k] + v.double() if v.is_floating_point() else v.clone()
    n = float(len(paths))
    ref = model.state_dict()
    model.load_state_dict({k: (v / n).to(ref[k].dtype) if ref[k].is_floating_point() else v for k, v in acc.items()})
    return model.eval(), cfg, ck


def export_checkpoint(ckpt_path: str | Path | Sequence[str | Path], out_path: str | Path, half: bool = False) -> Path:
    """Write the model of a training checkpoint in the project format (``simplerecon.model.save_model``).

    ``ckpt_path`` may be a list of checkpoints of one run, or of weights files fine-tuned from one
    start: their weights are averaged (:func:`average_checkpoints`). ``out_path`` ending in ``.safetensors`` is one file (config in its
    metadata); otherwise a folder receiving ``model.safetensors`` and ``config.json``. ``half`` stores
    the parameters as float16 (half the size; ``load_model`` casts them back to the model's float32);
    buffers stay float32: they are small, and some are constants that float16 would change (the
    projection epsilon 1e-8 would round to 0, the plane ramp by up to 2e-4, i.e. ~2 mm at 5 m).
    Returns what ``save_model`` wrote.
    """
    paths = [ckpt_path] if isinstance(ckpt_path, (str, os.PathLike)) else list(ckpt_path)
    model, _, _ = average_checkpoints(paths)
    if half:
        for p in model.parameters():
            p.data = p.data.half()
    return Path(save_model(model, out_path))
