"""ATLAS-style mesh evaluation (ATLAS / NeuralRecon / VoRTX tables).

1. The predicted mesh is rendered (ray-cast, one ray per pixel centre) into **every** GT camera
   at the GT depth resolution.
2. Those depth maps are fused again into a TSDF (NeuralRecon's settings: 4 cm voxels,
   12 cm truncation, depth cut at 5 m) and a mesh is extracted: surface the GT cameras could not
   have seen (hole filling, far-away geometry) disappears.
3. The re-fused mesh vertices and the GT mesh vertices are voxel-downsampled at 2 cm
   (Open3D ``voxel_down_sample`` rule: points averaged per voxel, grid anchored at
   ``min - voxel / 2``).
4. Nearest neighbours both ways, **no clamp**, no visibility mask; threshold 5 cm.
   ``acc`` = mean pred -> GT ("dist1"), ``comp`` = mean GT -> pred ("dist2"),
   ``chamfer`` = (acc + comp) / 2, precision / recall / fscore as usual.

The TSDF used here is a small dense one internal to evaluation (:class:`_DenseTSDF`): weight 1
per observation, running average, marching cubes only on cubes whose 8 corners were observed
(as Open3D does), which can give double-walled surfaces for thin structures, the known bias of
this protocol (Atlas#24).

Poses are ``world_T_cam`` (camera -> world), metres.
"""

from __future__ import annotations

import logging

import numpy as np

from simplerecon.data.scan import ScanError
from simplerecon.evaluation.mesh import empty_prediction_metrics, load_mesh, point_metrics
from simplerecon.evaluation.raycast import MeshRaycaster
from simplerecon.geometry import invert_pose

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


class _DenseTSDF:
    """Minimal dense TSDF (internal to evaluation). Voxel centres at origin + voxel * (i, j, k)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, voxel_size: float, trunc: float, max_depth: float):
        import torch

        self.voxel = float(voxel_size)
        self.trunc = float(trunc)
        self.max_depth = float(max_depth)
        self.origin = np.asarray(lo, dtype=np.float64)
        self.dims = np.maximum(np.ceil((np.asarray(hi) - self.origin) / voxel_size).astype(np.int64) + 1, 2)
        n = int(np.prod(self.dims))
        if n > 200_000_000:
            raise ScanError(f"re-fusion grid too large ({self.dims.tolist()} voxels of {voxel_size} m)")
        ii, jj, kk = np.meshgrid(*(np.arange(d) for d in self.dims), indexing="ij")
        pts = np.stack([ii.ravel(), jj.ravel(), kk.ravel()], 1) * self.voxel + self.origin
        self._pts = torch.from_numpy(pts.astype(np.float32))
        self.tsdf = torch.ones(n, dtype=torch.float32)
        self.weight = torch.zeros(n, dtype=torch.float32)

    def integrate(self, depth_hw: np.ndarray, K_33: np.ndarray, world_T_cam: np.ndarray) -> None:
        import torch

        d = np.asarray(depth_hw, dtype=np.float32)
        d = np.where(np.isfinite(d) & (d > 0) & (d <= self.max_depth), d, np.nan).astype(np.float32)
        H, W = d.shape
        P = np.asarray(K_33, dtype=np.float64)[:3, :3] @ invert_pose(np.asarray(world_T_cam, dtype=np.float64))[:3]
        P = torch.from_numpy(P.astype(np.float32))
        cam = self._pts @ P[:, :3].T + P[:, 3]
        z = cam[:, 2]
        front = z > 1e-6
        zs = torch.where(front, z, torch.ones_like(z))
        u = torch.floor(cam[:, 0] / zs)
        v = torch.floor(cam[:, 1] / zs)
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        pix = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).to(torch.int64)
        ds = torch.from_numpy(d.reshape(-1))[pix]
        sdf = ds - z
        upd = inside & torch.isfinite(ds) & (sdf >= -self.trunc)
        if not bool(upd.any()):
            return
        t_new = torch.clamp(sdf[upd] / self.trunc, max=1.0)
        w_old = self.weight[upd]
        self.tsdf[upd] = (self.tsdf[upd] * w_old + t_new) / (w_old + 1.0)
        self.weight[upd] = w_old + 1.0

    def extract_vertices(self) -> np.ndarray:
        """Marching-cubes vertices (world m) on cubes whose 8 corners were observed."""
        from skimage import measure

        X, Y, Z = (int(x) for x in self.dims)
        t = self.tsdf.numpy().reshape(X, Y, Z)
        obs = self.weight.numpy().reshape(X, Y, Z) > 0
        cube = np.zeros_like(obs)
        c = obs[:-1, :-1, :-1].copy()
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    c &= obs[dx : X - 1 + dx, dy : Y - 1 + dy, dz : Z - 1 + dz]
        cube[:-1, :-1, :-1] = c
        if not cube.any():
            return np.zeros((0, 3))
        tv = t[cube]
        if not (tv.min() < 0 < tv.max()):
            return np.zeros((0, 3))
        try:
            verts, _, _, _ = measure.marching_cubes(t, level=0.0, mask=cube, allow_degenerate=False)
        except (ValueError, RuntimeError):
            return np.zeros((0, 3))
        # Keep only vertices whose edge joins two observed voxels (robust to the mask convention).
        lo = np.clip(np.floor(verts).astype(np.int64), 0, self.dims - 1)
        hi = np.clip(np.ceil(verts).astype(np.int64), 0, self.dims - 1)
        ok = obs[lo[:, 0], lo[:, 1], lo[:, 2]] & obs[hi[:, 0], hi[:, 1], hi[:, 2]]
        return verts[ok] * self.voxel + self.origin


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
    lo = mesh.bounds[0] - 2 * trunc
    hi = mesh.bounds[1] + 2 * trunc
    tsdf = _DenseTSDF(lo, hi, voxel_size, trunc, max_depth)
    caster = MeshRaycaster(mesh)
    for K, T, size in cameras:
        tsdf.integrate(caster.render_depth(K, T, size), K, T)
    return tsdf.extract_vertices()


def scan_cameras(scan, frame_stride: int = 1):
    """(K_33, world_T_cam, (w, h)) of the scan's GT depth cameras (colour camera if no depth K)."""
    out = []
    for f in list(scan.frames)[:: max(1, int(frame_stride))]:
        if f.depth_K is not None:
            out.append((np.asarray(f.depth_K), f.world_T_cam, tuple(f.depth_K_size)))
        else:
            out.append((np.asarray(f.K), f.world_T_cam, tuple(f.K_size)))
    return out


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
) -> dict[str, float]:
    """ATLAS-protocol metrics (module docstring) of a predicted mesh against a GT mesh.

    Args:
        pred: predicted mesh (path or Trimesh); missing / empty scores as
            :func:`~simplerecon.evaluation.mesh.empty_prediction_metrics`.
        gt: GT mesh (path or Trimesh); its vertices are used.
        scan: :class:`~simplerecon.data.scan.Scan` giving the GT cameras (``world_T_cam``).
        threshold: precision / recall threshold (m).
        downsample: voxel size (m) of the downsampling of both point sets.
        voxel_size, trunc, max_depth: re-fusion TSDF settings (m).
        frame_stride: use every n-th camera (1 = all, the protocol).

    Returns:
        dict ``acc``, ``comp``, ``chamfer`` (m, unclamped), ``precision``, ``recall``, ``fscore``.
    """
    gt_mesh = load_mesh(gt, what="GT mesh")
    if len(gt_mesh.vertices) == 0:
        raise ScanError(f"{gt}: GT mesh has no vertices")
    pred_mesh = None if pred is None else load_mesh(pred, what="predicted mesh", missing_ok=True)
    if pred_mesh is None or len(pred_mesh.faces) == 0:
        log.warning("predicted mesh %s missing or without faces: scored as empty", pred)
        return empty_prediction_metrics(1.0)
    cams = scan_cameras(scan, frame_stride)
    if not cams:
        raise ScanError(f"{scan.root}: scan {scan.name} has no cameras for re-fusion")
    verts = refuse_mesh(pred_mesh, cams, voxel_size=voxel_size, trunc=trunc, max_depth=max_depth)
    pred_pts = voxel_downsample(verts, downsample)
    gt_pts = voxel_downsample(np.asarray(gt_mesh.vertices), downsample)
    if len(pred_pts) == 0:
        return empty_prediction_metrics(1.0)
    return point_metrics(pred_pts, gt_pts, None, threshold=threshold, clamp=None)
