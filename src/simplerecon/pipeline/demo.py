"""The built-in demo: a synthetic room -> shipped model -> depth, mesh, scores -> ``report.html``.

The synthetic scan (:func:`simplerecon.data.synthetic.generate_scan`) is rendered once and
cached (``$SIMPLERECON_CACHE``, else ``~/.cache/simplerecon``, else ``<out>/cache`` when the home
cache cannot be written). The reconstruction is a :class:`~simplerecon.pipeline.reconstruct.Reconstructor` run
into ``<out>/recon``; the report embeds its pictures (self-contained HTML).
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.image import resize_nearest
from simplerecon.core.mesh import load_mesh
from simplerecon.data.formats import detect_format, load_scan
from simplerecon.data.scan import Scan
from simplerecon.data.synthetic import generate_scan
from simplerecon.evaluation.mesh import MESH_METRIC_KEYS
from simplerecon.fusion.config import FusionConfig
from simplerecon.pipeline.config import DemoConfig, ReconstructConfig
from simplerecon.pipeline.outputs import output_folder
from simplerecon.pipeline.reconstruct import DEPTH_VMAX, Reconstructor, ReconstructResult, latency_stats
from simplerecon.pipeline.weights import load_pipeline_model
from simplerecon.viz import (
    HtmlReport,
    depth_normals_rgb,
    depth_to_rgb,
    error_to_rgb,
    orbit_cameras,
    render_mesh_views,
)

log = logging.getLogger(__name__)

__all__ = ["DEMO_SEED", "cache_root", "demo_scan", "run_demo", "write_report"]

_DEFAULTS = DemoConfig()
DEMO_SEED = _DEFAULTS.seed
DEMO_FRAMES = _DEFAULTS.frames
DEMO_SIZE = _DEFAULTS.size  # rendered colour/depth resolution (width, height)
DEMO_MAX_DEPTH = _DEFAULTS.max_depth  # fusion depth cut, metres (see DemoConfig)
DEMO_MESH_EVAL_POINTS = _DEFAULTS.mesh_eval_points


def cache_root(out_dir: Path | None = None) -> Path:
    """Writable cache folder for demo data (see module docstring)."""
    cands = []
    if os.environ.get("SIMPLERECON_CACHE"):
        cands.append(Path(os.environ["SIMPLERECON_CACHE"]))
    cands.append(Path.home() / ".cache" / "simplerecon")
    if out_dir is not None:
        cands.append(Path(out_dir) / "cache")
    for c in cands:
        try:
            c.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=c)
            os.close(fd)
            os.unlink(tmp)
            return c
        except OSError:
            continue
    raise UserError(f"no writable cache folder for the demo data (tried {', '.join(map(str, cands))})")


def demo_scan(
    n_frames: int = DEMO_FRAMES, size: tuple[int, int] = DEMO_SIZE, seed: int = DEMO_SEED, cache: Path | None = None
) -> Path:
    """Folder of the cached synthetic demo scan, rendering it first if needed (atomically)."""
    cache = cache or cache_root()
    # "-gt2": scans whose GT mesh is the observed part (older caches hold the whole room)
    key = f"demo_seed{seed}_n{n_frames}_{size[0]}x{size[1]}-gt2"
    final = cache / key
    if final.is_dir():
        found = [p for p in final.iterdir() if p.is_dir() and detect_format(p)]
        if found:
            return found[0]
        shutil.rmtree(final, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=cache))
    try:
        log.info("rendering the synthetic demo scan (%d frames, %dx%d) into %s", n_frames, size[0], size[1], final)
        scene = Path(generate_scan(tmp, seed=seed, n_frames=n_frames, width=size[0], height=size[1]))
        rel = scene.relative_to(tmp)
        try:
            os.replace(tmp, final)
        except OSError:  # another process finished first
            shutil.rmtree(tmp, ignore_errors=True)
        return final / rel
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _pick(n: int, k: int) -> list[int]:
    return sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist())) if n else []


def write_report(
    scan: Scan,
    res: ReconstructResult,
    out_path: Path,
    title: str = "SimpleRecon demo",
    n_show: int = 4,
    extra_text: str | None = None,
) -> Path:
    """Write the HTML report of a reconstruction (``res`` from a run with ``keep_predictions=True``)."""
    rep = HtmlReport(title)
    rep.text(
        f"Scan {scan.name}: {len(scan)} frames, {res.n_keyframes} keyframes "
        f"({res.n_predicted} predicted, {res.n_resumed} reused, {res.n_skipped} skipped). "
        f"Total time {res.total_time:.1f} s."
    )
    if extra_text:
        rep.text(extra_text)
    ids = list(res.predictions)
    show = [ids[i] for i in _pick(len(ids), n_show)]
    rep.heading("Input frames (keyframes)")
    rep.images([(f"frame {fid}", scan[scan.index_of(fid)].load_color()[0]) for fid in show], width=320)
    _depth_section(rep, scan, res.predictions, show)
    _mesh_section(rep, scan, res)
    _metrics_section(rep, res.scores or {})
    _latency_section(rep, res)
    return rep.write(out_path)


def _display_size(scan: Scan, show: list[str]) -> tuple[int, int]:
    if not show:
        return (320, 240)
    w, h = scan[scan.index_of(show[0])].K_size
    return (320, max(32, round(320 * h / w)))


def _depth_section(rep: HtmlReport, scan: Scan, preds: dict[str, dict[str, Any]], show: list[str]) -> None:
    """Predicted, GT and error depth per shown keyframe, then normals."""
    rep.heading(f"Depth: predicted, ground truth, |error| (fixed scales 0-{DEPTH_VMAX:g} m, 0-0.2 m)")
    disp = _display_size(scan, show)
    for fid in show:
        pred = resize_nearest(preds[fid]["depth"], disp)  # nearest upsampling for display only
        row = [(f"{fid}: predicted", depth_to_rgb(pred, 0.0, DEPTH_VMAX))]
        frame = scan[scan.index_of(fid)]
        if frame.depth_path is not None:
            try:
                gt, _ = frame.load_depth(size=disp, in_color=True)
                row.append((f"{fid}: ground truth", depth_to_rgb(gt, 0.0, DEPTH_VMAX)))
                row.append((f"{fid}: |error|", error_to_rgb(pred, gt, vmax=0.2)))
            except ScanError as e:  # GT unreadable: show the prediction only
                log.warning("frame %s: GT depth not shown: %s", fid, e)
        rep.images(row)
    rep.heading("Normals (from predicted depth, camera frame)")
    rep.images(
        [
            (f"{fid}: normals", resize_nearest(depth_normals_rgb(preds[fid]["depth"], preds[fid]["K"]), disp))
            for fid in show
        ]
    )


def _mesh_section(rep: HtmlReport, scan: Scan, res: ReconstructResult) -> None:
    """Renders of the predicted and GT meshes from the same orbit cameras."""
    rep.heading("Mesh renders (same cameras for prediction and ground truth)")
    centre = np.mean([f.world_T_cam[:3, 3] for f in scan.frames], axis=0)
    mesh = load_mesh(res.mesh_path)
    gt_mesh = None
    if scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file():
        gt_mesh = load_mesh(scan.gt_mesh_path)
        if not (isinstance(gt_mesh, trimesh.Trimesh) and len(gt_mesh.faces)):
            gt_mesh = None
    ref = gt_mesh if gt_mesh is not None else (mesh if len(mesh.faces) else None)
    if ref is None:
        rep.text("The fused mesh is empty.")
        return
    cams = orbit_cameras(ref.vertices, 3, (320, 240), elevation_deg=55)
    for label, m in (("prediction", mesh), ("ground truth", gt_mesh)):
        if m is not None and len(m.faces):
            views = render_mesh_views(m, cameras=cams, inside_point=centre)
            rep.images([(f"{label}, view {i + 1}", im) for i, im in enumerate(views)])
        elif m is not None:
            rep.text(f"The {label} mesh is empty.")


def _metrics_section(rep: HtmlReport, scores: dict[str, Any]) -> None:
    rep.heading("Metrics")
    if scores.get("depth"):
        rep.text("Depth (SimpleRecon protocol, frame average; abs_diff and rmse in metres, a5..a3 in %):")
        rep.table([dict(scores["depth"])])
    if scores.get("mesh"):
        rep.text("Mesh (TransformerFusion protocol; acc, comp, chamfer in metres, 5 cm threshold):")
        rep.table([{k: scores["mesh"][k] for k in MESH_METRIC_KEYS if k in scores["mesh"]}])
        for key in ("pred_points", "gt_points"):
            if scores["mesh"].get(key):
                rep.text(f"{key.replace('_', ' ')}: {scores['mesh'][key]}")
    if not scores:
        rep.text("No ground truth: no scores.")


def _latency_section(rep: HtmlReport, res: ReconstructResult) -> None:
    rep.heading("Per-frame latency")
    lat = latency_stats(res.depth_times, res.fusion_times)
    rep.table([{"stage": k, **v} for k, v in lat.items()], ["stage", "n", "p50_ms", "p95_ms", "mean_ms"])
    if res.depth_times:
        rows = [{"keyframe": i, "depth_ms": 1000 * t} for i, t in enumerate(res.depth_times)]
        for r, ft in zip(rows, res.fusion_times):
            r["fusion_ms"] = 1000 * ft
        rep.table(rows)


def run_demo(
    out_dir: str | os.PathLike = "outputs/demo",
    n_frames: int = DEMO_FRAMES,
    weights: str | os.PathLike | None = None,
    size: tuple[int, int] = DEMO_SIZE,
    device: str = "cpu",
    mesh_eval_points: int = DEMO_MESH_EVAL_POINTS,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the demo; returns ``{"report": Path, "result": ReconstructResult, "scan": Path, "time": s}``."""
    t0 = time.perf_counter()
    if n_frames < 3:
        raise UserError(f"--frames must be >= 3, got {n_frames}")
    with output_folder(out_dir) as out:
        model = load_pipeline_model(weights, device)
        scan_dir = demo_scan(n_frames, size, cache=cache_root(out))
        scan = load_scan(scan_dir)
        config = ReconstructConfig(
            fusion=FusionConfig(max_depth=DEMO_MAX_DEPTH),
            device=device,
            keep_predictions=True,
            mesh_eval_points=mesh_eval_points,
            progress=progress,
        )
        res = Reconstructor(model, config).run(scan, out / "recon")
        report = write_report(
            scan,
            res,
            out / "report.html",
            extra_text=f"Model: {getattr(model.config, 'name', '?')} at "
            f"{model.image_size[0]}x{model.image_size[1]}; weights: "
            f"{weights or 'shipped default'}.",
        )
    return {"report": report, "result": res, "scan": scan_dir, "time": time.perf_counter() - t0}
