"""Fusion settings: the single source of their defaults (official SimpleRecon / ScanNet values)."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any

from simplerecon.core.errors import UserError

__all__ = ["BACKENDS", "FusionConfig"]

BACKENDS = ("torch", "open3d")


@dataclass(frozen=True)
class FusionConfig:
    """TSDF fusion settings.

    Attributes:
        voxel_size: voxel edge, metres (4 cm, as the official fusion).
        max_depth: depth beyond this is not fused, metres (3 m, the ScanNet evaluation setting).
        trunc_voxels: truncation distance in voxels (3, i.e. 12 cm at 4 cm voxels).
        backend: "torch" (sparse blocks in PyTorch, CPU or CUDA) or "open3d" (``VoxelBlockGrid``).
        block_resolution: voxels per block edge.
    """

    voxel_size: float = 0.04
    max_depth: float = 3.0
    trunc_voxels: float = 3.0
    backend: str = "torch"
    block_resolution: int = 8

    def validate(self) -> FusionConfig:
        """Raise :class:`UserError` naming the first bad value; returns self."""
        if not (isinstance(self.voxel_size, (int, float)) and math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise UserError(f"voxel_size must be a positive number of metres, got {self.voxel_size!r}")
        if not (isinstance(self.max_depth, (int, float)) and math.isfinite(self.max_depth) and self.max_depth > 0.5):
            raise UserError(f"max_depth must be > 0.5 m (confidence falls to 0 at max_depth), got {self.max_depth!r}")
        if not (
            isinstance(self.trunc_voxels, (int, float)) and math.isfinite(self.trunc_voxels) and self.trunc_voxels > 0
        ):
            raise UserError(f"trunc_voxels must be positive, got {self.trunc_voxels!r}")
        if int(self.block_resolution) < 2:
            raise UserError(f"block_resolution must be >= 2, got {self.block_resolution!r}")
        if self.backend not in BACKENDS:
            raise UserError(f"unknown fusion backend {self.backend!r}; use one of {', '.join(BACKENDS)}")
        return self

    def replace(self, **changes: Any) -> FusionConfig:
        """A copy with ``changes`` applied."""
        return replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the settings (keyword arguments accepted by :class:`~simplerecon.fusion.TSDFFuser`)."""
        return tuple(f.name for f in fields(cls))
