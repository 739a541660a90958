"""Generic folder reader (``format="generic"``): your own posed images.

Layout::

    <scan>/images/<stem>.jpg|.jpeg|.png     colour images, ordered by natural sort of <stem>
    <scan>/K.txt                            intrinsics at the image resolution: 3×3, 4×4 or one
                                            line "fx fy cx cy" (pixels, pixel centres at +0.5)
    <scan>/intrinsics/<stem>.txt            optional per-frame intrinsics at that image's size
                                            (override K.txt; for images of another size)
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

``K.txt`` describes the resolution of the *first* image (in natural order). Images of another
size need their own ``intrinsics/<stem>.txt`` (at that image's size); without one they are
resized to the first image's size when loaded and K.txt is applied to them as it is, which a
:class:`~simplerecon.core.errors.SimpleReconWarning` naming them says when the scan is read.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from simplerecon.core.errors import SimpleReconWarning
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


#: At most this many resized frames are named in the warning of :func:`_warn_other_sizes`.
MAX_NAMED_FRAMES = 5


def _warn_other_sizes(path: Path, images: list[tuple[str, Path]], K_size: tuple[int, int]) -> None:
    """Warn, naming them, about images (stem, file) that K.txt (made for ``K_size``) does not fit.

    Only image headers are read; an unreadable image is left to fail when it is loaded.
    """
    other = []
    for stem, file in images:
        try:
            size = image_size(file)
        except ScanError:
            continue
        if tuple(size) != tuple(K_size):
            other.append((stem, size))
    if not other:
        return
    W, H = K_size
    named = ", ".join(f"{s} ({w}x{h})" for s, (w, h) in other[:MAX_NAMED_FRAMES])
    more = f" and {len(other) - MAX_NAMED_FRAMES} more" if len(other) > MAX_NAMED_FRAMES else ""
    stretched = sum(1 for _, (w, h) in other if w * H != h * W)
    shape = f"; {stretched} of them have another aspect ratio and are stretched" if stretched else ""
    warnings.warn(
        f"scan {path.name}: {len(other)} images differ in size from the first image ({W}x{H}), the size "
        f"{path / 'K.txt'} is taken to describe: {named}{more}. They are resized to {W}x{H} when loaded and "
        f"K.txt is applied to them{shape}. If they have their own calibration, give it as "
        f"intrinsics/<stem>.txt (3x3, 4x4 or 'fx fy cx cy' at that image's size)",
        SimpleReconWarning,
        stacklevel=4,
    )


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
    if K is not None:
        rest = [(s, path / "images" / images[s]) for s in stems[1:] if s not in per_frame_K]
        _warn_other_sizes(path, rest, K_size)
    frames, dropped = build_frames(entries, K, K_size, depth_scale=depth_scale)
    mesh = path / "mesh.ply"
    return assemble_scan(path.name, path, frames, dropped, "generic", mesh if mesh.is_file() else None)
