"""ScanNet ``.sens`` reader (``format="sens"``): the raw stream, read directly without an export step.

A scan folder ``<scene>/`` holding ``<scene>.sens`` (ScanNet's download layout; optional
``<scene>_vh_clean_2.ply`` GT mesh) is read by walking the frame headers once; the colour (JPEG) and
depth (zlib-compressed uint16) of a frame are read from their byte ranges only when loaded.

The file layout, as ScanNet's SensReader defines it (little-endian): version (uint32, 4), sensor name
(uint64 length + bytes), colour intrinsics, colour extrinsics, depth intrinsics, depth extrinsics
(4×4 float32 each), colour and depth compression (int32), colour width, height, depth width, height
(uint32), depth shift (float32, units per metre), frame count (uint64); then per frame camera_to_world
(4×4 float32), colour and depth timestamps (uint64), colour and depth byte sizes (uint64) and the two
byte strings. Lost tracking is stored as a ``-inf`` pose; such frames are dropped with a warning.

Like the ScanNet exports the official SimpleRecon code reads, colour and depth both use the depth
intrinsics at the depth resolution (the colour image is resized to it); ``load_color`` at any size
rescales them as usual.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from simplerecon.core.errors import ScanError
from simplerecon.core.io import EmbeddedImage
from simplerecon.data.formats._common import FrameEntry, build_frames
from simplerecon.data.scan import Scan, assemble_scan

__all__ = ["is_sens", "read_sens", "sens_file", "SensHeader", "read_sens_header"]

_COLOR_CODECS = {1: "png", 2: "jpeg"}
_DEPTH_CODECS = {0: "raw_ushort", 1: "zlib_ushort"}


def sens_file(path: Path) -> Path | None:
    """The ``.sens`` file of a scan folder (``<name>.sens``, else the only one), or None."""
    p = Path(path)
    named = p / f"{p.name}.sens"
    if named.is_file():
        return named
    found = list(p.glob("*.sens"))
    return found[0] if len(found) == 1 else None


def is_sens(path: Path) -> bool:
    """True if ``path`` holds a ScanNet ``.sens`` file."""
    return Path(path).is_dir() and sens_file(path) is not None


class SensHeader:
    """The stream header: intrinsics (4×4), compression, resolutions, depth shift, frame count, data offset."""

    def __init__(self, f, path: Path) -> None:
        def take(fmt: str):
            n = struct.calcsize(fmt)
            data = f.read(n)
            if len(data) != n:
                raise ScanError(f"{path}: truncated .sens header")
            return struct.unpack(fmt, data)

        (self.version,) = take("<I")
        if self.version != 4:
            raise ScanError(f"{path}: .sens version {self.version}; only version 4 (ScanNet) is supported")
        (n,) = take("<Q")
        self.sensor = f.read(n).decode(errors="replace")
        mats = np.array(take("<64f"), np.float64).reshape(4, 4, 4)
        self.K_color, self.color_extrinsic, self.K_depth, self.depth_extrinsic = mats
        self.color_codec, self.depth_codec = take("<ii")
        self.color_size, self.depth_size = take("<II"), take("<II")
        (self.depth_shift,) = take("<f")
        (self.n_frames,) = take("<Q")
        self.data_offset = f.tell()
        if self.color_codec not in _COLOR_CODECS or self.depth_codec not in _DEPTH_CODECS:
            raise ScanError(
                f"{path}: colour compression {self.color_codec} / depth compression {self.depth_codec} not supported "
                "(ScanNet streams are JPEG colour, zlib depth)"
            )


def read_sens_header(path: Path) -> SensHeader:
    """The header of a ``.sens`` file."""
    with open(path, "rb") as f:
        return SensHeader(f, Path(path))


def _frame_entries(path: Path, head: SensHeader) -> list[FrameEntry]:
    """One entry per frame, walking the frame headers (seeking over the image bytes)."""
    w, h = head.depth_size
    out = []
    with open(path, "rb") as f:
        f.seek(head.data_offset)
        for i in range(head.n_frames):
            rec = f.read(64 + 32)
            if len(rec) != 96:
                raise ScanError(f"{path}: truncated at frame {i} of {head.n_frames}")
            pose = np.array(struct.unpack_from("<16f", rec, 0), np.float64).reshape(4, 4)
            c_size, d_size = struct.unpack_from("<QQ", rec, 80)
            c_off = f.tell()
            d_off = c_off + c_size
            f.seek(d_off + d_size)
            color = EmbeddedImage(path, c_off, c_size, "encoded", None, f"frame{i}.color")
            depth = EmbeddedImage(path, d_off, d_size, _DEPTH_CODECS[head.depth_codec], (h, w), f"frame{i}.depth")
            out.append(FrameEntry(str(i), i, color, pose, depth, True))
        if f.tell() > path.stat().st_size:
            raise ScanError(f"{path}: truncated in the image data of its last frames")
    return out


def read_sens(path: Path) -> Scan:
    """Read the ``.sens`` stream of a ScanNet scan folder (see the module docstring)."""
    root = Path(path)
    file = sens_file(root)
    if file is None:
        raise ScanError(f"{root}: no .sens file (or several)")
    head = read_sens_header(file)
    entries = _frame_entries(file, head)
    size = tuple(int(v) for v in head.depth_size)
    frames, dropped = build_frames(entries, head.K_depth[:3, :3], size, depth_scale=float(head.depth_shift))
    gt = root / f"{root.name}_vh_clean_2.ply"
    return assemble_scan(root.name, root, frames, dropped, "sens", gt_mesh_path=gt if gt.is_file() else None)
