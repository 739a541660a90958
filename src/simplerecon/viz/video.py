"""MP4 (or GIF fallback) of colourised depth over a sequence, written atomically."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path

import imageio.v2 as imageio
import numpy as np

from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_path

__all__ = ["write_video", "has_mp4_writer"]

log = logging.getLogger(__name__)


def has_mp4_writer() -> bool:
    """True when imageio can write MP4 (the ``imageio-ffmpeg`` package is installed)."""
    try:
        # lazy: probes whether imageio-ffmpeg is installed (without it videos are written as GIF)
        import imageio_ffmpeg  # noqa: F401
    except ImportError:
        return False
    return True


def _even(img: np.ndarray) -> np.ndarray:
    """Pad to even width and height (H.264 with yuv420p needs both even)."""
    h, w = img.shape[:2]
    ph, pw = h % 2, w % 2
    if ph or pw:
        img = np.pad(img, ((0, ph), (0, pw), (0, 0)), mode="edge")
    return img


def write_video(frames: Iterable[np.ndarray], path: str | os.PathLike, fps: float = 10.0) -> Path:
    """Write uint8 RGB frames [H, W, 3] (all the same size) to ``path``.

    ``.mp4`` uses H.264 through imageio-ffmpeg; if that package is missing the video is written
    as an animated GIF next to it (``path`` with suffix ``.gif``) and a warning is logged.
    The file appears only when complete (temporary file + ``os.replace``). Returns the path
    written. ``fps``: frames per second.
    """
    path = Path(path)
    if path.suffix.lower() == ".mp4" and not has_mp4_writer():
        log.warning("imageio-ffmpeg is not installed; writing %s as GIF instead of MP4", path.name)
        path = path.with_suffix(".gif")
    n = 0
    with atomic_path(path) as tmp:  # temp name keeps the suffix: imageio picks GIF/MP4 from it
        if path.suffix.lower() == ".gif":
            writer = imageio.get_writer(str(tmp), mode="I", duration=1000.0 / fps, loop=0)
        else:
            writer = imageio.get_writer(
                str(tmp),
                format="FFMPEG",
                mode="I",
                fps=fps,
                codec="libx264",
                quality=7,
                macro_block_size=1,
                ffmpeg_log_level="error",
            )
        with writer:
            for fr in frames:
                writer.append_data(_even(np.ascontiguousarray(fr, np.uint8)))
                n += 1
        if n == 0:
            raise UserError(f"{path}: no frames to write")
    return path
