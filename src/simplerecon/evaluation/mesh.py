"""Mesh metrics: the TransformerFusion protocol (used by SimpleRecon's main table) and variants.

TransformerFusion protocol (``protocol="transformerfusion"``):

* ``n_points`` = 200,000 points sampled uniformly (area-weighted) on the predicted surface
  with a fixed seed (``numpy.random.Generator(PCG64(seed))``: repeatable across runs);
* GT points are the GT mesh **vertices** as stored (no merging, no resampling);
* optional visibility culling of the predicted points: the visibility volume is trilinearly
  interpolated and a point is kept if the value is >= 1 - 1e-5 (all 8 neighbours visible);
  if no point is visible all are kept;
* nearest-neighbour Euclidean distances, clamped at 1 m: ``acc`` = mean pred -> GT over the kept
  predicted points, ``comp`` = mean GT -> pred over all GT vertices (against all predicted
  points), ``chamfer`` = (acc + comp) / 2 (metres);
* ``precision`` = fraction of kept predicted points within ``threshold`` (5 cm) of the GT,
  ``recall`` = fraction of GT vertices within it of the prediction, ``fscore`` = 2PR / (P + R);
* an empty or missing prediction scores acc = comp = chamfer = 1 m, precision = 1 (the
  reference code's quirk), recall = 0, fscore = 0.

DoubleTake variant (``protocol="doubletake"``): the same with a visibility volume built from the
scan (see :mod:`simplerecon.evaluation.visibility`) and points kept where visibility > 0.5.
ATLAS protocol (``protocol="atlas"``): see :mod:`simplerecon.evaluation.atlas`.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from simplerecon.core.errors import ScanError
from simplerecon.core.mesh import MeshLike, load_mesh, sample_surface, subdivide_mesh  # noqa: F401  (re-exported here)

log = logging.getLogger(__name__)

__all__ = [
    "MESH_METRIC_KEYS",
    "PROTOCOLS",
    "load_mesh",
    "sample_surface",
    "nn_distances",
    "point_metrics",
    "empty_prediction_metrics",
    "mesh_metrics",
    "evaluate_mesh",
    "average_meshes",
]

MESH_METRIC_KEYS: tuple[str, ...] = ("acc", "comp", "chamfer", "precision", "recall", "fscore")
PROTOCOLS: tuple[str, ...] = ("transformerfusion", "doubletake", "atlas")
#: TransformerFusion keeps a point if interpolated visibility >= this.
TF_VISIBILITY_THRESHOLD = 1.0 - 1e-5
#: DoubleTake keeps a point if interpolated visibility > this.
DT_VISIBILITY_THRESHOLD = 0.5


def nn_distances(query_n3: np.ndarray, ref_m3: np.ndarray, clamp: float | None = 1.0) -> np.ndarray:
    """Euclidean distance (m) from each query point to its nearest reference point.

    scipy ``cKDTree`` with all cores. With ``clamp`` the search is bounded and distances are
    ``min(d, clamp)``; ``clamp=None`` gives exact unbounded distances. Empty reference: every
    distance is ``clamp`` (or inf).
    """
    from scipy.spatial import cKDTree

    q = np.asarray(query_n3, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(ref_m3, dtype=np.float64).reshape(-1, 3)
    fill = math.inf if clamp is None else float(clamp)
    if len(q) == 0:
        return np.zeros(0)
    if len(r) == 0:
        return np.full(len(q), fill)
    tree = cKDTree(r, balanced_tree=False, compact_nodes=False)
    # Query in a spatially coherent order (cells of 1/200 of the extent): ~2x faster on
    # randomly ordered samples thanks to cache locality; results are put back in input order.
    lo = q.min(0)
    cell = max(float((q.max(0) - lo).max()) / 200.0, 1e-9)
    c = np.floor((q - lo) / cell).astype(np.int64)
    order = np.lexsort((c[:, 2], c[:, 1], c[:, 0]))
    d = np.empty(len(q))
    if clamp is None:
        d[order], _ = tree.query(q[order], k=1, workers=-1)
        return d
    d[order], _ = tree.query(q[order], k=1, workers=-1, distance_upper_bound=float(clamp) * (1 + 1e-9))
    return np.minimum(d, float(clamp))


def empty_prediction_metrics(clamp: float = 1.0) -> dict[str, float]:
    """Scores of an empty / missing prediction under the TransformerFusion code's conventions."""
    return {"acc": clamp, "comp": clamp, "chamfer": clamp, "precision": 1.0, "recall": 0.0, "fscore": 0.0}


def _fscore(p: float, r: float) -> float:
    return 2.0 * p * r / (p + r) if (p + r) > 0 else 0.0


def point_metrics(
    pred_n3: np.ndarray,
    gt_m3: np.ndarray,
    pred_keep: np.ndarray | None = None,
    threshold: float = 0.05,
    clamp: float | None = 1.0,
) -> dict[str, float]:
    """Accuracy / completion / chamfer (m) and precision / recall / F between two point sets.

    Args:
        pred_n3: predicted points (m).
        gt_m3: GT points (m); must not be empty.
        pred_keep: optional bool [N]: the predicted points that count for ``acc`` / ``precision``
            (e.g. the visible ones). ``comp`` / ``recall`` always use all predicted points.
        threshold: distance (m) under which a point is matched (strictly less).
        clamp: distances are clamped at this (m); None = no clamp.
    """
    pred = np.asarray(pred_n3, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_m3, dtype=np.float64).reshape(-1, 3)
    if len(gt) == 0:
        raise ValueError("GT point set is empty")
    if len(pred) == 0:
        return empty_prediction_metrics(1.0 if clamp is None else clamp)
    acc_pts = pred if pred_keep is None else pred[np.asarray(pred_keep, dtype=bool)]
    if len(acc_pts) == 0:
        acc_pts = pred
    d_pred = nn_distances(acc_pts, gt, clamp)
    d_gt = nn_distances(gt, pred, clamp)
    acc = float(d_pred.mean())
    comp = float(d_gt.mean())
    prec = float(np.mean(d_pred < threshold))
    rec = float(np.mean(d_gt < threshold))
    return {
        "acc": acc,
        "comp": comp,
        "chamfer": 0.5 * (acc + comp),
        "precision": prec,
        "recall": rec,
        "fscore": _fscore(prec, rec),
    }


def _visibility_of(visibility):
    from simplerecon.evaluation.visibility import VisibilityVolume

    if visibility is None or isinstance(visibility, VisibilityVolume):
        return visibility
    return VisibilityVolume.load(visibility)


def mesh_metrics(
    pred: MeshLike | None,
    gt: MeshLike,
    visibility=None,
    n_points: int = 200_000,
    threshold: float = 0.05,
    seed: int = 0,
    visibility_threshold: float = TF_VISIBILITY_THRESHOLD,
    clamp: float | None = 1.0,
) -> dict[str, float]:
    """TransformerFusion mesh metrics of a predicted mesh against a GT mesh (module docstring).

    Args:
        pred: predicted mesh: path or ``trimesh.Trimesh``; a missing file, None, or a mesh with
            no area scores :func:`empty_prediction_metrics`. A file with vertices but no faces
            (a point cloud) is evaluated on its points as they are.
        gt: GT mesh (path or Trimesh); its vertices are the GT points. Missing -> ScanError.
        visibility: None (no culling), a
            :class:`~simplerecon.evaluation.visibility.VisibilityVolume`, or a path to one
            (``.npz`` from ``VisibilityVolume.save`` or TransformerFusion ``occlusion_mask.npy``).
        n_points: points sampled on the prediction.
        threshold: precision / recall distance threshold (m), strict ``<``.
        seed: sampling seed.
        visibility_threshold: keep predicted points whose interpolated visibility is ``>=`` this
            (TransformerFusion: 1 - 1e-5).
        clamp: distance clamp (m); None disables it.

    Returns:
        dict ``acc``, ``comp``, ``chamfer`` (metres), ``precision``, ``recall``, ``fscore`` (0-1).
    """
    gt_mesh = load_mesh(gt, what="GT mesh")
    gt_pts = np.asarray(gt_mesh.vertices, dtype=np.float64)
    if len(gt_pts) == 0:
        where = gt if not hasattr(gt, "vertices") else "GT mesh"
        raise ScanError(f"{where}: GT mesh has no vertices")
    pred_mesh = None if pred is None else load_mesh(pred, what="predicted mesh", missing_ok=True)
    if pred_mesh is None:
        log.warning("predicted mesh %s missing: scored as empty", pred)
        return empty_prediction_metrics(1.0 if clamp is None else clamp)
    if len(pred_mesh.faces):
        pts = sample_surface(pred_mesh.vertices, pred_mesh.faces, n_points, seed)
    else:
        pts = np.asarray(pred_mesh.vertices, dtype=np.float64)
    if len(pts) == 0:
        return empty_prediction_metrics(1.0 if clamp is None else clamp)
    keep = None
    vol = _visibility_of(visibility)
    if vol is not None:
        keep = vol.sample(pts) >= visibility_threshold
        if not keep.any():
            log.warning("no predicted point is inside the visible volume: keeping all points")
            keep = None
    return point_metrics(pts, gt_pts, keep, threshold=threshold, clamp=clamp)


def evaluate_mesh(
    pred: MeshLike | None,
    gt: MeshLike,
    protocol: str = "transformerfusion",
    scan=None,
    visibility=None,
    n_points: int = 200_000,
    threshold: float = 0.05,
    seed: int = 0,
    frame_stride: int = 1,
) -> dict[str, float]:
    """Mesh metrics under a named protocol.

    * ``"transformerfusion"``: :func:`mesh_metrics` with ``visibility`` (TransformerFusion masks or
      any volume) and the >= 1 - 1e-5 rule; if ``visibility`` is None but ``scan`` is given, a
      volume is built from the scan's GT depth (:meth:`VisibilityVolume.from_scan`).
    * ``"doubletake"``: the same distances with a visibility volume (given, or built from
      ``scan``; one of them is required) and the > 0.5 rule.
    * ``"atlas"``: :func:`simplerecon.evaluation.atlas.atlas_metrics`; ``scan`` is required
      (the GT cameras).

    ``frame_stride`` thins the cameras used to build visibility / re-fuse (1 = all, the protocol).
    """
    from simplerecon.evaluation.visibility import VisibilityVolume

    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}")
    if protocol == "atlas":
        if scan is None:
            raise ScanError("the atlas protocol needs the scan (GT cameras): pass scan")
        from simplerecon.evaluation.atlas import atlas_metrics

        return atlas_metrics(pred, gt, scan, threshold=threshold, frame_stride=frame_stride)
    vol = _visibility_of(visibility)
    if vol is None and scan is not None:
        vol = VisibilityVolume.from_scan(scan, gt_mesh=gt, frame_stride=frame_stride)
    if protocol == "doubletake":
        if vol is None:
            raise ScanError("the doubletake protocol needs a visibility volume or the scan to build one")
        # DoubleTake: visible if sampled visibility > 0.5.
        return mesh_metrics(
            pred, gt, vol, n_points, threshold, seed, visibility_threshold=np.nextafter(DT_VISIBILITY_THRESHOLD, 1)
        )
    return mesh_metrics(pred, gt, vol, n_points, threshold, seed)


def average_meshes(per_scene: dict[str, dict[str, float]]) -> dict[str, float]:
    """Plain mean over scenes of :data:`MESH_METRIC_KEYS` (the protocols' aggregation), plus ``n_scenes``."""
    out: dict[str, float] = {}
    for k in MESH_METRIC_KEYS:
        vals = [m[k] for m in per_scene.values() if k in m and np.isfinite(m[k])]
        out[k] = float(np.mean(vals)) if vals else math.nan
    out["n_scenes"] = len(per_scene)
    return out
