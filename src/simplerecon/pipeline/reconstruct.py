"""The reconstruction engine: a posed scan -> depth maps -> TSDF mesh (-> scores).

:func:`reconstruct_scan` picks keyframes and source frames on the fly (or reads an official
tuple file), predicts depth for every keyframe with ``model.predict``, fuses the depth maps
into a :class:`~simplerecon.fusion.TSDFFuser` and writes, under ``out_dir``:

* ``depth/<frame>.png``: uint16 millimetres (0 = invalid) at the model's output resolution;
* ``depth/<frame>.npz``: ``depth`` float32 [h, w] metres (NaN invalid), ``K`` [3, 3] (pixels, at
  the depth resolution), ``world_T_cam`` [4, 4] (camera-to-world), ``frame_id``, ``source_ids``;
* ``mesh.ply`` (vertex colours with ``color=True``), ``points.ply`` with ``points=True``;
* ``depth.mp4`` with ``video=True`` (colourised depth, fixed scale);
* ``scores.json`` when the scan has GT depth or a GT mesh (depth metrics, frame-averaged, and
  TransformerFusion mesh metrics), plus ``summary.json`` (counts and timings) always.

Every file is written atomically. A depth ``.npz`` is the "done" marker of its frame: an
interrupted run started again with the same ``out_dir`` skips those frames (still fusing them).
Frames whose colour image cannot be read or whose pose is not finite are skipped with a
warning; the run completes without them.
"""

from __future__ import annotations

import logging
import math
import os
import tempfile
import time
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

import simplerecon.core.io as _io
from simplerecon.core.errors import UserError
from simplerecon.data.scan import FrameDroppedWarning, Scan, ScanError

log = logging.getLogger(__name__)

__all__ = [
    "TUPLE_CHOICES",
    "DEFAULT_WEIGHTS",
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
]

TUPLE_CHOICES = ("default", "dense", "offline", "dense_offline")
#: Shipped model: ``<package>/weights/default.safetensors`` (project format, see save_model).
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "default.safetensors"
#: Fixed colour scale of depth images and videos (metres).
DEPTH_VMAX = 5.0


# --------------------------------------------------------------------------- small helpers


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (NaN written as null) atomically (:func:`simplerecon.core.io.atomic_write_json`)."""
    return _io.atomic_write_json(path, _jsonable(obj), indent=2)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def format_table(rows: Sequence[dict[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Plain-text table (one row per dict); floats with 4 significant decimals."""
    if not rows:
        return "(empty)"
    columns = list(columns or dict.fromkeys(k for r in rows for k in r))

    def fmt(v: Any) -> str:
        if v is None:
            return "-"
        if isinstance(v, (float, np.floating)):
            if not math.isfinite(v):
                return "-"
            return f"{v:.4f}" if abs(v) < 100 else f"{v:.1f}"
        return str(v)

    cells = [[fmt(r.get(c)) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = "  ".join(c.ljust(w) for c, w in zip(columns, widths))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(v.rjust(w) if i else v.ljust(w) for i, (v, w) in enumerate(zip(row, widths))) for row in cells]
    return "\n".join([line, sep, *body])


def configure_threads(threads: int | None = None) -> int:
    """Set torch's CPU thread count; returns it.

    ``threads`` given: used as is. None: torch's default, except on a machine already busy
    (1-minute load average >= the usable cores), where OpenMP threads that wait for each other
    are many times slower than one thread; then 1 thread is used.
    """
    import torch

    if threads is not None:
        if threads < 1:
            raise UserError(f"--threads must be >= 1, got {threads}")
        torch.set_num_threads(int(threads))
        return int(threads)
    try:
        cores = len(os.sched_getaffinity(0))
        busy = os.getloadavg()[0] >= cores
    except (AttributeError, OSError):
        busy = False
    if busy and torch.get_num_threads() > 1:
        log.info("machine busy (load average >= %d cores): using 1 CPU thread (set --threads to override)", cores)
        torch.set_num_threads(1)
    return torch.get_num_threads()


def default_weights_path() -> Path | None:
    """The shipped model file, or None when the package ships no weights.

    Looked up in ``<package>/weights/``: ``default.safetensors`` (project format, config in the
    metadata or in ``default.json`` beside it), else ``model.safetensors``.
    """
    folder = DEFAULT_WEIGHTS.parent
    for name in ("default.safetensors", "model.safetensors"):
        if (folder / name).is_file():
            return folder / name
    return None


def load_pipeline_model(weights: str | os.PathLike | None = None, device: str = "cpu"):
    """Load the depth model for the pipeline; every failure is one clear :class:`UserError`.

    ``weights`` is a project checkpoint (``.json`` + ``.safetensors`` or ``.safetensors``), an
    official SimpleRecon checkpoint (``.ckpt``), or None for the shipped model
    (:data:`DEFAULT_WEIGHTS`). ``device`` "cpu" or "cuda[:N]".
    """
    import torch

    from simplerecon.model import load_model

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise UserError(f"--device {device}: no CUDA GPU is visible to torch; use --device cpu")
    if weights is None:
        weights = default_weights_path()
        if weights is None:
            raise UserError(
                f"no shipped weights found (no default.safetensors in {DEFAULT_WEIGHTS.parent}); pass --weights PATH "
                "(a simplerecon checkpoint or an official SimpleRecon .ckpt)"
            )
    path = Path(weights)
    if not path.exists():
        from simplerecon.model.presets import PRESET_ALIASES, PRESETS

        if str(weights) in PRESETS or str(weights) in PRESET_ALIASES:
            log.warning("--weights %s is a preset name: the model has RANDOM weights (for testing only)", weights)
            return load_model(str(weights), device=device).eval()
        raise UserError(f"{path}: weights file not found")
    try:
        model = load_model(path, device=device)
    except (UserError, ScanError):
        raise
    except Exception as e:  # wrong architecture, corrupt file, ...
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        if len(msg) > 300:
            msg = msg[:300] + " ..."
        raise UserError(f"{path}: cannot load weights ({type(e).__name__}: {msg})") from None
    model.eval()
    return model


def check_output_dir(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` and check that files can be written there (:class:`UserError` if not)."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=out)
        os.close(fd)
        os.unlink(tmp)
    except (OSError, ValueError) as e:
        raise UserError(f"{out}: output folder cannot be written ({type(e).__name__}: {e.strerror or e})") from None
    return out


def depth_file_stem(frame_id: str) -> str:
    """File name stem for a frame id (path separators replaced)."""
    return str(frame_id).replace("/", "_").replace("\\", "_")


def save_depth(
    depth_dir: Path,
    frame_id: str,
    depth_hw: np.ndarray,
    K_33: np.ndarray,
    world_T_cam: np.ndarray,
    source_ids: Sequence[str] = (),
    flip_average: bool = False,
) -> Path:
    """Write ``<frame>.png`` (uint16 mm, 0 invalid) then ``<frame>.npz`` (float metres, K, pose, sources,
    whether the depth is a flip average), atomically.

    The ``.npz`` is written last, so its presence means the frame is complete.
    """
    import io

    from simplerecon.data.formats.writers import write_depth_png

    stem = depth_file_stem(frame_id)
    d = np.asarray(depth_hw, np.float32)
    write_depth_png(depth_dir / f"{stem}.png", d, 1000.0)

    buf = io.BytesIO()
    np.savez(
        buf,
        depth=d,
        K=np.asarray(K_33, np.float64),
        world_T_cam=np.asarray(world_T_cam, np.float64),
        frame_id=np.array(str(frame_id)),
        source_ids=np.array([str(s) for s in source_ids]),
        flip_average=np.array(bool(flip_average)),
    )
    return _io.atomic_write_bytes(depth_dir / f"{stem}.npz", buf.getvalue())


def load_depth_npz(path: str | os.PathLike) -> dict[str, Any] | None:
    """Read a depth ``.npz`` written by :func:`save_depth`; None if missing or unreadable."""
    try:
        with np.load(path) as z:
            out = {
                "depth": z["depth"].astype(np.float32),
                "K": z["K"],
                "world_T_cam": z["world_T_cam"],
                "frame_id": str(z["frame_id"]),
                "source_ids": [str(s) for s in z["source_ids"]],
                "flip_average": bool(z["flip_average"]) if "flip_average" in z.files else False,
            }
    except Exception:
        return None
    if out["depth"].ndim != 2 or out["K"].shape != (3, 3) or out["world_T_cam"].shape != (4, 4):
        return None
    return out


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


def plan_tuples(scan: Scan, tuples: str | os.PathLike = "default", num_sources: int = 7):
    """Reference/source tuples to predict: a tuple type of :data:`TUPLE_CHOICES` or a tuple file.

    A tuple file may hold many scans; only lines of ``scan.name`` are used (or all lines if the
    file names a single scan). Tuples naming frames the scan does not have are skipped with a
    warning. Returns a list of :class:`~simplerecon.data.tuples.FrameTuple`.
    """
    from simplerecon.data.tuples import FrameTuple, make_tuples, read_tuples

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


class _ColorCache:
    """Colour images at the model's input size, loaded once (LRU); unreadable frames recorded."""

    def __init__(self, scan: Scan, size: tuple[int, int], capacity: int = 96):
        self.scan, self.size, self.capacity = scan, size, capacity
        self._d: OrderedDict[str, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self.bad: dict[str, str] = {}

    def get(self, frame_id: str) -> tuple[np.ndarray, np.ndarray] | None:
        if frame_id in self.bad:
            return None
        if frame_id in self._d:
            self._d.move_to_end(frame_id)
            return self._d[frame_id]
        frame = self.scan[self.scan.index_of(frame_id)]
        try:
            img, K = frame.load_color(self.size)
            item = (np.array(img), K)  # writable copy (torch.as_tensor warns on read-only arrays)
        except ScanError as e:
            self.bad[frame_id] = str(e)
            _warn(f"scan {self.scan.name}: frame {frame_id} skipped: {e}")
            return None
        self._d[frame_id] = item
        while len(self._d) > self.capacity:
            self._d.popitem(last=False)
        return item


@dataclass
class ReconstructResult:
    """What :func:`reconstruct_scan` did. Times in seconds; ``scores`` as in ``scores.json``."""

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
    scores: dict[str, Any] | None = None
    mesh_vertices: int = 0
    mesh_faces: int = 0
    depth_source: str = "model"  # "gt" when GT depth was fused in place of predictions
    flip_average: bool = False
    trunc_voxels: float = 3.0
    predictions: dict[str, dict[str, Any]] = field(default_factory=dict, repr=False)

    def skip(self, frame_id: str, reason: str) -> None:
        """Record a keyframe that was not fused."""
        self.n_skipped += 1
        self.skipped.append((frame_id, reason))

    def summary_row(self) -> dict[str, Any]:
        """One row of the summary table (also used for the many-scan table)."""
        row: dict[str, Any] = {
            "scan": self.scan,
            "frames": self.n_frames,
            "keyframes": self.n_keyframes,
            "predicted": self.n_predicted,
            "resumed": self.n_resumed,
            "skipped": self.n_skipped,
            "depth_fps": (len(self.depth_times) / sum(self.depth_times)) if sum(self.depth_times) > 0 else None,
            "fuse_ms": 1000 * float(np.mean(self.fusion_times)) if self.fusion_times else None,
            "faces": self.mesh_faces,
        }
        s = self.scores or {}
        d = s.get("depth") or {}
        m = s.get("mesh") or {}
        for k in ("abs_diff", "abs_rel", "a5", "a25"):
            if k in d:
                row[k] = d[k]
        for k in ("chamfer", "fscore"):
            if k in m:
                row[k] = m[k]
        return row

    def to_json(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("predictions", "scores")}
        d["latency"] = latency_stats(self.depth_times, self.fusion_times)
        return _jsonable(d)


def latency_stats(depth_times: Sequence[float], fusion_times: Sequence[float]) -> dict[str, Any]:
    """p50 / p95 / mean (milliseconds) of per-frame depth and fusion times (seconds)."""
    out = {}
    for name, ts in (("depth", depth_times), ("fusion", fusion_times)):
        a = np.asarray(ts, np.float64) * 1000.0
        out[name] = (
            {
                "n": int(a.size),
                "p50_ms": float(np.percentile(a, 50)),
                "p95_ms": float(np.percentile(a, 95)),
                "mean_ms": float(a.mean()),
            }
            if a.size
            else {"n": 0, "p50_ms": None, "p95_ms": None, "mean_ms": None}
        )
    return out


# --------------------------------------------------------------------------- the engine


def reconstruct_scan(
    scan: Scan,
    out_dir: str | os.PathLike,
    model,
    tuples: str | os.PathLike = "default",
    device: str = "cpu",
    fuser: str = "torch",
    voxel_size: float = 0.04,
    max_depth: float = 3.0,
    trunc_voxels: float = 3.0,
    color: bool = False,
    points: bool = False,
    video: bool = False,
    evaluate: bool = True,
    mesh_eval_points: int = 200_000,
    mesh_protocol: str = "transformerfusion",
    progress: bool = True,
    resume: bool = True,
    keep_predictions: bool = False,
    depth_source: str = "model",
    flip_average: bool = False,
) -> ReconstructResult:
    """Reconstruct one scan end to end; see the module docstring for the files written.

    Args:
        scan: the capture (``world_T_cam`` camera-to-world poses, metres).
        out_dir: output folder (created).
        model: a :class:`~simplerecon.model.DepthModel` (``model.predict`` API).
        tuples: "default" | "dense" | "offline" | "dense_offline" (chosen on the fly from the
            poses) or the path of an official tuple file.
        device: torch device of the fuser ("cpu", "cuda"); the model stays on its own device.
        fuser: TSDF backend, "torch" or "open3d".
        voxel_size: TSDF voxel edge (metres).
        max_depth: depth beyond this is not fused (metres).
        trunc_voxels: TSDF truncation distance in voxels (3, i.e. 12 cm at 4 cm voxels, as the official fusion).
        color: fuse colour and write a coloured mesh.
        points: also write ``points.ply`` from multi-view consistent point-cloud fusion.
        video: also write ``depth.mp4``.
        evaluate: write ``scores.json`` when GT depth or a GT mesh exists.
        mesh_eval_points: points sampled on the predicted mesh for the mesh metrics.
        mesh_protocol: "transformerfusion" (no visibility mask), "doubletake" (visibility volume
            built from the scan's GT depth) or "atlas" (re-fusion into the GT cameras); see
            :func:`simplerecon.evaluation.evaluate_mesh`.
        progress: show a tqdm progress bar (frames per second).
        resume: reuse depth ``.npz`` files already in ``out_dir/depth``.
        keep_predictions: keep the depth maps in memory (``result.predictions``: frame id ->
            dict of depth, K, world_T_cam) for reports.
        depth_source: "model" (predict) or "gt": fuse the scan's GT depth of the same keyframes at
            the model's output resolution instead, which scores the upper bound that fusion and the
            mesh protocol allow (nothing is written to ``out_dir/depth``).
        flip_average: predict each keyframe also mirrored left-right and keep the geometric mean of the
            two depths (``DepthModel.predict_batch``); twice the network work. Depth maps saved with the
            other setting are predicted again, not resumed.

    Returns:
        :class:`ReconstructResult` (also saved as ``summary.json``).
    """
    import torch
    from tqdm import tqdm

    from simplerecon.fusion import TSDFFuser

    t_start = time.perf_counter()
    if points:
        import simplerecon.fusion as _fusion

        if not hasattr(_fusion, "fuse_point_cloud"):
            raise UserError("--points needs simplerecon.fusion.fuse_point_cloud, which this version does not have")
    from simplerecon.evaluation.mesh import PROTOCOLS

    if mesh_protocol not in PROTOCOLS:
        raise UserError(f"unknown mesh protocol {mesh_protocol!r}; use one of {', '.join(PROTOCOLS)}")
    if depth_source not in ("model", "gt"):
        raise UserError(f"unknown depth source {depth_source!r}; use model or gt")
    if depth_source == "gt" and not scan.has_depth:
        raise ScanError(f"{scan.root}: scan {scan.name} has no GT depth to fuse (depth source gt)")
    out = check_output_dir(out_dir)
    depth_dir = out / "depth"
    depth_dir.mkdir(exist_ok=True)
    drop_bad_poses(scan)
    cfg = model.config
    size = tuple(model.image_size) if hasattr(model, "image_size") else (cfg.image_width, cfg.image_height)
    plan = plan_tuples(scan, tuples, num_sources=cfg.num_sources)
    if not plan:
        raise ScanError(
            f"{scan.root}: scan {scan.name} gives no keyframe with source frames "
            f"({len(scan)} frames; is the camera moving?)"
        )
    try:
        fus = TSDFFuser(
            voxel_size=voxel_size, max_depth=max_depth, backend=fuser, device=device, trunc_voxels=trunc_voxels
        )
    except ValueError as e:
        raise UserError(str(e)) from None

    images = _ColorCache(scan, size)
    res = ReconstructResult(
        scan.name,
        out,
        len(scan),
        len(plan),
        depth_source=depth_source,
        flip_average=flip_average,
        trunc_voxels=trunc_voxels,
    )
    res.skipped = [(fid, reason) for fid, reason in scan.dropped]
    predictions: dict[str, dict[str, Any]] = {}
    video_frames: list[np.ndarray] = []
    depth_scores: dict[str, dict[str, float]] = {}
    has_gt_depth = evaluate and scan.has_depth
    if has_gt_depth:
        from simplerecon.evaluation import depth_metrics

    bar = tqdm(plan, desc=f"{scan.name}", unit="frame", disable=not progress, dynamic_ncols=True, leave=True)
    for tup in bar:
        ref_id = tup.ref
        frame = scan[scan.index_of(ref_id)]
        stem = depth_file_stem(ref_id)
        rec = load_depth_npz(depth_dir / f"{stem}.npz") if resume and depth_source == "model" else None
        if rec is not None and rec["flip_average"] != flip_average:
            rec = None  # made with the other --flip-average setting: predict again
        if depth_source == "gt":
            try:
                gt_depth, gt_K = frame.load_depth(size=(size[0] // 2, size[1] // 2))  # the network's output size
            except ScanError as e:
                _warn(f"scan {scan.name}: frame {ref_id}: GT depth unreadable, not fused: {e}")
                res.skip(ref_id, f"GT depth unreadable: {e}")
                continue
            rec = {"depth": gt_depth, "K": gt_K.astype(np.float64), "world_T_cam": frame.world_T_cam}
            res.n_predicted += 1
        elif rec is not None:
            res.n_resumed += 1
        else:
            ref = images.get(ref_id)
            srcs = [(s, images.get(s)) for s in tup.sources]
            srcs = [(s, v) for s, v in srcs if v is not None]
            if ref is None or not srcs:
                res.skip(ref_id, images.bad.get(ref_id, "no readable source frame"))
                continue
            src_frames = [scan[scan.index_of(s)] for s, _ in srcs]
            t0 = time.perf_counter()
            with torch.inference_mode():
                pred = model.predict(
                    ref[0],
                    ref[1],
                    frame.world_T_cam,
                    [v[0] for _, v in srcs],
                    np.stack([v[1] for _, v in srcs]),
                    np.stack([f.world_T_cam for f in src_frames]),
                    flip_average=flip_average,
                )
            depth = pred.depth.float().cpu().numpy()
            K_d = pred.K.cpu().numpy().astype(np.float64)
            res.depth_times.append(time.perf_counter() - t0)
            depth = np.where(np.isfinite(depth) & (depth > 0), depth, np.nan).astype(np.float32)
            save_depth(depth_dir, ref_id, depth, K_d, frame.world_T_cam, [s for s, _ in srcs], flip_average)
            rec = {"depth": depth, "K": K_d, "world_T_cam": frame.world_T_cam}
            res.n_predicted += 1
        # Fusion (also for resumed frames).
        col = None
        if color:
            c = images.get(ref_id)
            if c is not None:
                h, w = rec["depth"].shape
                col = c[0] if c[0].shape[:2] == (h, w) else np.asarray(Image.fromarray(c[0]).resize((w, h)))
        t0 = time.perf_counter()
        fus.integrate(rec["depth"], rec["K"], rec["world_T_cam"], col)
        res.fusion_times.append(time.perf_counter() - t0)
        if has_gt_depth:
            try:
                gt, _ = frame.load_depth(in_color=True)  # pixel for pixel with the prediction
                depth_scores[ref_id] = depth_metrics(rec["depth"], gt)
            except ScanError as e:
                _warn(f"scan {scan.name}: frame {ref_id}: GT depth unreadable, not scored: {e}")
        if video:
            from simplerecon.viz import depth_to_rgb

            video_frames.append(depth_to_rgb(rec["depth"], 0.0, DEPTH_VMAX))
        if keep_predictions or points:
            if col is not None:
                rec = dict(rec, color=col)
            predictions[ref_id] = rec
        if progress and res.depth_times:
            bar.set_postfix(depth_fps=f"{len(res.depth_times) / sum(res.depth_times):.2f}")
    bar.close()

    if res.n_predicted + res.n_resumed == 0:
        raise ScanError(f"{scan.root}: no frame of scan {scan.name} could be processed (see warnings)")

    mesh = fus.extract_mesh(single_walled=True)
    res.mesh_vertices, res.mesh_faces = len(mesh.vertices), len(mesh.faces)
    from simplerecon.fusion.meshing import save_mesh_ply

    res.mesh_path = save_mesh_ply(mesh, out / "mesh.ply")
    if points:
        res.points_path = _write_points(predictions, out / "points.ply", max_depth)
    if video and video_frames:
        from simplerecon.viz import write_video

        res.video_path = write_video(video_frames, out / "depth.mp4", fps=10)

    if evaluate and (depth_scores or scan.gt_mesh_path is not None):
        res.scores = _scores(scan, mesh, depth_scores, mesh_eval_points, mesh_protocol)
        atomic_write_json(out / "scores.json", res.scores)
    res.total_time = time.perf_counter() - t_start
    atomic_write_json(out / "summary.json", res.to_json())
    if keep_predictions:
        res.predictions = predictions
    return res


def _write_points(predictions: dict[str, dict[str, Any]], path: Path, max_depth: float) -> Path:
    """Multi-view consistent point cloud of the predicted depth maps (:func:`simplerecon.fusion.fuse_point_cloud`)."""
    from simplerecon.fusion import fuse_point_cloud, save_point_cloud_ply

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
    scan: Scan, mesh, depth_scores: dict[str, dict[str, float]], n_points: int, protocol: str = "transformerfusion"
) -> dict[str, Any]:
    from simplerecon.evaluation import average_frames

    scores: dict[str, Any] = {"scan": scan.name, "depth": None, "mesh": None}
    if depth_scores:
        scores["depth"] = average_frames(depth_scores.values())
        scores["depth_per_frame"] = depth_scores
    if scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file():
        from simplerecon.evaluation import evaluate_mesh

        scores["mesh_protocol"] = protocol
        try:
            scores["mesh"] = evaluate_mesh(
                mesh,
                scan.gt_mesh_path,
                protocol=protocol,
                scan=None if protocol == "transformerfusion" else scan,
                n_points=n_points,
            )
        except ScanError as e:
            _warn(f"scan {scan.name}: mesh not scored: {e}")
    return scores
