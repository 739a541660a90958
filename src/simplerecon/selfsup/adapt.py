"""Test-time adaptation: fine-tune a copy of the depth network on a scan's own posed frames.

No depth is read: the supervision is the scan's colour frames and poses (:mod:`simplerecon.selfsup.losses`).
With the matching encoder and the cost volume frozen (the default), each keyframe's cost volume is
computed once; every step then runs only the image prior, the cost-volume encoder and the decoder of a
batch of keyframes, forward and backward, and warps each keyframe's source frames (and the next
keyframes) through the predicted depth.

>>> adapted, report = adapt_to_scan(model, scan, tuples, AdaptConfig(steps=150))
>>> adapted.predict(...)        # the original ``model`` is untouched
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from simplerecon.core import geometry
from simplerecon.core.errors import ScanError, UserError
from simplerecon.data.scan import Scan
from simplerecon.data.tuples import FrameTuple
from simplerecon.model import DepthModel
from simplerecon.model.depth_model import normalize_images, order_sources
from simplerecon.model.precision import choose_precision, cpu_has_native_bf16
from simplerecon.selfsup.config import AdaptConfig
from simplerecon.selfsup.losses import (
    consistency_loss,
    depth_from_log,
    identity_error,
    photometric_loss,
    self_supervised_loss,
    smoothness_loss,
)

__all__ = ["AdaptReport", "ScanViews", "adapt_to_scan", "trainable_copy", "recheck_bf16", "BF16_RECHECK_FACTOR"]

#: Keyframes of the fixed probe batch on which the loss is reported before and after adaptation.
PROBE_KEYFRAMES = 16


@dataclass
class AdaptReport:
    """What adaptation did: settings, steps, seconds, and the self-supervised loss (no GT involved).

    ``loss_before`` / ``loss_after``: the loss of a fixed probe set of keyframes with the loaded and the
    adapted weights (the same pixels, no augmentation); ``history``: the training loss of every step."""

    config: dict[str, Any]
    keyframes: int
    frames_loaded: int
    steps: int = 0
    seconds: float = 0.0
    setup_seconds: float = 0.0
    loss_before: float | None = None
    loss_after: float | None = None
    history: list[float] = field(default_factory=list)
    bf16: str = "not checked"

    def to_json(self) -> dict[str, Any]:
        return {
            "config": self.config,
            "keyframes": self.keyframes,
            "frames_loaded": self.frames_loaded,
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "setup_seconds": round(self.setup_seconds, 2),
            "loss_before": self.loss_before,
            "loss_after": self.loss_after,
            "history": [round(float(v), 6) for v in self.history],
            "bf16": self.bf16,
        }


def trainable_copy(model: DepthModel) -> DepthModel:
    """A copy of ``model`` with ordinary (trainable) parameter tensors, whatever the original went through.

    ``predict`` may have run ``optimize_for_inference`` and created tensors under inference mode; those
    cannot take part in autograd, so the copy is built fresh and loaded from clones. The copy does not
    inherit the "bf16 validated" flag: that was measured for the original weights."""
    copy = DepthModel(model.config)
    with torch.inference_mode(False):
        state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    copy.load_state_dict(state)
    copy.fast = model.fast
    copy.bf16_validated = False
    return copy.to(model.device).eval()


class ScanViews:
    """Colour frames of a scan at the network's input size, loaded once: uint8 [3, H, W] tensors, with
    K [4, 4] (pixels at that size) and ``world_T_cam`` [4, 4]. Reads colour only, never depth."""

    def __init__(self, scan: Scan, size: tuple[int, int]):
        self.scan, self.size = scan, size
        self.images: dict[str, torch.Tensor] = {}
        self.K: dict[str, np.ndarray] = {}
        self.pose: dict[str, np.ndarray] = {}

    def load(self, frame_ids: Sequence[str], progress: bool = False) -> list[str]:
        """Load ``frame_ids`` (those not loaded yet); returns the ids that could not be read."""
        bad = []
        todo = [f for f in dict.fromkeys(frame_ids) if f not in self.images]
        for fid in tqdm(todo, desc="adapt: frames", unit="frame", disable=None if progress else True):
            frame = self.scan[self.scan.index_of(fid)]
            try:
                img, K = frame.load_color(self.size)
            except ScanError:
                bad.append(fid)
                continue
            # a writable copy: decoded frames may be read-only, which torch.from_numpy warns about
            self.images[fid] = torch.from_numpy(np.array(img)).permute(2, 0, 1).contiguous()
            K44 = np.eye(4)
            K44[:3, :3] = np.asarray(K, np.float64)
            self.K[fid] = K44
            self.pose[fid] = np.asarray(frame.world_T_cam, np.float64)
        return bad

    def __contains__(self, fid: str) -> bool:
        return fid in self.images


@dataclass
class _Item:
    """One keyframe of adaptation: its network tuple (model order) and its photometric sources."""

    ref: str
    sources: list[str]  # the network's sources, in the model's order
    photo: list[str]  # frames warped into it for the loss (its sources, then later keyframes)
    next_index: int | None  # the neighbouring keyframe for the consistency term
    anchor: torch.Tensor | None = None  # the loaded model's log depth [1, h, w] (the anchor term), if used


def _spread(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (all of them when k >= n)."""
    if k >= n:
        return list(range(n))
    return sorted({int(round(i)) for i in np.linspace(0, n - 1, k)})


def _items(plan: Sequence[FrameTuple], views: ScanViews, cfg: AdaptConfig, num_sources: int) -> list[_Item]:
    """Adaptation keyframes: those of ``plan`` whose frames load, at most ``max_keyframes``, spread out."""
    usable = [t for t in plan if t.ref in views and sum(s in views for s in t.sources) > 0]
    keep = [usable[i] for i in _spread(len(usable), int(cfg.max_keyframes))]
    items = []
    for i, t in enumerate(keep):
        srcs = [s for s in t.sources if s in views]
        order = order_sources(views.pose[t.ref], np.stack([views.pose[s] for s in srcs]), num_sources)
        later = [u.ref for u in keep[i + 1 : i + 1 + int(cfg.future)]]
        n_past = max(1, int(cfg.photo_sources) - len(later))
        photo = list(dict.fromkeys([srcs[j] for j in order][:n_past] + later))[: int(cfg.photo_sources)]
        items.append(_Item(t.ref, [srcs[j] for j in order], photo, i + 1 if i + 1 < len(keep) else None))
    return items


def _as_batch(views: ScanViews, ids: Sequence[str], device: torch.device) -> torch.Tensor:
    """float RGB in [0, 1] [N, 3, H, W] of ``ids``."""
    return torch.stack([views.images[f] for f in ids]).to(device).float().div_(255.0)


@torch.inference_mode()
def _cost_volumes(model: DepthModel, items: list[_Item], views: ScanViews, progress: bool) -> torch.Tensor:
    """The cost volume [N, D, H/4, W/4] of every item (frozen matching encoder and volume), float32.
    Matching features are computed once per frame."""
    dev = model.device
    frames = list(dict.fromkeys(f for it in items for f in [it.ref, *it.sources]))
    feats: dict[str, torch.Tensor] = {}
    for i in range(0, len(frames), 8):
        chunk = frames[i : i + 8]
        f = model.matching_features(normalize_images(_as_batch(views, chunk, dev)), batched=True)
        feats.update(zip(chunk, f))
    costs = []
    for it in tqdm(items, desc="adapt: cost volumes", unit="keyframe", disable=None if progress else True):
        ids = [it.ref, *it.sources]
        K = torch.from_numpy(np.stack([views.K[f] for f in ids]))[None].float().to(dev)
        T = torch.from_numpy(np.stack([views.pose[f] for f in ids]))[None]
        geo = model.prepare_geometry(K, T.float().to(dev), geometry.invert_pose(T).float().to(dev))
        fv = torch.stack([feats[f] for f in ids])[None]
        cost, _, _ = model.cost_volume(
            fv[:, 0], fv[:, 1:], geo["src_T_ref_bm44"], geo["ref_T_src_bm44"], geo["K_s1_bv44"][:, 1:],
            geo["ref_invK_s1_b44"], return_mask=False, fast=True,
        )  # fmt: skip
        costs.append(cost[0].float().clone())
    return torch.stack(costs)


class _Batcher:
    """Batches of keyframe indices: pairs of neighbouring keyframes, in a seeded random order."""

    def __init__(self, items: list[_Item], batch: int, seed: int):
        self.items, self.batch = items, batch
        self.rng = np.random.default_rng(seed)
        self.order: list[int] = []

    def next(self) -> list[int]:
        out: list[int] = []
        while len(out) < self.batch:
            if not self.order:
                self.order = list(self.rng.permutation(len(self.items)))
            i = int(self.order.pop())
            j = self.items[i].next_index
            out.extend([i] if (j is None or self.batch - len(out) < 2) else [i, j])
        return out[: self.batch]


def _photo_tensors(views: ScanViews, items: list[_Item], idx: list[int], dev: torch.device):
    """Reference images [B, 3, H, W] (0..1), sources [B, K, 3, H, W], their K [B, K, 4, 4], src_T_ref
    [B, K, 4, 4] and the valid-slot mask [B, K] (keyframes with fewer sources are padded)."""
    K = max(len(items[i].photo) for i in idx)
    refs = [items[i].ref for i in idx]
    src_ids, valid = [], []
    for i in idx:
        p = items[i].photo
        src_ids.append(p + [p[0]] * (K - len(p)))
        valid.append([True] * len(p) + [False] * (K - len(p)))
    ref_img = _as_batch(views, refs, dev)
    src_img = _as_batch(views, [f for row in src_ids for f in row], dev).view(len(idx), K, *ref_img.shape[1:])
    Ks = torch.from_numpy(np.stack([[views.K[f] for f in row] for row in src_ids])).float().to(dev)
    src_T_ref = np.stack(
        [[geometry.invert_pose(views.pose[f]) @ views.pose[r] for f in row] for r, row in zip(refs, src_ids)]
    )
    ref_K = torch.from_numpy(np.stack([views.K[r] for r in refs])).float().to(dev)
    return ref_img, src_img, ref_K, Ks, torch.from_numpy(src_T_ref).float().to(dev), torch.tensor(valid, device=dev)


def _step_losses(
    model: DepthModel,
    costs: torch.Tensor,
    views: ScanViews,
    items: list[_Item],
    idx: list[int],
    cfg: AdaptConfig,
    automask: bool,
) -> dict[str, torch.Tensor]:
    """The loss terms of one batch of keyframes ``idx`` (with gradients when enabled)."""
    dev = model.device
    ref_img, src_img, ref_K, src_K, src_T_ref, valid = _photo_tensors(views, items, idx, dev)
    choice = _train_precision(cfg, dev)
    with choice.autocast(dev):
        log_depths = model.decode_cost_volume(
            normalize_images(ref_img), costs[idx].to(dev), fast=False, fp32_parts=choice.fp32_parts
        )
    H, W = ref_img.shape[-2:]
    ident = identity_error(ref_img, src_img, valid) if automask else False
    photo = []
    for s in cfg.scales:
        depth = F.interpolate(depth_from_log(log_depths[f"log_depth_s{s}"]), size=(H, W), mode="bilinear")
        loss, _ = photometric_loss(
            ref_img, src_img, depth, ref_K, src_K, src_T_ref,
            automask=ident, brightness=cfg.brightness, source_valid_bk=valid,
        )  # fmt: skip
        photo.append(loss)
    d0 = depth_from_log(log_depths["log_depth_s0"])
    terms = {"photometric": torch.stack(photo).mean(), "smoothness": smoothness_loss(d0, ref_img)}
    if cfg.anchor > 0:  # |log d - log d_loaded|: where the photometric signal is weak, stay as loaded
        held = torch.stack([items[i].anchor for i in idx]).to(dev)
        terms["anchor"] = (log_depths["log_depth_s0"].float() - held).abs().mean()
    if cfg.consistency > 0:
        terms["consistency"] = _pair_consistency(d0, idx, items, views, (W, H))
    return terms


def _train_precision(cfg: AdaptConfig, device: torch.device):
    """The autocast of the network during adaptation (the losses always run in float32)."""
    if cfg.precision == "auto":
        native = device.type == "cpu" and cpu_has_native_bf16()
        return choose_precision("bf16" if native else "fp32", device)
    return choose_precision(cfg.precision, device)


def _pair_consistency(d0: torch.Tensor, idx: list[int], items: list[_Item], views: ScanViews, size) -> torch.Tensor:
    """Mean consistency (both directions) of the neighbouring-keyframe pairs present in the batch."""
    pos = {k: n for n, k in enumerate(idx)}
    h, w = d0.shape[-2:]
    losses = []
    for n, i in enumerate(idx):
        j = items[i].next_index
        if j is None or j not in pos:
            continue
        m = pos[j]
        a, b = items[i].ref, items[j].ref
        Ka = torch.from_numpy(geometry.scale_intrinsics(views.K[a], size, (w, h))).float()[None].to(d0.device)
        Kb = torch.from_numpy(geometry.scale_intrinsics(views.K[b], size, (w, h))).float()[None].to(d0.device)
        b_T_a = torch.from_numpy(geometry.invert_pose(views.pose[b]) @ views.pose[a]).float()[None].to(d0.device)
        losses.append(consistency_loss(d0[n : n + 1], d0[m : m + 1], Ka, Kb, b_T_a))
        losses.append(consistency_loss(d0[m : m + 1], d0[n : n + 1], Kb, Ka, torch.linalg.inv(b_T_a)))
    return torch.stack(losses).mean() if losses else d0.sum() * 0


def _weights(cfg: AdaptConfig) -> dict[str, float]:
    return {
        "photometric": cfg.photometric,
        "smoothness": cfg.smoothness,
        "consistency": cfg.consistency,
        "anchor": cfg.anchor,
    }


@torch.no_grad()
def _set_anchors(model: DepthModel, costs: torch.Tensor, views: ScanViews, items: list[_Item]) -> None:
    """Each item's log depth from the loaded weights (before any step): what the anchor term holds to."""
    for k in range(0, len(items), 8):
        idx = list(range(k, min(k + 8, len(items))))
        ref = normalize_images(_as_batch(views, [items[i].ref for i in idx], model.device))
        log_d = model.decode_cost_volume(ref, costs[idx].to(model.device), fast=False)["log_depth_s0"].float()
        for j, i in enumerate(idx):
            items[i].anchor = log_d[j].cpu()


def _probe_loss(model, costs, views, items, probe: list[int], cfg: AdaptConfig) -> float:
    """The loss of the probe keyframes, without gradients and with a fixed auto-mask noise."""
    total = 0.0
    with torch.no_grad():
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(12345)
        for k in range(0, len(probe), cfg.batch):
            idx = probe[k : k + cfg.batch]
            terms = _step_losses(model, costs, views, items, idx, cfg, cfg.automask)
            total += float(self_supervised_loss(terms, _weights(cfg))) * len(idx)
        torch.random.set_rng_state(gen_state)
    return total / max(len(probe), 1)


def _trainable(model: DepthModel, parts: Sequence[str]) -> list[torch.nn.Parameter]:
    params = []
    for name, p in model.named_parameters():
        on = name.split(".", 1)[0] in parts
        p.requires_grad_(on)
        if on:
            params.append(p)
    return params


def adapt_to_scan(
    model: DepthModel,
    scan: Scan,
    plan: Sequence[FrameTuple],
    config: AdaptConfig,
    *,
    progress: bool = True,
    on_step: Callable[[int, float], None] | None = None,
) -> tuple[DepthModel, AdaptReport]:
    """Fine-tune a copy of ``model`` on ``scan``'s frames and poses (the keyframe tuples of ``plan``).

    Returns the adapted copy (eval mode, the loaded model unchanged) and an :class:`AdaptReport`. Reads the
    frames' colour images and poses only. Raises :class:`UserError` when fewer than two keyframes load."""
    cfg = config.validate()
    t0 = time.perf_counter()
    adapted = trainable_copy(model)
    size = adapted.image_size
    views = ScanViews(scan, size)
    views.load([f for t in plan for f in (t.ref, *t.sources)], progress)
    items = _items(plan, views, cfg, adapted.config.num_sources)
    if len(items) < 2:
        raise UserError(f"{scan.root}: adaptation needs at least two keyframes with readable frames, got {len(items)}")
    frozen_volume = not ({"matching_model", "cost_volume"} & set(cfg.parts))
    if not frozen_volume:
        raise UserError("adapting the matching encoder or the cost volume is not supported yet; leave them out")
    costs = _cost_volumes(adapted, items, views, progress)
    rep = AdaptReport(cfg.to_dict(), len(items), len(views.images))
    probe = _spread(len(items), PROBE_KEYFRAMES)
    if cfg.anchor > 0:
        adapted.eval()
        _set_anchors(adapted, costs, views, items)
    adapted.train()
    _freeze_norm_stats(adapted)
    params = _trainable(adapted, cfg.parts)
    rep.loss_before = _probe_loss(adapted, costs, views, items, probe, cfg)
    rep.setup_seconds = time.perf_counter() - t0
    _train(adapted, params, costs, views, items, cfg, rep, progress, on_step)
    rep.loss_after = _probe_loss(adapted, costs, views, items, probe, cfg)
    for p in adapted.parameters():
        p.requires_grad_(False)
    adapted.eval()
    rep.bf16 = recheck_bf16(model, adapted, costs, views, items, probe[:8])
    rep.seconds = time.perf_counter() - t0
    return adapted, rep


def _freeze_norm_stats(model: torch.nn.Module) -> None:
    """Batch-norm layers keep their running statistics (eval mode): a batch of 4 frames of one room is
    too small and too alike to re-estimate them; their affine parameters still train."""
    for m in model.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.eval()


def _train(model, params, costs, views, items, cfg: AdaptConfig, rep: AdaptReport, progress, on_step) -> None:
    opt = torch.optim.Adam(params, lr=cfg.lr)
    batcher = _Batcher(items, int(cfg.batch), int(cfg.seed))
    torch.manual_seed(int(cfg.seed))
    steps = cfg.steps_for(len(items))
    warmup = max(1, min(int(cfg.warmup), steps // 5))
    bar = tqdm(range(steps), desc="adapt", unit="step", disable=None if progress else True)
    for step in bar:
        # linear warm-up, then cosine decay to a tenth: late steps refine instead of wandering
        warm = min(1.0, (step + 1) / warmup)
        frac = step / max(1, steps - 1)
        for g in opt.param_groups:
            g["lr"] = cfg.lr * warm * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac)))
        idx = batcher.next()
        terms = _step_losses(model, costs, views, items, idx, cfg, cfg.automask)
        loss = self_supervised_loss(terms, _weights(cfg))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        value = float(loss.detach())
        rep.history.append(value)
        rep.steps = step + 1
        if progress:
            bar.set_postfix(loss=f"{value:.4f}")
        if on_step is not None:
            on_step(step, value)


#: How much more bf16 may move the adapted network's depth than it moved the loaded one's (mean |Δ log depth|).
BF16_RECHECK_FACTOR = 1.5


@torch.inference_mode()
def _bf16_shift(
    model: DepthModel, costs: torch.Tensor, views: ScanViews, items: list[_Item], probe: list[int]
) -> float:
    """Mean |log d_bf16 - log d_fp32| of the finest depth over the probe keyframes (bf16 as ``predict`` runs it)."""
    choice = choose_precision("bf16", model.device)
    ref = normalize_images(_as_batch(views, [items[i].ref for i in probe], model.device))
    c = costs[probe].to(model.device)
    fp32 = model.decode_cost_volume(ref, c, fast=False)["log_depth_s0"].float()
    with choice.autocast(model.device):
        bf16 = model.decode_cost_volume(ref, c, fast=False, fp32_parts=choice.fp32_parts)["log_depth_s0"].float()
    return float((bf16 - fp32).abs().mean())


def recheck_bf16(
    original: DepthModel, adapted: DepthModel, costs: torch.Tensor, views: ScanViews, items: list[_Item], probe
) -> str:
    """Carry the loaded weights' "bf16 validated" flag over to the adapted copy only if bf16 moves the adapted
    network's depth at most :data:`BF16_RECHECK_FACTOR` times as much as it moved the loaded one's on this
    scan's probe keyframes (no GT needed). Sets ``adapted.bf16_validated``; returns what was found."""
    if not original.bf16_validated:
        return "not validated for the loaded weights"
    if not cpu_has_native_bf16() or adapted.device.type != "cpu":
        return "not checked (bf16 is not used here)"
    before = _bf16_shift(original, costs, views, items, probe)
    after = _bf16_shift(adapted, costs, views, items, probe)
    adapted.bf16_validated = after <= BF16_RECHECK_FACTOR * before + 1e-4
    verdict = "holds" if adapted.bf16_validated else "does not hold: fp32"
    return f"{verdict} (mean |d log depth| bf16 vs fp32: {after:.2e} adapted, {before:.2e} loaded)"
