"""ATLAS-style mesh evaluation (ATLAS / NeuralRecon / VoRTX tables).

1. The predicted mesh is rendered (ray-cast, one ray per pixel centre) into **every** GT camera
   at the GT depth resolution.
2. Those depth maps are fused again into a TSDF (NeuralRecon's settings: 4 cm voxels,
   12 cm truncation, depth cut at 5 m) and a mesh is extracted: surface the GT cameras could not
   have seen (hole filling, far-away geometry) disappears.
3. The re-fused mesh vertices and the GT mesh vertices (or, for a GT mesh too coarse for the
   threshold, samples of its surface: ``gt_points`` as in
   :func:`~simplerecon.evaluation.points.gt_point_set`) are voxel-downsampled at 2 cm
   (Open3D ``voxel_down_sample`` rule: points averaged per voxel, grid anchored at
   ``min - voxel / 2``).
4. Nearest neighbours both ways, **no clamp**, no visibility mask; threshold 5 cm.
   ``acc`` = mean pred -> GT ("dist1"), ``comp`` = mean GT -> pred ("dist2"),
   ``chamfer`` = (acc + comp) / 2, precision / recall / fscore as usual.

The TSDF used here is :class:`simplerecon.fusion.TSDFFuser` with the Open3D ``VoxelBlockGrid``
backend (sparse blocks, no bounds needed; weight 1 per observation, running average, as ATLAS /
NeuralRecon fuse with Open3D), meshed single-walled: marching cubes only on cubes whose 8 corners
were observed. Thin structures can still come out double-walled, the known bias of this protocol
(Atlas#24).

A prediction without faces (a point cloud) cannot be rendered: it scores as an empty prediction.
Besides the metrics, a result holds ``pred_points`` and ``gt_points``: what was scored, in words.

Poses are ``world_T_cam`` (camera -> world), metres.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from simplerecon.core.errors import ScanError
from simplerecon.core.mesh import load_mesh
from simplerecon.evaluation.points import empty_prediction_metrics, gt_point_set, point_metrics
from simplerecon.evaluation.raycast import MeshRaycaster
from simplerecon.evaluation.visibility import GTCull, apply_gt_cull
from simplerecon.fusion.fuser import TSDFFuser

log = logging.getLogger(__name__)

__all__ = ["voxel_downsample", "refuse_mesh", "atlas_metrics"]


def voxel_downsample(points_n3: np.ndarray, voxel_size: float = 0.02) -> np.ndarray:
    """Average the points falling into each voxel (m), as Open3D ``voxel_down_sample``.

    Voxel index = floor((p - (min(p) - voxel / 2)) / voxel). Output order: sorted voxel index.
    """
    p = np.asarray(points_n3, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return p
    lo = p.min(0) - 0.5 * voxel_size
    idx = np.floor((p - lo) / voxel_size).astype(np.int64)
    dims = idx.max(0) + 1
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    cnt = np.bincount(inv, minlength=len(uniq)).astype(np.float64)
    out = np.stack([np.bincount(inv, weights=p[:, c], minlength=len(uniq)) for c in range(3)], 1)
    return out / cnt[:, None]


def refuse_mesh(
    mesh,
    cameras,
    voxel_size: float = 0.04,
    trunc: float = 0.12,
    max_depth: float = 5.0,
) -> np.ndarray:
    """Render ``mesh`` into every camera and fuse the depths again; returns the re-fused vertices [N, 3] (m).

    Args:
        mesh: ``trimesh.Trimesh``.
        cameras: iterable of (K_33, world_T_cam_44, (width, height)).
        voxel_size, trunc, max_depth: TSDF settings (m); NeuralRecon uses 0.04, 0.12, 5.0.
    """
    cameras = list(cameras)
    if len(mesh.faces) == 0 or not cameras:
        return np.zeros((0, 3))
    fuser = TSDFFuser(voxel_size=voxel_size, max_depth=max_depth, backend="open3d", trunc_voxels=trunc / voxel_size)
    caster = MeshRaycaster(mesh)
    for K, T, size in cameras:
        fuser.integrate(caster.render_depth(K, T, size), K, T)
    verts = np.asarray(fuser.extract_mesh(single_walled=True).vertices, dtype=np.float64)
    return verts.reshape(-1, 3)


def scan_cameras(scan, frame_stride: int = 1):
    """(K_33, world_T_cam, (w, h)) of the scan's GT depth cameras (colour camera if no depth K)."""
    out = []
    for f in list(scan.frames)[:: max(1, int(frame_stride))]:
        if f.depth_K is not None:
            out.append((np.asarray(f.depth_K), f.world_T_depth_cam, tuple(f.depth_K_size)))
        else:
            out.append((np.asarray(f.K), f.world_T_cam, tuple(f.K_size)))
    return out


def _empty(pred, pred_mesh) -> dict[str, Any]:
    """The empty result, with why the prediction scored as empty."""
    if pred_mesh is None:
        what = "no prediction" if pred is None else f"missing prediction ({pred})"
    elif len(pred_mesh.vertices):
        what = (
            f"{len(pred_mesh.vertices):,} points of a point cloud (no faces): the atlas protocol renders a mesh "
            "into the GT cameras"
        )
    else:
        what = "empty prediction (no vertices)"
    log.warning("%s: %s: scored as the protocol's empty result", pred, what)
    out: dict[str, Any] = empty_prediction_metrics(1.0)
    return {**out, "pred_points": f"{what}: scored as the protocol's empty result", "gt_points": "not used"}


def atlas_metrics(
    pred,
    gt,
    scan,
    threshold: float = 0.05,
    downsample: float = 0.02,
    voxel_size: float = 0.04,
    trunc: float = 0.12,
    max_depth: float = 5.0,
    frame_stride: int = 1,
    gt_points: str = "auto",
    seed: int = 0,
    gt_cull: GTCull | None = None,
) -> dict[str, Any]:
    """ATLAS-protocol metrics (module docstring) of a predicted mesh against a GT mesh.

    Args:
        pred: predicted mesh (path or Trimesh); missing / empty / without faces scores as
            :func:`~simplerecon.evaluation.points.empty_prediction_metrics`.
        gt: GT mesh (path or Trimesh); its vertices are used (see ``gt_points``).
        scan: :class:`~simplerecon.data.scan.Scan` giving the GT cameras (``world_T_cam``).
        threshold: precision / recall threshold (m).
        downsample: voxel size (m) of the downsampling of both point sets.
        voxel_size, trunc, max_depth: re-fusion TSDF settings (m).
        frame_stride: use every n-th camera (1 = all, the protocol).
        gt_points: ``"auto"`` | ``"vertices"`` | ``"surface"``: the GT point set before downsampling
            (:func:`~simplerecon.evaluation.points.gt_point_set`; ``seed`` seeds its samples).
        gt_cull: None (the full GT), or measure ``comp`` / ``recall`` on the GT points the scan's
            cameras saw (culled before downsampling; :class:`~simplerecon.evaluation.visibility.GTCull`).

    Returns:
        dict ``acc``, ``comp``, ``chamfer`` (m, unclamped), ``precision``, ``recall``, ``fscore``,
        ``pred_points``, ``gt_points`` (and, when GT points were scored, ``gt_culled`` and
        ``gt_kept_fraction``).
    """
    gt_mesh = load_mesh(gt, what="GT mesh")
    if len(gt_mesh.vertices) == 0:
        raise ScanError(f"{gt}: GT mesh has no vertices")
    pred_mesh = None if pred is None else load_mesh(pred, what="predicted mesh", missing_ok=True)
    if pred_mesh is None or len(pred_mesh.faces) == 0:
        return _empty(pred, pred_mesh)
    cams = scan_cameras(scan, frame_stride)
    if not cams:
        raise ScanError(f"{scan.root}: scan {scan.name} has no cameras for re-fusion")
    verts = refuse_mesh(pred_mesh, cams, voxel_size=voxel_size, trunc=trunc, max_depth=max_depth)
    pred_pts = voxel_downsample(verts, downsample)
    if len(pred_pts) == 0:
        log.warning("%s: re-fusion into the GT cameras left no surface: scored as the protocol's empty result", pred)
        out: dict[str, Any] = empty_prediction_metrics(1.0)
        what = "nothing left after re-fusion into the GT cameras: scored as the protocol's empty result"
        return {**out, "pred_points": what, "gt_points": "not used"}
    gt_name = gt if not hasattr(gt, "vertices") else "GT mesh"
    gt_raw, gt_desc = gt_point_set(gt_mesh, gt_points, threshold, seed, name=str(gt_name))
    gt_seen, gt_desc, culled = apply_gt_cull(gt_cull, gt_raw, gt_desc, gt_mesh, seed)
    gt_pts = voxel_downsample(gt_raw, downsample)
    gt_seen = gt_pts if gt_cull is None else voxel_downsample(gt_seen, downsample)
    out = point_metrics(pred_pts, gt_pts, None, threshold=threshold, clamp=None, gt_complete=gt_seen)
    pred_desc = f"{len(pred_pts):,} points: the re-fused mesh's vertices, {downsample:g} m voxel-downsampled"
    gt_desc = f"{gt_desc}, {downsample:g} m voxel-downsampled"
    return {**out, "pred_points": pred_desc, "gt_points": gt_desc, **culled}
