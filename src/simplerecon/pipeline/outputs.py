"""The files a reconstruction writes: depth maps, JSON summaries, and the output folder itself.

Every file is written atomically (temp file, then rename). A depth ``.npz`` is the "done" marker
of its frame, so an interrupted run resumes from it.
"""

from __future__ import annotations

import io
import logging
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from simplerecon.core import io as core_io
from simplerecon.core.errors import OutputError
from simplerecon.core.image import write_depth_png

log = logging.getLogger(__name__)

__all__ = [
    "jsonable",
    "atomic_write_json",
    "depth_file_stem",
    "save_depth",
    "load_depth_npz",
    "saved_depth_and_gt",
    "check_output_dir",
    "output_folder",
]


def jsonable(x: Any) -> Any:
    """``x`` with NumPy scalars and arrays, paths and tuples made JSON types; NaN / inf become None."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, Path):
        return str(x)
    return x


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON (NaN written as null), atomically."""
    return core_io.atomic_write_json(path, jsonable(obj), indent=2)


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
    weights: str = "",
    confidence_hw: np.ndarray | None = None,
) -> Path:
    """Write ``<frame>.png`` (uint16 mm, 0 invalid) then ``<frame>.npz``, atomically.

    The ``.npz`` holds ``depth`` float32 [h, w] metres (NaN invalid), ``K`` [3, 3] pixels at the
    depth resolution, ``world_T_cam`` [4, 4] camera-to-world, ``frame_id``, ``source_ids``,
    ``flip_average``, ``weights`` (the network's
    :func:`~simplerecon.model.runtimes.weights_fingerprint`, "" if unknown) and, when given,
    ``confidence`` float32 [h, w] (the cost volume's matching contrast, see
    :class:`~simplerecon.model.DepthPrediction`). It is written last, so its presence means the frame
    is complete.
    """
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
        weights=np.array(str(weights)),
        **({} if confidence_hw is None else {"confidence": np.asarray(confidence_hw, np.float32)}),
    )
    return core_io.atomic_write_bytes(depth_dir / f"{stem}.npz", buf.getvalue())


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
                "weights": str(z["weights"]) if "weights" in z.files else "",  # "" in files of older versions
                "confidence": z["confidence"].astype(np.float32) if "confidence" in z.files else None,
            }
    except Exception:  # any damage means "not done": the frame is predicted again
        return None
    if out["depth"].ndim != 2 or out["K"].shape != (3, 3) or out["world_T_cam"].shape != (4, 4):
        return None
    if out["confidence"] is not None and out["confidence"].shape != out["depth"].shape:
        out["confidence"] = None  # damaged: fused as depth without a confidence map
    return out


def saved_depth_and_gt(
    run_dir: str | os.PathLike, scan_roots: Sequence[str | os.PathLike]
) -> Iterator[tuple[str, str, np.ndarray, np.ndarray]]:
    """``(scan, frame_id, depth_hw, gt_hw)`` for every depth map a reconstruction saved under
    ``run_dir/<scan>/depth/``: the prediction (float32 metres, NaN invalid) and the scan's GT depth
    resized to it (nearest, metres), the scan found by name under one of ``scan_roots``. Scans not
    found there, and unreadable depth files, are logged and skipped."""
    from simplerecon.data.formats import load_scan  # lazy: the readers load only when scoring

    roots = [Path(r) for r in scan_roots]
    for scan_dir in sorted(p for p in Path(run_dir).iterdir() if (p / "depth").is_dir()):
        src = next((r / scan_dir.name for r in roots if (r / scan_dir.name).is_dir()), None)
        if src is None:
            log.warning("%s: no scan of that name under %s, skipped", scan_dir, ", ".join(map(str, roots)))
            continue
        scan = load_scan(src)
        for f in sorted((scan_dir / "depth").glob("*.npz")):
            saved = load_depth_npz(f)
            if saved is None:
                log.warning("%s: unreadable depth file, skipped", f)
                continue
            depth = saved["depth"]
            gt, _ = scan[scan.index_of(saved["frame_id"])].load_depth((depth.shape[1], depth.shape[0]))
            yield scan_dir.name, saved["frame_id"], depth, gt


def check_output_dir(out_dir: str | os.PathLike) -> Path:
    """Create ``out_dir`` and check that files can be written there (:class:`OutputError` if not)."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=out)
        os.close(fd)
        os.unlink(tmp)
    except (OSError, ValueError) as e:
        reason = getattr(e, "strerror", None) or e
        raise OutputError(f"{out}: output folder cannot be written ({type(e).__name__}: {reason})") from None
    return out


def _missing_parents(path: Path) -> list[Path]:
    """``path`` and its ancestors that do not exist yet, deepest first."""
    out, p = [], path.absolute()
    while not p.exists() and p != p.parent:
        out.append(p)
        p = p.parent
    return out


@contextmanager
def output_folder(out_dir: str | os.PathLike) -> Iterator[Path]:
    """Create and check ``out_dir`` (:func:`check_output_dir`) for a run; if the run fails, remove
    the folders it created that hold no file, so a run that fails before writing anything leaves
    nothing behind (a resumable partial result is kept)."""
    created = _missing_parents(Path(out_dir))
    out = check_output_dir(out_dir)
    try:
        yield out
    except BaseException:
        for d in created:
            if d.is_dir() and not any(f.is_file() for f in d.rglob("*")):
                shutil.rmtree(d, ignore_errors=True)
        raise
