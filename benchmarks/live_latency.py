"""Live-mode per-frame latency: depth with the matching-feature cache (new) vs recomputing (baseline).

Both runs use the same model and the same synthetic scan, in the same process, frame by frame
through :class:`simplerecon.pipeline.live.LiveReconstructor`. Prints p50 / p95 / mean per keyframe
of depth, fusion and mesh updates, and the cache speed-up ratio.

    .venv/bin/python benchmarks/live_latency.py [--weights PATH|PRESET] [--frames 60] [--size 320x240]
        [--threads 2] [--device cpu|cuda] [--every 10]

Default weights: the shipped model if present, else the ``lite`` preset with random weights
(latency does not depend on the weight values).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch


def run_stream(model, frames, use_cache: bool, device: str, every: int):
    from simplerecon.pipeline.live import LiveReconstructor

    live = LiveReconstructor(model, device=device, mesh_every=every, use_feature_cache=use_cache)
    for fid, img, K, T in frames:
        live.add_frame(img, K, T, frame_id=fid)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
    live.finish()
    return live.latency()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", default=None)
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--every", type=int, default=10)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from simplerecon import load_scan
    from simplerecon.data.synthetic import generate_scan
    from simplerecon.pipeline.reconstruct import default_weights_path, format_table, load_pipeline_model

    weights = args.weights or (default_weights_path() and str(default_weights_path())) or "lite"
    model = load_pipeline_model(weights, args.device)
    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory() as tmp:
        scan = load_scan(generate_scan(Path(tmp), seed=3, n_frames=args.frames, width=w, height=h))
        frames = []
        for f in scan.frames:
            img, K = f.load_color(model.image_size)
            frames.append((f.frame_id, np.array(img), K, f.world_T_cam))
    # Warm-up (allocator, kernels), then baseline and new alternately measured in this process.
    run_stream(model, frames[: min(12, len(frames))], True, args.device, 0)
    base = run_stream(model, frames, False, args.device, args.every)
    new = run_stream(model, frames, True, args.device, args.every)
    rows = []
    for label, lat in (("recompute features (baseline)", base), ("feature cache (new)", new)):
        for stage in ("depth", "fusion", "mesh_update"):
            s = lat[stage]
            rows.append(
                {
                    "run": label,
                    "stage": stage,
                    "n": s["n"],
                    "p50_ms": s["p50_ms"],
                    "p95_ms": s["p95_ms"],
                    "mean_ms": s["mean_ms"],
                }
            )
    print(
        f"model {model.config.name} {model.image_size[0]}x{model.image_size[1]}, {model.config.num_views} views; "
        f"scan {len(frames)} frames {w}x{h}, {new['keyframes']} keyframes; device {args.device}, "
        f"{args.threads} threads"
    )
    print(format_table(rows, ["run", "stage", "n", "p50_ms", "p95_ms", "mean_ms"]))
    if base["depth"]["n"] and new["depth"]["n"]:
        print(
            f"depth p50 speed-up with the feature cache: {base['depth']['p50_ms'] / new['depth']['p50_ms']:.2f}x "
            f"(mean {base['depth']['mean_ms'] / new['depth']['mean_ms']:.2f}x)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
