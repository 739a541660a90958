"""``simplerecon evaluate depth|mesh``: metrics with the published protocols, as JSON + markdown.

Depth::

    simplerecon evaluate depth --pred PRED_DIR --scan SCAN [--pred ... --scan ...] [--out DIR]

``PRED_DIR`` holds one file per predicted frame, ``<frame_id>.npz`` (key ``depth``, float metres,
NaN invalid), ``<frame_id>.npy`` (float metres) or ``<frame_id>.png`` (uint16 millimetres, 0
invalid); frame ids match the scan's (``12`` also matches ``000012``). If ``SCAN`` is a dataset
root holding several scans, predictions are read from ``PRED_DIR/<scan name>/``.

Mesh::

    simplerecon evaluate mesh --pred mesh.ply --gt GT.ply [--scan SCAN]
        [--protocol transformerfusion|doubletake|atlas] [--visibility FILE]
        [--gt-points auto|vertices|surface] [--cull-gt [--cull-max-depth M]] [--out DIR]

Repeat ``--pred/--gt`` (and ``--scan``/``--visibility``) for several scenes, or give folders:
``--pred DIR`` with ``<scene>.ply`` files, ``--gt DIR`` with ``<scene>.ply``,
``<scene>/<scene>_vh_clean_2.ply`` or ``<scene>/mesh_gt.ply``, ``--scan ROOT`` with ``<scene>/``.

``--gt-points``: the GT point set. ``vertices`` is the protocols' own (the GT mesh's vertices, as
published numbers use); ``auto`` (default) keeps them unless the GT mesh is too coarse for the
threshold (more than a quarter of its surface farther than the threshold from every vertex), then
samples its surface at about threshold / 3 spacing; ``surface`` always samples. Each scene's result
says what was scored (``pred_points``: surface samples, a point cloud's points, or an empty
prediction; ``gt_points``), and the table lists departures from the protocol below it.

``--cull-gt`` (needs ``--scan``; off by default: the published protocols score the full GT): for
GT meshes of whole rooms (synthetic, Replica), completion and recall count only the GT surface the
scan's cameras saw, within ``--cull-max-depth`` metres (default the fusion's 3 m), found by
ray-casting the GT mesh into the cameras (no GT depth needed); accuracy and precision are the
protocol's. Each scene's result records ``gt_culled`` and ``gt_kept_fraction``.

Outputs ``depth_metrics.json|.md`` / ``mesh_metrics_<protocol>.json|.md`` in ``--out``
(default ``./evaluation``): per scene and averaged; distances in the tables are in cm.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

from simplerecon.cli.options import add_format_option
from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_write_text
from simplerecon.core.paths import require_path
from simplerecon.core.tables import format_table
from simplerecon.evaluation.protocols import GT_POINT_MODES, PROTOCOLS
from simplerecon.fusion.config import FusionConfig

log = logging.getLogger(__name__)

#: Mesh table columns: metric key -> (title, scale, decimals).
_MESH_COLUMNS = {
    "acc": ("acc (cm)", 100.0, 2),
    "comp": ("comp (cm)", 100.0, 2),
    "chamfer": ("chamfer (cm)", 100.0, 2),
    "precision": ("precision", 1.0, 3),
    "recall": ("recall", 1.0, 3),
    "fscore": ("F-score", 1.0, 3),
}

_GT_CANDIDATES = ("{s}.ply", "{s}/{s}_vh_clean_2.ply", "{s}/{s}_vh_clean.ply", "{s}/mesh_gt.ply", "{s}_vh_clean_2.ply")


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="depth and mesh metrics (SimpleRecon / TransformerFusion / ATLAS protocols)"
    )
    sub = p.add_subparsers(dest="eval_kind", metavar="KIND")
    sub.required = True

    d = sub.add_parser("depth", help="depth metrics of predicted depth maps against a scan's GT depth")
    d.add_argument(
        "--pred", action="append", required=True, type=Path, help="folder of per-frame predictions (repeatable)"
    )
    d.add_argument(
        "--scan",
        action="append",
        required=True,
        type=Path,
        help="scan folder or dataset root (repeatable, pairs with --pred)",
    )
    add_format_option(d)
    d.add_argument("--out", type=Path, default=Path("evaluation"), help="output folder (default ./evaluation)")
    d.set_defaults(func=run)

    m = sub.add_parser("mesh", help="mesh metrics of predicted meshes against GT meshes")
    m.add_argument(
        "--pred",
        action="append",
        required=True,
        type=Path,
        help="predicted mesh .ply or folder of <scene>.ply (repeatable)",
    )
    m.add_argument(
        "--gt", action="append", required=True, type=Path, help="GT mesh .ply or folder (repeatable, pairs with --pred)"
    )
    m.add_argument(
        "--scan",
        action="append",
        type=Path,
        help="scan folder (repeatable) or dataset root: cameras/GT depth for visibility or atlas",
    )
    m.add_argument("--protocol", choices=PROTOCOLS, default="transformerfusion")
    m.add_argument(
        "--visibility",
        action="append",
        type=Path,
        help="visibility volume .npz or TransformerFusion occlusion_mask.npy (repeatable)",
    )
    m.add_argument("--n-points", type=int, default=200_000, help="points sampled on the prediction (default 200000)")
    m.add_argument("--threshold", type=float, default=0.05, help="precision/recall threshold in metres (default 0.05)")
    m.add_argument("--seed", type=int, default=0, help="sampling seed (default 0)")
    m.add_argument(
        "--gt-points",
        choices=GT_POINT_MODES,
        default="auto",
        help="GT point set: the GT mesh's vertices (the protocol, as published numbers), surface samples, or "
        "auto: vertices unless the GT mesh is too coarse for the threshold (default auto)",
    )
    m.add_argument(
        "--frame-stride", type=int, default=1, help="use every n-th camera for visibility / re-fusion (default 1 = all)"
    )
    m.add_argument(
        "--cull-gt",
        action="store_true",
        help="completion/recall only on the GT surface the scan's cameras saw (for whole-room synthetic or "
        "Replica GT meshes; needs --scan; off: the published protocols)",
    )
    m.add_argument(
        "--cull-max-depth",
        type=float,
        metavar="M",
        help=f"with --cull-gt: GT farther than M metres from every camera is culled (default the fusion's "
        f"{FusionConfig.max_depth:g})",
    )
    add_format_option(m)
    m.add_argument("--out", type=Path, default=Path("evaluation"), help="output folder (default ./evaluation)")
    m.set_defaults(func=run)


# ---------------------------------------------------------------------- helpers
def _fmt(x, scale: float = 1.0, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "nan"
    return f"{x * scale:.{digits}f}"


def _write_outputs(out_dir: Path, stem: str, result: dict, table: str) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    jp, mp = out_dir / f"{stem}.json", out_dir / f"{stem}.md"
    atomic_write_text(jp, json.dumps(result, indent=2, allow_nan=True) + "\n")
    atomic_write_text(mp, table)
    return jp, mp


def _pair(preds: list[Path], others: list[Path] | None, name: str, allow_broadcast_one: bool = True) -> list:
    if others is None:
        return [None] * len(preds)
    if len(others) == len(preds):
        return list(others)
    if allow_broadcast_one and len(others) == 1 and len(preds) == 1:
        return list(others)
    raise UserError(f"got {len(preds)} --pred but {len(others)} --{name}; give one --{name} per --pred")


# ---------------------------------------------------------------------- depth
def _norm_id(s: str) -> str:
    return str(int(s)) if s.isdigit() else s


def _pred_files(pred_dir: Path) -> dict[str, Path]:
    files: dict[str, Path] = {}
    for ext in (".png", ".npy", ".npz"):  # later extensions win
        for p in sorted(pred_dir.glob(f"*{ext}")):
            files[p.stem] = p
    return files


def _eval_depth_scan(scan, pred_dir: Path) -> tuple[list[dict], list[str], int]:
    # lazy: the evaluation layer imports numpy; importing it in the command keeps `simplerecon --help` fast
    from simplerecon.evaluation.depth import depth_metrics, read_predicted_depth

    require_path(pred_dir, "prediction folder", kind="dir")
    files = _pred_files(pred_dir)
    by_norm = {_norm_id(k): v for k, v in files.items()}
    if not scan.has_depth:
        raise UserError(f"{scan.root}: scan {scan.name} has no GT depth maps")
    metrics, ids, n_unmatched = [], [], 0
    matched = set()
    for f in scan.frames:
        p = files.get(f.frame_id) or by_norm.get(_norm_id(f.frame_id))
        if p is None:
            continue
        matched.add(p)
        gt, _ = f.load_depth(in_color=True)  # predictions are in the colour camera
        metrics.append(depth_metrics(read_predicted_depth(p), gt))
        ids.append(f.frame_id)
    n_unmatched = len(set(files.values()) - matched)
    if not metrics:
        raise UserError(
            f"{pred_dir}: no prediction file (<frame_id>.npz|.npy|.png) matches a frame of scan {scan.name} "
            f"({len(files)} files, {len(scan.frames)} frames)"
        )
    return metrics, ids, n_unmatched


def _depth_table(res: dict, keys: tuple[str, ...]) -> str:
    """Markdown table of :func:`simplerecon.evaluation.depth.average_scenes` output; ``keys``: the metrics."""

    def row(name, m, n):
        cells = {k: _fmt(m[k], 1, 2 if k.startswith("a") and k[1:].isdigit() else 4) for k in keys}
        return {"scene": name, "frames": str(n), **cells}

    rows = [row(s, m, m["n_frames"]) for s, m in res["scenes"].items()]
    rows.append(row("**frame average**", res["frame_average"], res["frame_average"]["n_frames"]))
    rows.append(row("**scene average**", res["scene_average"], res["scene_average"]["n_scenes"]))
    table = format_table(rows, ["scene", "frames", *keys], markdown=True)
    note = "\nabs_diff, rmse in metres; a5..a3 in percent; valid GT > 0.5 m, no upper cap; scene average column 2 = scenes.\n"
    return "# Depth metrics (SimpleRecon protocol)\n\n" + table + "\n" + note


def _run_depth(args) -> int:
    scans_arg = _pair(args.pred, args.scan, "scan")
    for pred_dir, scan_path in zip(args.pred, scans_arg):  # before torch loads: a wrong path is reported at once
        require_path(pred_dir, "prediction folder", kind="dir", option="--pred")
        require_path(scan_path, "scan folder", kind="dir", option="--scan")
    # lazy: the data and evaluation layers import torch; importing them here keeps `simplerecon --help` fast
    from simplerecon.data.formats import list_scans, load_scan
    from simplerecon.evaluation.depth import DEPTH_METRIC_KEYS, average_scenes  # lazy: as above

    per_scene: dict[str, list[dict]] = {}
    frames: dict[str, list[str]] = {}
    for pred_dir, scan_path in zip(args.pred, scans_arg):
        roots = list_scans(scan_path)
        if not roots:
            raise UserError(f"{scan_path}: no scan found")
        multi = len(roots) > 1 or roots[0] != Path(scan_path)
        for root in roots:
            scan = load_scan(root, format=args.format)
            pdir = pred_dir / scan.name if multi else pred_dir
            if multi and not pdir.is_dir():
                log.warning("scan %s: no prediction folder %s, skipped", scan.name, pdir)
                continue
            metrics, ids, n_unmatched = _eval_depth_scan(scan, pdir)
            if n_unmatched:
                log.warning("%s: %d prediction files match no frame of %s", pdir, n_unmatched, scan.name)
            name = scan.name if scan.name not in per_scene else f"{scan.name}#{len(per_scene)}"
            per_scene[name] = metrics
            frames[name] = ids
    if not per_scene:
        raise UserError("no scan had predictions to evaluate")
    res = average_scenes(per_scene)
    res["protocol"] = "simplerecon: nearest upsampling to GT, valid GT > 0.5 m, no upper cap; a* in percent"
    res["frames"] = {s: [dict(frame_id=i, **m) for i, m in zip(frames[s], per_scene[s])] for s in per_scene}
    table = _depth_table(res, DEPTH_METRIC_KEYS)
    jp, mp = _write_outputs(args.out, "depth_metrics", res, table)
    print(table)
    print(f"wrote {jp} and {mp}")
    return 0


# ---------------------------------------------------------------------- mesh
def _find_gt(gt_dir: Path, scene: str) -> Path | None:
    for pat in _GT_CANDIDATES:
        p = gt_dir / pat.format(s=scene)
        if p.is_file():
            return p
    return None


def _mesh_jobs(args) -> list[tuple[str, Path, Path, Path | None, Path | None]]:
    """(scene, pred, gt, scan_path, visibility) for every scene to evaluate."""
    scans = _pair(args.pred, args.scan, "scan")
    vis = _pair(args.pred, args.visibility, "visibility")
    gts = _pair(args.pred, args.gt, "gt")
    jobs = []
    for pred, gt, scan, v in zip(args.pred, gts, scans, vis):
        if pred.is_dir():
            if not gt.is_dir():
                raise UserError(f"{gt}: with a prediction folder ({pred}) --gt must be a folder too")
            plys = sorted(pred.glob("*.ply"))
            if not plys:
                raise UserError(f"{pred}: no <scene>.ply prediction in the folder")
            for p in plys:
                s = p.stem
                g = _find_gt(gt, s)
                if g is None:
                    raise UserError(
                        f"{gt}: no GT mesh for scene {s} (tried {', '.join(c.format(s=s) for c in _GT_CANDIDATES)})"
                    )
                sp = (scan / s if (scan / s).is_dir() else scan) if scan is not None else None
                vp = None
                if v is not None:
                    vp = v / f"{s}.npz" if v.is_dir() else v
                    if v.is_dir() and not vp.is_file():
                        vp = v / s / "occlusion_mask.npy"
                jobs.append((s, p, g, sp, vp))
        else:
            if gt.is_dir():
                s = pred.stem
                g = _find_gt(gt, s)
                if g is None:
                    raise UserError(f"{gt}: no GT mesh for scene {s}")
                gt = g
            jobs.append((pred.stem, pred, gt, scan, v))
    return jobs


def _departures(m: dict) -> list[str]:
    """What of a scene's mesh result departs from the protocol's usual points, in words."""
    out = []
    pred, gt = m.get("pred_points", ""), m.get("gt_points", "")
    if "point cloud" in pred or "empty result" in pred:
        out.append(f"prediction: {pred}")
    if gt.startswith("surface samples") or "no surface" in gt:
        out.append(f"GT: {gt}")  # says how it was culled, if it was
    elif m.get("gt_culled") and m.get("gt_kept_fraction") is not None:
        out.append(
            f"GT culled to the cameras' view for comp/recall: {m['gt_kept_fraction']:.0%} of the GT surface kept"
        )
    return out


def _mesh_table(res: dict, protocol: str) -> str:
    def row(name, m):
        return {"scene": name, **{k: _fmt(m[k], scale, digits) for k, (_, scale, digits) in _MESH_COLUMNS.items()}}

    rows = [row(s, m) for s, m in res["scenes"].items()]
    rows.append(row(f"**mean ({res['average']['n_scenes']} scenes)**", res["average"]))
    titles = {k: title for k, (title, _, _) in _MESH_COLUMNS.items()}
    table = format_table(rows, ["scene", *_MESH_COLUMNS], markdown=True, titles=titles)
    notes = [f"- {s}: {d}" for s, m in res["scenes"].items() for d in _departures(m)]
    notes_md = "\nScored differently from the protocol:\n\n" + "\n".join(notes) + "\n" if notes else ""
    gt_used = ", GT culled to the cameras' view" if res.get("cull_gt") else ""
    return f"# Mesh metrics ({protocol} protocol{gt_used})\n\n" + table + "\n" + notes_md


def _check_mesh_args(args: argparse.Namespace) -> list[tuple[str, Path, Path, Path | None, Path | None]]:
    """The scenes to score (:func:`_mesh_jobs`) after checking the flags and that the GT meshes, scans
    and visibility files exist; imports nothing heavy. (A missing prediction is scored as an empty
    result, as the protocols do for a method that produced no mesh.)"""
    if args.n_points <= 0:
        raise UserError("--n-points must be positive")
    if args.protocol == "atlas" and not args.scan:
        raise UserError("--protocol atlas needs --scan (the GT cameras to render the prediction into)")
    if args.protocol == "doubletake" and not args.scan and not args.visibility:
        raise UserError("--protocol doubletake needs --scan (to build the visibility volume) or --visibility")
    if args.cull_gt and not args.scan:
        raise UserError("--cull-gt needs --scan (the cameras whose view the GT mesh is culled to)")
    if args.cull_max_depth is not None and not args.cull_gt:
        raise UserError("--cull-max-depth only applies with --cull-gt")
    if args.cull_max_depth is not None and not (math.isfinite(args.cull_max_depth) and args.cull_max_depth > 0):
        raise UserError(f"--cull-max-depth must be a positive number of metres, got {args.cull_max_depth}")
    for gt in args.gt:
        require_path(gt, "GT mesh", option="--gt")
    for scan in args.scan or []:
        require_path(scan, "scan folder", kind="dir", option="--scan")
    jobs = _mesh_jobs(args)
    for _, _, gt, _, vis in jobs:
        require_path(gt, "GT mesh", kind="file", option="--gt")
        if vis is not None:
            what = "occlusion mask" if vis.suffix == ".npy" else "visibility volume"
            require_path(vis, what, kind="file", option="--visibility")
    return jobs


def _run_mesh(args) -> int:
    jobs = _check_mesh_args(args)  # before torch loads: a wrong path is reported at once
    # lazy: the data and evaluation layers import numpy and torch; here they keep `simplerecon --help` fast
    from simplerecon.data.formats import load_scan
    from simplerecon.evaluation.mesh import average_meshes, evaluate_mesh  # lazy: as above
    from simplerecon.evaluation.visibility import GTCull  # lazy: as above

    cull_depth = FusionConfig.max_depth if args.cull_max_depth is None else float(args.cull_max_depth)
    per_scene: dict[str, dict] = {}
    for scene, pred, gt, scan_path, vis in jobs:
        scan = load_scan(scan_path, format=args.format) if scan_path is not None else None
        if args.protocol == "transformerfusion" and vis is None and scan is None:
            log.warning("%s: no visibility mask and no scan: no visibility culling", scene)
        gt_cull = GTCull.from_scan(scan, cull_depth, args.frame_stride) if args.cull_gt else None
        vis_scan = scan
        if gt_cull is not None and args.protocol == "transformerfusion" and vis is None and not scan.has_depth:
            # the scan came for its cameras: without GT depth it has no visibility volume to give
            log.warning("%s: scan without GT depth: predicted points not visibility-culled", scene)
            vis_scan = None
        log.info("evaluating %s (%s protocol)", scene, args.protocol)
        m = evaluate_mesh(
            pred,
            gt,
            protocol=args.protocol,
            scan=vis_scan,
            visibility=vis,
            n_points=args.n_points,
            threshold=args.threshold,
            seed=args.seed,
            frame_stride=args.frame_stride,
            gt_points=args.gt_points,
            gt_cull=gt_cull,
        )
        name = scene if scene not in per_scene else f"{scene}#{len(per_scene)}"
        per_scene[name] = m
        log.info("%s: scored %s against GT %s", name, m["pred_points"], m["gt_points"])
    res = {
        "protocol": args.protocol,
        "threshold_m": args.threshold,
        "n_points": args.n_points,
        "seed": args.seed,
        "gt_points": args.gt_points,
        "cull_gt": bool(args.cull_gt),
        "cull_max_depth_m": cull_depth if args.cull_gt else None,
        "units": "acc, comp, chamfer in metres",
        "scenes": per_scene,
        "average": average_meshes(per_scene),
    }
    table = _mesh_table(res, args.protocol)
    jp, mp = _write_outputs(args.out, f"mesh_metrics_{args.protocol}", res, table)
    print(table)
    print(f"wrote {jp} and {mp}")
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``simplerecon evaluate``."""
    if args.eval_kind == "depth":
        return _run_depth(args)
    return _run_mesh(args)
