"""Data-layer speed: scan loading and tuple generation, each against a baseline in the same run.

    .venv/bin/python benchmarks/bench_data.py [--frames 1000]

Rows:
* load_scan (lazy: lists files, reads pose text) vs. a baseline that also opens every colour
  and depth image (what an eager loader does).
* dense tuples with the vectorised pairwise pose measures vs. a baseline computing every pose
  distance with relative_pose + pose_distance per pair (a per-frame-loop implementation).
"""

from __future__ import annotations

import argparse
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np


def _timeit(fn, repeat=3):
    best = float("inf")
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1000)
    args = ap.parse_args()
    from simplerecon.core.geometry import make_K, pose_distance, relative_pose, rotation_matrix
    from simplerecon.data.formats import load_scan
    from simplerecon.data.formats.writers import write_scannet
    from simplerecon.data.keyframes import select_sources
    from simplerecon.data.scan import read_color, read_depth_raw
    from simplerecon.data.tuples import dense_tuples

    n = args.frames
    rng = np.random.default_rng(0)
    poses = np.stack([np.eye(4)] * n)
    p, ang = np.zeros(3), 0.0
    for i in range(n):
        p = p + rng.normal(0, 0.01, 3)
        ang += rng.normal(0, 0.01)
        poses[i, :3, :3] = rotation_matrix([0, 0, 1], ang)
        poses[i, :3, 3] = p
    colors = [np.full((480, 640, 3), 128, np.uint8)] * n
    depths = [np.full((480, 640), 2.0)] * n
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = write_scannet(Path(tmp), "scene0000_00", colors, poses, make_K(577, 577, 320, 240, False), depths)

        def eager():
            s = load_scan(d)
            for f in s:
                read_color(f.color_path)
                read_depth_raw(f.depth_path)
            return s

        t_base, _ = _timeit(eager, repeat=1)
        t_new, scan = _timeit(lambda: load_scan(d))
        rows.append((f"load_scan, {n} frames 640x480", t_base, t_new))

    sub = scan.subset(range(min(n, 300)))
    P = sub.poses()

    def naive_dense():
        # per-pair pose distances (baseline) with the same acceptance rule, walking backwards
        out = []
        for ref in range(len(P)):
            acc = []
            for j in range(ref - 1, -1, -1):
                if all(pose_distance(relative_pose(P[k], P[j]))[0] >= 0.1 for k in [ref, *acc]):
                    acc.append(j)
                    if len(acc) == 30:
                        break
            if acc:
                out.append(select_sources(P[ref], P[acc], 7))
        return out

    t_base, _ = _timeit(naive_dense, repeat=1)
    t_new, _ = _timeit(lambda: dense_tuples(sub), repeat=1)
    rows.append((f"dense tuples, {len(P)} frames", t_base, t_new))

    print(f"{'case':<36} {'baseline s':>11} {'new s':>9} {'speed-up':>9}")
    for name, b, t in rows:
        print(f"{name:<36} {b:>11.3f} {t:>9.3f} {b / t:>8.1f}x")


if __name__ == "__main__":
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        main()
