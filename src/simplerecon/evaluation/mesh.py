"""Mesh metrics: the TransformerFusion protocol (used by SimpleRecon's main table) and variants.

TransformerFusion protocol (``protocol="transformerfusion"``):

* ``n_points`` = 200,000 points sampled uniformly (area-weighted) on the predicted surface
  with a fixed seed (``numpy.random.Generator(PCG64(seed))``: repeatable across runs);
* GT points are the GT mesh **vertices** as stored (no merging, no resampling); a GT mesh too
  coarse for that (more than a quarter of its surface farther than the threshold from every
  vertex: the vertices of big flat triangles) is sampled on its surface instead, unless
  ``gt_points="vertices"`` asks for the protocol exactly (:func:`~simplerecon.evaluation.points.gt_point_set`);
* optional visibility culling of the predicted points: the visibility volume is trilinearly
  interpolated and a point is kept if the value is >= 1 - 1e-5 (all 8 neighbours visible);
  if no point is visible all are kept;
* nearest-neighbour Euclidean distances, clamped at 1 m: ``acc`` = mean pred -> GT over the kept
  predicted points, ``comp`` = mean GT -> pred over all GT vertices (against all predicted
  points), ``chamfer`` = (acc + comp) / 2 (metres);
* ``precision`` = fraction of kept predicted points within ``threshold`` (5 cm) of the GT,
  ``recall`` = fraction of GT vertices within it of the prediction, ``fscore`` = 2PR / (P + R);
* an empty or missing prediction scores acc = comp = chamfer = 1 m, precision = 1 (the
  reference code's quirk), recall = 0, fscore = 0; a prediction without faces (a point cloud) is
  scored on its points as they are.

Besides the metrics, a result holds ``pred_points`` and ``gt_points``: what was scored, in words
(e.g. ``"12,345 points of a point cloud (no faces): points used directly instead of surface
samples"``, ``"vertices"``); they are also logged when they depart from the protocol.

Optional GT culling (``gt_cull``, ``--cull-gt``; off by default, the published protocols do not
cull): for GT meshes of whole rooms (synthetic, Replica) the GT point set is cut to what the scan's
cameras saw (:class:`~simplerecon.evaluation.visibility.GTCull`, from GT mesh renders, no GT depth)
for ``comp`` / ``recall``, under every protocol; ``acc`` / ``precision`` are the protocol's own
(against the full GT: a predicted wall no camera saw is still right where the GT has one).
Results then say ``gt_culled`` and ``gt_kept_fraction`` (fraction of the GT surface kept).

DoubleTake variant (``protocol="doubletake"``): the same with a visibility volume built from the
scan (see :mod:`simplerecon.evaluation.visibility`) and points kept where visibility > 0.5.
ATLAS protocol (``protocol="atlas"``): see :mod:`simplerecon.evaluation.atlas`.
"""

from __future__ import annotations

import logging
import math
from typing import Any

import numpy as np

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.mesh import MeshLike, load_mesh, sample_surface, subdivide_mesh  # noqa: F401  (re-exported here)
from simplerecon.evaluation.atlas import atlas_metrics
from simplerecon.evaluation.points import (  # noqa: F401  (nn_distances, point_metrics re-exported here)
    GT_POINT_MODES,
    empty_prediction_metrics,
    gt_point_set,
    nn_distances,
    point_metrics,
)
from simplerecon.evaluation.protocols import PROTOCOLS
from simplerecon.evaluation.visibility import GTCull, VisibilityVolume, apply_gt_cull

log = logging.getLogger(__name__)

__all__ = [
    "MESH_METRIC_KEYS",
    "PROTOCOLS",
    "GT_POINT_MODES",
    "load_mesh",
    "sample_surface",
    "nn_distances",
    "point_metrics",
    "empty_prediction_metrics",
    "prediction_points",
    "mesh_metrics",
    "evaluate_mesh",
    "average_meshes",
]

MESH_METRIC_KEYS: tuple[str, ...] = ("acc", "comp", "chamfer", "precision", "recall", "fscore")
#: TransformerFusion keeps a point if interpolated visibility >= this.
TF_VISIBILITY_THRESHOLD = 1.0 - 1e-5
#: DoubleTake keeps a point if interpolated visibility > this.
DT_VISIBILITY_THRESHOLD = 0.5
#: What an empty prediction is scored as (the protocols' convention).
EMPTY_RESULT = "scored as the protocol's empty result"


def prediction_points(pred: MeshLike | None, n_points: int = 200_000, seed: int = 0) -> tuple[np.ndarray, str]:
    """The points a prediction is scored on [N, 3] (N = 0: empty), and what they are, in words.

    A mesh gives ``n_points`` area-weighted surface samples (seed ``seed``); a file with vertices
    but no faces (a point cloud) gives its points as they are; None, a missing file, no vertices or
    faces without area give no point. Departures from "surface samples of a mesh" are logged.
    """
    mesh = None if pred is None else load_mesh(pred, what="predicted mesh", missing_ok=True)
    none = np.zeros((0, 3))
    if mesh is None:
        what = "no prediction" if pred is None else f"missing prediction ({pred})"
        log.warning("%s: %s", what, EMPTY_RESULT)
        return none, f"{what}: {EMPTY_RESULT}"
    name = pred if not hasattr(pred, "vertices") else "predicted mesh"
    if len(mesh.faces):
        pts = sample_surface(mesh.vertices, mesh.faces, n_points, seed)
        if len(pts):
            return pts, f"{len(pts):,} surface samples of a mesh ({len(mesh.faces):,} faces)"
        what = f"empty prediction ({len(mesh.faces):,} faces without area)"
    else:
        pts = np.asarray(mesh.vertices, dtype=np.float64).reshape(-1, 3)
        if len(pts):
            what = f"{len(pts):,} points of a point cloud (no faces): points used directly instead of surface samples"
            log.warning("%s: scored %s", name, what)
            return pts, what
        what = "empty prediction (no vertices)"
    log.warning("%s: %s: %s", name, what, EMPTY_RESULT)
    return none, f"{what}: {EMPTY_RESULT}"


def _visibility_of(visibility):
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
    gt_points: str = "auto",
    gt_cull: GTCull | None = None,
) -> dict[str, Any]:
    """TransformerFusion mesh metrics of a predicted mesh against a GT mesh (module docstring).

    Args:
        pred: predicted mesh: path or ``trimesh.Trimesh``; a missing file, None, or a mesh with
            no area scores :func:`empty_prediction_metrics`. A file with vertices but no faces
            (a point cloud) is evaluated on its points as they are.
        gt: GT mesh (path or Trimesh). Missing or without vertices -> ScanError.
        visibility: None (no culling), a
            :class:`~simplerecon.evaluation.visibility.VisibilityVolume`, or a path to one
            (``.npz`` from ``VisibilityVolume.save`` or TransformerFusion ``occlusion_mask.npy``).
        n_points: points sampled on the prediction.
        threshold: precision / recall distance threshold (m), strict ``<``.
        seed: sampling seed.
        visibility_threshold: keep predicted points whose interpolated visibility is ``>=`` this
            (TransformerFusion: 1 - 1e-5).
        clamp: distance clamp (m); None disables it.
        gt_points: the GT point set: ``"vertices"`` (the protocol exactly), ``"surface"`` (uniform
            samples at about threshold / 3 spacing) or ``"auto"`` (vertices unless the GT mesh is too
            coarse for ``threshold``; see :func:`~simplerecon.evaluation.points.gt_point_set`).
        gt_cull: None (the full GT), or keep the GT points the scan's cameras saw
            (:class:`~simplerecon.evaluation.visibility.GTCull`).

    Returns:
        dict ``acc``, ``comp``, ``chamfer`` (metres), ``precision``, ``recall``, ``fscore`` (0-1),
        then ``pred_points`` and ``gt_points``: what was scored, in words, ``gt_culled`` and
        ``gt_kept_fraction`` (fraction of the GT surface kept; None for an empty prediction).
    """
    if gt_points not in GT_POINT_MODES:
        raise UserError(f"unknown gt_points {gt_points!r}; use one of {', '.join(GT_POINT_MODES)}")
    gt_mesh = load_mesh(gt, what="GT mesh")
    if len(gt_mesh.vertices) == 0:
        where = gt if not hasattr(gt, "vertices") else "GT mesh"
        raise ScanError(f"{where}: GT mesh has no vertices")
    pts, pred_desc = prediction_points(pred, n_points, seed)
    if len(pts) == 0:
        out: dict[str, Any] = empty_prediction_metrics(1.0 if clamp is None else clamp)
        return {**out, "pred_points": pred_desc, "gt_points": "not used (empty prediction)", **_unused_cull(gt_cull)}
    gt_name = gt if not hasattr(gt, "vertices") else "GT mesh"
    gt_pts, gt_desc = gt_point_set(gt_mesh, gt_points, threshold, seed, name=str(gt_name))
    gt_seen, gt_desc, culled = apply_gt_cull(gt_cull, gt_pts, gt_desc, gt_mesh, seed)
    keep = None
    vol = _visibility_of(visibility)
    if vol is not None:
        keep = vol.sample(pts) >= visibility_threshold
        if not keep.any():
            log.warning("no predicted point is inside the visible volume: keeping all points")
            keep = None
    out = point_metrics(pts, gt_pts, keep, threshold=threshold, clamp=clamp, gt_complete=gt_seen)
    return {**out, "pred_points": pred_desc, "gt_points": gt_desc, **culled}


def _unused_cull(gt_cull: GTCull | None) -> dict[str, Any]:
    """The cull keys of a result that scored no GT point (an empty prediction): nothing was measured."""
    return {"gt_culled": gt_cull is not None, "gt_kept_fraction": None if gt_cull is not None else 1.0}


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
    gt_points: str = "auto",
    gt_cull: GTCull | None = None,
) -> dict[str, Any]:
    """Mesh metrics under a named protocol.

    * ``"transformerfusion"``: :func:`mesh_metrics` with ``visibility`` (TransformerFusion masks or
      any volume) and the >= 1 - 1e-5 rule; if ``visibility`` is None but ``scan`` is given, a
      volume is built from the scan's GT depth (:meth:`VisibilityVolume.from_scan`).
    * ``"doubletake"``: the same distances with a visibility volume (given, or built from
      ``scan``; one of them is required) and the > 0.5 rule.
    * ``"atlas"``: :func:`simplerecon.evaluation.atlas.atlas_metrics`; ``scan`` is required
      (the GT cameras).

    ``frame_stride`` thins the cameras used to build visibility / re-fuse (1 = all, the protocol).
    ``gt_points``: ``"auto"`` | ``"vertices"`` | ``"surface"``, as in :func:`mesh_metrics` (for every
    protocol). ``gt_cull``: keep only the GT surface the scan's cameras saw
    (:meth:`GTCull.from_scan <simplerecon.evaluation.visibility.GTCull.from_scan>`; None: the full GT,
    as published). The result holds the metrics, ``pred_points``, ``gt_points``, ``gt_culled`` and
    ``gt_kept_fraction``.
    """
    if protocol not in PROTOCOLS:
        raise UserError(f"unknown protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}")
    if gt_points not in GT_POINT_MODES:
        raise UserError(f"unknown gt_points {gt_points!r}; use one of {', '.join(GT_POINT_MODES)}")
    if protocol == "atlas":
        if scan is None:
            raise ScanError("the atlas protocol needs the scan (GT cameras): pass scan")
        out = atlas_metrics(
            pred,
            gt,
            scan,
            threshold=threshold,
            frame_stride=frame_stride,
            gt_points=gt_points,
            seed=seed,
            gt_cull=gt_cull,
        )
        return {**_unused_cull(gt_cull), **out}  # an empty prediction's result has no cull keys of its own
    vol = _visibility_of(visibility)
    if vol is None and scan is not None:
        vol = VisibilityVolume.from_scan(scan, gt_mesh=gt, frame_stride=frame_stride)
    if protocol == "doubletake":
        if vol is None:
            raise ScanError("the doubletake protocol needs a visibility volume or the scan to build one")
        # DoubleTake: visible if sampled visibility > 0.5.
        dt = np.nextafter(DT_VISIBILITY_THRESHOLD, 1)
        return mesh_metrics(
            pred, gt, vol, n_points, threshold, seed, visibility_threshold=dt, gt_points=gt_points, gt_cull=gt_cull
        )
    return mesh_metrics(pred, gt, vol, n_points, threshold, seed, gt_points=gt_points, gt_cull=gt_cull)


def average_meshes(per_scene: dict[str, dict[str, float]]) -> dict[str, float]:
    """Plain mean over scenes of :data:`MESH_METRIC_KEYS` (the protocols' aggregation), plus ``n_scenes``."""
    out: dict[str, float] = {}
    for k in MESH_METRIC_KEYS:
        vals = [m[k] for m in per_scene.values() if k in m and np.isfinite(m[k])]
        out[k] = float(np.mean(vals)) if vals else math.nan
    out["n_scenes"] = len(per_scene)
    return out
