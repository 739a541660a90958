"""Fast vs straightforward inference path on *trained* weights and real (held-out) tuples.

The random-weight fixture (log depths up to ~60) puts float32 rounding at ~1e-4; trained weights give
log depths of about -1.4..1.6, where the comparison shows the paths' real agreement.

    python benchmarks/fast_path_exactness.py WEIGHTS [WEIGHTS ...] --scans SCAN [SCAN ...] [--every 4]

Prints per model: tuples compared, max and median |Δ log depth| (s0 output, metres -> log).
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

from simplerecon import load_model, load_scan
from simplerecon.data.tuples import default_tuples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights", nargs="+", help="model files (project .safetensors, official .ckpt)")
    ap.add_argument("--scans", nargs="+", required=True)
    ap.add_argument("--every", type=int, default=4, help="use every n-th default (keyframe) tuple")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print("| weights | volume | tuples | max abs Δ log depth | median |")
    print("|---|---|---|---|---|")
    for w in args.weights:
        model = load_model(w).eval().optimize_for_inference()
        diffs = []
        for scan_dir in args.scans:
            scan = load_scan(scan_dir)
            for tup in default_tuples(scan)[:: args.every]:
                fr = [scan[scan.index_of(i)] for i in (tup.ref, *tup.sources)]
                col = [f.load_color(model.image_size) for f in fr]
                inputs = (
                    np.asarray(col[0][0]),
                    col[0][1],
                    fr[0].world_T_cam,
                    [np.asarray(c) for c, _ in col[1:]],
                    np.stack([k for _, k in col[1:]]),
                    np.stack([f.world_T_cam for f in fr[1:]]),
                )
                with torch.inference_mode():
                    a = model.predict(*inputs, fast=False)
                    b = model.predict(*inputs, fast=True)
                diffs.append(float(np.nanmax(np.abs(np.log(np.asarray(a.depth)) - np.log(np.asarray(b.depth))))))
        v = np.array(diffs)
        print(f"| {w} | {model.config.volume} | {len(v)} | {v.max():.2e} | {np.median(v):.2e} |")


if __name__ == "__main__":
    main()
