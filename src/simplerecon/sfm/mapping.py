"""Camera poses of sampled frames with COLMAP (pycolmap, CPU): features, matching, mapping, the model written.

:func:`register` runs SIFT extraction (one shared camera; an optional focal prior), sequential or
exhaustive matching, then global (rotation averaging + global positioning + bundle adjustment) or
incremental mapping (the other too when the first splits the capture), and writes the largest model as ``<scan>/sparse/0`` (binary), the layout
:func:`~simplerecon.data.formats.colmap.read_colmap` reads. When the first mapper leaves too many
frames out it tries the other one; when neither registers ``cfg.min_registered`` of the frames it raises
:class:`~simplerecon.core.errors.UserError` naming how many were registered and where the frames stop
matching.

Why this order (measured on a real 373-frame HoloLens walk, docs/experiments.md): the incremental mapper
is the accurate one (ATE 8 cm on its largest model) but splits such a hand-held walk wherever a few frames
turn fast or blur; the global mapper keeps every frame with verified matches in one model, less accurately
(ATE 29 cm). So the incremental fragments are joined on the global model (:mod:`simplerecon.sfm.merge`).
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from tqdm import tqdm

from simplerecon.core.errors import UserError
from simplerecon.sfm.config import PoseConfig
from simplerecon.sfm.merge import join_fragments, poses_of

__all__ = ["CameraPrior", "SfmResult", "load_pycolmap", "register", "rejoin", "weak_links"]

log = logging.getLogger(__name__)


@dataclass
class CameraPrior:
    """What is known of the camera before mapping: a focal length (pixels at the written images' size),
    optionally the principal point and whether to keep the intrinsics fixed (known calibration)."""

    focal: float
    cx: float | None = None
    cy: float | None = None
    fixed: bool = False
    source: str = ""


@dataclass
class SfmResult:
    """Outcome of :func:`register`: frames in and registered, the sizes of all models found, the fitted
    camera (COLMAP model name and parameters), the mapper that produced the kept model and stage times.
    For a model joined from fragments, ``core`` names the largest fragment's frames (the joined model's
    units are its units) and ``fragments`` says how each was placed: ``{"model": work-folder path,
    "frames", "scale": its units -> the joined units, "tie": what the scale came from, "names"}``
    (:class:`~simplerecon.sfm.merge.Placement`)."""

    frames: int
    registered: int
    model_sizes: list[int]
    camera_model: str
    camera_params: list[float]
    mapper: str
    seconds: dict[str, float] = field(default_factory=dict)
    unregistered: list[str] = field(default_factory=list)
    core: list[str] = field(default_factory=list)
    fragments: list[dict[str, Any]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return dict(self.__dict__)


def load_pycolmap():
    """The pycolmap module; :class:`UserError` saying how to install it when it is missing."""
    try:
        import pycolmap  # lazy: an optional extra (pose)
    except ImportError:
        raise UserError("posing a video or photo folder needs pycolmap: pip install 'simplerecon[pose]'") from None
    return pycolmap


def _quiet_colmap(verbose: bool) -> None:
    pycolmap = load_pycolmap()

    pycolmap.logging.minloglevel = 0 if verbose else 2  # INFO lines per image otherwise flood the terminal
    pycolmap.logging.logtostderr = True


def _reader_options(cfg: PoseConfig, prior: CameraPrior | None, size: tuple[int, int]):
    pycolmap = load_pycolmap()

    ro = pycolmap.ImageReaderOptions()
    ro.camera_model = cfg.camera_model
    if prior is not None:
        w, h = size
        cx = prior.cx if prior.cx is not None else w / 2
        cy = prior.cy if prior.cy is not None else h / 2
        extra = {"SIMPLE_PINHOLE": [], "PINHOLE": [], "SIMPLE_RADIAL": [0.0], "RADIAL": [0.0, 0.0]}
        if cfg.camera_model not in extra:
            raise UserError(f"camera model {cfg.camera_model}: a focal prior needs SIMPLE_RADIAL, RADIAL or a pinhole")
        f = [prior.focal, prior.focal] if cfg.camera_model == "PINHOLE" else [prior.focal]
        ro.camera_params = ",".join(f"{v:.6f}" for v in [*f, cx, cy, *extra[cfg.camera_model]])
    return ro


def _extract(db: Path, images: Path, names: list[str], cfg: PoseConfig, prior: CameraPrior | None) -> None:
    pycolmap = load_pycolmap()

    with Image.open(images / names[0]) as im:
        size = im.size
    eo = pycolmap.FeatureExtractionOptions()
    eo.num_threads = cfg.threads
    eo.max_image_size = cfg.max_image_size
    eo.sift.max_num_features = cfg.max_features
    if max(size) < cfg.upsample_below:
        eo.sift.first_octave = -1
    pycolmap.extract_features(
        db,
        images,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=_reader_options(cfg, prior, size),
        extraction_options=eo,
        device=pycolmap.Device.cpu,
    )


def _match(db: Path, n: int, cfg: PoseConfig) -> str:
    pycolmap = load_pycolmap()

    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = cfg.threads
    kind = cfg.matcher if cfg.matcher != "auto" else ("exhaustive" if n <= cfg.exhaustive_max else "sequential")
    if kind == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    else:
        po = pycolmap.SequentialPairingOptions()
        po.overlap = cfg.overlap
        po.quadratic_overlap = True
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
    return kind


def _map(db: Path, images: Path, out: Path, mapper: str, cfg: PoseConfig, prior: CameraPrior | None) -> dict:
    pycolmap = load_pycolmap()

    fixed = prior is not None and prior.fixed
    if mapper == "global":
        opt = pycolmap.GlobalPipelineOptions()
        opt.num_threads = cfg.threads
        opt.random_seed = cfg.seed
        ba = opt.mapper.bundle_adjustment
        ba.refine_focal_length = not fixed
        ba.refine_extra_params = not fixed
        return pycolmap.global_mapping(db, images, out, opt)
    opt = pycolmap.IncrementalPipelineOptions()
    opt.num_threads = cfg.threads
    opt.random_seed = cfg.seed
    # Video frames are close together: COLMAP's defaults (16 degree initial triangulation angle, 30 pose
    # inliers at a 25 % ratio) stop a hand-held walk at every fast turn. Relaxed, and with bounded bundle
    # adjustment work, the 373-frame HoloLens walk maps in 2 models in 51 s instead of 5 in 180 s.
    m = opt.mapper
    m.init_min_tri_angle, m.init_min_num_inliers = 4.0, 50
    m.abs_pose_min_num_inliers, m.abs_pose_min_inlier_ratio, m.max_reg_trials = 15, 0.1, 5
    opt.ba_local_max_num_iterations = 10
    opt.ba_global_frames_ratio = opt.ba_global_points_ratio = 1.4
    if fixed:
        opt.ba_refine_focal_length = opt.ba_refine_extra_params = False
        opt.mapper.abs_pose_refine_focal_length = opt.mapper.abs_pose_refine_extra_params = False
    return pycolmap.incremental_mapping(db, images, out, opt)


def weak_links(db: Path, names: list[str], min_inliers: int = 30) -> list[tuple[str, str, int]]:
    """Consecutive frames (in ``names`` order) whose verified matches number fewer than ``min_inliers``:
    where the chain of frames breaks. ``(first, second, inliers)`` rows."""
    pycolmap = load_pycolmap()

    database = pycolmap.Database.open(str(db))
    try:
        ids = {im.name: im.image_id for im in database.read_all_images()}
        out = []
        for a, b in zip(names[:-1], names[1:]):
            ia, ib = ids.get(a), ids.get(b)
            n = 0
            if ia is not None and ib is not None and database.exists_two_view_geometry(ia, ib):
                n = int(database.read_two_view_geometry(ia, ib).inlier_matches.shape[0])
            if n < min_inliers:
                out.append((a, b, n))
        return out
    finally:
        database.close()


def _failure(images: Path, n: int, sizes: list[int], db: Path, names: list[str], cfg: PoseConfig) -> UserError:
    weak = weak_links(db, names)
    where = "; ".join(f"{a} -> {b}: {k} matches" for a, b, k in weak[:5])
    why = (
        f"consecutive frames stop matching at {len(weak)} places ({where}{'; ...' if len(weak) > 5 else ''}): "
        "too fast motion, blur or texture-less views there; sample more frames (--fps) or film more slowly"
        if weak
        else "the frames match their neighbours but do not form one rigid scene (moving objects, pure rotation)"
    )
    best = max(sizes) if sizes else 0
    return UserError(
        f"{images}: mapping registered {best} of {n} frames in its largest model "
        f"({len(sizes)} models: {', '.join(map(str, sizes)) or 'none'}; at least {cfg.min_registered:.0%} needed): {why}"
    )


def _write_model(rec, scan_dir: Path) -> Path:
    """``rec`` as ``scan_dir/sparse/0`` (binary), replacing an older model only once the new one is complete."""
    sparse = scan_dir / "sparse"
    tmp = sparse / f".0.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    rec.write(str(tmp))
    final = sparse / "0"
    if final.exists():
        old = sparse / f".0.old-{os.getpid()}"
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)
    return final


def register(
    scan_dir: str | os.PathLike,
    names: list[str],
    cfg: PoseConfig | None = None,
    prior: CameraPrior | None = None,
    progress: bool = False,
    verbose: bool = False,
) -> SfmResult:
    """Poses for ``scan_dir/images/<names>`` (capture order); writes ``scan_dir/sparse/0``.

    The work files (``colmap/database.db``, the mappers' models) stay in ``scan_dir/colmap``.
    Raises :class:`UserError` when the largest model holds fewer than ``cfg.min_registered`` of the frames.
    """
    cfg = (cfg or PoseConfig()).validate()
    scan_dir = Path(scan_dir)
    images, work = scan_dir / "images", scan_dir / "colmap"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    db = work / "database.db"
    _quiet_colmap(verbose)

    times: dict[str, float] = {}
    bar = tqdm(
        total=3,
        desc="pose",
        unit="stage",
        disable=None if progress else True,
        bar_format="{desc}: {n}/{total} {postfix}",
    )
    t0 = time.perf_counter()
    bar.set_postfix_str(f"extracting features of {len(names)} frames")
    _extract(db, images, names, cfg, prior)
    times["features"] = time.perf_counter() - t0
    bar.update()
    bar.set_postfix_str("matching")
    t0 = time.perf_counter()
    kind = _match(db, len(names), cfg)
    times[f"matching_{kind}"] = time.perf_counter() - t0
    bar.update()
    bar.set_postfix_str("mapping")
    t0 = time.perf_counter()
    rec, mapper, sizes, core, placed = _map_all(db, images, work, names, cfg, prior)
    times["mapping"] = time.perf_counter() - t0
    bar.update()
    bar.close()
    if rec is None:
        raise _failure(images, len(names), sizes, db, names, cfg)
    _write_model(rec, scan_dir)
    cam = next(iter(rec.cameras.values()))
    done = {im.name for im in rec.images.values() if im.has_pose}
    return SfmResult(
        frames=len(names),
        registered=len(done),
        model_sizes=sizes,
        camera_model=str(cam.model.name),
        camera_params=[float(v) for v in cam.params],
        mapper=mapper,
        seconds=times,
        unregistered=[n for n in names if n not in done],
        core=[n for n in names if n in core] if core else sorted(done, key=names.index),
        fragments=placed,
    )


def _largest(recs: dict):
    return max(recs.values(), key=lambda r: r.num_reg_images()) if recs else None


def _map_all(db: Path, images: Path, work: Path, names: list[str], cfg: PoseConfig, prior: CameraPrior | None):
    """The model to keep, how it was made, the sizes of the models found (None first when none holds
    ``cfg.min_registered`` of the frames), the names of its core frames (None: all) and, for a joined
    model, the fragments' placements. Incremental first; when it splits the capture, the global model is
    the scaffold the fragments are joined on (:mod:`simplerecon.sfm.merge`)."""
    n, need = len(names), int(np.ceil(cfg.min_registered * len(names)))
    first = cfg.mapper
    recs = _map(db, images, work / first, first, cfg, prior)
    sizes = _sizes(recs)
    if sizes and sizes[0] >= cfg.one_model * n:
        return _largest(recs), first, sizes, None, []
    other = "global" if first == "incremental" else "incremental"
    log.info("%s mapping: models of %s frames (of %d); running %s mapping", first, sizes, n, other)
    recs2 = _map(db, images, work / other, other, cfg, prior)
    inc, glob = (recs, recs2) if first == "incremental" else (recs2, recs)
    scaffold_key = max(glob, key=lambda k: glob[k].num_reg_images()) if glob else None
    keys = [k for k in sorted(inc) if inc[k].num_reg_images() >= 3]
    if (
        scaffold_key is not None
        and keys
        and glob[scaffold_key].num_reg_images() > max(inc[k].num_reg_images() for k in keys)
    ):
        joined = _join(work, [f"incremental/{k}" for k in keys], f"global/{scaffold_key}")
        if joined is not None:
            rec, placed, core = joined
            used = [p["frames"] for p in placed]
            how = f"incremental fragments {used} joined on the global model"
            return rec, how, [rec.num_reg_images(), *sizes], core, placed
    scaffold = _largest(glob)
    best = max((_largest(r) for r in (recs, recs2) if r), key=lambda r: r.num_reg_images(), default=None)
    all_sizes = sorted(set(sizes) | set(_sizes(recs2)), reverse=True)
    if best is None or best.num_reg_images() < need:
        return None, "", all_sizes, None, []
    return best, "global" if best is scaffold else "incremental", all_sizes, None, []


def _join(work: Path, dirs: list[str], scaffold_dir: str, scales: list[float | None] | None = None):
    """The fragments in ``work/<dirs>`` joined on the model in ``work/<scaffold_dir>`` (``scales``: see
    :func:`~simplerecon.sfm.merge.join_fragments`): ``(model, placements as dicts, core frame names)``,
    None when no fragment could be placed."""
    pycolmap = load_pycolmap()

    frags = [pycolmap.Reconstruction(str(work / d)) for d in dirs]
    scaffold = pycolmap.Reconstruction(str(work / scaffold_dir))
    poses = [poses_of(r) for r in frags]
    merged, placed = join_fragments(poses, poses_of(scaffold), scales=scales)
    if not placed:
        return None
    camera_from = frags[placed[0].index]
    record = [
        {"model": dirs[p.index], "frames": p.frames, "scale": p.scale, "tie": p.tie, "names": sorted(poses[p.index])}
        for p in placed
    ]
    record[0]["scaffold"] = scaffold_dir
    return _posed_copy(scaffold, merged, camera_from), record, set(poses[placed[0].index])


def rejoin(
    scan_dir: str | os.PathLike, fragments: list[dict[str, Any]], scales: dict[str, float]
) -> list[dict[str, Any]]:
    """Join the fragments of an earlier :func:`register` (its ``fragments`` record) again, with the scale
    of some known (``scales``: metres, or any common unit, per unit of the fragment model named), and
    rewrite ``scan_dir/sparse/0``. The joined model keeps the largest fragment's units. Returns the new
    placements."""
    scan_dir = Path(scan_dir)
    work = scan_dir / "colmap"
    dirs = [f["model"] for f in fragments]
    joined = _join(work, dirs, fragments[0]["scaffold"], [scales.get(d) for d in dirs])
    if joined is None:
        raise UserError(f"{work}: the fragments recorded could not be joined again")
    rec, record, _ = joined
    _write_model(rec, scan_dir)
    return record


def _posed_copy(rec, poses: dict[str, np.ndarray], camera_from):
    """``rec`` with the given ``world_T_cam`` poses (by image name) and the camera of ``camera_from``; its
    3D points are dropped (they belong to the old poses)."""
    pycolmap = load_pycolmap()

    out = pycolmap.Reconstruction(rec)
    out.delete_all_points2D_and_points3D()
    for cid, cam in out.cameras.items():
        if cid in camera_from.cameras:
            cam.params = camera_from.cameras[cid].params
    for im in out.images.values():
        if im.name in poses and im.has_pose:
            cam_T_world = np.linalg.inv(poses[im.name])
            out.frame(im.frame_id).rig_from_world = pycolmap.Rigid3d(
                pycolmap.Rotation3d(cam_T_world[:3, :3]), cam_T_world[:3, 3]
            )
    return out


def _sizes(recs: dict) -> list[int]:
    return sorted((r.num_reg_images() for r in recs.values()), reverse=True)
