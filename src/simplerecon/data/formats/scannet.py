"""ScanNetv2 readers: the layout the official SimpleRecon code reads, and the SensReader export.

Official exported layout (``format="scannet"``)::

    <scene>/sensor_data/frame-000000.color.jpg   colour (any size; resized on load)
    <scene>/sensor_data/frame-000000.depth.png   uint16 millimetres, 0 = invalid
    <scene>/sensor_data/frame-000000.pose.txt    4×4 world_T_cam (camera-to-world), -inf = lost
    <scene>/<scene>.txt                          ``key = value`` metadata (depthWidth, depthHeight, ...)
    <scene>/intrinsic/intrinsic_depth.txt        4×4 K at depthWidth × depthHeight
    <scene>/<scene>_vh_clean_2.ply               optional ground-truth mesh

SensReader export (``format="sensreader"``, what ``SensReader/python/reader.py`` writes)::

    <scene>/color/0.jpg  <scene>/depth/0.png  <scene>/pose/0.txt
    <scene>/intrinsic/intrinsic_depth.txt (and intrinsic_color.txt)

As in the official code, ``intrinsic_depth.txt`` is used for colour *and* depth, at the depth
resolution (colour is resized to it on load). Without a depth folder the SensReader reader uses
``intrinsic_color.txt`` at the colour resolution. Frame ids are the frame numbers without
padding ("0", "1", ...), the ids used by the official tuple files.
"""

from __future__ import annotations

import re
from pathlib import Path

from simplerecon.data.formats._common import FrameEntry, build_frames, list_files, read_key_values
from simplerecon.data.scan import Scan, ScanError, Size, assemble_scan, image_size, read_intrinsics_file

SCANNET_DEPTH_SCALE = 1000.0  # uint16 millimetres
_EXPORTED = re.compile(r"^frame-(\d+)\.(color\.jpg|color\.png|depth\.png|pose\.txt)$")
_SENS = re.compile(r"^(\d+)\.(jpg|png|txt)$")


def is_scannet(path: Path) -> bool:
    """True if ``path`` looks like one scene in the official exported layout."""
    return (Path(path) / "sensor_data").is_dir()


def is_sensreader(path: Path) -> bool:
    """True if ``path`` looks like one scene exported by SensReader (color/, pose/ folders)."""
    p = Path(path)
    return (p / "color").is_dir() and (p / "pose").is_dir()


def _meta_size(meta: dict[str, str], meta_path: Path, prefix: str) -> Size | None:
    w, h = meta.get(f"{prefix}Width"), meta.get(f"{prefix}Height")
    if w is None or h is None:
        return None
    try:
        size = (int(float(w)), int(float(h)))
    except ValueError:
        raise ScanError(f"{meta_path}: {prefix}Width/{prefix}Height must be integers, got {w!r} x {h!r}") from None
    if size[0] <= 0 or size[1] <= 0:
        raise ScanError(f"{meta_path}: {prefix}Width/{prefix}Height must be positive, got {size}")
    return size


def _gt_mesh(path: Path, scene: str) -> Path | None:
    p = path / f"{scene}_vh_clean_2.ply"
    return p if p.is_file() else None


def read_scannet(path: Path) -> Scan:
    """Read one ScanNetv2 scene in the official exported layout (see module docstring).

    Only file names are listed and pose text files read; images are opened lazily (at most
    one image header is read when ``<scene>.txt`` lacks the depth size).
    """
    path = Path(path)
    scene = path.name
    sd = path / "sensor_data"
    names = list_files(sd)
    meta_path = path / f"{scene}.txt"
    meta = read_key_values(meta_path)

    by_id: dict[int, set[str]] = {}
    for n in names:
        m = _EXPORTED.match(n)
        if m:
            by_id.setdefault(int(m.group(1)), set()).add(m.group(2))
    if "numColorFrames" in meta:
        try:
            n_frames = int(meta["numColorFrames"])
        except ValueError:
            raise ScanError(f"{meta_path}: numColorFrames must be an integer, got {meta['numColorFrames']!r}") from None
        for i in range(n_frames):
            by_id.setdefault(i, set())
    if not by_id:
        raise ScanError(f"{sd}: no frames (expected frame-XXXXXX.color.jpg, .depth.png, .pose.txt)")

    K_path = path / "intrinsic" / "intrinsic_depth.txt"
    if not K_path.is_file():
        raise ScanError(f"{K_path}: intrinsics file not found")
    K = read_intrinsics_file(K_path)
    has_depth = any("depth.png" in kinds for kinds in by_id.values())
    K_size = _meta_size(meta, meta_path, "depth")
    if K_size is None:
        probe = next(
            (
                sd / f"frame-{i:06d}.{k}"
                for i, kinds in sorted(by_id.items())
                for k in ("depth.png", "color.jpg", "color.png")
                if k in kinds
            ),
            None,
        )
        if probe is None:
            raise ScanError(
                f"{sd}: no images to take the resolution from, and {meta_path} lacks depthWidth/depthHeight"
            )
        K_size = image_size(probe)

    entries = []
    for i, kinds in sorted(by_id.items()):
        stem = sd / f"frame-{i:06d}"
        color = next((Path(f"{stem}.{k}") for k in ("color.jpg", "color.png") if k in kinds), None)
        entries.append(
            FrameEntry(
                frame_id=str(i),
                index=i,
                color_path=color,
                pose=Path(f"{stem}.pose.txt") if "pose.txt" in kinds else None,
                depth_path=Path(f"{stem}.depth.png") if "depth.png" in kinds else None,
                depth_expected=has_depth,
            )
        )
    frames, dropped = build_frames(entries, K, K_size, depth_scale=SCANNET_DEPTH_SCALE)
    return assemble_scan(scene, path, frames, dropped, "scannet", _gt_mesh(path, scene))


def read_sensreader(path: Path) -> Scan:
    """Read one ScanNet scene exported by SensReader (``color/ depth/ pose/ intrinsic/``)."""
    path = Path(path)
    scene = path.name
    folders = {k: path / k for k in ("color", "depth", "pose")}
    listing = {k: (list_files(p) if p.is_dir() else set()) for k, p in folders.items()}
    by_id: dict[int, dict[str, str]] = {}
    for kind, names in listing.items():
        for n in names:
            m = _SENS.match(n)
            if m:
                by_id.setdefault(int(m.group(1)), {})[kind] = n
    if not by_id:
        raise ScanError(f"{path}: no frames (expected color/0.jpg, depth/0.png, pose/0.txt)")
    has_depth = bool(listing["depth"])
    meta_path = path / f"{scene}.txt"
    meta = read_key_values(meta_path)
    if has_depth:
        K_path = path / "intrinsic" / "intrinsic_depth.txt"
        kind0 = "depth"
    else:
        K_path = path / "intrinsic" / "intrinsic_color.txt"
        kind0 = "color"
    if not K_path.is_file():
        raise ScanError(f"{K_path}: intrinsics file not found")
    K = read_intrinsics_file(K_path)
    K_size = _meta_size(meta, meta_path, kind0)
    if K_size is None:
        probe = next((folders[kind0] / d[kind0] for _, d in sorted(by_id.items()) if kind0 in d), None)
        if probe is None:
            raise ScanError(f"{folders[kind0]}: no images to take the resolution from")
        K_size = image_size(probe)

    entries = []
    for i, d in sorted(by_id.items()):
        entries.append(
            FrameEntry(
                frame_id=str(i),
                index=i,
                color_path=folders["color"] / d["color"] if "color" in d else None,
                pose=folders["pose"] / d["pose"] if "pose" in d else None,
                depth_path=folders["depth"] / d["depth"] if "depth" in d else None,
                depth_expected=has_depth,
            )
        )
    frames, dropped = build_frames(entries, K, K_size, depth_scale=SCANNET_DEPTH_SCALE)
    return assemble_scan(scene, path, frames, dropped, "sensreader", _gt_mesh(path, scene))
