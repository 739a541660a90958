"""Fuse the GT depth of the shared synthetic scan; compare with its GT mesh (observed part)."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

import simplerecon
from simplerecon.fusion import TSDFFuser


def test_synthetic_scan_gt_depth_fuses_to_gt_mesh(synthetic_scan_dir):
    scan = simplerecon.load_scan(synthetic_scan_dir)
    f = TSDFFuser(voxel_size=0.04, max_depth=3.0)
    obs = []
    for fr in scan.frames:
        depth, K = fr.load_depth()
        color, _ = fr.load_color(size=(depth.shape[1], depth.shape[0]))
        f.integrate(depth, K, fr.world_T_cam, color_hw3=color)
        H, W = depth.shape
        v, u = np.meshgrid(np.arange(0, H, 2) + 0.5, np.arange(0, W, 2) + 0.5, indexing="ij")
        d = depth[::2, ::2]
        ok = np.isfinite(d) & (d < 2.8)
        p = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)[ok]
        obs.append(p @ fr.world_T_cam[:3, :3].T + fr.world_T_cam[:3, 3])
    mesh = f.extract_mesh()
    assert mesh.visual.kind == "vertex"
    gt = trimesh.load(scan.gt_mesh_path, process=False)
    gt_pts, _ = trimesh.sample.sample_surface(gt, 300_000, seed=0)
    pred, _ = trimesh.sample.sample_surface(mesh, 100_000, seed=0)
    d_pred, _ = cKDTree(gt_pts).query(pred)
    d_obs, _ = cKDTree(pred).query(np.concatenate(obs))
    P, R = (d_pred < 0.05).mean(), (d_obs < 0.05).mean()
    assert 2 * P * R / (P + R) >= 0.95, (P, R)
    assert 0.5 * (d_pred.mean() + d_obs.mean()) <= 0.02
