"""PyTorch Lightning training of SimpleRecon: :class:`DepthTrainingModule` and :class:`DepthDataModule`.

* Optimiser: AdamW (lr, weight decay from :class:`~simplerecon.training.config.OptimConfig`), LR
  multiplied by ``lr_gamma`` at every step of ``lr_steps`` (``LambdaLR`` stepped per step).
* Image-prior flip: with probability 0.5 per training batch, the image-prior pathway sees
  mirrored images (the model's ``flip_prior`` forward argument).
* Validation: the same losses plus SimpleRecon depth metrics (``simplerecon.evaluation``),
  logged as ``val/<name>``; the first validation batch's depth maps go to TensorBoard.
* Checkpoints (:func:`make_callbacks`): ``best.ckpt`` (min ``val/loss``) and ``last.ckpt``; every
  checkpoint holds the config (``hyper_parameters["config"]``) and the RNG states, so
  ``fit(ckpt_path=...)`` resumes step, optimizer, schedule and random streams.

Batches are dicts from :class:`~simplerecon.training.data.TupleDataset` (reference = view 0).
Poses are camera -> world (``world_T_cam``).
"""

from __future__ import annotations

import inspect
import logging
import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.callbacks import LearningRateMonitor, ModelCheckpoint
from pytorch_lightning.plugins.io import TorchCheckpointIO
from pytorch_lightning.utilities.exceptions import SIGTERMException
from torch.utils.data import DataLoader

from simplerecon.core.errors import ScanError
from simplerecon.core.io import atomic_path, temp_path_for
from simplerecon.data.formats import list_scans, load_scan
from simplerecon.data.scan import read_depth_raw
from simplerecon.data.tuples import make_tuples, read_tuples_numbered
from simplerecon.evaluation import DEPTH_METRIC_KEYS, depth_metrics
from simplerecon.model import build_model, get_preset
from simplerecon.model.depth_model import denormalize_images
from simplerecon.selfsup.losses import depth_from_log, tuple_terms
from simplerecon.training.config import TrainConfig, config_from_dict
from simplerecon.training.data import FrameCache, MixedDataset, ResumableSampler, TupleDataset
from simplerecon.training.init import init_from_lite0_imagenet
from simplerecon.training.losses import LossWeights, compute_losses
from simplerecon.training.rates import element_rates, install_element_rates, lr_groups
from simplerecon.viz.colormaps import depth_to_rgb, error_to_rgb, hstack

__all__ = [
    "DepthTrainingModule",
    "DepthDataModule",
    "RNGStateCallback",
    "SnapshotCheckpoints",
    "FinalCheckpoint",
    "LastCheckpoint",
    "AtomicCheckpointIO",
    "make_callbacks",
    "build_model_for",
    "model_config_for",
    "lr_factor",
    "load_scans",
]

log = logging.getLogger(__name__)

#: the keys of :func:`compute_losses` (zero in a batch of self-supervised tuples only)
_SUPERVISED_KEYS = (
    "loss", "ms_loss", "grad_loss", "normals_loss", "mv_loss", "si_loss", "abs_loss", "inv_abs_loss", "log_l1_loss",
)  # fmt: skip


def lr_factor(step: int, lr_steps: list[int], gamma: float) -> float:
    """LR multiplier at optimisation ``step``: gamma^(number of milestones <= step)."""
    return float(gamma ** sum(1 for s in lr_steps if step >= s))


def model_config_for(cfg: TrainConfig):
    """The ``ModelConfig`` of ``cfg.model.preset`` with ``cfg.model.model_overrides`` (and the data image size)."""
    overrides = dict(cfg.model.model_overrides)
    if cfg.data.image_width is not None:
        overrides.setdefault("image_width", cfg.data.image_width)
    if cfg.data.image_height is not None:
        overrides.setdefault("image_height", cfg.data.image_height)
    overrides.setdefault("num_views", cfg.data.num_views)
    return get_preset(cfg.model.preset, **overrides)


def build_model_for(cfg: TrainConfig) -> torch.nn.Module:
    """The DepthModel of :func:`model_config_for` ``(cfg)`` (random weights, eval mode)."""
    return build_model(model_config_for(cfg))


def _image_encoder(model: torch.nn.Module) -> torch.nn.Module | None:
    for name in ("encoder", "image_encoder"):
        m = getattr(model, name, None)
        if isinstance(m, torch.nn.Module):
            return m
    return None


class DepthTrainingModule(pl.LightningModule):
    """Lightning wrapper of a DepthModel with the paper's losses.

    Args:
        config: :meth:`TrainConfig.to_dict` output (stored in every checkpoint).
        model: optional prebuilt model (default: :func:`build_model_for`).
    """

    def __init__(self, config: dict[str, Any], model: torch.nn.Module | None = None):
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.cfg: TrainConfig = config_from_dict(config)
        self.model = model if model is not None else build_model_for(self.cfg)
        self.model.train()  # build_model returns eval mode; Lightning keeps submodule modes as found
        m = self.cfg.model
        if model is None and m.init_imagenet and not m.init_weights and self._encoder_name() == "efficientnet_lite0":
            enc = _image_encoder(self.model)
            if enc is not None:
                init_from_lite0_imagenet(enc)
        if m.channels_last:
            # (in place: parameters keep their identity; checkpoints store values, any layout loads)
            self.model.to(memory_format=torch.channels_last)
        self.loss_weights = LossWeights(**self.cfg.optim.loss_weights)  # weights not given: LossWeights'
        try:
            self._prior_flip_ok = "flip_prior" in inspect.signature(self.model.forward).parameters
        except (TypeError, ValueError):
            self._prior_flip_ok = False
        if m.image_prior_flip and not self._prior_flip_ok:
            log.warning("model forward has no flip_prior argument; image-prior flip disabled")
        self._val_metrics: list[dict[str, float]] = []

    def _encoder_name(self) -> str | None:
        c = getattr(self.model, "config", None)
        return getattr(c, "image_encoder", None)

    # ------------------------------------------------------------------ forward / losses
    def forward(self, batch: dict[str, torch.Tensor], flip_prior: bool = False) -> dict[str, torch.Tensor]:
        """Model outputs for a batch. With gradients enabled the differentiable (non-fast) cost volume
        is used, with the matching encoder run once over all B·V images (as the official training)."""
        images = batch["images_v3hw"]
        kw: dict[str, Any] = {"flip_prior": flip_prior} if self._prior_flip_ok else {}
        if torch.is_grad_enabled() and hasattr(self.model, "matching_features"):
            B, V = images.shape[:2]
            feats = self.model.matching_features(images.flatten(0, 1), batched=True)
            kw.update(matching_feats_bvchw=feats.view(B, V, *feats.shape[1:]), fast=False)
        return self.model(images, batch["K_v44"], batch["world_T_cam_v44"], **kw)

    def _losses(self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The supervised losses of the labelled tuples plus the self-supervised ones of the rest
        (``batch["labelled"]`` False: tuples of ``data.selfsup_scans``), each the mean over its tuples."""
        labelled = batch.get("labelled")
        if labelled is None or bool(labelled.all()):
            return self._supervised(batch, out)
        B = labelled.shape[0]
        pick = {k: v for k, v in out.items() if isinstance(v, torch.Tensor) and v.ndim and v.shape[0] == B}
        sup = None
        if bool(labelled.any()):
            m = labelled.to(batch["depth_v1hw"].device)
            sup = self._supervised({k: v[m] for k, v in batch.items()}, {k: v[m] for k, v in pick.items()})
        u = ~labelled.to(batch["images_v3hw"].device)
        w = self.loss_weights
        terms = tuple_terms(
            denormalize_images(batch["images_v3hw"][u]),
            batch["K_v44"][u],
            batch["world_T_cam_v44"][u],
            depth_from_log(out["log_depth_s0"][u]),
        )
        selfsup = w.photometric * terms["photometric"] + w.smoothness * terms["smoothness"]
        zero = selfsup.detach() * 0
        losses = dict(sup) if sup is not None else dict.fromkeys(_SUPERVISED_KEYS, zero)
        losses["loss"] = (losses["loss"] if sup is not None else zero) + selfsup
        losses.update(photometric_loss=terms["photometric"].detach(), smoothness_loss=terms["smoothness"].detach())
        return losses

    def _supervised(self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        depth = batch["depth_v1hw"]
        return compute_losses(
            out,
            depth[:, 0],
            batch["invK_s0_v44"][:, 0],
            batch["world_T_cam_v44"][:, 0],
            depth[:, 1:],
            batch["K_s0_v44"][:, 1:],
            batch["world_T_cam_v44"][:, 1:],
            weights=self.loss_weights,
        )

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        flip = bool(self.cfg.model.image_prior_flip and self._prior_flip_ok and torch.rand(()).item() < 0.5)
        out = self(batch, flip_prior=flip)
        losses = self._losses(batch, out)
        B = batch["images_v3hw"].shape[0]
        step = self.global_step
        if step % max(1, self.cfg.log_every) == 0:
            if self.global_rank == 0:
                log.info(
                    "step %d  loss %.4f  (ms %.4f grad %.4f normals %.4f mv %.4f)",
                    step,
                    *(float(losses[k].detach()) for k in ("loss", "ms_loss", "grad_loss", "normals_loss", "mv_loss")),
                )
            self.log_dict({f"train/{k}": v.detach() for k, v in losses.items()}, batch_size=B, sync_dist=False)
            self.log("train/lr", self.optimizers().param_groups[0]["lr"], batch_size=B)
        self.log("train_loss", losses["loss"].detach(), prog_bar=True, batch_size=B, logger=False)
        if self.cfg.image_log_every > 0 and step % self.cfg.image_log_every == 0:
            self._log_images("train", batch, out)
        return losses["loss"]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        out = self(batch, flip_prior=False)
        losses = self._losses(batch, out)
        B = batch["images_v3hw"].shape[0]
        self.log_dict({f"val/{k}": v for k, v in losses.items()}, batch_size=B, sync_dist=True, on_epoch=True)
        pred = out["depth_s0"].detach().float().cpu().numpy()
        gt = batch["depth_v1hw"][:, 0].float().cpu().numpy()
        for b in range(B):
            self._val_metrics.append(depth_metrics(pred[b, 0], gt[b, 0]))
        if batch_idx == 0:
            self._log_images("val", batch, out)

    def on_validation_epoch_end(self) -> None:
        # Sums and counts of finite per-frame values, reduced over ranks: every rank logs the same keys
        # and values (a rank whose frames lack a metric must not skip a collective the others make).
        frames = self._val_metrics
        self._val_metrics = []
        sums = torch.tensor(
            [
                [
                    sum(m[k] for m in frames if math.isfinite(m.get(k, math.nan))),
                    sum(1 for m in frames if math.isfinite(m.get(k, math.nan))),
                ]
                for k in DEPTH_METRIC_KEYS
            ],
            dtype=torch.float64,
            device=self.device,
        )
        if self.trainer.world_size > 1:
            sums = self.trainer.strategy.reduce(sums, reduce_op="sum")
        vals = {f"val_metrics/{k}": float(s / n) for k, (s, n) in zip(DEPTH_METRIC_KEYS, sums.tolist()) if n > 0}
        if vals and self.global_rank == 0:  # identical on every rank: log once
            self.log_dict({k: torch.tensor(v, device=self.device) for k, v in vals.items()}, rank_zero_only=True)

    def _log_images(self, phase: str, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor]) -> None:
        logger = self.logger
        exp = getattr(logger, "experiment", None) if logger is not None else None
        if exp is None or not hasattr(exp, "add_image") or self.global_rank != 0:
            return
        gt = batch["depth_v1hw"][0, 0, 0].float().cpu().numpy()
        pred = out["depth_s0"][0, 0].detach().float().cpu().numpy()
        finite = gt[np.isfinite(gt)]
        vmax = float(np.percentile(finite, 98)) * 1.1 if finite.size else 5.0
        img = hstack(
            [
                depth_to_rgb(pred, 0.0, vmax, bar=False),
                depth_to_rgb(gt, 0.0, vmax, bar=False),
                error_to_rgb(pred, gt, bar=False),
            ]
        )
        exp.add_image(f"{phase}/depth_pred_gt_error", img, self.global_step, dataformats="HWC")

    # ------------------------------------------------------------------ optimiser
    def configure_optimizers(self):
        o = self.cfg.optim
        groups = [
            {"params": params, "lr": o.lr * factor}
            for factor, params in lr_groups(self.model, o.lr_multipliers).items()
        ]
        opt = torch.optim.AdamW(groups, lr=o.lr, weight_decay=o.weight_decay)
        install_element_rates(opt, element_rates(self.model, o.lr_multipliers))
        steps, gamma = list(o.lr_steps), float(o.lr_gamma)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, steps, gamma))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step", "frequency": 1}}


class RNGStateCallback(pl.Callback):
    """Stores Python / NumPy / torch (CPU and CUDA) RNG states in checkpoints and restores them."""

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        # only tensors and plain Python values, so checkpoints load with torch.load(weights_only=True)
        name, keys, pos, has_gauss, gauss = np.random.get_state()
        checkpoint["rng_states"] = {
            "python": random.getstate(),
            "numpy": [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)],
            "torch": torch.get_rng_state(),
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        }

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict) -> None:
        st = checkpoint.get("rng_states")
        if not st:
            return
        random.setstate(st["python"])
        name, keys, pos, has_gauss, gauss = st["numpy"]
        np.random.set_state((name, np.asarray(keys, dtype=np.int64).astype(np.uint32), pos, has_gauss, gauss))
        torch.set_rng_state(st["torch"])
        if st.get("cuda") and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(st["cuda"])


class CheckpointOnSigterm(pl.Callback):
    """Writes ``last.ckpt`` when the run is stopped with SIGTERM, so that no step is lost.

    Lightning turns SIGTERM into ``SIGTERMException`` at the end of the current training step (after the
    optimiser and LR schedule have stepped), so the state saved is that of a finished step and resuming
    continues exactly. (A backgrounded job started from a script ignores SIGINT, so SIGTERM is the way to
    stop it; other exceptions are not checkpointed, since they may strike mid-step.)
    """

    def __init__(self, ckpt_dir: str | Path):
        self.path = Path(ckpt_dir) / "last.ckpt"

    def on_exception(self, trainer, pl_module, exception: BaseException) -> None:
        if isinstance(exception, SIGTERMException) and trainer.state.fn == "fit":
            trainer.save_checkpoint(str(self.path))
            if trainer.is_global_zero:
                log.info("SIGTERM: stopped after step %d; wrote %s (re-run to resume)", trainer.global_step, self.path)


class FinalCheckpoint(pl.Callback):
    """Writes ``last.ckpt`` after the final step (``max_steps``, or the step at which the time budget
    ``max_seconds`` ran out) when the periodic ``last.ckpt`` (every ``every`` steps) did not fall on it, so
    the last steps are kept and exported.

    It saves at the end of the step's batch, the moment the periodic checkpoint saves at, so a
    resume with more steps continues exactly as from any other ``last.ckpt``. The time budget counts from
    ``started`` (``time.monotonic()``; None: the start of the training loop); when it is spent the run is
    stopped (``trainer.should_stop``, rank 0 deciding for all ranks), and Lightning validates once more.
    """

    def __init__(self, ckpt_dir: str | Path, every: int, max_seconds: float = 0.0, started: float | None = None):
        self.path = Path(ckpt_dir) / "last.ckpt"
        self.every = max(1, int(every))
        self.max_seconds = float(max_seconds)
        self.started = started

    def on_train_start(self, trainer, pl_module) -> None:
        if self.started is None:
            self.started = time.monotonic()

    def _out_of_time(self, trainer) -> bool:
        if self.max_seconds <= 0 or self.started is None:
            return False
        spent = time.monotonic() - self.started >= self.max_seconds
        return bool(trainer.strategy.broadcast(spent, src=0))  # every rank stops at the same step

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step
        out_of_time = self._out_of_time(trainer)
        final = out_of_time or (trainer.max_steps > 0 and step == trainer.max_steps)
        if final and step % self.every:
            trainer.save_checkpoint(str(self.path))  # collective under DDP: every rank calls it
        if out_of_time and not trainer.should_stop:
            trainer.should_stop = True
            if trainer.is_global_zero:
                log.info("time budget of %.4g min spent: stopped after step %d", self.max_seconds / 60, step)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's torch checkpoint writer, but to a temporary file in the target's folder renamed over
    the target (``simplerecon.core.io.atomic_path``), so a run killed while writing leaves the previous
    ``last.ckpt`` intact instead of a truncated one, and its temporary file (named with the writer's
    pid) is removed by the next run. (Lightning's own writer stages the file in the system temp folder,
    where a kill leaves a checkpoint-sized orphan.)"""

    def save_checkpoint(self, checkpoint: dict[str, Any], path, storage_options: Any | None = None) -> None:
        if storage_options is not None:  # as TorchCheckpointIO
            raise TypeError(f"`storage_options` is not supported by {type(self).__name__}")
        with atomic_path(path) as tmp:
            torch.save(checkpoint, tmp)


class SnapshotCheckpoints(pl.Callback):
    """Keeps ``snapshot-<step, 6 digits>.ckpt`` at the multiples of ``every`` (optimisation steps) >= ``start``.

    ``last.ckpt`` is overwritten as the run goes; these stay, so that the late, flat part of a run can be
    averaged afterwards (:func:`simplerecon.training.train.average_checkpoints`). They are full
    checkpoints (a run can also be resumed from one). Each is written to a temporary name and renamed,
    so an interrupted write leaves no half file under the final name.
    """

    pattern = "snapshot-*.ckpt"  # glob of the files written (for averaging, and the stale-folder check)

    def __init__(self, ckpt_dir: str | Path, every: int, start: int = 0):
        if every <= 0:
            raise ValueError(f"snapshot interval must be positive, got {every}")
        self.dir, self.every, self.start = Path(ckpt_dir), int(every), int(start)
        self._saved_step = -1  # several batches share a step under gradient accumulation

    def path_for(self, step: int) -> Path:
        return self.dir / f"snapshot-{step:06d}.ckpt"

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        step = trainer.global_step  # optimisation steps finished
        if step == 0 or step < self.start or step % self.every or step == self._saved_step:
            return
        self._saved_step = step
        final = self.path_for(step)
        tmp = temp_path_for(final)  # (named with rank 0's pid: a leftover of a kill is removed by the next run)
        trainer.save_checkpoint(str(tmp))  # collective under DDP: every rank calls it, rank 0 writes
        if trainer.is_global_zero:
            tmp.replace(final)


class LastCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` for ``last.ckpt`` without Lightning's end-of-fit save: that one (written when the
    callback saved nothing in this session) records the epoch as finished, so a run resumed from it would
    start a new epoch instead of continuing the data order. :class:`FinalCheckpoint` saves the end."""

    def on_train_end(self, trainer, pl_module) -> None:
        pass


def make_callbacks(
    cfg: TrainConfig, ckpt_dir: str | Path, lr_monitor: bool = True, started: float | None = None
) -> list[pl.Callback]:
    """best.ckpt (min val/loss, after each validation), last.ckpt (every checkpoint_every steps, at the end,
    and when stopped by SIGTERM), kept snapshots (``cfg.snapshot_every`` > 0), RNG states, and (with a logger) the
    LR monitor. ``started``: ``time.monotonic()`` at the start of the call, where ``optim.max_minutes`` counts from."""
    cbs: list[pl.Callback] = [
        RNGStateCallback(),
        CheckpointOnSigterm(ckpt_dir),
        FinalCheckpoint(ckpt_dir, cfg.checkpoint_every, cfg.optim.max_minutes * 60.0, started),
    ]
    last = LastCheckpoint(
        dirpath=str(ckpt_dir),
        filename="step-{step}",
        save_top_k=0,
        save_last=True,
        every_n_train_steps=max(1, cfg.checkpoint_every),
        auto_insert_metric_name=False,
        enable_version_counter=False,  # always overwrite last.ckpt (also after a kill + resume)
    )
    cbs.append(last)
    if cfg.snapshot_every > 0:
        cbs.append(SnapshotCheckpoints(ckpt_dir, cfg.snapshot_every, cfg.snapshot_from))
    if cfg.data.val_root:
        best = ModelCheckpoint(
            dirpath=str(ckpt_dir),
            filename="best",
            monitor="val/loss",
            mode="min",
            save_top_k=1,
            save_last=False,
            auto_insert_metric_name=False,
            enable_version_counter=False,
        )
        cbs.append(best)
    if lr_monitor:
        cbs.append(LearningRateMonitor(logging_interval="step"))
    return cbs


# ---------------------------------------------------------------------- data module


def load_scans(root: str | Path, names: list[str] | None, fmt: str = "auto", need_depth: bool = True) -> dict[str, Any]:
    """Scans under ``root`` (or only ``names``, folder names relative to root), keyed by scan name.
    ``need_depth=False`` for scans trained self-supervised."""
    root = Path(root)
    paths = [root / n for n in names] if names else list_scans(root)
    if not paths:
        raise ScanError(f"{root}: no scans found")
    scans = {}
    for p in paths:
        s = load_scan(p, fmt)
        if need_depth and not s.has_depth:
            raise ScanError(
                f"{p}: scan has no depth maps; supervised training needs ground-truth depth "
                "(train it self-supervised with --self-supervised)"
            )
        if s.name in scans:
            raise ScanError(f"{p}: two scans are named {s.name!r}")
        scans[s.name] = s
    return scans


def _usable_file_tuples(
    path: str | Path, scans: dict[str, Any], num_sources: int | None = None, numbered: list | None = None
) -> list:
    """The tuples of a tuple file whose scan is loaded and whose frames it has (of the sources, only the
    first ``num_sources`` are used, so only those are needed).

    Lines naming frames a scan lacks (e.g. dropped by the reader for a missing image or an invalid
    pose) are skipped with one warning that counts them and quotes the first as ``file:line``; a file
    with nothing usable is a :class:`ScanError` that does the same. ``numbered``: the file's
    ``read_tuples_numbered`` lines when already read.
    """
    kept, bad, other_scans = [], [], 0
    ids: dict[str, set[str]] = {}
    for n, t in numbered if numbered is not None else read_tuples_numbered(path):
        scan = scans.get(t.scan)
        if scan is None:
            other_scans += 1
            continue
        have = ids.setdefault(t.scan, set(scan.frame_ids))
        absent = [f for f in (t.ref, *t.sources[:num_sources]) if f not in have]
        if absent:
            why = dict(scan.dropped).get(absent[0])
            bad.append(
                f"{path}:{n}: scan {t.scan} has no valid frame {absent[0]}" + (f" (dropped: {why})" if why else "")
            )
            continue
        kept.append(t)
    if not kept:
        first = bad[0] if bad else f"no line names a loaded scan ({', '.join(list(scans)[:3])}, ...)"
        raise ScanError(f"{path}: no usable tuple; {first}")
    if bad:
        log.warning(
            "%s: skipped %d of %d tuples naming frames their scan does not have; first: %s",
            path,
            len(bad),
            len(bad) + len(kept) + other_scans,
            bad[0],
        )
    if other_scans:
        log.warning(
            "%s: %d tuples name scans that are not loaded (not under the data folder, or not in "
            "train_scans / val_scans); they are not used",
            path,
            other_scans,
        )
    return kept


def check_depth_targets(scans: dict[str, Any], cache: Any, size: tuple[int, int], frames_per_scan: int = 3) -> None:
    """Refuse scans whose ground-truth depth has no valid pixel (wrong depth scale or units).

    Checks ``frames_per_scan`` frames spread over each scan, at the training target ``size`` = (w, h).
    Such depth would make every loss 0: the run would train on nothing without a word. Raises
    :class:`ScanError` naming the depth file, the raw value range and the depth scale used.
    """
    for scan in scans.values():
        idx = np.unique(np.linspace(0, len(scan) - 1, min(frames_per_scan, len(scan))).round().astype(int))
        if any(np.isfinite(cache.depth(scan[i], size)).any() for i in idx):
            continue
        f = scan[int(idx[0])]
        raw = read_depth_raw(f.depth_path).astype(np.float64)
        finite = raw[np.isfinite(raw) & (raw != 0)]
        rng = f"{finite.min():g}..{finite.max():g}" if finite.size else "all zero / non-finite"
        raise ScanError(
            f"{f.depth_path}: no valid ground-truth depth in {len(idx)} frames of scan {scan.name}: raw values "
            f"{rng}, divided by depth_scale {f.depth_scale:g} must fall in (0.001, 10) m; is the depth scale right?"
        )


class _ResumableLoader(DataLoader):
    """A DataLoader over a :class:`~simplerecon.training.data.ResumableSampler`.

    Its state (stored by Lightning in checkpoints) is what the data order depends on besides the
    epoch and step Lightning stores itself; a resume that changes it cannot continue the same order.
    """

    def state_dict(self) -> dict[str, int]:
        s = self.sampler
        return {"seed": s.seed, "num_replicas": s.num_replicas, "n": s.n, "batch_size": int(self.batch_size)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        now = self.state_dict()
        diff = {k: (state[k], now[k]) for k in now if k in state and state[k] != now[k]}
        if diff:
            log.warning(
                "resuming with different data settings (%s): the rest of this epoch will not follow "
                "the interrupted run's order",
                ", ".join(f"{k} {a} -> {b}" for k, (a, b) in diff.items()),
            )


class DepthDataModule(pl.LightningDataModule):
    """Train / validation :class:`TupleDataset` s from a :class:`TrainConfig`.

    Training tuples: the tuple file ``data.train_tuples`` or the DVMVS train crawl of every scan;
    validation tuples: ``data.val_tuples`` or the default (online keyframe) test tuples, capped
    at ``data.max_val_tuples`` spread evenly.
    """

    def __init__(self, config: dict[str, Any] | TrainConfig, image_size: tuple[int, int]):
        super().__init__()
        self.cfg = config if isinstance(config, TrainConfig) else config_from_dict(config)
        self.image_size = image_size
        self.train_set = None
        self.val_set = None
        self._no_gt_batches = 0
        self._file_tuples: dict[str, list] = {}

    def _read_tuple_file(self, path: str) -> list:
        """``read_tuples_numbered(path)``, read once (it chooses the scans and then gives the tuples)."""
        if path not in self._file_tuples:
            self._file_tuples[path] = read_tuples_numbered(path)
        return self._file_tuples[path]

    def _tuples(self, scans, path, kind: str):
        n_src = self.cfg.data.num_views - 1
        if path:
            return _usable_file_tuples(path, scans, n_src, self._read_tuple_file(path))
        out = []
        for s in scans.values():
            out.extend(make_tuples(s, kind, num_sources=n_src, seed=self.cfg.seed))
        return out

    def _scans(self, root: str, names: list[str] | None, tuple_path: str | None) -> dict[str, Any]:
        """The scans to train / validate on: ``names``, else those a tuple file names (when they are
        folders under ``root``), else every scan under ``root``."""
        if not names and tuple_path:
            named = sorted({t.scan for _, t in self._read_tuple_file(tuple_path)})
            present = [n for n in named if (Path(root) / n).is_dir()]
            if present:
                names = present
        return load_scans(root, names, self.cfg.data.format)

    def _train_set(self, scans: dict[str, Any], tuples: list, cache: FrameCache, labelled: bool) -> TupleDataset:
        d = self.cfg.data
        return TupleDataset(
            scans,
            tuples,
            self.image_size,
            d.num_views,
            train=True,
            color_jitter=d.color_jitter,
            few_views_prob=d.few_views_prob,
            sensor_effects=d.sensor_effects,
            depth_holes=d.depth_holes,
            flip_prob=d.flip_prob,
            cache=cache,
            labelled=labelled,
        )

    def _labelled_set(self, cache: FrameCache, depth_size: tuple[int, int]) -> TupleDataset:
        d = self.cfg.data
        scans = self._scans(d.train_root, d.train_scans, d.train_tuples)
        check_depth_targets(scans, cache, depth_size)
        tuples = self._tuples(scans, d.train_tuples, "train")
        if not tuples:
            raise ScanError(f"{d.train_root}: the train crawl found no tuples (too few frames or too little motion)")
        return self._train_set(scans, tuples, cache, labelled=True)

    def _selfsup_set(self, cache: FrameCache) -> TupleDataset:
        """Tuples of the unlabelled captures (``data.selfsup_scans``): the same train crawl, no depth read."""
        d = self.cfg.data
        scans: dict[str, Any] = {}
        for root in d.selfsup_scans or []:
            for name, scan in load_scans(root, None, d.format, need_depth=False).items():
                if name in scans:
                    raise ScanError(f"{root}: two self-supervised scans are named {name!r}")
                scans[name] = scan
        tuples = self._tuples(scans, None, "train")
        if not tuples:
            raise ScanError(
                f"{', '.join(d.selfsup_scans or [])}: the train crawl found no tuples in the self-supervised "
                "scans (too few frames or too little motion)"
            )
        return self._train_set(scans, tuples, cache, labelled=False)

    def setup(self, stage: str | None = None) -> None:
        d = self.cfg.data
        cache = FrameCache(d.cache_dir)
        depth_size = (self.image_size[0] // 2, self.image_size[1] // 2)
        if self.train_set is None and stage in (None, "fit"):
            parts = [self._selfsup_set(cache)] if d.selfsup_scans else []
            if d.train_root:
                parts.insert(0, self._labelled_set(cache, depth_size))
            self.train_set = parts[0] if len(parts) == 1 else MixedDataset(parts)
        if self.val_set is None and d.val_root and stage in (None, "fit", "validate"):
            scans = self._scans(d.val_root, d.val_scans, d.val_tuples)
            check_depth_targets(scans, cache, depth_size)
            tuples = self._tuples(scans, d.val_tuples, "default")
            if not tuples:
                raise ScanError(f"{d.val_root}: validation found no tuples (too few frames in its scans)")
            if len(tuples) > d.max_val_tuples:
                idx = np.linspace(0, len(tuples) - 1, d.max_val_tuples).round().astype(int)
                tuples = [tuples[i] for i in idx]
            self.val_set = TupleDataset(scans, tuples, self.image_size, d.num_views, train=False, cache=cache)

    def on_before_batch_transfer(self, batch: Any, dataloader_idx: int) -> Any:
        # on the CPU copy, so that the check costs no device synchronisation
        trainer = getattr(self, "trainer", None)
        if trainer is not None and trainer.training and isinstance(batch, dict) and "depth_v1hw" in batch:
            ref_depth = batch["depth_v1hw"][:, 0]
            if "labelled" in batch:  # self-supervised tuples carry no depth by design
                ref_depth = ref_depth[batch["labelled"]]
            if ref_depth.numel() and not bool(torch.isfinite(ref_depth).any()):
                self._no_gt_batches += 1  # such a batch gives loss 0: say so, but not every time
                if self._no_gt_batches in (1, 10, 100, 1000, 10000):
                    log.warning(
                        "step %d: %d training batch(es) so far had no valid ground-truth depth in "
                        "their reference frames (loss 0, nothing learned)",
                        trainer.global_step,
                        self._no_gt_batches,
                    )
        return batch

    def _loader(self, ds, batch_size: int, shuffle: bool, drop_last: bool) -> DataLoader:
        nw = self.cfg.data.num_workers
        trainer = getattr(self, "trainer", None)
        world, rank = (trainer.world_size, trainer.global_rank) if trainer is not None else (1, 0)
        sampler = ResumableSampler(len(ds), shuffle=shuffle, seed=self.cfg.seed, num_replicas=world, rank=rank)
        if shuffle and trainer is not None and trainer.fit_loop.restarting:
            # resumed mid-epoch: skip the batches of this epoch that were already trained on
            fit = trainer.fit_loop
            done = fit.epoch_loop.batch_progress.current.ready
            sampler.start_at(fit.epoch_progress.current.processed, done * batch_size)
        # own generator: creating the iterator must not consume the global RNG (resume exactness)
        g = torch.Generator()
        g.manual_seed(self.cfg.seed)
        return _ResumableLoader(
            ds,
            batch_size=batch_size,
            sampler=sampler,
            drop_last=drop_last,
            num_workers=nw,
            pin_memory=torch.cuda.is_available(),
            persistent_workers=nw > 0,
            generator=g,
        )

    def train_dataloader(self) -> DataLoader:
        bs = self.cfg.data.batch_size
        trainer = getattr(self, "trainer", None)
        world = trainer.world_size if trainer is not None else 1
        # each rank sees ceil(n / world) tuples: drop a short last batch only if a full one remains
        return self._loader(self.train_set, bs, True, -(-len(self.train_set) // world) >= bs)

    def val_dataloader(self) -> DataLoader:
        if self.val_set is None:
            return []
        return self._loader(self.val_set, self.cfg.data.val_batch_size, False, False)
