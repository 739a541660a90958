"""Settings of self-supervised adaptation: the single source of its defaults (torch-free: the CLI reads them).

The defaults were chosen by measurement on several scans (docs/experiments.md, "self-supervised
adaptation"), not on one scan's luck.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from typing import Any

from simplerecon.core.errors import UserError

__all__ = ["ADAPT_PARTS", "AdaptConfig"]

#: The parts of the network adaptation may train. The matching encoder and the cost volume are left out by
#: default: the cost volumes are then computed once per keyframe, and each step runs only the rest.
ADAPT_PARTS = ("encoder", "cost_volume_net", "depth_decoder", "matching_model", "cost_volume")


@dataclass(frozen=True)
class AdaptConfig:
    """How a copy of the depth network is fine-tuned on a scan's own posed frames before it predicts.

    Attributes:
        steps: optimiser steps (0: no adaptation; None: ``epochs`` passes over the scan's keyframes, so the
            time grows with the scan as the plain reconstruction's does).
        epochs: with ``steps=None``, keyframes seen per keyframe of the scan (steps = epochs x keyframes / batch,
            at least ``min_steps``).
        min_steps: the fewest steps of an epoch-sized run.
        batch: keyframes per step (pairs of neighbouring keyframes, for the consistency term).
        lr: Adam learning rate.
        parts: the parts of :data:`ADAPT_PARTS` that are trained; the rest stay as loaded.
        future: later keyframes warped into each keyframe besides its source frames (the loss sees both sides).
        photo_sources: frames warped into each keyframe at most (the nearest of its sources, then the later
            keyframes).
        scales: decoder outputs (0 = finest) whose depth enters the photometric loss, each upsampled to the
            network input size.
        photometric, smoothness, consistency: loss weights (``selfsup.losses``).
        anchor: weight of |log depth - the loaded model's log depth| (0: off), which keeps the adapted model
            near the loaded one where the capture's own signal is weak.
        automask: leave out pixels that match better unwarped (static camera, moving objects).
        brightness: fit gain and offset per source and channel before comparing (auto exposure).
        max_keyframes: keyframes used at most (spread over the scan; bounds the cost-volume memory).
        seed: batch order.
        warmup: steps of linear learning-rate warm-up.
        precision: autocast of the network: "fp32" (default; bf16 measured no faster for training on a CPU),
            "bf16", or "auto" (bf16 on a CPU with native bf16).
    """

    steps: int | None = None
    epochs: float = 1.5
    min_steps: int = 10
    batch: int = 4
    lr: float = 1e-4
    parts: tuple[str, ...] = ("encoder", "cost_volume_net", "depth_decoder")
    future: int = 2
    photo_sources: int = 5
    scales: tuple[int, ...] = (0,)
    photometric: float = 1.0
    smoothness: float = 1e-3
    consistency: float = 0.1
    anchor: float = 0.0
    automask: bool = True
    brightness: bool = True
    max_keyframes: int = 400
    seed: int = 0
    warmup: int = 10
    precision: str = "fp32"
    extra: dict[str, Any] = field(default_factory=dict, compare=False, repr=False)

    @property
    def enabled(self) -> bool:
        return self.steps is None or int(self.steps) > 0

    def steps_for(self, keyframes: int) -> int:
        """Optimiser steps for a scan of ``keyframes`` adaptation keyframes."""
        if self.steps is not None:
            return int(self.steps)
        return max(int(self.min_steps), int(round(float(self.epochs) * keyframes / int(self.batch))))

    def replace(self, **changes: Any) -> AdaptConfig:
        """A copy with ``changes``."""
        if "parts" in changes:
            changes["parts"] = tuple(changes["parts"])
        if "scales" in changes:
            changes["scales"] = tuple(int(s) for s in changes["scales"])
        return replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.pop("extra")
        return d

    def validate(self) -> AdaptConfig:
        """Raise :class:`UserError` naming the first bad value; returns self."""
        if self.steps is not None and int(self.steps) < 0:
            raise UserError(f"--adapt-steps must be >= 0, got {self.steps}")
        if not float(self.epochs) > 0 or int(self.min_steps) < 1:
            raise UserError(f"adaptation epochs must be > 0 and min_steps >= 1, got {self.epochs}, {self.min_steps}")
        if int(self.batch) < 1:
            raise UserError(f"adaptation batch must be >= 1, got {self.batch}")
        if not float(self.lr) > 0:
            raise UserError(f"adaptation learning rate must be positive, got {self.lr}")
        bad = [p for p in self.parts if p not in ADAPT_PARTS]
        if bad or not self.parts:
            raise UserError(f"adaptation parts {list(self.parts)}: choose from {', '.join(ADAPT_PARTS)}")
        if not self.scales or any(s not in (0, 1, 2, 3) for s in self.scales):
            raise UserError(f"adaptation scales {list(self.scales)}: choose from 0, 1, 2, 3")
        if min(self.photometric, self.smoothness, self.consistency) < 0 or self.photometric <= 0:
            raise UserError("adaptation loss weights must be >= 0 and the photometric weight > 0")
        if self.precision not in ("auto", "fp32", "bf16"):
            raise UserError(f"adaptation precision must be auto, fp32 or bf16, got {self.precision!r}")
        if int(self.photo_sources) < 1:
            raise UserError(f"adaptation photo_sources must be >= 1, got {self.photo_sources}")
        if int(self.future) < 0 or int(self.max_keyframes) < 2:
            raise UserError("adaptation future must be >= 0 and max_keyframes >= 2")
        return self
