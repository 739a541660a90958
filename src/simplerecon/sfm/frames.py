"""Frames for structure from motion: a video or a folder of images -> the sharp frames worth registering.

* :func:`sharpness` -- variance of the Laplacian of a grey image (higher: sharper).
* :func:`read_video` -- decoded frames of a video file with their times (PyAV, else OpenCV).
* :func:`sample_video` -- the sharpest frame of each 1/fps window, blurred ones skipped, written as JPEG.
* :func:`sample_folder` -- the images of a folder (names kept), thinned and de-blurred the same way.
* :func:`exif_focal` -- a focal length prior (pixels) from a photo's EXIF, or None.

Every sampler returns :class:`SampledFrame` rows and writes ``frames.txt`` beside the images.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_path, atomic_write_text
from simplerecon.data.formats._common import natural_key
from simplerecon.sfm.config import IMAGE_SUFFIXES, VIDEO_SUFFIXES, PoseConfig, is_video

__all__ = [
    "IMAGE_SUFFIXES",
    "VIDEO_SUFFIXES",
    "SampledFrame",
    "exif_focal",
    "is_video",
    "list_images",
    "read_video",
    "sample_folder",
    "sample_video",
    "sharpness",
]

log = logging.getLogger(__name__)

#: Sharpness is measured on images brought to at most this many pixels on the longer side (cheap, and
#: comparable between frames of different sizes).
SHARPNESS_SIZE = 640
#: A frame is compared with the median sharpness of this many neighbours on each side.
BLUR_WINDOW = 5


@dataclass
class SampledFrame:
    """One kept frame: its file name in the images folder, its index in the input (video frame number or
    position in the sorted folder), its time (seconds; None for photos) and sharpness."""

    name: str
    index: int
    time_s: float | None
    sharpness: float


def sharpness(rgb_hw3: np.ndarray) -> float:
    """Variance of the 4-neighbour Laplacian of the grey image (0..255 units²), measured at most
    :data:`SHARPNESS_SIZE` pixels wide; motion blur lowers it."""
    img = _fit(Image.fromarray(np.asarray(rgb_hw3, np.uint8)).convert("L"), SHARPNESS_SIZE, Image.BILINEAR)
    g = np.asarray(img, np.float32)
    if min(g.shape) < 3:
        return 0.0
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def _video_frames_av(path: Path) -> Iterator[tuple[int, float, np.ndarray]]:
    import av  # lazy: optional decoder

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for i, frame in enumerate(container.decode(stream)):
            t = float(frame.time) if frame.time is not None else i / float(stream.average_rate or 30)
            yield i, t, frame.to_ndarray(format="rgb24")


def _video_frames_cv2(path: Path) -> Iterator[tuple[int, float, np.ndarray]]:
    import cv2  # lazy: optional decoder

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise UserError(f"{path}: cannot open the video (OpenCV could not read it)")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    i = 0
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            yield i, i / fps, bgr[..., ::-1].copy()
            i += 1
    finally:
        cap.release()


def read_video(path: str | os.PathLike) -> Iterator[tuple[int, float, np.ndarray]]:
    """``(frame number, time in seconds, RGB uint8 [H, W, 3])`` of every frame of a video file.

    Decoded with PyAV when it is installed, else OpenCV; :class:`UserError` naming the file when neither
    can read it.
    """
    p = Path(path)
    try:
        import av  # noqa: F401

        reader = _video_frames_av
    except ImportError:
        reader = _video_frames_cv2
    try:
        yield from reader(p)
    except UserError:
        raise
    except Exception as e:  # the decoders raise their own types (av.error.InvalidDataError, ...)
        raise UserError(f"{p}: cannot decode the video ({type(e).__name__}: {e})") from None


def _fit(img: Image.Image, max_size: int, resample: int = Image.LANCZOS) -> Image.Image:
    """``img`` brought to at most ``max_size`` pixels on its longer side (aspect kept; never enlarged)."""
    s = max_size / max(img.size)
    if s >= 1:
        return img
    return img.resize((max(1, round(img.width * s)), max(1, round(img.height * s))), resample)


def _save_jpeg(rgb_hw3: np.ndarray, path: Path, max_size: int) -> None:
    with atomic_path(path) as tmp:
        _fit(Image.fromarray(rgb_hw3), max_size).save(tmp, quality=95)


def blurred(values: list[float], ratio: float, window: int = BLUR_WINDOW) -> list[bool]:
    """Per value: True where it is below ``ratio`` times the median of its ``window`` neighbours on each
    side (itself excluded); ratio 0 keeps everything."""
    v = np.asarray(values, np.float64)
    out = []
    for i in range(len(v)):
        nb = np.concatenate([v[max(0, i - window) : i], v[i + 1 : i + 1 + window]])
        out.append(bool(ratio > 0 and nb.size and v[i] < ratio * np.median(nb)))
    return out


def _thin(frames: list[SampledFrame], max_frames: int) -> list[SampledFrame]:
    """At most ``max_frames``: the sharpest of each of ``max_frames`` equal runs."""
    if len(frames) <= max_frames:
        return frames
    edges = np.linspace(0, len(frames), max_frames + 1).round().astype(int)
    return [max(frames[a:b], key=lambda f: f.sharpness) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _write_list(images_dir: Path, frames: list[SampledFrame]) -> None:
    rows = ["# name index time_s sharpness"]
    rows += [f"{f.name} {f.index} {'-' if f.time_s is None else f'{f.time_s:.4f}'} {f.sharpness:.2f}" for f in frames]
    atomic_write_text(images_dir.parent / "frames.txt", "\n".join(rows) + "\n")


def _drop_blurred(frames: list[SampledFrame], ratio: float, where: Path) -> list[SampledFrame]:
    flags = blurred([f.sharpness for f in frames], ratio)
    kept = [f for f, b in zip(frames, flags) if not b]
    if len(kept) < len(frames):
        log.info("%s: %d of %d frames skipped as blurred", where, len(frames) - len(kept), len(frames))
    return kept


def sample_video(
    video: str | os.PathLike, images_dir: str | os.PathLike, cfg: PoseConfig | None = None, progress: bool = False
) -> list[SampledFrame]:
    """Keep the sharpest frame of every ``1/cfg.fps`` seconds of ``video``, skip blurred ones, thin to
    ``cfg.max_frames``; write them to ``images_dir`` as ``frame_<number>.jpg`` (at most
    ``cfg.max_image_size`` pixels) and ``frames.txt`` beside it. :class:`UserError` for an unreadable
    video or one with fewer than 3 usable frames."""
    cfg = (cfg or PoseConfig()).validate()
    video, images_dir = Path(video), Path(images_dir)
    images_dir.mkdir(parents=True, exist_ok=True)

    frames: list[SampledFrame] = []
    best: tuple[SampledFrame, np.ndarray] | None = None
    window = -1
    bar = tqdm(desc="reading video", unit="frame", disable=None if progress else True)
    for i, t, rgb in read_video(video):
        bar.update()
        w = int(t * cfg.fps + 1e-6)
        if w != window and best is not None:
            frames.append(best[0])
            _save_jpeg(best[1], images_dir / best[0].name, cfg.max_image_size)
            best = None
        window = w
        s = sharpness(rgb)
        if best is None or s > best[0].sharpness:
            best = (SampledFrame(f"frame_{i:06d}.jpg", i, t, s), rgb)
    bar.close()
    if best is not None:
        frames.append(best[0])
        _save_jpeg(best[1], images_dir / best[0].name, cfg.max_image_size)
    if not frames:
        raise UserError(f"{video}: the video holds no frames")
    kept = _thin(_drop_blurred(frames, cfg.blur_ratio, video), cfg.max_frames)
    names = {f.name for f in kept}
    for f in frames:
        if f.name not in names:
            (images_dir / f.name).unlink(missing_ok=True)
    if len(kept) < 3:
        raise UserError(f"{video}: only {len(kept)} usable frames at {cfg.fps:g} fps; need at least 3 (raise --fps)")
    _write_list(images_dir, kept)
    return kept


def list_images(folder: str | os.PathLike) -> list[Path]:
    """The image files directly in ``folder``, in natural order ("2.jpg" before "10.jpg")."""

    folder = Path(folder)
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return sorted(files, key=lambda p: natural_key(p.name))


def sample_folder(
    folder: str | os.PathLike, images_dir: str | os.PathLike, cfg: PoseConfig | None = None, progress: bool = False
) -> list[SampledFrame]:
    """The images of ``folder`` (natural order, names kept), blurred ones skipped, thinned to
    ``cfg.max_frames``; copied (or resized to ``cfg.max_image_size``) into ``images_dir``."""
    cfg = (cfg or PoseConfig()).validate()
    folder, images_dir = Path(folder), Path(images_dir)
    files = list_images(folder)
    if len(files) < 3:
        raise UserError(f"{folder}: {len(files)} images found ({', '.join(IMAGE_SUFFIXES)}); need at least 3")

    frames = []
    for i, p in enumerate(tqdm(files, desc="measuring sharpness", unit="image", disable=None if progress else True)):
        try:
            with Image.open(p) as im:
                frames.append(SampledFrame(p.name, i, None, sharpness(np.asarray(im.convert("RGB")))))
        except OSError as e:
            log.warning("%s: skipped, not a readable image (%s)", p, e)
    kept = _thin(_drop_blurred(frames, cfg.blur_ratio, folder), cfg.max_frames)
    if len(kept) < 3:
        raise UserError(f"{folder}: only {len(kept)} readable, sharp images; need at least 3")
    images_dir.mkdir(parents=True, exist_ok=True)
    for f in kept:
        src, dst = folder / f.name, images_dir / f.name
        if dst.resolve() == src.resolve():
            continue
        with Image.open(src) as im:
            if max(im.size) <= cfg.max_image_size:
                with atomic_path(dst) as tmp:
                    shutil.copyfile(src, tmp)
            else:
                with atomic_path(dst) as tmp:
                    _fit(im.convert("RGB"), cfg.max_image_size).save(tmp, quality=95)
    _write_list(images_dir, kept)
    return kept


def exif_focal(path: str | os.PathLike) -> float | None:
    """Focal length in pixels of the photo's own size from its EXIF (35 mm equivalent focal length, or
    the focal length in mm with the focal-plane resolution), or None when the EXIF does not say."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
    except (OSError, AttributeError):
        return None
    f35 = exif.get(0xA405)  # FocalLengthIn35mmFilm
    if f35:
        # 35 mm equivalence is defined on the diagonal (43.27 mm)
        return float(f35) / 43.27 * float(np.hypot(w, h))
    f_mm, xres, unit = exif.get(0x920A), exif.get(0xA20E), exif.get(0xA210, 2)  # FocalLength, FocalPlaneXResolution
    if f_mm and xres:
        per_mm = float(xres) / {2: 25.4, 3: 10.0, 4: 1.0}.get(int(unit), 25.4)
        return float(f_mm) * per_mm
    return None
