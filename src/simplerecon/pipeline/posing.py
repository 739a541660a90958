"""From a video or a folder of photos to a posed, metric scan folder (``simplerecon pose``).

:func:`pose_capture` samples frames (:mod:`simplerecon.sfm.frames`), registers them with COLMAP
(:mod:`simplerecon.sfm.mapping`) and sets the metric scale, in this order: the user's ``scale``; a known
distance between two frames' camera centres; the network's own estimate
(:func:`~simplerecon.pipeline.scale.estimate_scale`). The scan folder it writes::

    OUT/images/          the sampled frames (a folder's images keep their names: frame ids = image names)
    OUT/frames.txt       name, input index, time and sharpness of each sampled frame
    OUT/sparse/0/        the COLMAP model (binary), read by ``load_scan`` as format "colmap"
    OUT/scale.txt        metres per model unit (first number), how it was found after it
    OUT/pose.json        registration and scale record: frames, registered, models, camera, times, spread
    OUT/colmap/          COLMAP's database and the mappers' own models (for inspection; safe to delete)
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_write_json, atomic_write_text
from simplerecon.data.formats import detect_format
from simplerecon.data.formats.colmap import read_colmap
from simplerecon.pipeline.scale import estimate_scale
from simplerecon.sfm.config import PoseConfig
from simplerecon.sfm.frames import exif_focal, is_video, list_images, sample_folder, sample_video
from simplerecon.sfm.mapping import CameraPrior, SfmResult, register, rejoin

__all__ = ["PoseResult", "find_images", "camera_prior", "pose_capture", "needs_pose", "scale_from_distance"]

log = logging.getLogger(__name__)


@dataclass
class PoseResult:
    """A posed scan folder: where, the registration record and how the scale was set."""

    scan_dir: Path
    sfm: SfmResult
    scale: dict[str, Any]
    seconds: float

    def to_json(self) -> dict[str, Any]:
        return {"scan_dir": str(self.scan_dir), "sfm": self.sfm.to_json(), "scale": self.scale, "seconds": self.seconds}


def find_images(folder: Path) -> Path:
    """The folder holding the images of a photo-folder input: itself, or its ``images/`` sub-folder."""
    if list_images(folder):
        return folder
    if (folder / "images").is_dir() and list_images(folder / "images"):
        return folder / "images"
    raise UserError(f"{folder}: no images found (expected image files in it or in images/) and it is not a video")


def needs_pose(path: str | os.PathLike) -> bool:
    """Whether ``path`` is input for :func:`pose_capture`: a video file, or a folder of images that no
    scan reader recognises (no poses)."""

    p = Path(path)
    if is_video(p):
        return True
    if not p.is_dir() or detect_format(p) is not None:
        return False
    try:
        find_images(p)
    except UserError:
        return False
    return True


def _transforms_prior(folder: Path, width: int) -> CameraPrior | None:
    """The intrinsics of a ``transforms.json`` beside the images, brought to images ``width`` pixels wide."""
    for cand in (folder / "transforms.json", folder.parent / "transforms.json"):
        if not cand.is_file():
            continue
        try:
            meta = json.loads(cand.read_text())
            fx, w = float(meta.get("fl_x") or meta["fl_y"]), float(meta["w"])
        except (ValueError, KeyError, TypeError, OSError):
            continue
        s = width / w
        cx, cy = meta.get("cx"), meta.get("cy")
        return CameraPrior(
            fx * s, None if cx is None else float(cx) * s, None if cy is None else float(cy) * s, source=str(cand)
        )
    return None


def camera_prior(input_dir: Path | None, original: Path, written: Path) -> CameraPrior | None:
    """A focal prior for the written frames (``written``: the first of them; ``original``: the input image it
    came from): a nerfstudio/instant-ngp ``transforms.json`` or ``K.txt`` beside the images, else the photo's
    EXIF; None when nothing says (COLMAP then starts from 1.2 x the width)."""
    with Image.open(original) as a, Image.open(written) as b:
        w0, w1 = a.size[0], b.size[0]
    if input_dir is not None:
        prior = _transforms_prior(input_dir, w1)
        if prior is not None:
            return prior
        k_file = input_dir / "K.txt"
        if k_file.is_file():
            try:
                K = np.loadtxt(k_file).reshape(-1)[:9].reshape(3, 3) * (w1 / w0)
                return CameraPrior(float(K[0, 0]), float(K[0, 2]), float(K[1, 2]), source=str(k_file))
            except ValueError:
                log.warning("%s: not a 3x3 matrix; ignored as a focal prior", k_file)
    f = exif_focal(original)
    return None if f is None else CameraPrior(f * w1 / w0, source=f"{original} (EXIF)")


def scale_from_distance(scan_dir: Path, frame_a: str, frame_b: str, metres: float) -> float:
    """Metres per model unit from the true distance between the camera centres of two registered frames
    (frame ids: image names without extension)."""

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scan = read_colmap(scan_dir)
    ids = {f.frame_id: f for f in scan.frames}
    for fid in (frame_a, frame_b):
        if fid not in ids:
            raise UserError(f"--known-distance: frame {fid} is not registered in {scan_dir}/sparse/0")
    d = float(np.linalg.norm(ids[frame_a].world_T_cam[:3, 3] - ids[frame_b].world_T_cam[:3, 3]))
    if d <= 0:
        raise UserError(f"--known-distance: frames {frame_a} and {frame_b} have the same camera centre")
    return metres / d


def _prepare_frames(inp: Path, out: Path, cfg: PoseConfig, progress: bool) -> tuple[list[str], CameraPrior | None]:
    images = out / "images"
    if images.exists():
        shutil.rmtree(images)
    if is_video(inp):
        frames = sample_video(inp, images, cfg, progress)
        first = images / frames[0].name
        prior = camera_prior(inp.parent, first, first)
        if prior is not None and prior.source.endswith("(EXIF)"):
            prior = None  # our own JPEGs carry no EXIF
        return [f.name for f in frames], prior
    src = find_images(inp)
    frames = sample_folder(src, images, cfg, progress)
    names = [f.name for f in frames]
    return names, camera_prior(inp if src == inp else src.parent, src / names[0], images / names[0])


def pose_capture(
    inp: str | os.PathLike,
    out: str | os.PathLike,
    cfg: PoseConfig | None = None,
    *,
    scale: float | None = None,
    known_distance: tuple[str, str, float] | None = None,
    model=None,
    precision: str = "auto",
    progress: bool = False,
    verbose: bool = False,
) -> PoseResult:
    """Pose the video or photo folder ``inp`` into the scan folder ``out`` (see the module docstring).

    ``model`` (a depth network) estimates the scale when neither ``scale`` nor ``known_distance`` is
    given; without one the shipped model is loaded. Raises :class:`UserError` for unreadable input or
    a registration that fails (naming how many frames were registered and why).
    """
    cfg = (cfg or PoseConfig()).validate()
    inp, out = Path(inp), Path(out)
    if not inp.exists():
        raise UserError(f"{inp}: not found (expected a video file or a folder of images)")
    if out.resolve() == inp.resolve():
        raise UserError(f"{out}: the output folder must differ from the input")
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    (out / "scale.txt").unlink(missing_ok=True)
    names, prior = _prepare_frames(inp, out, cfg, progress)
    if prior is not None:
        log.info("focal prior %.1f px from %s", prior.focal, prior.source)
    sfm = register(out, names, cfg, prior, progress=progress, verbose=verbose)
    info = _set_scale(out, scale, known_distance, model, precision, progress, sfm=sfm)
    res = PoseResult(out, sfm, info, time.perf_counter() - t0)
    record = res.to_json()
    record["focal_prior"] = None if prior is None else {"focal": prior.focal, "source": prior.source}
    atomic_write_json(out / "pose.json", record)
    return res


def _set_scale(
    out: Path, scale, known_distance, model, precision: str, progress: bool, sfm: SfmResult | None = None
) -> dict[str, Any]:
    if scale is not None:
        info: dict[str, Any] = {"scale": float(scale), "method": "given (--scale)"}
    elif known_distance is not None:
        a, b, metres = known_distance
        info = {"scale": scale_from_distance(out, a, b, metres), "method": f"known distance {a}-{b} = {metres} m"}
    else:
        if model is None:
            # lazy: the weights module imports the model registry; only needed without a model
            from simplerecon.pipeline.weights import load_pipeline_model

            model = load_pipeline_model(None, "cpu")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no scale.txt": that is what is being estimated
            scan = read_colmap(out)
        core = sfm.core if sfm is not None else None
        # measured where the poses are one model's: the joined model is in the largest fragment's units
        est = estimate_scale(model, _frames_named(scan, core) if core else scan, precision=precision, progress=progress)
        info = {**est.to_json(), "method": "estimated by the network (photometric)"}
        if sfm is not None and any(f["tie"] == "scaffold" for f in sfm.fragments):
            info["fragments"] = _fragment_scales(out, scan, sfm, est.scale, model, precision, progress)
    atomic_write_text(out / "scale.txt", f"{info['scale']:.9g}  # metres per model unit: {info['method']}\n")
    return info


#: Fragments with fewer frames keep the global model's relative scale (too few views to judge their own).
MIN_FRAGMENT_FRAMES = 20


def _frames_named(scan, names: list[str]):
    keep = {Path(n).stem for n in names}
    return scan.subset([i for i, f in enumerate(scan.frames) if f.frame_id in keep])


def _fragment_scales(
    out: Path, scan, sfm: SfmResult, core_scale: float, model, precision: str, progress: bool
) -> list[dict[str, Any]]:
    """Each fragment the global model alone tied in scale gets its own network estimate, and the
    fragments are joined again with them (``sfm.fragments`` updated). A walk splits where the camera
    turns fast, with no baseline to carry the scale across: on the HoloLens walk the global model put
    the two fragments' relative scale 13 % off, their own network estimates 5-9 % (depth abs_rel 0.121
    -> 0.109-0.114, docs/experiments.md)."""
    scales = {sfm.fragments[0]["model"]: core_scale}  # the joined units are the largest fragment's
    rows = []
    for f in sfm.fragments[1:]:
        if f["tie"] != "scaffold" or f["frames"] < MIN_FRAGMENT_FRAMES:
            continue
        # in the joined model the fragment is a similarity copy of its own: metres per joined unit there,
        # searched around the core's, times its placement scale = metres per unit of the fragment
        est = estimate_scale(model, _frames_named(scan, f["names"]), precision=precision, progress=progress,
                             around=core_scale)  # fmt: skip
        scales[f["model"]] = est.scale * f["scale"]
        rows.append({"model": f["model"], "frames": f["frames"], "correction": est.scale / core_scale,
                     "spread": est.spread, "seconds": est.seconds})  # fmt: skip
    if rows:
        sfm.fragments = rejoin(out, sfm.fragments, scales)
    return rows
