"""Synthetic-scan generation speed: per-frame cost of each renderer, and whole ``simplerecon synth`` runs.

Part 1 (per frame, one process): the OpenGL renderer (moderngl + EGL; Mesa llvmpipe on a CPU-only
machine; camera effects on the GPU) against the baseline, the Open3D raycasting fallback (NumPy
shading and camera effects): scene set-up, render + effects, file writing, frames per second.

Part 2 (whole runs): the real command, ``simplerecon synth OUT --scenes 1 --frames N --seed S``
at 640x480 with the default workers, over several seeds and frame counts, with the ray-cast
backend on the first seed and frame count as the baseline. One camera pose can stall a GL
worker (issue 38: frame 59 of seed 5's 60-frame path took the watchdog's 120 s): a median
hides that, so each run reports its wall time, the longest time no frame was written (from the
pose files' times) and the frames its ``synth_summary.json`` lists as ray cast.

    python benchmarks/synth_speed.py [--frames 30] [--seeds 5,0,1] [--frame-counts 40,60,61] [--skip-frames]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from simplerecon.core.tables import format_table


def bench(backend: str, width: int, height: int, frames: int, seed: int, out: Path) -> dict:
    """Per-frame cost of ``backend`` in this process: set-up, render + effects, writing (seconds)."""
    from simplerecon.data.synthetic import SynthConfig, _Scene
    from simplerecon.data.synthetic.writer import write_frame

    cfg = SynthConfig(seed, 300, width, height, backend=backend)
    t0 = time.perf_counter()
    sc = _Scene(cfg)
    setup = time.perf_counter() - t0
    t_frame = t_write = 0.0
    d = out / f"{backend}_{width}"
    c0 = time.process_time()
    for i in range(frames):
        a = time.perf_counter()
        colour, depth, pose = sc.frame(i)
        b = time.perf_counter()
        write_frame(d, i, colour, depth, pose)
        t_frame += b - a
        t_write += time.perf_counter() - b
    cpu = (time.process_time() - c0) / frames
    sc.renderer.close()
    per = (t_frame + t_write) / frames
    return {
        "renderer": backend,
        "size": f"{width}x{height}",
        "setup s": setup,
        "frame ms": 1e3 * t_frame / frames,
        "write ms": 1e3 * t_write / frames,
        "cpu ms": 1e3 * cpu,
        "frames/s": 1.0 / per,
        "300 fr s": setup + 300 * per,
    }


def cli_run(seed: int, frames: int, width: int, height: int, backend: str, out: Path) -> dict:
    """One ``simplerecon synth`` run in a fresh process: wall time, the gaps between written
    frames (start: launch to the first frame) and the frames its summary lists as ray cast."""
    exe = Path(sys.executable).with_name("simplerecon")
    cmd = [str(exe), "synth", str(out), "--scenes", "1", "--frames", str(frames), "--seed", str(seed)]
    cmd += ["--width", str(width), "--height", str(height), "--backend", backend, "--no-progress"]
    t0 = time.time()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    wall = time.time() - t0
    scene = out / f"synth_{seed:05d}"
    written = np.sort([p.stat().st_mtime for p in (scene / "sensor_data").glob("*.pose.txt")])
    gaps = np.diff(np.concatenate([[t0], written]))
    try:
        cast = ",".join(
            str(r["frame"]) for r in json.loads((scene / "synth_summary.json").read_text())["raycast_frames"]
        )
    except (OSError, KeyError, ValueError):
        cast = "?"  # written by a version without the summary
    return {
        "run": f"{backend} seed {seed}",
        "frames": frames,
        "wall s": wall,
        "frames/s": frames / wall,
        "start s": float(gaps[0]),
        "gap p50 ms": 1e3 * float(np.median(gaps[1:])),
        "gap p95 ms": 1e3 * float(np.percentile(gaps[1:], 95)),
        "gap max s": float(gaps[1:].max()),
        "ray cast": cast or "none",
        "_per_frame": wall / frames,
    }


def _cpu_name() -> str:
    """The CPU model from /proc/cpuinfo ("unknown CPU" elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def whole_runs(seeds: list[int], counts: list[int], width: int, height: int, tmp: Path) -> list[dict]:
    """The ray-cast baseline (first seed and count), then every GL run; adds "vs raycast": the
    baseline's seconds per frame over the run's (the same run of this script, same machine)."""
    rows = [cli_run(seeds[0], counts[0], width, height, "raycast", tmp / "base")]
    for seed in seeds:
        for n in counts:
            rows.append(cli_run(seed, n, width, height, "gl", tmp / f"gl_{seed}_{n}"))
    for r in rows:
        r["vs raycast"] = f"{rows[0]['_per_frame'] / r['_per_frame']:.1f}x"
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="frames timed per renderer in part 1 (raycast: a quarter)")
    ap.add_argument("--seed", type=int, default=0, help="scene of part 1")
    ap.add_argument("--seeds", default="5,0,1", help="scenes of the whole runs (part 2)")
    ap.add_argument("--frame-counts", default="40,60,61", help="frame counts of the whole runs (part 2)")
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--skip-frames", action="store_true", help="only the whole runs (part 2)")
    args = ap.parse_args()
    seeds = [int(v) for v in args.seeds.split(",")]
    counts = [int(v) for v in args.frame_counts.split(",")]
    print(f"{_cpu_name()}, {os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f} at start")
    with tempfile.TemporaryDirectory() as tmp:
        if not args.skip_frames:
            rows = []
            for w, h in ((512, 384), (640, 480)):
                for be in ("raycast", "gl"):
                    n = args.frames if be == "gl" else max(4, args.frames // 4)
                    rows.append(bench(be, w, h, n, args.seed, Path(tmp)))
            base = {r["size"]: r for r in rows if r["renderer"] == "raycast"}
            for r in rows:
                r["vs raycast"] = f"{base[r['size']]['300 fr s'] / r['300 fr s']:.1f}x"
            print("\nper frame, one process (300 fr s = set-up + 300 x (frame + write)):")
            print(format_table(rows, digits=2))
        runs = whole_runs(seeds, counts, args.width, args.height, Path(tmp))
    print(f"\nwhole `simplerecon synth` runs at {args.width}x{args.height}, {os.cpu_count()} workers:")
    print(format_table(runs, [k for k in runs[0] if not k.startswith("_")], digits=2))
    gl = runs[1:]
    worst = max(gl, key=lambda r: r["gap max s"])
    print(
        f"GL runs: wall {min(r['wall s'] for r in gl):.1f}-{max(r['wall s'] for r in gl):.1f} s; longest time "
        f"without a frame {worst['gap max s']:.2f} s ({worst['run']}, {worst['frames']} frames); "
        f"runs with frames ray cast: {sum(r['ray cast'] not in ('none', '?') for r in gl)} of {len(gl)}"
    )
    print(f"load average {os.getloadavg()[0]:.2f} at end")
    print("gap = time between two frames written (both workers together); start = launch to the first frame")


if __name__ == "__main__":
    main()
