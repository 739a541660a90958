"""``report.html`` of a reconstruction: summary, interactive mesh viewer, depth strips, metrics, latency.

One self-contained file (no network, works from ``file://``): the WebGL viewer
(:mod:`simplerecon.viz.viewer`) shows the predicted mesh with its vertex colours, the GT mesh when
the scan has one, the camera path and the keyframes as frustums; meshes over the display budget
are decimated for the page (the files keep every face, and the page says so). Below it: one strip
per shown keyframe (input, predicted depth, GT depth, |error|, normals), the metrics, per-keyframe
latency plots (inline SVG) and the files written. ``reconstruct`` and ``demo`` both write it.
"""

from __future__ import annotations

import html
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from simplerecon.core.errors import ScanError
from simplerecon.core.image import resize_nearest
from simplerecon.core.mesh import load_mesh
from simplerecon.data.scan import Scan
from simplerecon.evaluation.mesh import MESH_METRIC_KEYS
from simplerecon.pipeline.engine import latency_summary
from simplerecon.pipeline.outputs import depth_file_stem, load_depth_npz
from simplerecon.viz import (
    DISPLAY_MAX_FACES,
    HtmlReport,
    decimate_for_display,
    depth_normals_rgb,
    depth_to_rgb,
    error_to_rgb,
    frustum_lines,
    line_plot_svg,
)

log = logging.getLogger(__name__)

__all__ = ["DEPTH_VMAX", "pick_shown", "scan_up", "write_report"]

#: Fixed colour scale of the depth strips (metres) and of the error strips.
DEPTH_VMAX = 5.0
ERROR_VMAX = 0.2
#: Display width of one strip image (pixels).
STRIP_WIDTH = 160


def pick_shown(ids: Sequence[str], k: int = 4) -> list[str]:
    """``k`` ids spread evenly over ``ids`` (first and last included)."""
    n = len(ids)
    if not n:
        return []
    idx = sorted(set(np.linspace(0, n - 1, min(k, n)).round().astype(int).tolist()))
    return [ids[i] for i in idx]


def scan_up(poses: np.ndarray) -> np.ndarray:
    """The world's up direction from camera poses: the mean of the cameras' up (OpenCV -y) axes,
    snapped to the nearest world axis (exact for z-up and y-up captures)."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    if not len(poses):
        return np.array([0.0, 0.0, 1.0])
    u = -poses[:, :3, 1].mean(0)
    axis = int(np.argmax(np.abs(u)))
    out = np.zeros(3)
    out[axis] = np.sign(u[axis]) or 1.0
    return out


def _rel(path: Path | None, base: Path) -> str | None:
    if path is None:
        return None
    try:
        return os.path.relpath(Path(path).resolve(), base.resolve()).replace(os.sep, "/")
    except ValueError:  # another drive (Windows)
        return Path(path).resolve().as_uri()


def write_report(
    scan: Scan,
    res: Any,
    out_path: str | os.PathLike,
    title: str | None = None,
    n_show: int = 4,
    extra_text: str | None = None,
    predictions: dict[str, dict[str, Any]] | None = None,
    mesh: trimesh.Trimesh | None = None,
    max_faces: int = DISPLAY_MAX_FACES,
    settings: dict[str, Any] | None = None,
) -> Path:
    """Write the report of a reconstruction of ``scan`` (``res``: a ``ReconstructResult``).

    ``predictions``: depth records (``depth``, ``K``, ``world_T_cam``) of the keyframes to show; default
    ``res.predictions``, else the depth ``.npz`` files under ``res.out_dir/depth`` of ``n_show``
    keyframes. ``mesh``: the fused mesh (default: read ``res.mesh_path``). ``max_faces``: the viewer's
    face budget per mesh. ``settings``: a table of the settings used.
    """
    out_path = Path(out_path)
    rep = HtmlReport(title or f"SimpleRecon: {scan.name}")
    preds = _shown_predictions(res, predictions, n_show)
    _summary_section(rep, scan, res, out_path.parent, extra_text)
    _viewer_section(rep, scan, res, mesh, preds, max_faces)
    _strips_section(rep, scan, preds)
    _metrics_section(rep, res.scores or {})
    _adaptation_section(rep, getattr(res, "adaptation", None))
    _latency_section(rep, res)
    if settings:
        rep.heading("Settings")
        rep.table([{"setting": k, "value": v} for k, v in settings.items()], ["setting", "value"])
    return rep.write(out_path)


def _shown_predictions(res: Any, predictions, n_show: int) -> dict[str, dict[str, Any]]:
    preds = predictions if predictions is not None else (getattr(res, "predictions", None) or {})
    if preds:
        return {fid: preds[fid] for fid in pick_shown(list(preds), n_show)}
    out: dict[str, dict[str, Any]] = {}
    ids = list(getattr(res, "keyframes", None) or [])
    for fid in pick_shown(ids, n_show):
        rec = load_depth_npz(Path(res.out_dir) / "depth" / f"{depth_file_stem(fid)}.npz")
        if rec is not None:
            out[fid] = rec
    return out


def _summary_section(rep: HtmlReport, scan: Scan, res: Any, base: Path, extra_text: str | None) -> None:
    centres = np.asarray([f.world_T_cam[:3, 3] for f in scan.frames]).reshape(-1, 3)
    path_m = float(np.linalg.norm(np.diff(centres, axis=0), axis=1).sum()) if len(centres) > 1 else 0.0
    ext = (centres.max(0) - centres.min(0)) if len(centres) else np.zeros(3)
    rows: list[tuple[str, Any]] = [
        ("scan", scan.name),
        ("format", scan.format),
        ("frames", f"{len(scan)} ({len(scan.dropped)} dropped)" if scan.dropped else len(scan)),
        (
            "keyframes",
            f"{res.n_keyframes}: {res.n_predicted} predicted, {res.n_resumed} reused, {res.n_skipped} skipped",
        ),
        ("depth source", "ground-truth depth" if res.depth_source == "gt" else "network prediction"),
        ("camera path", f"{path_m:.2f} m, extent {ext[0]:.2f} x {ext[1]:.2f} x {ext[2]:.2f} m"),
        ("mesh", f"{res.mesh_vertices:,} vertices, {res.mesh_faces:,} faces"),
        ("GT mesh", "yes" if scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file() else "no"),
        ("GT depth", "yes" if scan.has_depth else "no"),
        ("total time", f"{res.total_time:.1f} s"),
    ]
    rep.heading("Summary")
    rep.raw(
        '<table class="summary">' + "".join(f"<tr><td>{k}</td><td>{_esc(v)}</td></tr>" for k, v in rows) + "</table>"
    )
    if extra_text:
        rep.text(extra_text)
    files = [("mesh.ply", res.mesh_path), ("mesh.glb", getattr(res, "glb_path", None))]
    files += [("mesh.obj", getattr(res, "obj_path", None)), ("points.ply", res.points_path)]
    files += [("depth video", res.video_path), ("recording.rrd", getattr(res, "rerun_path", None))]
    links = [(name, _rel(p, base)) for name, p in files if p is not None]
    if links:
        rep.raw("<p>Files: " + " &middot; ".join(f'<a href="{_esc(h)}">{_esc(n)}</a>' for n, h in links) + "</p>")


def _esc(v: Any) -> str:
    return html.escape(str(v))


def _viewer_section(rep, scan: Scan, res: Any, mesh, preds: dict, max_faces: int) -> None:
    rep.heading("3D viewer")
    if mesh is None and res.mesh_path is not None:
        mesh = load_mesh(res.mesh_path, missing_ok=True)
    meshes = []
    if mesh is not None and len(mesh.faces):
        meshes.append(decimate_for_display(mesh, max_faces, "prediction"))
    else:
        rep.text("The fused mesh is empty.")
    gt = _gt_mesh(scan)
    if gt is not None:
        meshes.append(decimate_for_display(gt, max_faces, "ground truth"))
    poses = np.asarray([f.world_T_cam for f in scan.frames]).reshape(-1, 4, 4)
    kf_ids = list(getattr(res, "keyframes", None) or preds)
    kf_poses = [scan[scan.index_of(fid)].world_T_cam for fid in kf_ids if fid in set(scan.frame_ids)]
    frustums = None
    if kf_poses and scan.frames:
        f0 = scan.frames[0]
        extent = float(np.linalg.norm(np.ptp(poses[:, :3, 3], axis=0))) if len(poses) > 1 else 1.0
        frustums = frustum_lines(kf_poses, f0.K, f0.K_size, float(np.clip(0.08 * extent, 0.05, 0.3)))
    rep.viewer(meshes, poses[:, :3, 3], frustums, scan_up(poses))


def _gt_mesh(scan: Scan) -> trimesh.Trimesh | None:
    if scan.gt_mesh_path is None or not Path(scan.gt_mesh_path).is_file():
        return None
    try:
        gt = load_mesh(scan.gt_mesh_path, what="GT mesh")
    except ScanError as e:
        log.warning("GT mesh not shown: %s", e)
        return None
    return gt if isinstance(gt, trimesh.Trimesh) and len(gt.faces) else None


def _strips_section(rep: HtmlReport, scan: Scan, preds: dict[str, dict[str, Any]]) -> None:
    """One row per shown keyframe: input, predicted depth, GT depth, |error|, normals."""
    rep.heading(
        f"Keyframes: input, predicted depth, GT depth, |error|, normals (0-{DEPTH_VMAX:g} m, 0-{ERROR_VMAX:g} m)"
    )
    if not preds:
        rep.text("No depth map to show.")
    for fid, rec in preds.items():
        frame = scan[scan.index_of(fid)]
        w, h = frame.K_size
        disp = (STRIP_WIDTH, max(16, round(STRIP_WIDTH * h / w)))
        pred = resize_nearest(rec["depth"], disp)  # nearest upsampling, for display only
        row = [(f"{fid}: input", frame.load_color(disp)[0]), (f"{fid}: predicted", depth_to_rgb(pred, 0.0, DEPTH_VMAX))]
        if frame.depth_path is not None:
            try:
                gt, _ = frame.load_depth(size=disp, in_color=True)
                row.append((f"{fid}: ground truth", depth_to_rgb(gt, 0.0, DEPTH_VMAX)))
                row.append((f"{fid}: |error|", error_to_rgb(pred, gt, vmax=ERROR_VMAX)))
            except ScanError as e:  # GT unreadable: show the prediction only
                log.warning("frame %s: GT depth not shown: %s", fid, e)
        row.append((f"{fid}: normals", resize_nearest(depth_normals_rgb(rec["depth"], rec["K"]), disp)))
        rep.images(row, strip=True)


def _metrics_section(rep: HtmlReport, scores: dict[str, Any]) -> None:
    rep.heading("Metrics")
    if scores.get("depth"):
        rep.text("Depth (SimpleRecon protocol, frame average; abs_diff and rmse in metres, a5..a3 in %):")
        rep.table([dict(scores["depth"])])
    if scores.get("mesh"):
        proto = scores.get("mesh_protocol", "transformerfusion")
        rep.text(f"Mesh ({proto} protocol; acc, comp, chamfer in metres):")
        rep.table([{k: scores["mesh"][k] for k in MESH_METRIC_KEYS if k in scores["mesh"]}])
        for key in ("pred_points", "gt_points"):
            if scores["mesh"].get(key):
                rep.text(f"{key.replace('_', ' ')}: {scores['mesh'][key]}")
        rep.text(_gt_used(scores["mesh"]))
    if not scores.get("depth") and not scores.get("mesh"):
        rep.text("No ground truth (or --no-eval): no scores.")


def _gt_used(mesh_scores: dict[str, Any]) -> str:
    """Which GT the mesh scores used: the full GT mesh, or the part the cameras saw (``--cull-gt``)."""
    if not mesh_scores.get("gt_culled"):
        return "GT: full GT mesh."
    frac = mesh_scores.get("gt_kept_fraction")
    kept = f" ({100 * frac:.0f} % of the GT surface kept)" if frac is not None else ""
    return f"GT: GT mesh culled to the cameras' view{kept}, for completion and recall."


def _adaptation_section(rep: HtmlReport, adaptation: dict[str, Any] | None) -> None:
    """Self-supervised adaptation (``--adapt``): what was trained, how long, and the loss it lowered."""
    if not adaptation:
        return
    rep.heading("Self-supervised adaptation")
    c = adaptation["config"]
    rep.text(
        f"A copy of the network was fine-tuned on this scan's own frames and poses (no depth read): "
        f"{adaptation['steps']} steps of {c['batch']} keyframes, parts {', '.join(c['parts'])}, lr {c['lr']:g}, "
        f"{adaptation['keyframes']} keyframes; {adaptation['seconds']:.1f} s "
        f"({adaptation['setup_seconds']:.1f} s of it loading frames and computing cost volumes). bf16: {adaptation['bf16']}."
    )
    rows = [{"loss on probe keyframes": "before", "value": adaptation["loss_before"]}]
    rows.append({"loss on probe keyframes": "after", "value": adaptation["loss_after"]})
    rep.table(rows, ["loss on probe keyframes", "value"])
    hist = adaptation.get("history") or []
    if hist:
        k = max(1, len(hist) // 50)
        smooth = [float(np.mean(hist[i : i + k])) for i in range(0, len(hist), k)]
        title = f"self-supervised loss (mean of {k} steps per point)"
        rep.raw(line_plot_svg({"training loss": smooth}, title, xlabel=f"step / {k}", ylabel="loss"))


def _latency_section(rep: HtmlReport, res: Any) -> None:
    rep.heading("Per-keyframe latency")
    series = {"depth": [1000 * t for t in res.depth_times], "fusion": [1000 * t for t in res.fusion_times]}
    rows = [{"stage": k, **latency_summary(v)} for k, v in series.items()]
    rep.table(
        [{k: ("–" if v is None else v) for k, v in r.items()} for r in rows],
        ["stage", "n", "p50_ms", "p95_ms", "mean_ms"],
    )
    if not series["depth"]:
        rep.text("No depth time: every depth map was reused from an earlier run (or fused from GT depth).")
    if any(series.values()):
        rep.raw(line_plot_svg({k: v for k, v in series.items() if v}, "depth and fusion time per keyframe"))
