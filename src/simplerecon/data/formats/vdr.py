"""VDR reader (``format="vdr"``): the sample iPhone scans published with SimpleRecon and DoubleTake.

Layout (nianticlabs/simplerecon ``datasets/vdr_dataset.py``; nianticlabs/doubletake
``src/doubletake/datasets/vdr_dataset.py`` reads it the same way; scans under ``<vdr>/scans/<scan>/``)::

    <scan>/capture.json              {"frames": [{"pose4x4": [16 numbers], "resolution": [w, h],
                                                  "intrinsics": [fx, fy, cx, cy, _]}, ...]}
    <scan>/frame_<i>.jpg             colour of frame i (its index in "frames")
    <scan>/depth_<i>.bin             LiDAR depth: raw float32 metres, 256x192 (``native_depth_width/height``)
    <scan>/depthConfidence_<i>.bin   raw uint8 of the same size; 0 marks invalid depth

Conventions, as ``VDRDataset`` has them: frame ids are the indices ``0, 1, ...`` of ``capture.json``'s frames;
``intrinsics`` are pixels at ``resolution`` (per frame); ``pose4x4`` is ARKit's camera-to-world transform,
stored column-major (``load_pose``: ``.view(4, 4).T``), OpenGL camera axes in a y-up world; ``load_pose``
multiplies it element-wise by ``gl_to_cv`` (= ``S @ M @ S``, S = diag(1, -1, -1, 1)) and rotates the result by
``rotx(-pi / 2)`` (``utils/geometry_utils.py``), together ``world_T_cam = rotx(pi / 2) @ M @ S``: OpenCV camera
axes in a z-up world, the world the ios_logger preprocessing gives ARKit poses too (:mod:`.arkit`). Frames whose
pose holds NaN/inf are skipped (``get_valid_frame_ids``). Depth pixels whose confidence is 0 are invalid
(``load_full_res_depth_and_mask``: ``conf != 0``); depth is registered to colour (the same camera, K scaled to
the depth size). The loader fixes the depth width at 256; this reader takes the depth size from the file size
and the colour's aspect ratio (256x192 for the published 4:3 scans). Colour is resized bicubic
(``image_resampling_mode``). Cached resized copies (``frame.512_<i>.jpg``, ``depth.256_<i>.bin``) are not read.
DoubleTake's ``rotate_images`` option (portrait: images turned with ``rot90``) is off for VDR (its
``configs/data/vdr/*.yaml``); images are read as stored.
"""

from __future__ import annotations

import io
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from simplerecon.core.errors import ScanError
from simplerecon.core.geometry import make_K
from simplerecon.core.io import EmbeddedImage
from simplerecon.data.formats._common import FrameEntry, build_frames, list_files
from simplerecon.data.formats.arkit import ARKIT_WORLD_ROTATION
from simplerecon.data.scan import Scan, assemble_scan, read_text_file

__all__ = ["is_vdr", "read_vdr", "VdrDepth", "vdr_world_T_cam"]

GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def is_vdr(path: Path) -> bool:
    """True if ``path`` holds ``capture.json`` and ``frame_<i>.jpg`` images."""
    p = Path(path)
    if not (p / "capture.json").is_file():
        return False
    return any(n.startswith("frame_") and n.endswith(".jpg") for n in list_files(p))


def vdr_world_T_cam(pose4x4) -> np.ndarray:
    """``world_T_cam`` (OpenCV axes, z-up world) of a ``capture.json`` ``pose4x4`` (16 numbers, column-major
    ARKit camera-to-world), as ``VDRDataset.load_pose`` computes it."""
    M = np.asarray(pose4x4, dtype=np.float64).reshape(4, 4).T
    return ARKIT_WORLD_ROTATION @ M @ GL_TO_CV


@dataclass(frozen=True)
class VdrDepth(EmbeddedImage):
    """A VDR depth map: ``file`` holds raw float32 metres of ``shape`` (h, w), ``confidence`` raw uint8 of the
    same shape (0: invalid, stored as depth 0). Stands where a frame's ``depth_path`` would be; :meth:`open`
    gives it as a float32 TIFF, which the depth readers decode."""

    confidence: Path | None = None

    @property
    def name(self) -> str:
        return self.file.name

    def _raw(self, path: Path, dtype: type) -> np.ndarray:
        h, w = self.shape
        try:
            arr = np.fromfile(path, dtype=dtype)
        except FileNotFoundError:
            raise OSError(f"{path}: file not found") from None
        if arr.size != h * w:
            raise OSError(f"{path}: holds {arr.size} values of {np.dtype(dtype).name}, expected {w}x{h} = {w * h}")
        return arr.reshape(h, w)

    def open(self) -> io.BytesIO:
        depth = self._raw(self.file, np.dtype("<f4")).astype(np.float32)
        if self.confidence is not None:
            depth[self._raw(self.confidence, np.uint8) == 0] = 0.0
        out = io.BytesIO()
        Image.fromarray(depth, mode="F").save(out, format="TIFF")
        out.seek(0)
        return out

    def __str__(self) -> str:
        return str(self.file)


def _frame_meta(meta: Path, i: int, fr) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """(M, K, (w, h)) of entry ``i`` of capture.json; ScanError naming the file and the entry if malformed."""
    try:
        M = np.asarray(fr["pose4x4"], dtype=np.float64)
        w, h = (int(v) for v in fr["resolution"])
        fx, fy, cx, cy = (float(v) for v in list(fr["intrinsics"])[:4])
        if M.size != 16 or w <= 0 or h <= 0 or fx <= 0 or fy <= 0:
            raise ValueError("pose4x4 must have 16 numbers, resolution and focal lengths must be positive")
    except (KeyError, TypeError, ValueError) as e:
        raise ScanError(
            f"{meta}: frames[{i}] must hold pose4x4 (16 numbers), resolution [w, h] and intrinsics "
            f"[fx, fy, cx, cy, ...] ({type(e).__name__}: {e})"
        ) from None
    return M, make_K(fx, fy, cx, cy, size4=False), (w, h)


def _depth_shape(path: Path, color_size: tuple[int, int]) -> tuple[int, int]:
    """(h, w) of the raw float32 depth ``path``, from its size and the colour aspect ratio (256x192 for 4:3)."""
    try:
        n = os.stat(path).st_size // 4
    except OSError as e:
        raise ScanError(f"{path}: cannot read depth file ({e})") from None
    w = round(math.sqrt(n * color_size[0] / color_size[1])) if n else 0
    if w == 0 or n % w:
        raise ScanError(
            f"{path}: {n} float32 values do not make a depth map of the colour's aspect ratio "
            f"{color_size[0]}x{color_size[1]} (the published scans hold 256x192)"
        )
    return n // w, w


def read_vdr(path: Path) -> Scan:
    """Read a VDR scan folder (see the module docstring)."""
    root = Path(path)
    meta = root / "capture.json"
    try:
        frames_meta = json.loads(read_text_file(meta, "VDR capture"))["frames"]
        if not isinstance(frames_meta, list):
            raise TypeError("'frames' is not a list")
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ScanError(f"{meta}: expected {{'frames': [{{pose4x4, resolution, intrinsics}}, ...]}} ({e})") from None
    names = list_files(root)
    has_depth = any(n.startswith("depth_") and n.endswith(".bin") for n in names)
    entries, dropped, shape = [], [], None
    for i, fr in enumerate(frames_meta):
        M, K, size = _frame_meta(meta, i, fr)
        depth = None
        if f"depth_{i}.bin" in names and f"depthConfidence_{i}.bin" in names:
            shape = shape or _depth_shape(root / f"depth_{i}.bin", size)
            depth = VdrDepth(
                root / f"depth_{i}.bin", 0, 0, "encoded", shape, confidence=root / f"depthConfidence_{i}.bin"
            )
        elif has_depth:
            missing = f"depth_{i}.bin" if f"depth_{i}.bin" not in names else f"depthConfidence_{i}.bin"
            dropped.append((str(i), f"missing depth file {root / missing}"))
            continue
        pose = vdr_world_T_cam(M) if np.all(np.isfinite(M)) else M.reshape(4, 4)
        entries.append(
            FrameEntry(
                frame_id=str(i),
                index=i,
                color_path=root / f"frame_{i}.jpg" if f"frame_{i}.jpg" in names else None,
                pose=pose,
                depth_path=depth,
                depth_expected=has_depth,
                K=K,
                K_size=size,
            )
        )
    frames, bad = build_frames(entries, None, None, depth_scale=1.0, color_resample="bicubic")
    return assemble_scan(root.name, root, frames, dropped + bad, "vdr")
