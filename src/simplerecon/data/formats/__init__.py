"""Capture readers: every supported layout is read into one :class:`~simplerecon.data.scan.Scan`.

``load_scan(path, format="auto")`` detects the layout of one scan folder:

=========== ===================================================================
scannet     ``sensor_data/frame-XXXXXX.color.jpg|.depth.png|.pose.txt`` (official export)
sensreader  ``color/ depth/ pose/ intrinsic/`` (ScanNet SensReader export)
sens        ``<scene>.sens`` (the raw ScanNet stream, read without an export step)
7scenes     ``frame-XXXXXX.color.png|.pose.txt|.depth[.proj].png`` (a ``seq-XX`` folder)
nerfstudio  ``transforms.json`` (+ ``images/``, optional depth), OpenGL camera-to-world poses
colmap      ``images/`` + ``sparse/0/cameras|images|points3D.txt|.bin`` (text or binary model)
tum         ``rgb.txt`` + ``depth.txt`` + ``groundtruth.txt`` (TUM RGB-D benchmark)
replica     ``results/frame*.jpg|depth*.png`` + ``traj.txt`` (NICE-SLAM / iMAP Replica)
arkit       ``images/00000.png`` + ``poses/`` + ``intrinsics/`` + ``SyncedPoses.txt`` (ios_logger, SimpleRecon preprocessing)
arkitscenes ``lowres_wide/<video>_<ts>.png`` + ``lowres_wide.traj`` (+ ``lowres_depth/``) (ARKitScenes raw)
vdr         ``capture.json`` + ``frame_<i>.jpg`` (+ ``depth_<i>.bin``) (SimpleRecon / DoubleTake VDR scans)
generic     ``images/`` + ``K.txt`` + ``poses/`` or ``poses.txt`` (+ optional ``depth/``)
=========== ===================================================================

``list_scans(root)`` finds the scan folders under a dataset root (e.g. ScanNet ``scans_test/``
or the 7-Scenes root holding ``chess/seq-01``, ...).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

from simplerecon.data.formats.arkit import is_arkit, is_arkitscenes, read_arkit, read_arkitscenes
from simplerecon.data.formats.colmap import is_colmap, read_colmap
from simplerecon.data.formats.generic import is_generic, read_generic
from simplerecon.data.formats.nerfstudio import is_nerfstudio, read_nerfstudio
from simplerecon.data.formats.replica import is_replica, read_replica
from simplerecon.data.formats.scannet import is_scannet, is_sensreader, read_scannet, read_sensreader
from simplerecon.data.formats.sens import is_sens, read_sens
from simplerecon.data.formats.sevenscenes import is_sevenscenes, read_sevenscenes
from simplerecon.data.formats.tum import is_tum, read_tum
from simplerecon.data.formats.vdr import is_vdr, read_vdr
from simplerecon.data.scan import Scan, ScanError

__all__ = ["load_scan", "list_scans", "detect_format", "FORMATS"]

# name -> (detector, reader); detection tries them in this order.
FORMATS: dict[str, tuple[Callable[[Path], bool], Callable[[Path], Scan]]] = {
    "scannet": (is_scannet, read_scannet),
    "sensreader": (is_sensreader, read_sensreader),
    "sens": (is_sens, read_sens),
    "7scenes": (is_sevenscenes, read_sevenscenes),
    "nerfstudio": (is_nerfstudio, read_nerfstudio),
    "colmap": (is_colmap, read_colmap),
    "tum": (is_tum, read_tum),
    "replica": (is_replica, read_replica),
    "arkit": (is_arkit, read_arkit),
    "arkitscenes": (is_arkitscenes, read_arkitscenes),
    "vdr": (is_vdr, read_vdr),
    "generic": (is_generic, read_generic),
}


def detect_format(path: str | os.PathLike) -> str | None:
    """Name of the layout of the scan folder ``path`` (a key of :data:`FORMATS`), or None."""
    p = Path(path)
    if not p.is_dir():
        return None
    for name, (detect, _) in FORMATS.items():
        if detect(p):
            return name
    return None


def list_scans(root: str | os.PathLike, max_depth: int = 3) -> list[Path]:
    """Scan folders at or under ``root`` (sorted), searching at most ``max_depth`` levels down.

    ``root`` itself is returned alone if it is a scan. Hidden folders are skipped. Raises
    :class:`ScanError` if ``root`` is not a folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise ScanError(f"{root}: {'not a folder' if root.exists() else 'folder not found'}")
    if detect_format(root):
        return [root]
    found: list[Path] = []
    level = [root]
    for _ in range(max_depth):
        nxt = []
        for d in level:
            try:
                children = sorted(e for e in d.iterdir() if e.is_dir() and not e.name.startswith("."))
            except OSError:
                continue
            for c in children:
                (found if detect_format(c) else nxt).append(c)
        level = nxt
        if not level:
            break
    return sorted(found)


def load_scan(path: str | os.PathLike, format: str = "auto") -> Scan:
    """Read the capture at ``path`` into a :class:`Scan`.

    ``format`` is ``"auto"`` (detect from the files) or one of :data:`FORMATS`. Frames with
    missing files or invalid poses are dropped with a ``FrameDroppedWarning`` (listed in
    ``scan.dropped``). Raises :class:`ScanError` naming the path for a missing folder, an unknown
    layout, a dataset root holding several scans, or a scan without usable frames.
    """
    p = Path(path)
    if not p.exists():
        raise ScanError(f"{p}: scan folder not found")
    if not p.is_dir():
        raise ScanError(f"{p}: not a folder (a scan is a folder)")
    if format == "auto":
        fmt = detect_format(p)
        if fmt is None:
            scans = list_scans(p)
            if len(scans) == 1:
                raise ScanError(f"{p}: is a dataset root holding 1 scan ({scans[0]}); pass that scan folder")
            if scans:
                eg = ", ".join(str(s) for s in scans[:3])
                raise ScanError(f"{p}: is a dataset root holding {len(scans)} scans (e.g. {eg}); pass one scan folder")
            if not any(not e.name.startswith(".") for e in p.iterdir()):  # hidden files (.DS_Store) do not count
                raise ScanError(f"{p}: the folder is empty (a scan folder holds the images and poses of a capture)")
            raise ScanError(
                f"{p}: unknown scan layout; expected ScanNet (sensor_data/), SensReader (color/, pose/), "
                f"7-Scenes (frame-XXXXXX.color.png), nerfstudio (transforms.json), COLMAP (images/ + sparse/), TUM RGB-D (rgb.txt + "
                f"groundtruth.txt), Replica (results/ + traj.txt), ARKit ios_logger "
                f"(images/ + poses/ + intrinsics/ + SyncedPoses.txt), ARKitScenes (lowres_wide/ + lowres_wide.traj), "
                f"VDR (capture.json) or "
                f"generic (images/ + K.txt + poses) - see docs/formats.md"
            )
    elif format in FORMATS:
        fmt = format
    else:
        raise ScanError(f"unknown scan format {format!r}; use 'auto' or one of {', '.join(FORMATS)}")
    return FORMATS[fmt][1](p)
