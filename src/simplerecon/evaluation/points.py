"""Point-set metrics shared by the mesh protocols, and the GT point set they compare against.

* :func:`nn_distances` / :func:`point_metrics`: accuracy, completion, chamfer, precision, recall and
  F-score between a predicted and a GT point set (metres; precision/recall at a threshold, strict
  ``<``); :func:`empty_prediction_metrics`: the protocols' scores of an empty prediction.
* :func:`gt_point_set`: the GT points of a GT mesh. The TransformerFusion protocol uses the GT
  mesh's **vertices** as they are stored: right for ScanNet's dense meshes (a few cm apart), and
  meaningless for a coarse mesh, where most of the true surface is far from every vertex (a wall
  of two triangles is four points). ``gt_points="auto"`` (the default) keeps the vertices unless
  more than :data:`COARSE_FAR_FRACTION` of the GT surface is farther than the threshold from every
  vertex (a perfect prediction would then lose that much precision); such a mesh is sampled
  uniformly at about threshold / 3 spacing instead, and the output says so.
  ``gt_points="vertices"`` is the protocol exactly (for comparisons with published numbers),
  ``gt_points="surface"`` always samples.
"""

from __future__ import annotations

import logging
import math

import numpy as np
from scipy.spatial import cKDTree

from simplerecon.core.errors import UserError
from simplerecon.core.mesh import sample_surface
from simplerecon.evaluation.protocols import GT_POINT_MODES

log = logging.getLogger(__name__)

__all__ = [
    "GT_POINT_MODES",
    "COARSE_FAR_FRACTION",
    "nn_distances",
    "point_metrics",
    "empty_prediction_metrics",
    "surface_far_fraction",
    "gt_point_set",
]

#: "auto" samples the GT surface when more than this fraction of it is >= threshold from every vertex.
COARSE_FAR_FRACTION = 0.25
#: Points sampled on the GT surface to measure that fraction (fixed seed: the decision is repeatable).
PROBE_POINTS = 50_000
PROBE_SEED = 1234
#: GT surface samples are about this fraction of the threshold apart (area / spacing² samples) ...
GT_SAMPLE_SPACING = 1.0 / 3.0
#: ... within these bounds.
MIN_GT_SAMPLES = 10_000
MAX_GT_SAMPLES = 4_000_000


def nn_distances(query_n3: np.ndarray, ref_m3: np.ndarray, clamp: float | None = 1.0) -> np.ndarray:
    """Euclidean distance (m) from each query point to its nearest reference point.

    scipy ``cKDTree`` with all cores. With ``clamp`` the search is bounded and distances are
    ``min(d, clamp)``; ``clamp=None`` gives exact unbounded distances. Empty reference: every
    distance is ``clamp`` (or inf).
    """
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
    gt_complete: np.ndarray | None = None,
) -> dict[str, float]:
    """Accuracy / completion / chamfer (m) and precision / recall / F between two point sets.

    Args:
        pred_n3: predicted points (m).
        gt_m3: GT points (m); must not be empty.
        pred_keep: optional bool [N]: the predicted points that count for ``acc`` / ``precision``
            (e.g. the visible ones). ``comp`` / ``recall`` always use all predicted points.
        threshold: distance (m) under which a point is matched (strictly less).
        clamp: distances are clamped at this (m); None = no clamp.
        gt_complete: optional GT points (m) that ``comp`` / ``recall`` are measured on instead of
            ``gt_m3`` (the GT culled to what the cameras saw); ``acc`` / ``precision`` still measure
            against all of ``gt_m3``, since predicted surface on unseen GT is still right.
    """
    pred = np.asarray(pred_n3, dtype=np.float64).reshape(-1, 3)
    gt = np.asarray(gt_m3, dtype=np.float64).reshape(-1, 3)
    gt_c = gt if gt_complete is None else np.asarray(gt_complete, dtype=np.float64).reshape(-1, 3)
    if len(gt) == 0 or len(gt_c) == 0:
        raise UserError("GT point set is empty")
    if len(pred) == 0:
        return empty_prediction_metrics(1.0 if clamp is None else clamp)
    acc_pts = pred if pred_keep is None else pred[np.asarray(pred_keep, dtype=bool)]
    if len(acc_pts) == 0:
        acc_pts = pred
    d_pred = nn_distances(acc_pts, gt, clamp)
    d_gt = nn_distances(gt_c, pred, clamp)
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


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    a[~np.isfinite(a)] = 0.0
    return a


def surface_far_fraction(vertices: np.ndarray, faces: np.ndarray, threshold: float) -> float:
    """Fraction of a mesh's surface that is ``>= threshold`` (m) from every one of its vertices.

    That is 1 - the precision a perfect prediction scores against the vertices. 0 without
    sampling when no edge is longer than ``threshold`` (every surface point is then closer to a
    vertex of its triangle); otherwise measured on :data:`PROBE_POINTS` surface samples.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return 0.0
    edges = np.concatenate([v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 1]], v[f[:, 0]] - v[f[:, 2]]])
    if float(np.max(np.linalg.norm(edges, axis=1))) <= threshold:
        return 0.0
    probe = sample_surface(v, f, PROBE_POINTS, seed=PROBE_SEED)
    if len(probe) == 0:
        return 0.0
    return float(np.mean(nn_distances(probe, v, clamp=threshold) >= threshold))


def _median_spacing(vertices: np.ndarray) -> float:
    """Median distance (m) from a vertex to its nearest other vertex (duplicates merged)."""
    v = np.unique(np.asarray(vertices, dtype=np.float64), axis=0)
    if len(v) < 2:
        return math.nan
    d, _ = cKDTree(v).query(v, k=2, workers=-1)
    return float(np.median(d[:, 1]))


def gt_point_set(gt_mesh, mode: str = "auto", threshold: float = 0.05, seed: int = 0, name: str = "GT mesh"):
    """The GT points of ``gt_mesh`` (a Trimesh) for ``mode`` in :data:`GT_POINT_MODES`, and what they are.

    Returns ``(points [N, 3] float64, description)``; the description is ``"vertices"`` or
    ``"surface samples (N at S cm spacing; why)"``. Surface samples are drawn uniformly
    (area-weighted) with ``numpy.random.default_rng([seed, 1])``: repeatable, and independent of
    the prediction's samples. A mesh without faces or area can only give its vertices.
    ``name`` (the GT file) is named in the log line that reports a switch to surface samples.
    """
    if mode not in GT_POINT_MODES:
        raise UserError(f"unknown gt_points {mode!r}; use one of {', '.join(GT_POINT_MODES)}")
    v = np.asarray(gt_mesh.vertices, dtype=np.float64)
    f = np.asarray(gt_mesh.faces, dtype=np.int64).reshape(-1, 3)
    if mode == "vertices":
        return v, "vertices"
    area = float(_face_areas(v, f).sum()) if len(f) else 0.0
    if not area > 0:
        if mode == "surface":
            log.warning("%s: the GT has no surface to sample: its vertices are the GT points", name)
            return v, "vertices (the GT mesh has no surface to sample)"
        return v, "vertices"
    if mode == "auto":
        far = surface_far_fraction(v, f, threshold)
        if far <= COARSE_FAR_FRACTION:
            return v, "vertices"
        why = (
            f"GT mesh too coarse for the {threshold:g} m threshold: {far:.0%} of its surface is farther than "
            f"{threshold:g} m from every vertex, median vertex spacing {_median_spacing(v):.3g} m"
        )
    else:
        why = "requested"
    n = int(np.clip(math.ceil(area / (threshold * GT_SAMPLE_SPACING) ** 2), MIN_GT_SAMPLES, MAX_GT_SAMPLES))
    pts = sample_surface(v, f, n, seed=[int(seed), 1])
    desc = f"surface samples ({n:,} at {100 * math.sqrt(area / n):.2g} cm spacing; {why})"
    if mode == "auto":
        log.warning(
            "%s: %s: scored against %s surface samples instead of its %s vertices; gt_points='vertices' "
            "(--gt-points vertices) scores the vertices, as the protocol and published numbers do",
            name,
            why,
            f"{n:,}",
            f"{len(v):,}",
        )
    return pts, desc
