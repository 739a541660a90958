"""Synthetic-scan generation speed: frames per second and the time of a 300-frame scan.

Measures, in one run, the OpenGL renderer (moderngl + EGL; Mesa llvmpipe on a CPU-only machine;
camera effects on the GPU) against the baseline, the Open3D raycasting fallback (NumPy shading
and camera effects), at 512x384 and 640x480: scene set-up (room, textures, trajectory, shadow
baking), per-frame render+effects and file writing, frames per second and the estimated time
of a 300-frame scan in one process. ``--full`` also times a real 300-frame ``generate_scan``
with all cores (workers = CPU count). Target: < 120 s per 300-frame scan.

    python benchmarks/synth_speed.py [--frames 30] [--seed 0] [--full]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def bench(backend: str, width: int, height: int, frames: int, seed: int, out: Path) -> dict:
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
        "what": backend,
        "size": f"{width}x{height}",
        "setup": setup,
        "frame": t_frame / frames,
        "write": t_write / frames,
        "cpu": cpu,
        "fps": 1.0 / per,
        "t300": setup + 300 * per,
    }


def full_run(width: int, height: int, seed: int, out: Path) -> dict:
    from simplerecon.data.synthetic import generate_scan

    workers = os.cpu_count() or 1
    t0 = time.perf_counter()
    generate_scan(out / "full", seed, 300, width, height, workers=workers)
    t = time.perf_counter() - t0
    return {
        "what": f"cli x{workers}",
        "size": f"{width}x{height}",
        "setup": float("nan"),
        "frame": float("nan"),
        "write": float("nan"),
        "cpu": float("nan"),
        "fps": 300 / t,
        "t300": t,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="frames timed per configuration (raycast: a quarter)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--full", action="store_true", help="also generate a real 300-frame scan at 640x480 with all cores")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((512, 384), (640, 480)):
            for be in ("raycast", "gl"):
                rows.append(
                    bench(be, w, h, args.frames if be == "gl" else max(4, args.frames // 4), args.seed, Path(tmp))
                )
        if args.full:
            rows.append(full_run(640, 480, args.seed, Path(tmp)))
    base = {r["size"]: r for r in rows if r["what"] == "raycast"}
    print(f"cpu cores: {os.cpu_count()}  load average at end: {' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    print(
        f"{'renderer':9} {'size':8} {'setup s':>8} {'frame ms':>9} {'write ms':>9} {'cpu ms':>7} {'frames/s':>9} {'300 fr s':>9} {'vs raycast':>10}"
    )
    for r in rows:
        b = base.get(r["size"])
        ratio = f"{b['t300'] / r['t300']:.1f}x" if b else "-"
        print(
            f"{r['what']:9} {r['size']:8} {r['setup']:8.2f} {r['frame'] * 1e3:9.1f} {r['write'] * 1e3:9.1f} {r['cpu'] * 1e3:7.0f} {r['fps']:9.2f} {r['t300']:9.1f} {ratio:>10}"
        )
    print("cpu ms = CPU time per frame, all threads of the process (less sensitive to other load than wall time)")
    print("frame = render + camera effects; 300 fr s = setup + 300 x (frame + write), one process (cli row: measured)")
    print("vs raycast: estimated 300-frame time of the raycast baseline / this row (same run, same machine)")


if __name__ == "__main__":
    main()
