"""Many scans: a dataset root or a list of scans split over processes, GPUs and nodes.

* Local processes: :func:`reconstruct_many` with ``workers > 1`` starts that many spawned
  worker processes (each loads the model once); with ``devices=["cuda:0", "cuda:1"]`` worker i
  runs on ``devices[i % len(devices)]``.
* Nodes / GPUs through ``torchrun``: when ``WORLD_SIZE`` > 1 is set in the environment, each
  rank takes scans ``rank, rank + world, ...`` (on ``cuda:LOCAL_RANK`` when the device is
  CUDA), and rank 0 waits at a ``torch.distributed`` barrier (gloo) and writes the combined
  table. Example: ``torchrun --nnodes 2 --nproc-per-node 4 -m simplerecon.cli reconstruct
  /data/scans_test --out results --device cuda``.

One output folder per scan (``<out_root>/<scan name>``); the combined results are
``<out_root>/scores.json`` (per-scene, frame- and scene-averaged depth metrics, scene-averaged
mesh metrics) and ``<out_root>/summary.txt`` (the table also printed), both rebuilt from the
per-scan files so a resumed or sharded run gives the same table.
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tqdm import tqdm

from simplerecon.core.errors import SimpleReconError, UserError
from simplerecon.core.io import atomic_write_bytes
from simplerecon.core.paths import scan_arg_paths
from simplerecon.core.tables import format_table
from simplerecon.data.formats import detect_format, list_scans, load_scan
from simplerecon.evaluation import average_meshes, average_scenes
from simplerecon.model import DepthModel
from simplerecon.pipeline.config import ReconstructConfig
from simplerecon.pipeline.outputs import atomic_write_json, check_output_dir, depth_file_stem
from simplerecon.pipeline.reconstruct import Reconstructor
from simplerecon.pipeline.weights import load_pipeline_model, with_runtime

log = logging.getLogger(__name__)

__all__ = ["expand_scan_args", "shard", "dist_env", "reconstruct_many", "combine_results", "SUMMARY_COLUMNS"]

SUMMARY_COLUMNS = (
    "scan",
    "frames",
    "keyframes",
    "predicted",
    "resumed",
    "skipped",
    "depth_fps",
    "fuse_ms",
    "faces",
    "abs_diff",
    "abs_rel",
    "a5",
    "a25",
    "chamfer",
    "precision",
    "recall",
    "fscore",
    "error",
)


_MEAN_COLUMNS = ("depth_fps", "fuse_ms", "abs_diff", "abs_rel", "a5", "a25", "chamfer", "precision", "recall", "fscore")


def expand_scan_args(args: Sequence[str]) -> list[Path]:
    """Scan folders named by the command line: scan folders, dataset roots, or ``.txt`` lists.

    A ``.txt`` file lists one scan folder or dataset root per line (relative paths are relative
    to the file; ``#`` comments allowed). Duplicates are removed, order kept. The paths are checked
    by :func:`simplerecon.core.paths.scan_arg_paths` (the command line runs it before importing torch).
    """
    out: list[Path] = []
    for p in scan_arg_paths(args):
        if detect_format(p):
            out.append(p)
            continue
        found = list_scans(p)
        if not found:
            # Let load_scan give its detailed message (an empty folder, an unknown layout).
            out.append(p)
        out += found
    seen: set[Path] = set()
    uniq = []
    for p in out:
        r = p.resolve()
        if r not in seen:
            seen.add(r)
            uniq.append(p)
    return uniq


def shard(items: Sequence[Any], rank: int, world: int) -> list[Any]:
    """Items ``rank, rank + world, ...`` (round-robin split; every item goes to exactly one rank)."""
    if world < 1 or not (0 <= rank < world):
        raise ValueError(f"need 0 <= rank < world, got rank={rank}, world={world}")
    return list(items[rank::world])


def dist_env() -> tuple[int, int, int]:
    """(rank, world size, local rank) from torchrun's environment; (0, 1, 0) when not launched so."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    return rank, world, local


def scan_out_dir(out_root: Path, scan_name: str) -> Path:
    return out_root / depth_file_stem(scan_name)


def _run_one(scan_path: str, out_root: str, model: DepthModel, config: ReconstructConfig) -> dict[str, Any]:
    """Reconstruct one scan; returns its summary row (an ``error`` entry instead of raising)."""
    name = Path(scan_path).name
    try:
        scan = load_scan(scan_path, format=config.scan_format)
        name = scan.name
        res = Reconstructor(model, config).run(scan, scan_out_dir(Path(out_root), scan.name))
        return res.summary_row()
    except (SimpleReconError, OSError) as e:
        log.error("scan %s failed: %s", scan_path, e)
        return {"scan": name, "error": str(e)}


_WORKER_MODEL = None


def _worker_init(weights: str | None, devices: list[str], counter, n_workers: int, runtime: str = "torch") -> None:
    global _WORKER_MODEL
    with counter.get_lock():
        i = counter.value
        counter.value += 1
    dev = devices[i % len(devices)]
    # A worker process of our own: its threads share the cores with the other workers (oversubscribed
    # OpenMP threads are very slow). The caller's process is not changed.
    torch.set_num_threads(max(1, len(os.sched_getaffinity(0)) // n_workers))
    _WORKER_MODEL = (with_runtime(load_pipeline_model(weights, dev), runtime), dev)


def _worker_task(job: tuple[str, str, ReconstructConfig]) -> dict[str, Any]:
    scan_path, out_root, config = job
    model, dev = _WORKER_MODEL
    if str(config.device).startswith("cuda"):
        config = config.replace(device=dev)
    return _run_one(scan_path, out_root, model, config)


def _gather_errors(errors: dict[str, str], world: int) -> dict[str, str]:
    """Every rank's errors (torchrun), through a gloo group of our own unless one is running."""
    own_group = not dist.is_initialized()
    if own_group:
        dist.init_process_group("gloo")
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, errors)
    if own_group:
        # every rank past the gather, then an orderly teardown: a gloo group left to the
        # interpreter's exit can abort a rank that exits while another still holds the connection
        dist.barrier()
        dist.destroy_process_group()
    return {k: v for g in gathered for k, v in (g or {}).items()}


def _run_workers(paths: list[str], out_root: Path, weights, config: ReconstructConfig, workers: int, devices):
    load_pipeline_model(weights, "cpu")  # fail early and clearly in the parent
    ctx = mp.get_context("spawn")
    counter = ctx.Value("i", 0)
    devs = list(devices or [config.device])
    jobs = [(p, str(out_root), config.replace(progress=False)) for p in paths]
    n = min(workers, len(paths))
    initargs = (None if weights is None else str(weights), devs, counter, n, config.runtime)
    with ctx.Pool(n, initializer=_worker_init, initargs=initargs) as pool:
        it = pool.imap(_worker_task, jobs, chunksize=1)
        return list(tqdm(it, total=len(jobs), desc="scans", unit="scan", disable=None if config.progress else True))


def reconstruct_many(
    scan_paths: Sequence[str | os.PathLike],
    out_root: str | os.PathLike,
    weights: str | os.PathLike | None = None,
    device: str | None = None,
    workers: int = 1,
    devices: Sequence[str] | None = None,
    model: DepthModel | None = None,
    config: ReconstructConfig | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Reconstruct several scans into ``out_root/<scan>`` and write the combined table.

    Args:
        scan_paths: scan folders (see :func:`expand_scan_args`).
        out_root: output root.
        weights: model weights (None: shipped model); ignored when ``model`` is given (and then
            ``workers`` must be 1).
        device: "cpu" or "cuda" (under torchrun, rank r uses ``cuda:LOCAL_RANK``); None: ``config.device``.
        workers: local worker processes.
        devices: devices assigned round-robin to local workers (default: ``[device]``).
        config: the reconstruction settings; ``settings`` change single fields
            (as :func:`~simplerecon.pipeline.reconstruct.reconstruct_scan`).

    Returns:
        The combined results (also in ``out_root/scores.json``) with ``rows`` (one per scan).
    """
    cfg = ReconstructConfig.from_kwargs(config, **settings)
    if device is not None:
        cfg = cfg.replace(device=device)
    out_root = check_output_dir(out_root)
    paths = [str(p) for p in scan_paths]
    rank, world, local = dist_env()
    if world > 1:
        paths = shard(paths, rank, world)
        if cfg.device.startswith("cuda"):
            cfg = cfg.replace(device=f"cuda:{local}")
    if workers <= 1 or len(paths) <= 1:
        model = model if model is not None else with_runtime(load_pipeline_model(weights, cfg.device), cfg.runtime)
        rows = [_run_one(p, str(out_root), model, cfg) for p in paths]
    else:
        if model is not None:
            raise UserError("reconstruct_many: pass weights, not a model, when workers > 1")
        rows = _run_workers(paths, out_root, weights, cfg, workers, devices)
    errors = {r["scan"]: r["error"] for r in rows if r.get("error")}
    if world > 1:
        errors = _gather_errors(errors, world)
        if rank != 0:
            return {"rows": rows}
    return combine_results(out_root, errors)


def combine_results(out_root: str | os.PathLike, errors: dict[str, str] | None = None) -> dict[str, Any]:
    """Rebuild the combined table from every ``<out_root>/*/summary.json`` (+ ``scores.json``).

    Writes ``out_root/scores.json`` and ``out_root/summary.txt``; returns the scores dict with
    ``rows`` (summary rows) and ``table`` (the text table).
    """
    out_root = Path(out_root)
    rows, depth_frames, meshes = [], {}, {}
    for summ in sorted(out_root.glob("*/summary.json")):
        try:
            s = json.loads(summ.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        sc_path = summ.parent / "scores.json"
        scores = json.loads(sc_path.read_text()) if sc_path.is_file() else {}
        name = s.get("scan", summ.parent.name)
        d, m = (scores.get("depth") or {}), (scores.get("mesh") or {})
        dt, ft = s.get("depth_times") or [], s.get("fusion_times") or []
        row = {
            "scan": name,
            "frames": s.get("n_frames"),
            "keyframes": s.get("n_keyframes"),
            "predicted": s.get("n_predicted"),
            "resumed": s.get("n_resumed"),
            "skipped": s.get("n_skipped"),
            "depth_fps": len(dt) / sum(dt) if dt and sum(dt) > 0 else None,
            "fuse_ms": 1000 * sum(ft) / len(ft) if ft else None,
            "faces": s.get("mesh_faces"),
        }
        row.update({k: d.get(k) for k in ("abs_diff", "abs_rel", "a5", "a25") if k in d})
        row.update({k: m.get(k) for k in ("chamfer", "precision", "recall", "fscore") if k in m})
        rows.append(row)
        if scores.get("depth_per_frame"):
            depth_frames[name] = [
                {k: (float("nan") if v is None else v) for k, v in fm.items()}
                for fm in scores["depth_per_frame"].values()
            ]
        if m:
            meshes[name] = m
    for name, err in (errors or {}).items():
        if not any(r["scan"] == name for r in rows):
            rows.append({"scan": name, "error": err})
    result: dict[str, Any] = {"scans": [r["scan"] for r in rows]}
    if depth_frames:
        result["depth"] = average_scenes(depth_frames)
    if meshes:
        result["mesh"] = {"scene_average": average_meshes(meshes), "scenes": meshes}
    result["errors"] = dict(errors or {})
    cols = [c for c in SUMMARY_COLUMNS if any(c in r for r in rows)]
    mean_row: dict[str, Any] = {"scan": "mean"}
    for c in cols[1:]:
        vals = [r[c] for r in rows if isinstance(r.get(c), (int, float)) and r.get(c) is not None]
        if vals and c in _MEAN_COLUMNS:
            mean_row[c] = float(sum(vals) / len(vals))
    table = format_table(rows + ([mean_row] if len(rows) > 1 else []), cols)
    result["rows"] = rows
    atomic_write_json(out_root / "scores.json", result)
    atomic_write_bytes(out_root / "summary.txt", (table + "\n").encode())
    result["table"] = table
    return result
