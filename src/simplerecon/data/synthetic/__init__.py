"""Procedurally generated, rendered indoor scenes: built-in data for the demo, tests and training.

:func:`generate_scan` builds a random room for a seed (:mod:`.room`, :mod:`.textures`), walks a
handheld-like camera through it (:mod:`.trajectory`), renders exact z-depth and a camera-like
colour image for every frame (:mod:`.render`) and writes everything in the official ScanNetv2
exported layout (:mod:`.writer`), so :func:`simplerecon.load_scan` reads it as real data.

Deterministic: the same seed, frame count, resolution and intrinsics give identical files
(on the same renderer backend). Poses are ``world_T_cam`` (camera -> world), OpenCV camera
axes, world z up, metres.
"""

from __future__ import annotations

import filecmp
import json
import logging
import math
import multiprocessing as mp
import os
import queue
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter1d

from simplerecon.core.cache import LRUCache
from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.geometry import invert_pose
from simplerecon.core.io import atomic_write_bytes
from simplerecon.core.mesh import crop_to_observed
from simplerecon.data.formats import load_scan
from simplerecon.data.synthetic.lens import (
    SCANNET_FOCAL_640,
    STYLES,
    SceneCamera,
    defocus,
    motion_blur,
    scannet_intrinsics,
    scene_camera,
)
from simplerecon.data.synthetic.render import Renderer, make_renderer
from simplerecon.data.synthetic.room import OBJECT_SETS, ROOM_SIZES, Room, make_room
from simplerecon.data.synthetic.textures import gloss_table
from simplerecon.data.synthetic.trajectory import PATHS, camera_path, make_trajectory
from simplerecon.data.synthetic.writer import (
    frame_done,
    full_mesh_path,
    gt_mesh_path,
    read_summary,
    record_raycast_frames,
    scene_name,
    write_frame,
    write_intrinsics,
    write_mesh,
    write_metadata,
    write_summary,
)

__all__ = [
    "generate_scan",
    "SynthConfig",
    "scene_name",
    "scannet_intrinsics",
    "render_frames",
    "SCANNET_FOCAL_640",
    "STYLES",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SynthConfig:
    """Everything that determines one synthetic scan (hashable; used as a worker cache key).

    Sizes in pixels; ``focal_640``: focal length in pixels at 640×480; ``texture_size``: texture
    side in pixels; ``backend``: renderer (see :func:`generate_scan`); ``style``: camera variety
    (:mod:`.lens`: ``"base"`` one ScanNet-like sharp camera, ``"wide"`` per-scene field of view,
    principal point, glossy materials, motion blur, defocus, per-frame JPEG quality and stronger
    exposure drift); ``paths``: camera motion (:mod:`.trajectory`: ``"walk"`` a walk at chest
    height, ``"varied"`` per-scene height, clearance, close-ups, steeper pitch and step size);
    ``rooms``: room size (:func:`.room.make_room`: ``"standard"`` 3-8 m across, ``"large"``
    open-plan spaces 5-12 m across); ``objects``: ``"standard"`` furniture, or ``"thin"`` with thin
    structures added (bicycles, bar stools, coat stands, wire racks, slatted screens).
    """

    seed: int
    n_frames: int
    width: int = 640
    height: int = 480
    focal_640: float = SCANNET_FOCAL_640
    backend: str = "auto"
    texture_size: int = 256
    jpeg_quality: int = 90
    style: str = "base"
    paths: str = "walk"
    rooms: str = "standard"
    objects: str = "standard"

    def validate(self) -> SynthConfig:
        """Return ``self`` if every setting is in range, else raise :class:`UserError`."""
        if self.n_frames < 1:
            raise UserError(f"n_frames must be >= 1, got {self.n_frames}")
        if self.width < 16 or self.height < 16 or self.width > 4096 or self.height > 4096:
            raise UserError(f"image size must be 16..4096 pixels, got {self.width}x{self.height}")
        if not 1 <= self.jpeg_quality <= 100:
            raise UserError(f"jpeg_quality must be 1..100, got {self.jpeg_quality}")
        if self.seed < 0:
            raise UserError(f"seed must be >= 0, got {self.seed}")
        if self.style not in STYLES:
            raise UserError(f"unknown generator style {self.style!r}; use one of {', '.join(STYLES)}")
        if self.paths not in PATHS:
            raise UserError(f"unknown camera paths {self.paths!r}; use one of {', '.join(PATHS)}")
        if self.rooms not in ROOM_SIZES:
            raise UserError(f"unknown room size {self.rooms!r}; use one of {', '.join(ROOM_SIZES)}")
        if self.objects not in OBJECT_SETS:
            raise UserError(f"unknown object set {self.objects!r}; use one of {', '.join(OBJECT_SETS)}")
        return self

    def camera(self) -> SceneCamera:
        """The scan's camera (intrinsics and lens effects, :func:`.lens.scene_camera`)."""
        return scene_camera(self.style, self.seed, self.width, self.height, self.focal_640, self.jpeg_quality)

    def stamp(self) -> dict:
        """The settings that identify the scan's files (the renderer and a default style, paths and
        room size are left out, so scans written before those existed still resume)."""
        defaults = {"style": "base", "paths": "walk", "rooms": "standard", "objects": "standard"}
        return {k: v for k, v in asdict(self).items() if k != "backend" and defaults.get(k, object()) != v}


_ROOMS: LRUCache[Room] = LRUCache(2)  # the room is needed for mesh, frames and metadata


def _room(cfg: SynthConfig) -> Room:
    """The room of ``cfg`` (:func:`make_room`) with a small per-process cache."""
    key = (cfg.seed, cfg.texture_size, cfg.rooms, cfg.objects)
    return _ROOMS.get_or_make(key, lambda: make_room(*key))


class _Scene:
    """Room, poses, renderer and per-scene camera settings for one config."""

    def __init__(self, cfg: SynthConfig, need_renderer: bool = True):
        self.cfg = cfg
        self.room = _room(cfg)
        path = camera_path(cfg.paths, cfg.seed)
        self.poses = make_trajectory(self.room, cfg.n_frames, np.random.default_rng([cfg.seed, 3]), path)
        self.camera = cfg.camera()
        self.K = self.camera.K_33
        rng = np.random.default_rng([cfg.seed, 4])
        self.vignetting = float(rng.uniform(0.15, 0.4))
        self.noise = float(rng.uniform(0.006, 0.02))
        self.blur = float(rng.uniform(0.4, 0.8))
        self.wb = tuple(float(v) for v in rng.uniform(0.93, 1.07, 3))
        self.exposure = float(rng.uniform(0.85, 1.2))
        drift = gaussian_filter1d(rng.standard_normal(cfg.n_frames + 400), 30.0)
        self.exposure_t = np.exp(self.camera.exposure_drift * drift[: cfg.n_frames] / (drift.std() + 1e-12))
        self.renderer: Renderer | None = None
        if need_renderer:
            gloss = gloss_table(self.room.library, np.random.default_rng([cfg.seed, 9])) if self.camera.glossy else None
            self.renderer = make_renderer(self.room, cfg.width, cfg.height, self.K, cfg.backend, gloss)

    def frame(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(colour uint8 [H, W, 3], depth float32 [H, W] m (NaN invalid), world_T_cam [4, 4])."""
        rng = np.random.default_rng([self.cfg.seed, 5, i])
        scale = self.cfg.width / 640.0
        colour, depth = self.renderer.photo(
            self.poses[i],
            rng,
            exposure_bias=self.exposure * float(np.clip(self.exposure_t[i], 0.7, 1.4)),
            vignetting=self.vignetting,
            blur_sigma_px=self.blur * scale * float(rng.uniform(0.8, 1.3)),
            noise=self.noise,
            white_balance=self.wb,
        )
        return self._lens(colour, depth, i), depth, self.poses[i]

    def _lens(self, colour: np.ndarray, depth: np.ndarray, i: int) -> np.ndarray:
        """Defocus and motion blur of frame ``i`` (no-ops in the base style)."""
        cam = self.camera
        colour = defocus(colour, depth, cam.coc_px_m, cam.focus_m)
        if cam.exposure_fraction > 0 and len(self.poses) > 1:
            j = i + 1 if i + 1 < len(self.poses) else i - 1
            next_T_cam = invert_pose(self.poses[j]) @ self.poses[i]
            frac = cam.exposure_fraction * float(np.random.default_rng([self.cfg.seed, 8, i]).uniform(0.5, 1.5))
            colour = motion_blur(colour, depth, self.K, next_T_cam, frac)
        return colour

    def jpeg_quality(self, i: int) -> int:
        """JPEG quality of frame ``i`` (the config's in the base style, drawn per frame otherwise)."""
        return self.camera.jpeg_quality(self.cfg.seed, i)


_WORKER_SCENE: _Scene | None = None
_EVENTS: Any = None  # in a worker process: the supervisor's event queue (see _worker_init)


def _worker_init(events: Any = None) -> None:
    """Pool initializer: one rasteriser thread per worker process, and the queue on which
    :func:`_task` tells the supervisor when it starts, is set up and writes each frame."""
    global _EVENTS
    os.environ.setdefault("LP_NUM_THREADS", "1")
    _EVENTS = events


def _scene_for(cfg: SynthConfig) -> _Scene:
    """The scene of ``cfg``, reusing the one built for the previous call in this process when the
    config is the same (the renderer of a replaced scene is closed)."""
    global _WORKER_SCENE
    if _WORKER_SCENE is None or _WORKER_SCENE.cfg != cfg:
        if _WORKER_SCENE is not None and _WORKER_SCENE.renderer is not None:
            _WORKER_SCENE.renderer.close()
        _WORKER_SCENE = None  # a failed build below must not leave a closed renderer cached
        _WORKER_SCENE = _Scene(cfg)
    return _WORKER_SCENE


def render_frames(
    cfg: SynthConfig, scene_dir: Path, indices: Iterable[int], on_frame: Callable[[int], None] | None = None
) -> int:
    """Render and write the given frames of ``cfg`` into ``scene_dir`` (skipping finished ones).

    Reuses the scene built for the previous call in this process when the config is the same.
    ``on_frame(i)`` is called after frame ``i`` is written. Returns the number of frames written.
    """
    todo = [i for i in indices if not frame_done(scene_dir, i)]
    if not todo:
        return 0
    sc = _scene_for(cfg)
    for i in todo:
        colour, depth, pose = sc.frame(i)
        write_frame(scene_dir, i, colour, depth, pose, sc.jpeg_quality(i))
        if on_frame is not None:
            on_frame(i)
    return len(todo)


_Task = tuple[SynthConfig, str, list[int]]  # (config, scene folder, frame indices)


def _report(*event: Any) -> None:
    """Send ``event`` to the supervisor (no-op outside a supervised worker)."""
    if _EVENTS is not None:
        _EVENTS.put(event)


def _task(key: int, task: _Task) -> tuple[int, int]:
    """Worker: render task number ``key`` of the supervisor's list, reporting ``(key, "start")``,
    ``(key, "ready", backend, note)`` once the scene is set up and ``(key, "frame", i, seconds)``
    after each frame is written (render + write time), which is what the watchdog times."""
    cfg, scene_dir, indices = task
    _report(key, "start")
    renderer = _scene_for(cfg).renderer
    _report(key, "ready", renderer.backend, renderer.note)
    last = time.perf_counter()

    def written(i: int) -> None:
        nonlocal last
        now = time.perf_counter()
        _report(key, "frame", i, now - last)
        last = now

    stall = os.environ.get("_SIMPLERECON_SYNTH_STALL")  # "seed:frame": test hook imitating a stuck GL frame
    if stall:
        seed, frame = (int(v) for v in stall.split(":"))
        if cfg.seed == seed and frame in indices:
            k = list(indices).index(frame)
            render_frames(cfg, Path(scene_dir), indices[:k], written)
            time.sleep(3600)
    return cfg.seed, render_frames(cfg, Path(scene_dir), indices, written)


def prepare_scene(cfg: SynthConfig, out_root: Path) -> Path:
    """Create the scene folder and write the parts that do not need rendering (intrinsics, GT
    mesh); returns the folder. Cheap to call again on resume (files are only rewritten if missing).

    Raises :class:`UserError` if the folder holds a scan generated with other settings, or files
    this generator did not write.
    """
    scene_dir = Path(out_root) / scene_name(cfg.seed)
    settings = cfg.stamp()
    stamp = scene_dir / ".synth_config.json"
    if stamp.is_file():
        try:
            old = json.loads(stamp.read_text())
        except (OSError, ValueError):
            old = None
        if old != settings:
            raise UserError(
                f"{scene_dir} was generated with other settings ({old}); to resume use the same settings, "
                f"or write to another folder (requested {settings})"
            )
    elif scene_dir.exists() and any(scene_dir.iterdir()):
        raise UserError(f"{scene_dir} exists and was not written by this generator; choose another output folder")
    (scene_dir / "sensor_data").mkdir(parents=True, exist_ok=True)
    if not stamp.is_file():
        atomic_write_bytes(stamp, (json.dumps(settings, sort_keys=True) + "\n").encode())
    K = cfg.camera().K_33
    if not (scene_dir / "intrinsic" / "intrinsic_depth.txt").is_file():
        write_intrinsics(scene_dir, K)
    full, gt = full_mesh_path(scene_dir), gt_mesh_path(scene_dir)
    if not full.is_file():
        if gt.is_file():  # layout of older versions: vh_clean_2 was the whole room; keep it until cropped
            atomic_write_bytes(full, gt.read_bytes())
        else:
            write_mesh(scene_dir, _room(cfg).gt_trimesh())
    return scene_dir


def _gt_mesh_is_observed_part(scene_dir: Path) -> bool:
    """Whether ``<scene>_vh_clean_2.ply`` exists and is the cropped observed part (older versions
    wrote the whole room there, which :func:`prepare_scene` copied to ``_full.ply``)."""
    gt, full = gt_mesh_path(scene_dir), full_mesh_path(scene_dir)
    if not gt.is_file():
        return False
    return not (full.is_file() and gt.stat().st_size == full.stat().st_size and filecmp.cmp(gt, full, shallow=False))


def write_observed_gt_mesh(scene_dir: Path, size: tuple[int, int] | None = None) -> Path:
    """Write ``<scene>_vh_clean_2.ply``: the part of ``<scene>_full.ply`` that the frames' GT depth
    observed (:func:`simplerecon.core.mesh.crop_to_observed`, 5 cm edges), like a ScanNet GT
    mesh, which is fused from the capture itself. ``size``: depth resolution (width, height) in
    pixels used for the check (default: as stored). Returns the path written."""
    scene_dir = Path(scene_dir)
    scan = load_scan(scene_dir, format="scannet")
    depths, Ks, poses = [], [], []
    for fr in scan.frames:
        d, K = fr.load_depth(size)
        depths.append(d)
        Ks.append(K)
        poses.append(fr.world_T_cam)
    full = trimesh.load(full_mesh_path(scene_dir), process=False)
    crop = crop_to_observed(full, depths, Ks, poses, max_edge=0.05)
    out = gt_mesh_path(scene_dir)
    atomic_write_bytes(out, trimesh.exchange.ply.export_ply(crop, encoding="binary"))
    return out


def finish_scene(cfg: SynthConfig, scene_dir: Path, renderer: tuple[str, str] | None = None) -> None:
    """Write the observed GT mesh, ``synth_summary.json`` and ``<scene>.txt`` (the completion
    marker, last) once every frame exists; raises :class:`ScanError` if a frame is missing.

    ``renderer``: (backend, note) of the renderer that drew this run's frames (None: no frame was
    rendered now; the summary keeps what an earlier run recorded)."""
    missing = [i for i in range(cfg.n_frames) if not frame_done(scene_dir, i)]
    if missing:
        raise ScanError(f"{scene_dir}: {len(missing)} frames missing, e.g. frame {missing[0]}")
    if not _gt_mesh_is_observed_part(scene_dir):
        write_observed_gt_mesh(scene_dir)
    summary = read_summary(scene_dir)
    summary["frames"] = cfg.n_frames
    if renderer is not None:
        summary["renderer"] = renderer[0]
        summary["renderer_note"] = "" if renderer[0] == "gl" else renderer[1]
    summary.setdefault("renderer", "unknown")  # a scan whose frames an older version rendered
    summary.setdefault("renderer_note", "")
    summary["raycast_frames"] = [r for r in summary.get("raycast_frames", []) if int(r["frame"]) < cfg.n_frames]
    write_summary(scene_dir, summary)
    K = cfg.camera().K_33
    write_metadata(scene_dir, K, cfg.width, cfg.height, cfg.n_frames, _room(cfg).scene_type)


IN_PROCESS_FRAMES = 32  # fewer frames than this (one worker) render in the calling process
STALL_SECONDS = 120.0  # watchdog limit before any frame has been timed (worker start-up, scene set-up)
STALL_FACTOR = 20.0  # then a frame is stuck once it runs this many times the median frame time so far,
MIN_STALL_SECONDS = 5.0  # but never sooner (a worker's first frame also compiles its shaders: ~1 s)
_POLL_SECONDS = 0.5  # how often the supervisor looks at its workers


def _advance(pending: list[_Task], pos: list[int]) -> int:
    """Move ``pos[k]`` past the frames of task ``k`` written so far (a task writes its frames in
    order, so this counts the done prefix); returns the number of frames newly found."""
    n = 0
    for k, (_c, d, idx) in enumerate(pending):
        while pos[k] < len(idx) and frame_done(Path(d), idx[pos[k]]):
            pos[k] += 1
            n += 1
    return n


@dataclass
class _Stuck:
    """A task the watchdog stopped: in ``stage`` ("setup" or "frame") for ``waited_s`` seconds,
    over the limit ``limit_s``; ``median_s``: the median frame time it was derived from (0: none);
    ``backend``: its renderer ("gl", "raycast"; "" before its scene was set up)."""

    stage: str
    waited_s: float
    limit_s: float
    median_s: float
    backend: str = ""


@dataclass
class _Watch:
    """What the supervisor knows of its workers: the time of every frame written so far (kept
    across pool restarts), and for each running task when it last made progress and whether it is
    still setting up its scene. Times are ``time.monotonic()`` of the supervisor."""

    frame_s: list[float] = field(default_factory=list)
    since: dict[int, float] = field(default_factory=dict)
    stage: dict[int, str] = field(default_factory=dict)
    backend: dict[int, tuple[str, str]] = field(default_factory=dict)  # task -> (renderer backend, note)

    def limit(self) -> tuple[float, float]:
        """(seconds a frame may run before it counts as stuck, the median frame time it follows):
        ``STALL_FACTOR`` x the median, at least ``MIN_STALL_SECONDS``; ``STALL_SECONDS`` (and median
        0) while no frame has been timed."""
        if not self.frame_s:
            return STALL_SECONDS, 0.0
        median = float(np.median(self.frame_s))
        return max(MIN_STALL_SECONDS, STALL_FACTOR * median), median

    def take(self, event: tuple, finished: set[int]) -> None:
        """Record one worker event (see :func:`_task`); events of finished tasks arrive late and are ignored."""
        key, kind = event[0], event[1]
        if key in finished:
            return
        self.since[key] = time.monotonic()
        self.stage[key] = "setup" if kind == "start" else "frame"
        if kind == "ready":
            self.backend[key] = (event[2], event[3])
        elif kind == "frame":
            self.frame_s.append(float(event[3]))

    def stuck(self) -> dict[int, _Stuck]:
        """The running tasks whose current stage has run over its limit (set-up always gets
        ``STALL_SECONDS``: it is not a frame)."""
        now, (limit, median) = time.monotonic(), self.limit()
        out = {}
        for key, t in self.since.items():
            frame = self.stage[key] == "frame"
            lim = limit if frame else STALL_SECONDS
            if now - t > lim:
                backend = self.backend.get(key, ("", ""))[0]
                out[key] = _Stuck(self.stage[key], now - t, lim, median if frame else 0.0, backend)
        return out


def _run_pool(
    pending: list[_Task], workers: int, progress: Callable[[int], None] | None, watch: _Watch
) -> dict[int, _Stuck]:
    """Run ``pending`` in ``workers`` spawned processes until all finish or the watchdog finds a
    stuck one (:meth:`_Watch.stuck`); returns the stuck tasks (empty: all finished)."""
    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    watch.since, watch.stage = {}, {}
    finished: set[int] = set()
    stuck: dict[int, _Stuck] = {}
    with ctx.Pool(workers, initializer=_worker_init, initargs=(events,)) as pool:
        results = [pool.apply_async(_task, (k, t)) for k, t in enumerate(pending)]
        pos = [0] * len(pending)
        _advance(pending, pos)
        while len(finished) < len(results):
            _drain(events, watch, finished, _POLL_SECONDS)
            for k, r in enumerate(results):
                if r.ready() and k not in finished:
                    finished.add(k)
                    watch.since.pop(k, None)
                    r.get()  # re-raise a worker's error
            n = _advance(pending, pos)
            if progress is not None and n:
                progress(n)
            stuck = watch.stuck()
            if stuck:
                break
        _drain(events, watch, finished, 0.0)  # the renderer backends of tasks that ended meanwhile
        pool.terminate()
    events.close()
    n = _advance(pending, pos)
    if progress is not None and n:
        progress(n)
    return stuck


def _drain(events: Any, watch: _Watch, finished: set[int], wait: float) -> None:
    """Hand every queued worker event to ``watch``, waiting up to ``wait`` seconds for the first."""
    try:
        watch.take(events.get(timeout=wait) if wait > 0 else events.get_nowait(), finished)
        while True:
            watch.take(events.get_nowait(), finished)
    except queue.Empty:
        pass


def _stall_record(frame: int, st: _Stuck) -> dict[str, Any]:
    """The summary's record of a frame ray cast because its worker was stuck."""
    if st.stage == "setup":
        detail = f"the worker's scene set-up did not finish within {st.limit_s:.0f} s"
    else:
        detail = (
            f"the {st.backend} render did not finish within {st.limit_s:.1f} s ({STALL_FACTOR:g} x the median "
            f"frame time {st.median_s:.3f} s, at least {MIN_STALL_SECONDS:g} s)"
            if st.median_s > 0
            else f"the {st.backend} render did not finish within {st.limit_s:.0f} s (no frame timed yet)"
        )
    return {
        "frame": frame,
        "cause": f"{st.stage}-stall",
        "detail": detail,
        "waited_s": round(st.waited_s, 2),
        "limit_s": round(st.limit_s, 2),
        "median_frame_s": round(st.median_s, 4),
    }


def _ray_cast_frame(cfg: SynthConfig, scene_dir: Path, i: int, st: _Stuck) -> None:
    """Ray cast frame ``i`` in this process (same depth, numpy camera effects) and record why."""
    sc = _Scene(replace(cfg, backend="raycast"))
    colour, depth, pose = sc.frame(i)
    write_frame(scene_dir, i, colour, depth, pose, sc.jpeg_quality(i))
    rec = _stall_record(i, st)
    record_raycast_frames(scene_dir, [rec])
    log.warning(
        "%s: frame %d ray cast instead: %s (stopped after %.1f s)", scene_dir.name, i, rec["detail"], st.waited_s
    )


def _render_supervised(
    tasks: list[_Task], workers: int, progress: Callable[[int], None] | None
) -> dict[str, tuple[str, str]]:
    """Render ``tasks`` in spawned worker processes under a watchdog; returns, per scene folder,
    the (backend, note) its workers' renderers reported.

    Mesa's llvmpipe (the CPU OpenGL) could stall for minutes on rare exact camera poses (issue 38:
    its anisotropic sampler; the shader filters itself now), and a worker can stall or die for
    other reasons. A frame running longer than :meth:`_Watch.limit` (``STALL_FACTOR`` x the median
    frame time, at least ``MIN_STALL_SECONDS``) stops the workers; the stuck frame is ray cast in
    this process, recorded in the scene's ``synth_summary.json`` (frame, cause, limit), and the
    rest is handed out again. A stuck scene set-up has its task's frames ray cast by the workers.
    """
    watch, pending, backends = _Watch(), list(tasks), {}
    while pending:
        stuck = _run_pool(pending, workers, progress, watch)
        for k, (_c, d, _idx) in enumerate(pending):
            if k in watch.backend:
                backends.setdefault(d, watch.backend[k])  # the first report: before any task was forced to ray cast
        watch.backend = {}
        nxt = []
        for k, (c, d, idx) in enumerate(pending):
            idx = [i for i in idx if not frame_done(Path(d), i)]
            if idx and k in stuck and stuck[k].stage == "frame":
                _ray_cast_frame(c, Path(d), idx[0], stuck[k])
                if progress is not None:
                    progress(1)
                idx = idx[1:]
            elif idx and k in stuck:
                record_raycast_frames(Path(d), [_stall_record(i, stuck[k]) for i in idx])
                log.warning("%s: GL set-up stalled; ray casting frames %d-%d", Path(d).name, idx[0], idx[-1])
                c = replace(c, backend="raycast")
            if idx:
                nxt.append((c, d, idx))
        if not stuck:
            break
        pending = nxt
    return backends


def run_jobs(
    cfgs: list[SynthConfig],
    out_root: Path,
    workers: int = 1,
    progress: Callable[[int], None] | None = None,
    chunk: int = 40,
) -> list[Path]:
    """Generate several scans into ``out_root``, frames spread over ``workers`` processes (at
    most ``chunk`` frames per task); ``progress(n)`` is called with the number of frames just
    finished. Finished frames are skipped (resume). Returns the scene folders."""
    out_root = Path(out_root)
    dirs = [prepare_scene(c.validate(), out_root) for c in cfgs]
    tasks = []
    for c, d in zip(cfgs, dirs):
        todo = [i for i in range(c.n_frames) if not frame_done(d, i)]
        if progress is not None and c.n_frames - len(todo):
            progress(c.n_frames - len(todo))
        if workers > 1:  # spread one scene's frames over workers when there are few scenes
            size = max(1, min(chunk, math.ceil(len(todo) / max(1, workers // max(1, len(cfgs))))))
        else:
            size = max(1, len(todo))
        tasks += [(c, str(d), todo[k : k + size]) for k in range(0, len(todo), size)]
    n_todo = sum(len(t[2]) for t in tasks)
    backends: dict[str, tuple[str, str]] = {}
    if n_todo <= IN_PROCESS_FRAMES and workers <= 1:
        for c, d, idx in tasks:
            if render_frames(c, Path(d), idx, (lambda i: progress(1)) if progress else None):
                r = _scene_for(c).renderer  # the scene just used (cached)
                backends[d] = (r.backend, r.note)
    elif n_todo:
        backends = _render_supervised(tasks, max(1, workers), progress)
    for c, d in zip(cfgs, dirs):
        finish_scene(c, d, backends.get(str(d)))
    return dirs


def generate_scan(
    out_root: str | os.PathLike,
    seed: int,
    n_frames: int,
    width: int = 640,
    height: int = 480,
    focal_640: float = SCANNET_FOCAL_640,
    workers: int = 1,
    backend: str = "auto",
    jpeg_quality: int = 90,
    progress: Callable[[int], None] | None = None,
    style: str = "base",
    paths: str = "walk",
    rooms: str = "standard",
    objects: str = "standard",
) -> Path:
    """Generate one synthetic scan and return its folder ``<out_root>/synth_<seed:05d>``.

    Args:
        out_root: parent folder (created if needed).
        seed: scene seed (>= 0); same arguments give identical files.
        n_frames: number of frames (a 1-3 cm / 1-2° step apart).
        width, height: image size in pixels (colour and depth are registered, same size).
        focal_640: focal length in pixels at 640×480, scaled with the image (ScanNet: 577.87).
        workers: processes to render with (frames are split between them).
        backend: renderer, "auto" | "gl" (moderngl + EGL) | "raycast" (Open3D).
        jpeg_quality: JPEG quality of the colour images (1-100).
        progress: called with the number of frames just finished.
        style: camera variety, ``"base"`` or ``"wide"`` (see :class:`SynthConfig`; ``"wide"``
            draws the field of view per scene and ignores ``focal_640`` and ``jpeg_quality``).
        paths: camera motion, ``"walk"`` or ``"varied"`` (see :class:`SynthConfig`).
        rooms: room size, ``"standard"`` or ``"large"`` (see :class:`SynthConfig`).
        objects: ``"standard"`` or ``"thin"`` (thin structures added; see :class:`SynthConfig`).

    An interrupted call can be repeated: finished frames are kept and not rendered again.
    Raises :class:`UserError` for settings out of range.
    """
    cfg = SynthConfig(
        int(seed),
        int(n_frames),
        int(width),
        int(height),
        float(focal_640),
        backend,
        256,
        int(jpeg_quality),
        style,
        paths,
        rooms,
        objects,
    ).validate()
    return run_jobs([cfg], Path(out_root), workers=workers, progress=progress)[0]
