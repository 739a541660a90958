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
        consistency_views: multi-view consistency filter before integration
            (:mod:`simplerecon.fusion.consistency`): each keyframe's depth is checked against its this
            many nearest keyframes by pose (offline: before and after it; live: earlier ones only).
            0 turns the filter off (fusion is then exactly the unfiltered one). Default 4 (with tol 0.05,
            min_views 1): held-out synth_test F@5cm 0.636 -> 0.662 at 5 m, 0.579 -> 0.599 at 3 m.
        consistency_tol: a pixel agrees with a neighbour when, reprojected into it, its depth is within
            this fraction of the neighbour's depth at that pixel (relative, e.g. 0.05 = 5 %).
        consistency_min_views: pixels agreeing with fewer neighbours than this (or than the number of
            neighbours that see them with valid depth, if fewer) are not fused.
        confidence_ratio: confidence filter before the consistency filter
            (:mod:`simplerecon.fusion.confidence`): pixels whose cost-volume contrast is below this
            fraction of the run's running median contrast are not fused (0: off). Default 0.45 (with the
            consistency filter): mesh precision / F@5cm on the HoloLens office sample 0.350 / 0.422 ->
            0.379 / 0.442, held-out synth_test 0.677 / 0.664 -> 0.701 / 0.666, studio_test
            0.344 / 0.343 -> 0.377 / 0.351 (recall -0.001, -0.016, -0.010).
    """

    voxel_size: float = 0.04
    max_depth: float = 3.0
    trunc_voxels: float = 3.0
    backend: str = "torch"
    block_resolution: int = 8
    consistency_views: int = 4
    consistency_tol: float = 0.05
    consistency_min_views: int = 1
    confidence_ratio: float = 0.45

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
        self._validate_consistency()
        r = self.confidence_ratio
        if not (isinstance(r, (int, float)) and not isinstance(r, bool) and math.isfinite(r) and 0 <= r < 1):
            raise UserError(f"confidence_ratio must be a fraction in [0, 1) of the median contrast (0: off), got {r!r}")
        return self

    def _validate_consistency(self) -> None:
        views, min_views, tol = self.consistency_views, self.consistency_min_views, self.consistency_tol
        if not (isinstance(views, int) and not isinstance(views, bool) and views >= 0):
            raise UserError(f"consistency_views must be an integer >= 0 (0: no filter), got {views!r}")
        if not (isinstance(min_views, int) and not isinstance(min_views, bool) and min_views >= 1):
            raise UserError(f"consistency_min_views must be an integer >= 1, got {min_views!r}")
        if views and min_views > views:
            raise UserError(
                f"consistency_min_views ({min_views}) must not exceed consistency_views ({views}), "
                "the number of neighbours compared"
            )
        if not (isinstance(tol, (int, float)) and math.isfinite(tol) and 0 < tol < 1):
            raise UserError(f"consistency_tol must be a fraction in (0, 1), e.g. 0.05, got {tol!r}")

    def replace(self, **changes: Any) -> FusionConfig:
        """A copy with ``changes`` applied."""
        return replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """Names of the settings (flat keyword arguments of ``reconstruct_scan`` and the configs)."""
        return tuple(f.name for f in fields(cls))
