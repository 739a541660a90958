"""Model configuration and presets.

* ``hero`` – the official hero model: EfficientNetV2-S prior, metadata MLP feature volume.
* ``dot_product`` – the official dot-product model (same network, dot-product cost volume).
* ``lite`` – a CPU-friendly variant: timm ``efficientnet_lite0`` prior, narrower cost-volume
  encoder / decoder, 32 planes, 256x192 input by default (random weights: train it first).

Image size, number of views, planes and depth range are configuration, not constants.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

from simplerecon.core.errors import ConfigError

__all__ = ["ModelConfig", "PRESETS", "get_preset"]

VOLUME_TYPES = ("mlp", "dot_product")


@dataclass
class ModelConfig:
    """Architecture of a :class:`~simplerecon.model.depth_model.DepthModel`.

    Sizes in pixels (network input ``image_width`` × ``image_height``, both divisible by 32),
    depths in metres. ``num_views`` counts the reference plus ``num_views - 1`` sources.
    """

    name: str = "hero"
    image_encoder: str = "tf_efficientnetv2_s"
    volume: str = "mlp"  # "mlp" (metadata feature volume) or "dot_product"
    image_width: int = 512
    image_height: int = 384
    num_views: int = 8
    matching_dim: int = 16
    num_planes: int = 64
    min_depth: float = 0.25
    max_depth: float = 5.0
    mlp_hidden: tuple[int, ...] = (128, 128)
    cv_channels: tuple[int, ...] = (64, 128, 256, 384)
    dec_channels: tuple[int, ...] = (64, 64, 128, 256)

    def __post_init__(self) -> None:
        self.mlp_hidden = tuple(int(c) for c in self.mlp_hidden)
        self.cv_channels = tuple(int(c) for c in self.cv_channels)
        self.dec_channels = tuple(int(c) for c in self.dec_channels)
        self.validate()

    @property
    def num_sources(self) -> int:
        """Source views per reference (``num_views - 1``)."""
        return self.num_views - 1

    @property
    def matching_size(self) -> tuple[int, int]:
        """(width, height) of the matching / cost-volume grid (image / 4)."""
        return self.image_width // 4, self.image_height // 4

    @property
    def output_size(self) -> tuple[int, int]:
        """(width, height) of the finest depth output (image / 2)."""
        return self.image_width // 2, self.image_height // 2

    def validate(self) -> None:
        """Raise ConfigError for a value out of range (image size, views, planes, depth range in metres, widths)."""
        if self.volume not in VOLUME_TYPES:
            raise ConfigError(f"ModelConfig.volume must be one of {VOLUME_TYPES}, got {self.volume!r}")
        if self.image_width % 32 or self.image_height % 32 or self.image_width <= 0 or self.image_height <= 0:
            raise ConfigError(
                f"image size must be positive multiples of 32, got {self.image_width}x{self.image_height}"
            )
        if self.num_views < 2:
            raise ConfigError(f"num_views must be >= 2 (reference + sources), got {self.num_views}")
        if self.num_planes < 2:
            raise ConfigError(f"num_planes must be >= 2, got {self.num_planes}")
        if not (0 < self.min_depth < self.max_depth):
            raise ConfigError(f"need 0 < min_depth < max_depth, got {self.min_depth}, {self.max_depth}")
        if len(self.cv_channels) != 4 or len(self.dec_channels) != 4:
            raise ConfigError("cv_channels and dec_channels need 4 entries each")

    def differences(
        self, other: ModelConfig, ignore: frozenset[str] | set[str] = frozenset()
    ) -> list[tuple[str, Any, Any]]:
        """``(field, self's value, other's value)`` for every field that differs, in field order, except
        those named in ``ignore`` (e.g. the input size, which the weights do not depend on)."""
        return [
            (f.name, getattr(self, f.name), getattr(other, f.name))
            for f in dataclasses.fields(self)
            if f.name not in ignore and getattr(self, f.name) != getattr(other, f.name)
        ]

    def replace(self, **changes: Any) -> ModelConfig:
        """Copy with some fields changed (validated)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict of the fields (tuples as lists)."""
        d = dataclasses.asdict(self)
        for k in ("mlp_hidden", "cv_channels", "dec_channels"):
            d[k] = list(d[k])
        return d

    def to_json(self) -> str:
        """The fields as a JSON object (sorted keys)."""
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Config from :meth:`to_dict` output; ConfigError for unknown fields or bad values."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown ModelConfig fields {unknown}")
        return cls(**d)


PRESETS: dict[str, ModelConfig] = {
    "hero": ModelConfig(name="hero"),
    "dot_product": ModelConfig(name="dot_product", volume="dot_product"),
    "lite": ModelConfig(
        name="lite",
        image_encoder="efficientnet_lite0",
        volume="mlp",
        image_width=256,
        image_height=192,
        num_planes=32,
        mlp_hidden=(64, 64),
        cv_channels=(32, 64, 128, 192),
        dec_channels=(32, 32, 64, 128),
    ),
}
PRESET_ALIASES = {"hero_model": "hero", "dot_product_model": "dot_product", "dot": "dot_product"}


def get_preset(name: str, **overrides: Any) -> ModelConfig:
    """Preset by name (``hero``, ``dot_product``, ``lite``; official names ``hero_model`` etc. accepted)."""
    key = PRESET_ALIASES.get(name, name)
    if key not in PRESETS:
        raise ConfigError(f"unknown model preset {name!r}; choose one of {sorted(PRESETS)}")
    return PRESETS[key].replace(**overrides) if overrides else PRESETS[key].replace()
