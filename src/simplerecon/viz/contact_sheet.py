"""Contact sheet of synthetic scans: colour and colourised depth of a few frames per scene.

    python -m simplerecon.viz.contact_sheet OUT.png [--scenes 4] [--seed 0] [--frames 120]

generates the scenes (in a temporary folder, 320x240) and writes the sheet atomically.
"""

from __future__ import annotations

import argparse
import io
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.errors import UserError
from simplerecon.core.io import atomic_write_bytes
from simplerecon.data.formats import load_scan
from simplerecon.data.synthetic import SynthConfig, run_jobs
from simplerecon.viz.colormaps import depth_to_rgb, label_image


def contact_sheet(
    scan_dirs: Sequence[Path], frames_per_scan: int = 3, thumb: tuple[int, int] = (256, 192), max_depth: float = 6.0
) -> np.ndarray:
    """uint8 RGB image: one row per scan, ``frames_per_scan`` (colour | depth) pairs spread
    over the scan, each tile ``thumb`` = (width, height) pixels; depth colourised on a fixed
    0..``max_depth`` m scale (turbo)."""
    if not scan_dirs or frames_per_scan < 1:
        raise UserError(f"a contact sheet needs scans and frames, got {len(scan_dirs)} scans, {frames_per_scan} frames")
    rows = []
    for d in scan_dirs:
        scan = load_scan(d)
        idx = np.linspace(0, len(scan) - 1, frames_per_scan + 2)[1:-1].round().astype(int)
        tiles = []
        for k, i in enumerate(idx):
            colour, _ = scan[int(i)].load_color(thumb)
            depth, _ = scan[int(i)].load_depth(thumb)
            if k == 0:
                colour = label_image(colour, f"{scan.name}")
            tiles += [colour, depth_to_rgb(depth, 0.0, max_depth, bar=False)]
        row = np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=255) for t in tiles], 1)
        rows.append(row)
    return np.concatenate(rows, 0)


def main(argv: list[str] | None = None) -> int:
    """Command line (see the module docstring): generate the scenes at 320x240 pixels in a
    temporary folder and write the sheet as PNG; returns the exit code."""
    ap = argparse.ArgumentParser(description="contact sheet of synthetic scans")
    ap.add_argument("out", type=Path)
    ap.add_argument("--scenes", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--per-scan", type=int, default=3)
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.per_scan < 1:
        ap.error("--scenes and --per-scan must be >= 1")
    with tempfile.TemporaryDirectory() as tmp:
        cfgs = [SynthConfig(args.seed + k, args.frames, 320, 240) for k in range(args.scenes)]
        dirs = run_jobs(cfgs, Path(tmp), workers=1)
        sheet = contact_sheet(dirs, args.per_scan)
    buf = io.BytesIO()
    Image.fromarray(sheet).save(buf, format="PNG", optimize=True)
    atomic_write_bytes(args.out, buf.getvalue())
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
