"""Synthetic-scan generation speed: frames per second and the time of a 300-frame scan.

Measures, in one run, the OpenGL (moderngl + EGL, llvmpipe on CPU) renderer against the
Open3D raycasting fallback (the baseline), at 512x384 and 640x480: scene set-up (room,
textures, trajectory, shadows), per-frame time split into render / camera effects / writing,
and the estimated time of a 300-frame scan on one process. Target: < 120 s per 300 frames.

    python benchmarks/synth_speed.py [--frames 40] [--seed 0] [--backends gl raycast]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


def bench(backend: str, width: int, height: int, frames: int, seed: int, out: Path) -> dict:
    import numpy as np

    from simplerecon.data.synthetic import SynthConfig, _Scene
    from simplerecon.data.synthetic.render import camera_effects
    from simplerecon.data.synthetic.writer import write_frame

    cfg = SynthConfig(seed, 300, width, height, backend=backend)
    t0 = time.perf_counter()
    sc = _Scene(cfg)
    setup = time.perf_counter() - t0
    t_render = t_fx = t_write = 0.0
    d = out / f"{backend}_{width}"
    for i in range(frames):
        a = time.perf_counter()
        rad, depth = sc.renderer.render(sc.poses[i])
        b = time.perf_counter()
        pose = sc.poses[i]
        colour = camera_effects(rad, np.random.default_rng([seed, 5, i]), vignetting=sc.vignetting, noise=sc.noise, white_balance=sc.wb)
        c = time.perf_counter()
        write_frame(d, i, colour, depth, pose)
        e = time.perf_counter()
        t_render += b - a
        t_fx += c - b
        t_write += e - c
    per = (t_render + t_fx + t_write) / frames
    sc.renderer.close()
    return {"backend": backend, "size": f"{width}x{height}", "setup": setup, "render": t_render / frames, "fx": t_fx / frames, "write": t_write / frames, "fps": 1.0 / per, "t300": setup + 300 * per}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40, help="frames timed per configuration")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backends", nargs="+", default=["gl", "raycast"])
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for w, h in ((512, 384), (640, 480)):
            for be in args.backends:
                rows.append(bench(be, w, h, args.frames if be == "gl" else max(5, args.frames // 4), args.seed, Path(tmp)))
    base = {r["size"]: r for r in rows if r["backend"] == "raycast"}
    print(f"cpu cores: {os.cpu_count()}  load average: {' '.join(f'{v:.1f}' for v in os.getloadavg())}  (1 process)")
    print(f"{'backend':8} {'size':8} {'setup s':>8} {'render ms':>10} {'fx ms':>7} {'write ms':>9} {'frames/s':>9} {'300 fr s':>9} {'speed-up':>9}")
    for r in rows:
        b = base.get(r["size"])
        ratio = f"{b['t300'] / r['t300']:.1f}x" if b else "-"
        print(f"{r['backend']:8} {r['size']:8} {r['setup']:8.2f} {r['render'] * 1e3:10.1f} {r['fx'] * 1e3:7.1f} {r['write'] * 1e3:9.1f} {r['fps']:9.2f} {r['t300']:9.1f} {ratio:>9}")
    print("speed-up: estimated 300-frame time of the raycast baseline / this row (same run, same machine)")


if __name__ == "__main__":
    main()
