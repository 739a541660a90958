"""Generic folder reader (``format="generic"``): your own posed images.

Layout::

    <scan>/images/<stem>.jpg|.jpeg|.png     colour images, ordered by natural sort of <stem>
    <scan>/K.txt                            intrinsics at the image resolution: 3×3, 4×4 or one
                                            line "fx fy cx cy" (pixels, pixel centres at +0.5)
    <scan>/intrinsics/<stem>.txt            optional per-frame intrinsics (override K.txt)
    poses, either
    <scan>/poses/<stem>.txt                 one 4×4 world_T_cam per image, or
    <scan>/poses.txt                        all poses in image order: N rows of 16 numbers
                                            (row-major 4×4) or 4N rows of 4
    <scan>/depth/<stem>.png|.npy            optional depth registered to the images (any
                                            resolution): uint16 PNG in depth_scale units per
                                            metre, or float .npy in metres
    <scan>/depth_scale.txt                  optional, one number (default 1000: millimetres)
    <scan>/mesh.ply                         optional ground-truth mesh

Poses are camera-to-world (``X_w = world_T_cam @ X_c``) with OpenCV camera axes (x right,
y down, z forward), in metres. Frame ids are the image stems. A frame whose pose file is
missing, not 4×4 or holds NaN/inf is dropped with a warning; a ``poses.txt`` whose row count
does not match the images is an error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from simplerecon.data.formats._common import FrameEntry, build_frames, list_files, natural_key
from simplerecon.data.scan import (
    Scan,
    ScanError,
    assemble_scan,
    image_size,
    read_intrinsics_file,
    read_matrix_file,
)

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


def is_generic(path: Path) -> bool:
    """True if ``path`` holds an ``images/`` folder and a ``K.txt`` or ``intrinsics/``."""
    p = Path(path)
    return (p / "images").is_dir() and ((p / "K.txt").is_file() or (p / "intrinsics").is_dir())


def _stems(folder: Path, exts: tuple[str, ...]) -> dict[str, str]:
    if not folder.is_dir():
        return {}
    out = {}
    for n in list_files(folder):
        stem, dot, ext = n.rpartition(".")
        if dot and f".{ext.lower()}" in exts and not n.startswith("."):
            out.setdefault(stem, n)
    return out


def _read_pose_rows(path: Path, n_images: int) -> list[np.ndarray]:
    M = read_matrix_file(path, "poses")
    if M.shape[1] == 16:
        poses = M.reshape(-1, 4, 4)
    elif M.shape[1] == 4 and M.shape[0] % 4 == 0:
        poses = M.reshape(-1, 4, 4)
    else:
        raise ScanError(f"{path}: poses must be N rows of 16 numbers or 4N rows of 4, got {M.shape[0]} x {M.shape[1]}")
    if len(poses) != n_images:
        raise ScanError(f"{path}: holds {len(poses)} poses but images/ holds {n_images} images")
    return list(poses)


def read_generic(path: Path) -> Scan:
    """Read a generic posed-image folder (see module docstring) into a :class:`Scan`."""
    path = Path(path)
    images = _stems(path / "images", IMAGE_EXTS)
    if not images:
        raise ScanError(f"{path / 'images'}: no images (.jpg, .jpeg, .png)")
    stems = sorted(images, key=natural_key)

    K = K_size = None
    if (path / "K.txt").is_file():
        K = read_intrinsics_file(path / "K.txt")
        K_size = image_size(path / "images" / images[stems[0]])
    per_frame_K = _stems(path / "intrinsics", (".txt",))
    if K is None and not per_frame_K:
        raise ScanError(f"{path}: no intrinsics (expected K.txt or intrinsics/<stem>.txt)")

    pose_dir = path / "poses"
    pose_file = path / "poses.txt"
    if pose_dir.is_dir():
        pose_files = _stems(pose_dir, (".txt",))
        poses: list = [pose_dir / pose_files[s] if s in pose_files else None for s in stems]
    elif pose_file.is_file():
        poses = _read_pose_rows(pose_file, len(stems))
    else:
        raise ScanError(f"{path}: no poses (expected poses/<stem>.txt or poses.txt)")

    depth = _stems(path / "depth", (".png", ".npy"))
    depth_scale = 1000.0
    if (path / "depth_scale.txt").is_file():
        v = read_matrix_file(path / "depth_scale.txt", "depth scale")
        if v.size != 1 or not np.isfinite(v).all() or v.item() <= 0:
            raise ScanError(f"{path / 'depth_scale.txt'}: must hold one positive number")
        depth_scale = float(v.item())
    if depth and all(n.endswith(".npy") for n in depth.values()) and not (path / "depth_scale.txt").is_file():
        depth_scale = 1.0  # float metres

    entries = []
    for i, s in enumerate(stems):
        fK = fsize = None
        if s in per_frame_K:
            fK = read_intrinsics_file(path / "intrinsics" / per_frame_K[s])
            fsize = image_size(path / "images" / images[s])
        entries.append(
            FrameEntry(
                frame_id=s,
                index=i,
                color_path=path / "images" / images[s],
                pose=poses[i],
                depth_path=path / "depth" / depth[s] if s in depth else None,
                depth_expected=bool(depth),
                K=fK,
                K_size=fsize,
            )
        )
    frames, dropped = build_frames(entries, K, K_size, depth_scale=depth_scale)
    mesh = path / "mesh.ply"
    return assemble_scan(path.name, path, frames, dropped, "generic", mesh if mesh.is_file() else None)
