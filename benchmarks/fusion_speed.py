"""TSDF fusion speed and memory: torch sparse blocks vs Open3D VoxelBlockGrid vs a dense torch grid.

All three run in the same process on the same frames (GT depth of a synthetic scan), for 256x192 and
640x480 depth at 4 cm and 2 cm voxels. Torch and Open3D integrate each frame in turn (torch, then
Open3D, frame by frame), ``--repeats`` times with fresh volumes; a frame's time is its fastest
repeat, the per-frame time the mean of those over all frames after two warm-up frames (robust to
other jobs on a shared machine: a burst of load hits both backends, and the best repeat drops it).
Memory is the voxel storage each backend holds at the end; mesh extraction is a full (cold)
extraction, and an incremental one after one more frame. The dense reference runs once. On CPU the
torch backend's voxel update is a C loop when a compiler is available (``simplerecon.core.native``);
"torch ops" times the same backend with its tensor-op update (the path a GPU runs).

``--threads``: ``torch.set_num_threads`` (torch's intra-op threads). Open3D's kernels have their
own OpenMP threads (compare its CPU and wall time). Linux autogroup scheduling gives each login
session an equal CPU share whatever its nice value, so while another job keeps the cores busy a
second thread gets little CPU (and can make torch slower); the load average is printed.

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/fusion_speed.py [--frames 20] [--threads 1]
        [--repeats 3] [--device cpu|cuda] [--scan DIR]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import trimesh

from simplerecon import load_scan
from simplerecon.core.geometry import invert_pose
from simplerecon.core.tables import format_table
from simplerecon.data.synthetic import generate_scan
from simplerecon.fusion import TSDFFuser
from simplerecon.fusion.tsdf_dense import DenseTSDFVolume


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def time_frames(integrate, frames, device: str, cpu: dict | None = None, key: str = "") -> float:
    """Mean wall seconds per frame (frames after two warm-up frames); ``cpu[key]``: mean process
    CPU seconds per frame (all threads; less disturbed than wall time on a shared machine)."""
    for f in frames[:2]:
        integrate(*f)
    _sync(device)
    t0, c0 = time.perf_counter(), time.process_time()
    for f in frames[2:]:
        integrate(*f)
    _sync(device)
    n = max(len(frames) - 2, 1)
    if cpu is not None:
        cpu[key] = (time.process_time() - c0) / n
    return (time.perf_counter() - t0) / n


def time_interleaved(fusers: dict, frames, device: str, repeats: int) -> tuple[dict, dict, dict]:
    """Wall and process-CPU ms per frame of each fuser factory in ``fusers``, integrating the frames
    in turn (frame i: every backend, then frame i + 1), ``repeats`` times with fresh volumes; per frame
    the fastest repeat, then the mean over frames after two warm-up frames. Returns the wall and CPU
    dicts and the fusers of the last repeat."""
    n = len(frames) - 2
    wall = {k: np.full(n, np.inf) for k in fusers}
    cpu = {k: np.full(n, np.inf) for k in fusers}
    last = {}
    for _ in range(max(repeats, 1)):
        live = {k: make() for k, make in fusers.items()}
        for f in live.values():
            for fr in frames[:2]:
                f.integrate(*fr)
        _sync(device)
        for i, fr in enumerate(frames[2:]):
            for k, f in live.items():
                t0, c0 = time.perf_counter(), time.process_time()
                f.integrate(*fr)
                _sync(device)
                wall[k][i] = min(wall[k][i], time.perf_counter() - t0)
                cpu[k][i] = min(cpu[k][i], time.process_time() - c0)
        last = live
    return (
        {k: 1000 * float(v.mean()) for k, v in wall.items()},
        {k: 1000 * float(v.mean()) for k, v in cpu.items()},
        last,
    )


def run(frames, bounds, voxel: float, device: str, o3d_device: str, repeats: int = 3) -> dict:
    out = {}

    def ops_only():  # the torch backend without its C voxel-update kernel (the GPU code path)
        f = TSDFFuser(voxel_size=voxel, backend="torch", device=device)
        f.volume.use_kernel = False
        return f

    makers = {
        "torch": lambda: TSDFFuser(voxel_size=voxel, backend="torch", device=device),
        "o3d": lambda: TSDFFuser(voxel_size=voxel, backend="open3d", device=o3d_device),
    }
    if not device.startswith("cuda"):
        makers["ops"] = ops_only
    wall, cpu, last = time_interleaved(makers, frames[:-1], device, repeats)
    out["torch_ms"], out["o3d_ms"] = wall["torch"], wall["o3d"]
    out["ops_ms"] = wall.get("ops", float("nan"))
    out["torch_cpu_ms"], out["o3d_cpu_ms"] = cpu["torch"], cpu["o3d"]
    fz, fo = last["torch"], last["o3d"]
    # torch sparse: meshing and memory
    t0 = time.perf_counter()
    mesh = fz.extract_mesh()
    out["torch_mesh_ms"] = 1000 * (time.perf_counter() - t0)
    fz.integrate(*frames[-1])
    t0 = time.perf_counter()
    fz.extract_mesh()
    out["torch_inc_mesh_ms"] = 1000 * (time.perf_counter() - t0)
    out["torch_MB"] = fz.memory_bytes() / 2**20
    out["blocks"] = fz.n_blocks
    out["faces"] = len(mesh.faces)
    # Open3D: meshing and memory
    t0 = time.perf_counter()
    fo.extract_mesh()
    out["o3d_mesh_ms"] = 1000 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    fo.volume.vbg.extract_triangle_mesh()
    out["o3d_native_mesh_ms"] = 1000 * (time.perf_counter() - t0)
    out["o3d_MB"] = fo.memory_bytes() / 2**20
    # dense reference (official-style: GT bounds +- 3 voxels)
    dense = DenseTSDFVolume(bounds[0] - 3 * voxel, bounds[1] + 3 * voxel, voxel, device=device)
    dense_frames = [(d, K, invert_pose(T)) for d, K, T in frames[:-1]]
    out["dense_ms"] = 1000 * time_frames(dense.integrate, dense_frames, device)
    t0 = time.perf_counter()
    dense.extract()
    out["dense_mesh_ms"] = 1000 * (time.perf_counter() - t0)
    out["dense_MB"] = dense.memory_bytes() / 2**20
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (see the module doc)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats; per frame the fastest counts")
    ap.add_argument("--device", default="cpu", help="torch device for the torch and dense fusers")
    ap.add_argument("--scan", type=Path, default=None, help="existing ScanNet-layout scan (default: synthesise)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tmp = None
    if args.scan is None:
        tmp = tempfile.TemporaryDirectory()
        args.scan = generate_scan(tmp.name, seed=0, n_frames=args.frames, width=640, height=480, backend="raycast")
    scan = load_scan(args.scan)
    gt = trimesh.load(scan.gt_mesh_path, process=False)
    bounds = (np.asarray(gt.bounds[0]), np.asarray(gt.bounds[1]))
    o3d_device = "cuda" if args.device.startswith("cuda") else "cpu"
    try:
        from simplerecon.fusion.tsdf_open3d import open3d_cuda_available

        if o3d_device == "cuda" and not open3d_cuda_available():
            o3d_device = "cpu"
    except ImportError:
        o3d_device = "cpu"
    dev_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else f"CPU, {args.threads} threads"
    print(
        f"# TSDF fusion benchmark: {len(scan.frames)} frames of {scan.name}; torch/dense on {args.device} "
        f"({dev_name}), Open3D on {o3d_device}; {args.repeats} interleaved repeats; "
        f"load average {os.getloadavg()[0]:.2f} at start"
    )
    cols = [
        "depth",
        "voxel",
        "torch ms",
        "o3d ms",
        "dense ms",
        "torch/o3d",
        "torch ops ms",
        "dense/torch",
        "torch cpu ms",
        "o3d cpu ms",
        "cpu torch/o3d",
        "torch MB",
        "o3d MB",
        "dense MB",
        "blocks",
        "mesh torch ms",
        "inc mesh ms",
        "mesh o3d-native ms",
        "mesh dense ms",
    ]
    rows = []
    for size in [(256, 192), (640, 480)]:
        frames = []
        for fr in scan.frames[: args.frames]:
            d, K = fr.load_depth(size=size)
            frames.append((d, K, fr.world_T_cam))
        for voxel in (0.04, 0.02):
            r = run(frames, bounds, voxel, args.device, o3d_device, args.repeats)
            rows.append(
                [
                    f"{size[0]}x{size[1]}",
                    f"{voxel * 100:.0f} cm",
                    f"{r['torch_ms']:.1f}",
                    f"{r['o3d_ms']:.1f}",
                    f"{r['dense_ms']:.1f}",
                    f"{r['torch_ms'] / r['o3d_ms']:.2f}",
                    f"{r['ops_ms']:.1f}",
                    f"{r['dense_ms'] / r['torch_ms']:.2f}",
                    f"{r['torch_cpu_ms']:.1f}",
                    f"{r['o3d_cpu_ms']:.1f}",
                    f"{r['torch_cpu_ms'] / r['o3d_cpu_ms']:.2f}",
                    f"{r['torch_MB']:.1f}",
                    f"{r['o3d_MB']:.1f}",
                    f"{r['dense_MB']:.1f}",
                    str(r["blocks"]),
                    f"{r['torch_mesh_ms']:.0f}",
                    f"{r['torch_inc_mesh_ms']:.0f}",
                    f"{r['o3d_native_mesh_ms']:.0f}",
                    f"{r['dense_mesh_ms']:.0f}",
                ]
            )
            print("  done", rows[-1][:2], file=sys.stderr, flush=True)
    print(format_table([dict(zip(cols, row)) for row in rows], cols, markdown=True))
    print(f"load average {os.getloadavg()[0]:.2f} at the end")
    print("ms: wall time per frame; cpu ms: process CPU time per frame (all threads). 'torch ops': the torch backend")
    print("without its C voxel-update kernel (CPU only; the code path a GPU runs). torch MB / o3d MB: allocated")
    print(
        "voxel storage (capacity; torch: + block index and work buffers); 'inc mesh': extraction after one more frame."
    )
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
