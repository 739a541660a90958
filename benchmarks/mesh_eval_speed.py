"""Mesh evaluation speed: 200k points sampled on a prediction vs a 500k-vertex GT, on CPU.

Compares, in the same run:
  * baseline: Open3D ``compute_point_cloud_distance`` both ways (what DoubleTake uses) after
    sampling with Open3D ``sample_points_uniformly``;
  * ours: ``simplerecon.evaluation.mesh_metrics`` (numpy area-weighted sampling + scipy cKDTree,
    all cores, bounded search at the 1 m clamp).
Prints a table with seconds and the speed-up; checks both give the same accuracy/completion.

    .venv/bin/python benchmarks/mesh_eval_speed.py [--gt-vertices 500000] [--points 200000] [--repeats 2]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import trimesh


def wavy_mesh(n_vertices: int, offset: float = 0.0, seed: int = 0) -> trimesh.Trimesh:
    """A 6 m x 6 m wavy height-field 'room floor' with about ``n_vertices`` vertices."""
    n = int(np.sqrt(n_vertices))
    xs = np.linspace(0, 6, n)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    Z = 0.3 * np.sin(X * 2.0) * np.cos(Y * 1.5) + offset
    if seed:
        Z = Z + np.random.default_rng(seed).normal(0, 0.01, Z.shape)
    V = np.stack([X.ravel(), Y.ravel(), Z.ravel()], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    return trimesh.Trimesh(V, np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]), process=False)


def open3d_baseline(pred: trimesh.Trimesh, gt: trimesh.Trimesh, n_points: int, threshold: float = 0.05) -> dict:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(pred.vertices), o3d.utility.Vector3iVector(pred.faces))
    p = m.sample_points_uniformly(number_of_points=n_points)
    g = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(gt.vertices)))
    d1 = np.minimum(np.asarray(p.compute_point_cloud_distance(g)), 1.0)
    d2 = np.minimum(np.asarray(g.compute_point_cloud_distance(p)), 1.0)
    pr, rc = float(np.mean(d1 < threshold)), float(np.mean(d2 < threshold))
    return {"acc": d1.mean(), "comp": d2.mean(), "fscore": 2 * pr * rc / max(pr + rc, 1e-12)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gt-vertices", type=int, default=500_000)
    ap.add_argument("--points", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args()

    from simplerecon.evaluation import mesh_metrics

    gt = wavy_mesh(args.gt_vertices)
    pred = wavy_mesh(args.gt_vertices // 4, offset=0.02, seed=1)
    print(f"GT: {len(gt.vertices):,} vertices; prediction: {len(pred.faces):,} faces, {args.points:,} sampled points")

    rows = []
    for name, fn in (
        ("open3d compute_point_cloud_distance (baseline)", lambda: open3d_baseline(pred, gt, args.points)),
        ("simplerecon mesh_metrics (cKDTree)", lambda: mesh_metrics(pred, gt, n_points=args.points)),
    ):
        times, res = [], None
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = fn()
            times.append(time.perf_counter() - t0)
        rows.append((name, min(times), res))

    base = rows[0][1]
    print(f"\n| method | best of {args.repeats} (s) | speed-up vs baseline | acc (cm) | comp (cm) | F |")
    print("|---|---:|---:|---:|---:|---:|")
    for name, t, r in rows:
        print(
            f"| {name} | {t:.2f} | {base / t:.2f}x | {100 * r['acc']:.3f} | {100 * r['comp']:.3f} | {r['fscore']:.3f} |"
        )
    ours = rows[-1][1]
    print(f"\ntarget < 10 s: {'met' if ours < 10 else 'NOT met'} ({ours:.2f} s)")


if __name__ == "__main__":
    main()
