"""Offline reconstruction: a posed scan -> depth maps -> TSDF mesh (-> scores).

:class:`Reconstructor` picks keyframes and source frames (or reads an official tuple file),
runs the shared per-keyframe step (:class:`~simplerecon.pipeline.engine.ReconstructionEngine`)
for every keyframe and writes, under ``out_dir``:

* ``depth/<frame>.png``: uint16 millimetres (0 = invalid) at the model's output resolution;
* ``depth/<frame>.npz``: ``depth`` float32 [h, w] metres (NaN invalid), ``K`` [3, 3] (pixels, at
  the depth resolution), ``world_T_cam`` [4, 4] (camera-to-world), ``frame_id``, ``source_ids``;
* ``mesh.ply`` (vertex colours with ``color``), ``mesh.glb`` (the same, glTF binary for the web,
  phones and Blender; ``exports``) and ``mesh.obj`` with ``exports=("glb", "obj")``; ``points.ply`` with ``points``;
* ``report.html`` (``report``): a self-contained page with an interactive 3D viewer of the mesh (and the
  GT mesh), the camera path and keyframes, depth / error / normal strips, metrics and latency plots
  (:mod:`simplerecon.pipeline.report`);
* ``depth.mp4`` with ``video`` (colourised depth, fixed scale);
* ``scores.json`` when the scan has GT depth or a GT mesh (depth metrics, frame-averaged, and
  mesh metrics of the chosen protocol), plus ``summary.json`` (counts and timings) always.

With ``rerun`` / ``rerun_save`` every fused keyframe (colour, depth, camera) and the mesh every
``rerun_mesh_every`` keyframes go to the Rerun viewer or an ``.rrd`` recording
(:mod:`simplerecon.pipeline.rerun_log`).

Every file is written atomically. A depth ``.npz`` is the "done" marker of its frame: an
interrupted run started again with the same ``out_dir`` skips those frames (still fusing them),
if they were predicted by the same weights (the ``.npz`` records their fingerprint) and
``flip_average``; other depth maps are predicted again, with one warning.
Frames whose colour image cannot be read or whose pose is not finite are skipped with a
warning; the run completes without them. A run that fails before writing anything leaves no
folder behind.
"""

from __future__ import annotations

import json
import os
import time
import warnings
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from simplerecon.core.cache import LRUCache
from simplerecon.core.errors import FrameDroppedWarning, ScanError, SimpleReconWarning, UserError
from simplerecon.core.runtime import configure_threads  # noqa: F401  (re-exported here)
from simplerecon.core.tables import format_table  # noqa: F401  (re-exported here)
from simplerecon.data.checks import warn_conventions
from simplerecon.data.scan import Scan
from simplerecon.data.tuples import FrameTuple, make_tuples, read_tuples
from simplerecon.evaluation import GTCull, average_frames, depth_metrics, evaluate_mesh
from simplerecon.fusion import fuse_point_cloud, save_mesh_ply, save_point_cloud_ply
from simplerecon.fusion.consistency import DepthView, NeighbourSchedule
from simplerecon.fusion.meshing import save_mesh
from simplerecon.model import DepthModel, save_model
from simplerecon.model.runtimes import weights_fingerprint
from simplerecon.pipeline.config import TUPLE_CHOICES, ReconstructConfig
from simplerecon.pipeline.engine import KeyframeInput, ReconstructionEngine, latency_summary, model_input
from simplerecon.pipeline.outputs import (  # noqa: F401  (save_depth ... re-exported here)
    atomic_write_json,
    check_output_dir,
    depth_file_stem,
    jsonable,
    load_depth_npz,
    output_folder,
    save_depth,
)
from simplerecon.pipeline.report import pick_shown, scan_up, write_report
from simplerecon.pipeline.rerun_log import RerunLogger, open_rerun
from simplerecon.pipeline.weights import DEFAULT_WEIGHTS, default_weights_path, load_pipeline_model  # noqa: F401
from simplerecon.selfsup.adapt import adapt_to_scan
from simplerecon.viz import depth_to_rgb, write_video

__all__ = [
    "TUPLE_CHOICES",
    "DEFAULT_WEIGHTS",
    "Reconstructor",
    "ReconstructConfig",
    "ReconstructResult",
    "default_weights_path",
    "load_pipeline_model",
    "check_output_dir",
    "plan_tuples",
    "save_depth",
    "load_depth_npz",
    "depth_file_stem",
    "reconstruct_scan",
    "format_table",
    "atomic_write_json",
    "configure_threads",
    "latency_stats",
]

#: Fixed colour scale of depth images and videos (metres).
DEPTH_VMAX = 5.0
#: Colour images kept in memory (keyframes are sources of the next few keyframes).
COLOR_CACHE_FRAMES = 96


def _warn(msg: str) -> None:
    warnings.warn(msg, FrameDroppedWarning, stacklevel=3)


def drop_bad_poses(scan: Scan) -> Scan:
    """Drop (with a warning) frames whose pose is not a finite 4×4 matrix; returns the scan."""
    for f in list(scan.frames):
        T = np.asarray(f.world_T_cam)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            scan.drop(f.frame_id, "pose is not finite")
    if not scan.frames:
        raise ScanError(f"{scan.root}: scan {scan.name} has no frame with a valid pose")
    return scan


def plan_tuples(scan: Scan, tuples: str | os.PathLike = "default", num_sources: int = 7) -> list[FrameTuple]:
    """Reference/source tuples to predict: a tuple type of :data:`TUPLE_CHOICES` or a tuple file.

    A tuple file may hold many scans; only lines of ``scan.name`` are used (or all lines if the
    file names a single scan). Tuples naming frames the scan does not have are skipped with a
    warning.
    """
    if str(tuples) in TUPLE_CHOICES:
        return make_tuples(scan, str(tuples), num_sources=num_sources)
    path = Path(tuples)
    if not path.is_file():
        raise UserError(f"--tuples {tuples}: not one of {', '.join(TUPLE_CHOICES)} and no such tuple file")
    rows = read_tuples(path)
    names = {t.scan for t in rows}
    mine = [t for t in rows if t.scan == scan.name]
    if not mine and len(names) == 1:
        mine = rows
    if not mine:
        raise UserError(f"{path}: no tuples for scan {scan.name!r} (file names {len(names)} other scans)")
    have = set(scan.frame_ids)
    out, missing = [], 0
    for t in mine:
        srcs = tuple(s for s in t.sources if s in have)
        if t.ref not in have or not srcs:
            missing += 1
            continue
        out.append(FrameTuple(scan.name, t.ref, srcs))
    if missing:
        _warn(f"scan {scan.name}: {missing} tuples of {path.name} name frames that are not in the scan; skipped")
    return out


class _InputCache:
    """Network inputs of a scan's frames, loaded once (LRU); unreadable frames recorded in ``bad``."""

    def __init__(self, scan: Scan, size: tuple[int, int], capacity: int = COLOR_CACHE_FRAMES):
        self.scan, self.size = scan, size
        self._lru: LRUCache[KeyframeInput] = LRUCache(capacity)
        self.bad: dict[str, str] = {}

    def get(self, frame_id: str) -> KeyframeInput | None:
        if frame_id in self.bad:
            return None
        hit = self._lru.get(frame_id)
        if hit is not None:
            return hit
        try:
            item = model_input(self.scan[self.scan.index_of(frame_id)], self.size)
        except ScanError as e:
            self.bad[frame_id] = str(e)
            _warn(f"scan {self.scan.name}: frame {frame_id} skipped: {e}")
            return None
        return self._lru.put(frame_id, item)


def latency_stats(depth_times: list[float], fusion_times: list[float]) -> dict[str, Any]:
    """p50 / p95 / mean (milliseconds) of per-frame depth and fusion times (given in seconds)."""
    return {
        "depth": latency_summary([1000 * t for t in depth_times]),
        "fusion": latency_summary([1000 * t for t in fusion_times]),
    }


@dataclass
class ReconstructResult:
    """What :class:`Reconstructor` did. Times in seconds; ``scores`` as in ``scores.json``."""

    scan: str
    out_dir: Path
    n_frames: int
    n_keyframes: int
    n_predicted: int = 0
    n_resumed: int = 0
    n_skipped: int = 0
    skipped: list[tuple[str, str]] = field(default_factory=list)
    depth_times: list[float] = field(default_factory=list)
    fusion_times: list[float] = field(default_factory=list)
    total_time: float = 0.0
    mesh_path: Path | None = None
    points_path: Path | None = None
    video_path: Path | None = None
    glb_path: Path | None = None
    obj_path: Path | None = None
    report_path: Path | None = None
    rerun_path: Path | None = None
    keyframes: list[str] = field(default_factory=list)
    scores: dict[str, Any] | None = None
    mesh_vertices: int = 0
    mesh_faces: int = 0
    depth_source: str = "model"  # "gt" when GT depth was fused in place of predictions
    flip_average: bool = False
    trunc_voxels: float = 3.0
    consistency_kept: list[float] = field(default_factory=list)  # per fused keyframe, with the filter
    adaptation: dict[str, Any] | None = None  # AdaptReport.to_json() with --adapt
    adapted_path: Path | None = None  # --save-adapted
    predictions: dict[str, dict[str, Any]] = field(default_factory=dict, repr=False)

    def skip(self, frame_id: str, reason: str) -> None:
        """Record a keyframe that was not fused."""
        self.n_skipped += 1
        self.skipped.append((frame_id, reason))

    def summary_row(self) -> dict[str, Any]:
        """One row of the summary table (also used for the many-scan table)."""
        total = sum(self.depth_times)
        row: dict[str, Any] = {
            "scan": self.scan,
            "frames": self.n_frames,
            "keyframes": self.n_keyframes,
            "predicted": self.n_predicted,
            "resumed": self.n_resumed,
            "skipped": self.n_skipped,
            "depth_fps": (len(self.depth_times) / total) if total > 0 else None,
            "fuse_ms": 1000 * float(np.mean(self.fusion_times)) if self.fusion_times else None,
            "faces": self.mesh_faces,
        }
        s = self.scores or {}
        d, m = s.get("depth") or {}, s.get("mesh") or {}
        row.update({k: d[k] for k in ("abs_diff", "abs_rel", "a5", "a25") if k in d})
        row.update({k: m[k] for k in ("chamfer", "precision", "recall", "fscore") if k in m})
        return row

    def to_json(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("predictions", "scores")}
        d["latency"] = latency_stats(self.depth_times, self.fusion_times)
        return jsonable(d)


#: What the columns of :meth:`ReconstructResult.summary_row` mean (printed under the table).
SUMMARY_LEGEND = (
    "depth_fps: keyframes per second of network time; fuse_ms: TSDF time per keyframe; abs_diff: mean "
    "|pred - gt| (m); abs_rel: mean |pred - gt| / gt; a5 / a25: % of pixels within 5 % / 25 % of GT; "
    "chamfer: mesh chamfer distance (m); precision / recall: fraction of the mesh within 5 cm of GT / of GT "
    "within 5 cm of the mesh; fscore: their harmonic mean (F-score at 5 cm)"
)


@dataclass
class _Run:
    """The state of one scan's reconstruction."""

    scan: Scan
    out: Path
    plan: list[FrameTuple]
    engine: ReconstructionEngine
    inputs: _InputCache
    res: ReconstructResult
    predictions: dict[str, dict[str, Any]] = field(default_factory=dict)
    video_frames: list[np.ndarray] = field(default_factory=list)
    depth_scores: dict[str, dict[str, float]] = field(default_factory=dict)
    shown: dict[str, dict[str, Any]] = field(default_factory=dict)  # depth of the report's keyframes
    show_ids: frozenset = frozenset()
    rerun: RerunLogger | None = None
    n_fused: int = 0
    schedule: NeighbourSchedule | None = None  # with the consistency filter: fusion held for the neighbours
    weights: str = ""  # weights_fingerprint of the network; saved depth of other weights is not reused
    stale_warned: bool = False

    @property
    def depth_dir(self) -> Path:
        return self.out / "depth"


class Reconstructor:
    """Reconstruct scans end to end with one model and one :class:`ReconstructConfig`.

    >>> rec = Reconstructor(model, ReconstructConfig(tuples="offline"))
    >>> result = rec.run(scan, "outputs/scene0707_00")      # ReconstructResult, also summary.json
    """

    def __init__(self, model: DepthModel, config: ReconstructConfig | None = None) -> None:
        self.model = model
        self.config = (config or ReconstructConfig()).validate()

    @property
    def input_size(self) -> tuple[int, int]:
        """(width, height) of the network input."""
        if hasattr(self.model, "image_size"):
            return tuple(self.model.image_size)
        return self.model.config.image_width, self.model.config.image_height

    def run(self, scan: Scan, out_dir: str | os.PathLike) -> ReconstructResult:
        """Reconstruct ``scan`` into ``out_dir`` (see the module docstring for the files written)."""
        cfg = self.config
        t_start = time.perf_counter()
        if cfg.depth_source == "gt" and not scan.has_depth:
            raise ScanError(f"{scan.root}: scan {scan.name} has no GT depth to fuse (depth source gt)")
        with output_folder(out_dir) as out:
            run = self._start(scan, out)
            try:
                # disable=None: tqdm's own test, quiet when stderr is not a terminal
                bar = tqdm(run.plan, desc=scan.name, unit="keyframe", disable=None if cfg.progress else True)
                for tup in bar:
                    self._keyframe(run, tup)
                    if cfg.progress and run.res.depth_times:
                        bar.set_postfix(depth_fps=f"{len(run.res.depth_times) / sum(run.res.depth_times):.2f}")
                bar.close()
                if run.schedule is not None:
                    for fid, _, neighbours, rec in run.schedule.flush():
                        self._fuse(run, fid, rec, neighbours)
                if run.res.n_predicted + run.res.n_resumed == 0:
                    raise ScanError(f"{scan.root}: no frame of scan {scan.name} could be processed (see warnings)")
                return self._finish(run, t_start)
            finally:
                if run.rerun is not None:
                    run.rerun.close()

    def _start(self, scan: Scan, out: Path) -> _Run:
        cfg = self.config
        (out / "depth").mkdir(exist_ok=True)
        drop_bad_poses(scan)
        warn_conventions(scan)  # before any network work
        plan = plan_tuples(scan, cfg.tuples, num_sources=self.model.config.num_sources)
        if not plan:
            raise ScanError(
                f"{scan.root}: scan {scan.name} gives no keyframe with source frames "
                f"({len(scan)} frames; is the camera moving?)"
            )
        model, adaptation = self._adapted_model(scan, plan, out)
        rerun = None
        if cfg.rerun_enabled:
            rerun = open_rerun(cfg.rerun, cfg.rerun_save, scan.name, up=scan_up(scan.poses()))
        engine = ReconstructionEngine(
            model, cfg.fusion, cfg.device, cfg.color, cfg.flip_average, observer=rerun, precision=cfg.precision
        )
        res = ReconstructResult(
            scan.name,
            out,
            len(scan),
            len(plan),
            depth_source=cfg.depth_source,
            flip_average=cfg.flip_average,
            trunc_voxels=cfg.fusion.trunc_voxels,
        )
        res.skipped = [(fid, reason) for fid, reason in scan.dropped]
        res.keyframes = [t.ref for t in plan]
        res.rerun_path = None if rerun is None else rerun.path
        if adaptation is not None:
            res.adaptation, res.adapted_path = adaptation
        run = _Run(scan, out, plan, engine, _InputCache(scan, self.input_size), res, rerun=rerun)
        if cfg.depth_source == "model":
            run.weights = weights_fingerprint(model)
        run.show_ids = frozenset(pick_shown(res.keyframes, 4)) if cfg.report else frozenset()
        if cfg.fusion.consistency_views > 0:
            poses = [scan[scan.index_of(t.ref)].world_T_cam for t in plan]
            run.schedule = NeighbourSchedule(res.keyframes, poses, cfg.fusion.consistency_views)
        return run

    def _adapted_model(self, scan: Scan, plan: list[FrameTuple], out: Path):
        """The network that predicts: the loaded one, or with ``adapt`` a copy fine-tuned on the scan's frames
        and poses (its report and the saved weights' path second; None without adaptation)."""
        cfg = self.config
        if not cfg.adapting:
            return self.model, None
        adapted, rep = adapt_to_scan(self.model, scan, plan, cfg.adapt, progress=cfg.progress)
        saved = None
        if cfg.save_adapted is not None:
            path = Path(str(cfg.save_adapted).replace("{scan}", scan.name))
            meta = {"simplerecon.adapted_to": str(scan.root), "simplerecon.adapt": json.dumps(rep.config)}
            saved = save_model(adapted, path, metadata=meta)
        atomic_write_json(out / "adaptation.json", rep.to_json())
        return adapted, (rep.to_json(), saved)

    def _keyframe(self, run: _Run, tup: FrameTuple) -> None:
        """Depth (GT, resumed or predicted) for one keyframe, then fusion (held back until its
        neighbours have depth, with the consistency filter), scoring and what is kept."""
        cfg, frame = self.config, run.scan[run.scan.index_of(tup.ref)]
        rec = self._depth(run, tup, frame)
        if run.schedule is not None:
            view = None if rec is None else DepthView(rec["depth"], rec["K"], np.asarray(rec["world_T_cam"]))
            for fid, _, neighbours, ready in run.schedule.add(tup.ref, view, rec):
                self._fuse(run, fid, ready, neighbours)
        if rec is None:
            return
        if run.schedule is None:
            self._fuse(run, tup.ref, rec)
        if cfg.evaluate and run.scan.has_depth:
            try:
                gt, _ = frame.load_depth(in_color=True)  # pixel for pixel with the prediction
                run.depth_scores[tup.ref] = depth_metrics(rec["depth"], gt)
            except ScanError as e:
                _warn(f"scan {run.scan.name}: frame {tup.ref}: GT depth unreadable, not scored: {e}")
        if cfg.video:
            run.video_frames.append(depth_to_rgb(rec["depth"], 0.0, DEPTH_VMAX))

    def _fuse(self, run: _Run, frame_id: str, rec: dict[str, Any], neighbours=None) -> None:
        """Fuse one keyframe's depth (filtered against ``neighbours`` with the consistency filter)."""
        cfg = self.config
        ref = run.inputs.get(frame_id) if (cfg.color or run.rerun is not None) else None
        image = ref.image if ref is not None else None
        kf = run.engine.fuse(
            frame_id, rec["depth"], rec["K"], rec["world_T_cam"], image, neighbours, rec.get("confidence")
        )
        run.res.fusion_times.append(kf.fusion_ms / 1000)
        if kf.kept is not None:
            run.res.consistency_kept.append(kf.kept)
        self._observe(run, kf, rec, image)
        if frame_id in run.show_ids:
            run.shown[frame_id] = rec
        if cfg.keep_predictions or cfg.points:
            run.predictions[frame_id] = rec if kf.color is None else dict(rec, color=kf.color)

    def _observe(self, run: _Run, kf, rec: dict[str, Any], image) -> None:
        """The live view: the fused keyframe, and the mesh every ``rerun_mesh_every`` keyframes."""
        run.n_fused += 1
        if run.rerun is None:
            return
        kf.depth_ms = rec.get("depth_ms")
        run.engine.notify(kf, image)
        every = self.config.rerun_mesh_every
        if every > 0 and run.n_fused % every == 0:
            run.engine.extract_mesh()

    def _report(self, run: _Run, mesh) -> None:
        """``report.html``; a report that cannot be made is a warning, not the loss of the run's outputs."""
        cfg, res = self.config, run.res
        preds = run.predictions if cfg.keep_predictions and run.predictions else run.shown
        try:
            write_report(run.scan, res, res.report_path, predictions=preds, mesh=mesh, max_faces=cfg.report_max_faces)
        except Exception as e:  # noqa: BLE001  (the depth maps and meshes are written; keep them)
            res.report_path = None
            msg = f"scan {run.scan.name}: {run.out / 'report.html'} not written: {type(e).__name__}: {e}"
            warnings.warn(msg, SimpleReconWarning, stacklevel=2)

    def _depth(self, run: _Run, tup: FrameTuple, frame) -> dict[str, Any] | None:
        """``{"depth", "K", "world_T_cam"}`` of a keyframe, or None (recorded as skipped)."""
        cfg, res = self.config, run.res
        if cfg.depth_source == "gt":
            w, h = self.input_size
            try:
                gt_depth, gt_K = frame.load_depth(size=(w // 2, h // 2))  # the network's output size
            except ScanError as e:
                _warn(f"scan {run.scan.name}: frame {tup.ref}: GT depth unreadable, not fused: {e}")
                res.skip(tup.ref, f"GT depth unreadable: {e}")
                return None
            res.n_predicted += 1
            return {"depth": gt_depth, "K": gt_K.astype(np.float64), "world_T_cam": frame.world_T_cam}
        rec = load_depth_npz(run.depth_dir / f"{depth_file_stem(tup.ref)}.npz") if cfg.resume else None
        if rec is not None and self._reusable(run, rec):
            res.n_resumed += 1
            return rec
        ref = run.inputs.get(tup.ref)
        sources = [s for s in (run.inputs.get(i) for i in tup.sources) if s is not None]
        if ref is None or not sources:
            res.skip(tup.ref, run.inputs.bad.get(tup.ref, "no readable source frame"))
            return None
        depth, K, ms, conf = run.engine.predict(ref, sources)
        res.depth_times.append(ms / 1000)
        source_ids = [s.frame_id for s in sources]
        save_depth(run.depth_dir, tup.ref, depth, K, frame.world_T_cam, source_ids, cfg.flip_average, run.weights, conf)
        res.n_predicted += 1
        return {"depth": depth, "K": K, "world_T_cam": frame.world_T_cam, "depth_ms": ms, "confidence": conf}

    def _reusable(self, run: _Run, rec: dict[str, Any]) -> bool:
        """Whether a saved depth map came from this network and settings; warns once per scan when not."""
        if rec["flip_average"] == self.config.flip_average and rec["weights"] == run.weights:
            return True
        if not run.stale_warned:
            run.stale_warned = True
            if rec["flip_average"] != self.config.flip_average:
                why = f"flip_average={rec['flip_average']}"
            else:
                why = "other weights" if rec["weights"] else "weights not recorded (an older version)"
            msg = f"{run.depth_dir}: saved depth maps were made with {why}; predicting them again and replacing them"
            warnings.warn(msg, SimpleReconWarning, stacklevel=2)
        return False

    def _finish(self, run: _Run, t_start: float) -> ReconstructResult:
        """Mesh, optional points and video, scores and ``summary.json``."""
        cfg, res, out = self.config, run.res, run.out
        mesh = run.engine.extract_mesh(single_walled=True)
        res.mesh_vertices, res.mesh_faces = len(mesh.vertices), len(mesh.faces)
        res.mesh_path = save_mesh_ply(mesh, out / "mesh.ply")
        up = scan_up(run.scan.poses())
        if "glb" in cfg.exports:
            res.glb_path = save_mesh(mesh, out / "mesh.glb", up=up)
        if "obj" in cfg.exports:
            res.obj_path = save_mesh(mesh, out / "mesh.obj")
        if cfg.points:
            res.points_path = _write_points(run.predictions, out / "points.ply", cfg.fusion.max_depth)
        if cfg.video and run.video_frames:
            res.video_path = write_video(run.video_frames, out / "depth.mp4", fps=10)
        if cfg.evaluate and (run.depth_scores or run.scan.gt_mesh_path is not None):
            cull_depth = cfg.fusion.max_depth if cfg.cull_gt else None  # the GT seen within the fusion depth
            res.scores = _scores(run.scan, mesh, run.depth_scores, cfg.mesh_eval_points, cfg.mesh_protocol, cull_depth)
            atomic_write_json(out / "scores.json", res.scores)
        res.total_time = time.perf_counter() - t_start
        if cfg.report:
            res.report_path = out / "report.html"
        atomic_write_json(out / "summary.json", res.to_json())
        if cfg.report:
            self._report(run, mesh)
        if cfg.keep_predictions:
            res.predictions = run.predictions
        return res


def reconstruct_scan(
    scan: Scan, out_dir: str | os.PathLike, model: DepthModel, config: ReconstructConfig | None = None, **settings: Any
) -> ReconstructResult:
    """Reconstruct one scan end to end: ``Reconstructor(model, config).run(scan, out_dir)``.

    ``settings`` change single fields of ``config`` (default :class:`ReconstructConfig`), with the
    fusion ones flat: ``tuples=``, ``device=``, ``fuser=`` ("torch" | "open3d"), ``voxel_size=``,
    ``max_depth=`` and ``trunc_voxels=`` (metres / voxels), ``color=``, ``points=``, ``video=``,
    ``evaluate=``, ``mesh_eval_points=``, ``mesh_protocol=``, ``cull_gt=``, ``progress=``, ``resume=``,
    ``keep_predictions=``, ``depth_source=`` ("model" | "gt"), ``flip_average=``.
    """
    try:
        cfg = ReconstructConfig.from_kwargs(config, **settings)
    except TypeError as e:
        raise UserError(str(e)) from None
    return Reconstructor(model, cfg).run(scan, out_dir)


def _write_points(predictions: dict[str, dict[str, Any]], path: Path, max_depth: float) -> Path:
    """Multi-view consistent point cloud of the predicted depth maps (:func:`simplerecon.fusion.fuse_point_cloud`)."""
    recs = list(predictions.values())
    colors = [r["color"] for r in recs] if recs and all("color" in r for r in recs) else None
    xyz, cols = fuse_point_cloud(
        [r["depth"] for r in recs],
        [r["K"] for r in recs],
        [r["world_T_cam"] for r in recs],
        colors=colors,
        max_depth=max_depth,
    )
    return save_point_cloud_ply(path, xyz, cols)


def _scores(
    scan: Scan,
    mesh,
    depth_scores: dict[str, dict[str, float]],
    n_points: int,
    protocol: str = "transformerfusion",
    cull_max_depth: float | None = None,
) -> dict[str, Any]:
    """Depth and mesh scores; ``cull_max_depth`` (m): cull the GT mesh to the cameras' view (None: full GT)."""
    scores: dict[str, Any] = {"scan": scan.name, "depth": None, "mesh": None}
    if depth_scores:
        scores["depth"] = average_frames(depth_scores.values())
        scores["depth_per_frame"] = depth_scores
    if scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file():
        scores["mesh_protocol"] = protocol
        try:
            cull = None if cull_max_depth is None else GTCull.from_scan(scan, cull_max_depth)
            scores["mesh"] = evaluate_mesh(
                mesh,
                scan.gt_mesh_path,
                protocol=protocol,
                scan=None if protocol == "transformerfusion" else scan,
                n_points=n_points,
                gt_cull=cull,
            )
        except ScanError as e:
            _warn(f"scan {scan.name}: mesh not scored: {e}")
    return scores
