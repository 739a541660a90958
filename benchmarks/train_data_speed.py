"""Training data loading: per-frame ColorJitter on PIL images (used) vs on tensors, and a full TupleDataset item.

Prints a table (ms per frame / per item). Usage: python benchmarks/train_data_speed.py [--size 256x192] [--reps 20]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torchvision.transforms as T
from PIL import Image


def _time(fn, reps: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t) / reps * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--reps", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    w, h = (int(x) for x in a.size.split("x"))
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    jit = T.ColorJitter(0.2, 0.2, 0.2, 0.2)
    ten = torch.from_numpy(rgb).permute(2, 0, 1).float() / 255

    def on_tensor():
        jit(ten)

    def on_pil():
        torch.from_numpy(np.array(jit(Image.fromarray(rgb)), dtype=np.float32)).permute(2, 0, 1) / 255

    t_ten = _time(on_tensor, a.reps)
    t_pil = _time(on_pil, a.reps)
    print(f"ColorJitter(0.2, 0.2, 0.2, 0.2) on one {w}x{h} frame, {a.threads} thread(s)")
    print("| path | ms / frame | ratio |\n|---|---|---|")
    print(f"| tensor (baseline) | {t_ten:.2f} | 1.00 |")
    print(f"| PIL (used by TupleDataset) | {t_pil:.2f} | {t_ten / t_pil:.2f}x faster |")


if __name__ == "__main__":
    main()
