"""Settings of the pose front end (``simplerecon pose``): the single source of its defaults."""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Literal

from simplerecon.core.errors import UserError

__all__ = ["PoseConfig", "MATCHERS", "MAPPERS", "VIDEO_SUFFIXES", "IMAGE_SUFFIXES", "is_video"]

VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def is_video(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file with a video ending (here, importing nothing heavy: the command line asks
    before torch loads)."""
    p = Path(path)
    return p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES


MATCHERS = ("auto", "sequential", "exhaustive")
MAPPERS = ("global", "incremental")


@dataclass(frozen=True)
class PoseConfig:
    """How frames are sampled and registered.

    Attributes:
        fps: frames per second kept from a video (the sharpest of each 1/fps window).
        max_frames: at most this many frames (the sampling rate is lowered to fit).
        blur_ratio: a sampled frame whose sharpness (variance of the Laplacian) is below this fraction of
            the median of its neighbours is skipped as blurred. Only severe blur: the frames a walk blurs
            are where it turns fast, and dropping them there (0.5 drops 15 of the 373 HoloLens frames)
            splits the registration at those places.
        max_image_size: frames are written at most this many pixels on their longer side.
        matcher: ``sequential`` (neighbours in capture order, for video), ``exhaustive`` (every pair, for
            small photo sets) or ``auto`` (exhaustive up to ``exhaustive_max`` frames, else sequential).
        exhaustive_max: the largest frame count ``auto`` matches exhaustively.
        overlap: sequential matching pairs each frame with this many following frames (and quadratic
            steps beyond them).
        mapper: the mapper run first: ``incremental`` (COLMAP's registration one image at a time, with
            thresholds relaxed for video) or ``global`` (rotation averaging and global positioning, then
            bundle adjustment). When the first leaves fewer than ``one_model`` of the frames in one model
            the other runs too; incremental fragments are then joined on the global model.
        one_model: the fraction of the frames one model must hold for the first mapper to be enough.
        max_features: SIFT features per image.
        upsample_below: images whose longer side is below this many pixels are upsampled once for SIFT
            (first octave -1): small video frames otherwise give too few features to chain.
        camera_model: the COLMAP camera model fitted (one camera shared by all frames).
        min_registered: mapping fails unless the largest model holds at least this fraction of the frames.
        threads: CPU threads for COLMAP (-1: all).
        seed: random seed of the mapper (runs are repeatable).
    """

    fps: float = 5.0
    max_frames: int = 400
    blur_ratio: float = 0.35
    max_image_size: int = 1024
    matcher: Literal["auto", "sequential", "exhaustive"] = "auto"
    exhaustive_max: int = 80
    overlap: int = 12
    mapper: Literal["global", "incremental"] = "incremental"
    one_model: float = 0.95
    max_features: int = 8192
    upsample_below: int = 1000
    camera_model: str = "SIMPLE_RADIAL"
    min_registered: float = 0.5
    threads: int = -1
    seed: int = 0

    def validate(self) -> PoseConfig:
        """Self, after checking every field; :class:`UserError` naming a bad one."""
        if not self.fps > 0:
            raise UserError(f"fps must be > 0, got {self.fps}")
        if self.max_frames < 3:
            raise UserError(f"max_frames must be >= 3, got {self.max_frames}")
        if not 0 <= self.blur_ratio < 1:
            raise UserError(f"blur_ratio must be in [0, 1), got {self.blur_ratio}")
        if self.matcher not in MATCHERS:
            raise UserError(f"matcher must be one of {', '.join(MATCHERS)}, got {self.matcher!r}")
        if self.mapper not in MAPPERS:
            raise UserError(f"mapper must be one of {', '.join(MAPPERS)}, got {self.mapper!r}")
        if self.overlap < 1:
            raise UserError(f"overlap must be >= 1, got {self.overlap}")
        if not 0 < self.one_model <= 1:
            raise UserError(f"one_model must be in (0, 1], got {self.one_model}")
        if not 0 < self.min_registered <= 1:
            raise UserError(f"min_registered must be in (0, 1], got {self.min_registered}")
        if self.max_image_size < 64:
            raise UserError(f"max_image_size must be >= 64, got {self.max_image_size}")
        return self

    def replace(self, **kw: Any) -> PoseConfig:
        return replace(self, **kw)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)
