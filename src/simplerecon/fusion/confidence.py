"""Confidence filter before TSDF fusion: drop the pixels the cost volume has little evidence for.

The network's depth is the image prior's guess wherever matching says little: texture-less walls,
glare, parts the sources do not see. The cost volume tells those pixels apart by its contrast (the
standard deviation of the cost over the depth planes, :func:`simplerecon.model.cost_volume.
matching_contrast`): flat cost, little evidence. Contrast is in the cost's own units, which differ
between weights, so the cut is relative: a pixel is fused when its contrast is at least
``ratio`` times the median contrast of the run so far (the running median of the keyframes' own
medians), which works the same offline and live, for any weights. Settings: ``FusionConfig.
confidence_ratio`` (0: off). Runs before the multi-view consistency filter; depth without a
confidence map (GT depth, depth maps saved by older versions) passes unchanged.
"""

from __future__ import annotations

import numpy as np

from simplerecon.fusion.config import FusionConfig
from simplerecon.fusion.consistency import drop_pixels

__all__ = ["ConfidenceFilter"]


class ConfidenceFilter:
    """Drop depth pixels whose matching contrast is below ``ratio`` x the run's running median.

    Args:
        ratio: fraction of the running median contrast a pixel needs (0: off).
    """

    def __init__(self, ratio: float = FusionConfig.confidence_ratio) -> None:
        FusionConfig(confidence_ratio=ratio).validate()
        self.ratio = float(ratio)
        self._medians: list[float] = []

    @classmethod
    def from_config(cls, config: FusionConfig) -> ConfidenceFilter:
        """The filter of ``config.confidence_ratio``."""
        return cls(config.confidence_ratio)

    @property
    def enabled(self) -> bool:
        return self.ratio > 0

    def threshold(self, confidence_hw: np.ndarray, valid_hw: np.ndarray) -> float:
        """The contrast cut for this keyframe; records its median first (the run's median includes it)."""
        vals = np.asarray(confidence_hw, np.float32)[valid_hw]
        vals = vals[np.isfinite(vals)]
        if vals.size:
            self._medians.append(float(np.median(vals)))
        return self.ratio * float(np.median(self._medians)) if self._medians else 0.0

    def apply(self, depth_hw: np.ndarray, confidence_hw: np.ndarray | None) -> tuple[np.ndarray, float]:
        """``depth_hw`` (float32 [H, W] metres, NaN invalid) with low-contrast pixels NaN, and the
        fraction of valid pixels kept. Off, or without a confidence map (None): unchanged, 1.0."""
        if not self.enabled or confidence_hw is None:
            return depth_hw, 1.0
        d = np.asarray(depth_hw, np.float32)
        c = np.asarray(confidence_hw, np.float32)
        if c.shape != d.shape:
            raise ValueError(f"confidence map {c.shape} does not match the depth map {d.shape}")
        valid = np.isfinite(d) & (d > 0)
        return drop_pixels(d, valid & (c >= self.threshold(c, valid)))
