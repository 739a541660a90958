"""Live-mode throughput (keyframes per second of stream time) and memory over a long stream.

Throughput: the same synthetic stream (default 240 frames at 320x240, the shipped model) through
:class:`simplerecon.pipeline.live.LiveReconstructor` in several layouts of the 2 cores, in one run, each
after a warm-up: one worker with 2 intra-op threads (the baseline), one worker with 1 thread, and 2 depth
workers with 1 thread each (fusion and meshing on the calling thread). Frames are handed over as
functions that decode the PNG only for keyframes, as ``simplerecon live`` replays a scan. Columns:
keyframes per second over the whole stream (decode, keyframe decision, depth, fusion, mesh updates every
10 keyframes, final mesh), the ratio to the baseline, depth p50 / p95 per keyframe, and the largest
|Δ log depth| against the baseline's depth maps (another thread count changes only the order of float sums).

Memory (``--memory N``): N frames (default 10,000) streamed by walking the scan's frames forwards and
backwards (the camera keeps moving, so keyframes keep coming; the room stays the same, so the TSDF should
stop growing), with the process's RSS printed every ``--every`` frames; a flat RSS after the first pass
means no per-frame or per-keyframe growth (caches, logs, queues).

    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/live_throughput.py [--frames 240] [--size 320x240]
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python benchmarks/live_throughput.py --memory 10000 --workers 2 --threads 1
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch: busy-waiting threads are 10-30x slower under load

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from simplerecon import load_scan
from simplerecon.core.runtime import tune_cpu_allocator
from simplerecon.core.tables import format_table
from simplerecon.data.synthetic import generate_scan
from simplerecon.pipeline.live import LiveReconstructor
from simplerecon.pipeline.weights import load_pipeline_model

LAYOUTS = {"1 worker x 2 threads": (1, 2), "1 worker x 1 thread": (1, 1), "2 workers x 1 thread": (2, 1)}


def rss_mb() -> float:
    """Current resident set size of this process, MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def stream(model, frames, workers: int, threads: int, every: int = 10) -> tuple[float, dict, dict]:
    """Wall seconds of the whole stream, its latency summary and the depth map of each keyframe."""
    torch.set_num_threads(threads)
    live = LiveReconstructor(model, mesh_every=every, workers=workers)
    t0 = time.perf_counter()
    results = [live.add_frame(load, K, T, frame_id=fid) for fid, load, K, T in frames]
    live.finish()
    wall = time.perf_counter() - t0
    depths = {r.frame_id: r.depth for r in results if r.depth is not None}
    return wall, live.latency(), depths


def scan_frames(scan, size) -> list[tuple]:
    """(frame id, lazy colour loader, K at the model size, pose) of every frame."""
    return [(f.frame_id, (lambda f=f: f.load_color(size)[0]), f.K_at(size), f.world_T_cam) for f in scan.frames]


def throughput(model, frames, repeats: int) -> list[dict]:
    stream(model, frames[:30], 1, 2)  # warm-up: allocator, kernels
    runs = {name: [] for name in LAYOUTS}
    for _ in range(repeats):  # layouts take turns, so a burst of load hits all of them
        for name, (workers, threads) in LAYOUTS.items():
            runs[name].append(stream(model, frames, workers, threads))
    base_depths = runs[next(iter(LAYOUTS))][0][2]
    rows, base_rate = [], None
    for name, rs in runs.items():
        wall, lat, depths = sorted(rs, key=lambda r: r[0])[len(rs) // 2]
        rate = lat["predicted"] / wall
        base_rate = base_rate or rate
        dlog = max(float(np.nanmax(np.abs(np.log(depths[k]) - np.log(base_depths[k])))) for k in base_depths)
        rows.append(
            {
                "layout": name,
                "keyframes": lat["predicted"],
                "stream s": f"{wall:.1f}",
                "keyframes / s": f"{rate:.2f}",
                "vs baseline": f"{rate / base_rate:.2f}x",
                "depth p50 ms": f"{lat['depth']['p50_ms']:.0f}",
                "depth p95 ms": f"{lat['depth']['p95_ms']:.0f}",
                "fusion p50 ms": f"{lat['fusion']['p50_ms']:.1f}",
                "max |Δ log d| vs baseline": f"{dlog:.1e}",
            }
        )
    return rows


def memory(model, frames, n: int, workers: int, threads: int, every: int) -> list[dict]:
    """RSS every ``every`` frames over ``n`` frames walking the scan back and forth."""
    torch.set_num_threads(threads)
    live = LiveReconstructor(model, mesh_every=10, workers=workers)
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    rows, t0 = [], time.perf_counter()
    for i in range(n):
        fid, load, K, T = frames[order[i % len(order)]]
        live.add_frame(load, K, T, frame_id=f"{i}:{fid}")
        if (i + 1) % every == 0:
            rows.append(
                {
                    "frames": i + 1,
                    "keyframes": live.n_predicted,
                    "RSS MB": f"{rss_mb():.0f}",
                    "s": f"{time.perf_counter() - t0:.0f}",
                }
            )
            print(f"  {rows[-1]}", file=sys.stderr, flush=True)
    live.finish()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None, help="weights (default: the shipped model)")
    ap.add_argument("--frames", type=int, default=240)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--memory", type=int, default=0, metavar="N", help="stream N frames and report RSS instead")
    ap.add_argument("--workers", type=int, default=2, help="memory run: depth workers")
    ap.add_argument("--threads", type=int, default=1, help="memory run: intra-op threads")
    ap.add_argument("--every", type=int, default=500, help="memory run: report every N frames")
    args = ap.parse_args(argv)
    tune_cpu_allocator()
    model = load_pipeline_model(args.weights, "cpu")
    w, h = (int(v) for v in args.size.split("x"))
    cpu = next(
        (
            ln.split(":", 1)[1].strip()
            for ln in Path("/proc/cpuinfo").read_text().splitlines()
            if ln.startswith("model name")
        ),
        "unknown CPU",
    )
    with tempfile.TemporaryDirectory() as tmp:
        scan = load_scan(generate_scan(Path(tmp), seed=3, n_frames=args.frames, width=w, height=h))
        frames = scan_frames(scan, model.image_size)
        load = os.getloadavg()
        if args.memory:
            rows = memory(model, frames, args.memory, args.workers, args.threads, args.every)
            title = f"{args.memory} frames, {args.workers} workers x {args.threads} threads"
        else:
            rows = throughput(model, frames, args.repeats)
            title = f"{len(frames)} frames, median of {args.repeats}"
    print(
        f"live stream, {model.config.name} {model.image_size[0]}x{model.image_size[1]}, scan {w}x{h}, {title}; "
        f"{cpu}, {os.cpu_count()} cores; load average before {load[0]:.1f}, after {os.getloadavg()[0]:.1f}\n"
    )
    print(format_table(rows, markdown=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
