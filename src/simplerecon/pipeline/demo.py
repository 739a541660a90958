"""The built-in demo: a synthetic room -> shipped model -> depth, mesh, scores -> ``report.html``.

The synthetic scan (:func:`simplerecon.data.synthetic.generate_scan`) is rendered once and
cached (``$SIMPLERECON_CACHE``, else ``~/.cache/simplerecon``, else ``<out>/cache`` when the home
cache cannot be written). The reconstruction is :func:`~simplerecon.pipeline.reconstruct.reconstruct_scan`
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

from simplerecon.core.errors import UserError

log = logging.getLogger(__name__)

__all__ = ["DEMO_SEED", "cache_root", "demo_scan", "run_demo", "write_report"]

DEMO_SEED = 0
DEMO_FRAMES = 60
DEMO_SIZE = (320, 240)  # rendered colour/depth resolution (width, height)
DEMO_MAX_DEPTH = 5.0  # fusion depth cut, metres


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
    from simplerecon.data.formats import detect_format
    from simplerecon.data.synthetic import generate_scan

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
    scan, res, out_path: Path, title: str = "SimpleRecon demo", n_show: int = 4, extra_text: str | None = None
) -> Path:
    """Write the HTML report of a reconstruction (``res`` from ``reconstruct_scan(keep_predictions=True)``)."""
    import trimesh

    from simplerecon.core.mesh import load_mesh
    from simplerecon.data.scan import resize_nearest
    from simplerecon.pipeline.reconstruct import DEPTH_VMAX, latency_stats
    from simplerecon.viz import (
        HtmlReport,
        depth_normals_rgb,
        depth_to_rgb,
        error_to_rgb,
        orbit_cameras,
        render_mesh_views,
    )

    rep = HtmlReport(title)
    rep.text(
        f"Scan {scan.name}: {len(scan)} frames, {res.n_keyframes} keyframes "
        f"({res.n_predicted} predicted, {res.n_resumed} reused, {res.n_skipped} skipped). "
        f"Total time {res.total_time:.1f} s."
    )
    if extra_text:
        rep.text(extra_text)
    preds = res.predictions
    ids = list(preds)
    show = [ids[i] for i in _pick(len(ids), n_show)]
    # Inputs.
    rep.heading("Input frames (keyframes)")
    items = []
    for fid in show:
        img, _ = scan[scan.index_of(fid)].load_color()
        items.append((f"frame {fid}", img))
    rep.images(items, width=320)
    # Depth.
    rep.heading(f"Depth: predicted, ground truth, |error| (fixed scales 0-{DEPTH_VMAX:g} m, 0-0.2 m)")
    fr0 = scan[scan.index_of(show[0])] if show else None
    disp = (320, max(32, round(320 * fr0.K_size[1] / fr0.K_size[0]))) if fr0 is not None else (320, 240)
    for fid in show:
        rec = preds[fid]
        pred = resize_nearest(rec["depth"], disp)  # nearest upsampling for display only
        row = [(f"{fid}: predicted", depth_to_rgb(pred, 0.0, DEPTH_VMAX))]
        frame = scan[scan.index_of(fid)]
        if frame.depth_path is not None:
            try:
                gt, _ = frame.load_depth(size=disp, in_color=True)
                row.append((f"{fid}: ground truth", depth_to_rgb(gt, 0.0, DEPTH_VMAX)))
                row.append((f"{fid}: |error|", error_to_rgb(pred, gt, vmax=0.2)))
            except Exception as e:  # GT unreadable: show the prediction only
                log.warning("frame %s: GT depth not shown: %s", fid, e)
        rep.images(row)
    rep.heading("Normals (from predicted depth, camera frame)")
    rep.images(
        [
            (f"{fid}: normals", resize_nearest(depth_normals_rgb(preds[fid]["depth"], preds[fid]["K"]), disp))
            for fid in show
        ]
    )
    # Meshes.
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
    else:
        cams = orbit_cameras(ref.vertices, 3, (320, 240), elevation_deg=55)
        for label, m in (("prediction", mesh), ("ground truth", gt_mesh)):
            if m is not None and len(m.faces):
                rep.images(
                    [
                        (f"{label}, view {i + 1}", im)
                        for i, im in enumerate(render_mesh_views(m, cameras=cams, inside_point=centre))
                    ]
                )
            elif m is not None:
                rep.text(f"The {label} mesh is empty.")
    # Metrics.
    rep.heading("Metrics")
    s = res.scores or {}
    if s.get("depth"):
        d = s["depth"]
        rep.text("Depth (SimpleRecon protocol, frame average; abs_diff and rmse in metres, a5..a3 in %):")
        rep.table([{k: d[k] for k in d}])
    if s.get("mesh"):
        m = s["mesh"]
        rep.text("Mesh (TransformerFusion protocol; acc, comp, chamfer in metres, 5 cm threshold):")
        rep.table([{k: m[k] for k in m}])
    if not s:
        rep.text("No ground truth: no scores.")
    # Latency.
    rep.heading("Per-frame latency")
    lat = latency_stats(res.depth_times, res.fusion_times)
    rep.table([{"stage": k, **v} for k, v in lat.items()], ["stage", "n", "p50_ms", "p95_ms", "mean_ms"])
    if res.depth_times:
        rows = [{"keyframe": i, "depth_ms": 1000 * t} for i, t in enumerate(res.depth_times)]
        for r, ft in zip(rows, res.fusion_times):
            r["fusion_ms"] = 1000 * ft
        rep.table(rows)
    return rep.write(out_path)


def run_demo(
    out_dir: str | os.PathLike = "outputs/demo",
    n_frames: int = DEMO_FRAMES,
    weights: str | os.PathLike | None = None,
    size: tuple[int, int] = DEMO_SIZE,
    device: str = "cpu",
    mesh_eval_points: int = 100_000,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the demo; returns ``{"report": Path, "result": ReconstructResult, "scan": Path}``."""
    from simplerecon.data.formats import load_scan
    from simplerecon.pipeline.reconstruct import check_output_dir, load_pipeline_model, reconstruct_scan

    t0 = time.perf_counter()
    out = check_output_dir(out_dir)
    if n_frames < 3:
        raise UserError(f"--frames must be >= 3, got {n_frames}")
    model = load_pipeline_model(weights, device)
    scan_dir = demo_scan(n_frames, size, cache=cache_root(out))
    scan = load_scan(scan_dir)
    # Fused up to the model's 5 m range, not ScanNet's 3 m: the synthetic rooms are 3-8 m wide, and
    # far walls cut at 3 m cost more mesh F-score than their less accurate depth (docs/training.md).
    res = reconstruct_scan(
        scan,
        out / "recon",
        model,
        device=device,
        keep_predictions=True,
        mesh_eval_points=mesh_eval_points,
        progress=progress,
        video=False,
        max_depth=DEMO_MAX_DEPTH,
    )
    report = write_report(
        scan,
        res,
        out / "report.html",
        extra_text=f"Model: {getattr(model.config, 'name', '?')} at "
        f"{model.image_size[0]}x{model.image_size[1]}; weights: "
        f"{weights or 'shipped default'}.",
    )
    return {"report": report, "result": res, "scan": scan_dir, "time": time.perf_counter() - t0}
