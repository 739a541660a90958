"""Listing speed of long captures: ``load_scan`` on 5,000-frame captures of each format, against a naive
reader that opens every image (to learn its size) and parses every pose with ``np.loadtxt``, in the same run.

    .venv/bin/python benchmarks/list_speed.py [--frames 5000]

Prints one row per format: frames, load_scan seconds, naive seconds, ratio. Images are tiny (8x6) so the
files are quick to write; listing never decodes pixels, so their size does not matter.
"""

from __future__ import annotations

import argparse
import json
import platform
import struct
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.tables import format_table
from simplerecon.data.formats import load_scan


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def _poses(n: int) -> np.ndarray:
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, 0, 3] = np.arange(n) * 0.01
    return T


def make_scannet(root: Path, n: int) -> tuple[Path, list[Path], list[Path]]:
    d = root / "scene0000_00"
    sd = d / "sensor_data"
    sd.mkdir(parents=True)
    img = Image.fromarray(np.zeros((6, 8, 3), np.uint8))
    dep = Image.fromarray(np.full((6, 8), 1000, np.uint16))
    images, poses = [], []
    for i, T in enumerate(_poses(n)):
        img.save(sd / f"frame-{i:06d}.color.jpg")
        dep.save(sd / f"frame-{i:06d}.depth.png")
        np.savetxt(sd / f"frame-{i:06d}.pose.txt", T)
        images.append(sd / f"frame-{i:06d}.color.jpg")
        poses.append(sd / f"frame-{i:06d}.pose.txt")
    (d / "scene0000_00.txt").write_text("depthWidth = 8\ndepthHeight = 6\ncolorWidth = 8\ncolorHeight = 6\n")
    (d / "intrinsic").mkdir()
    np.savetxt(d / "intrinsic" / "intrinsic_depth.txt", np.diag([6.0, 6.0, 1.0, 1.0]) + np.eye(4) * 0)
    return d, images, poses


def make_nerfstudio(root: Path, n: int) -> Path:
    d = root / "ns"
    (d / "images").mkdir(parents=True)
    img = Image.fromarray(np.zeros((6, 8, 3), np.uint8))
    frames = []
    for i, T in enumerate(_poses(n)):
        img.save(d / "images" / f"frame_{i:05d}.png")
        frames.append(
            {"file_path": f"images/frame_{i:05d}.png", "transform_matrix": (T @ np.diag([1, -1, -1, 1])).tolist()}
        )
    meta = {"fl_x": 6.0, "fl_y": 6.0, "cx": 4.0, "cy": 3.0, "w": 8, "h": 6, "frames": frames}
    (d / "transforms.json").write_text(json.dumps(meta))
    return d


def make_sens(root: Path, n: int) -> Path:
    d = root / "scene0001_00"
    d.mkdir()
    K = np.diag([6.0, 6.0, 1.0, 1.0])
    head = (
        struct.pack("<IQ", 4, 1)
        + b"k"
        + struct.pack("<64f", *K.ravel(), *np.eye(4).ravel(), *K.ravel(), *np.eye(4).ravel())
    )
    head += struct.pack("<iiIIIIf", 2, 1, 8, 6, 8, 6, 1000.0) + struct.pack("<Q", n)
    import io

    buf = io.BytesIO()
    Image.fromarray(np.zeros((6, 8, 3), np.uint8)).save(buf, format="JPEG")
    color, depth = buf.getvalue(), zlib.compress(np.full((6, 8), 1000, "<u2").tobytes())
    body = b"".join(
        struct.pack("<16f", *T.ravel()) + struct.pack("<QQQQ", i, i, len(color), len(depth)) + color + depth
        for i, T in enumerate(_poses(n))
    )
    (d / "scene0001_00.sens").write_bytes(head + body)
    return d


def naive(images: list[Path], poses: list[Path]) -> int:
    for p in images:
        with Image.open(p) as im:
            im.size  # noqa: B018 (the header read is the work)
    return sum(np.loadtxt(p).size for p in poses)


def timed(fn, *a) -> float:
    t = time.perf_counter()
    fn(*a)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        sc, images, poses = make_scannet(root, args.frames)
        t_naive = timed(naive, images, poses)
        rows = []
        for name, folder in (
            ("scannet", sc),
            ("nerfstudio", make_nerfstudio(root, args.frames)),
            ("sens", make_sens(root, args.frames)),
        ):
            t = timed(load_scan, folder)
            rows.append(
                {
                    "format": name,
                    "frames": len(load_scan(folder)),
                    "load_scan_s": t,
                    "naive_s": t_naive,
                    "naive / load_scan": t_naive / t,
                }
            )
    print(f"CPU: {_cpu()}; naive = open every image header + np.loadtxt every ScanNet pose file")
    print(format_table(rows, digits=3))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
