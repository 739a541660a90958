"""Helpers shared by the format readers: fast file listing, per-frame validation."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simplerecon.core.camera import Distortion
from simplerecon.data.scan import Frame, ScanError, Size, check_pose, read_pose_file

_NUM = re.compile(r"(\d+)")


def natural_key(s: str) -> list:
    """Sort key that orders embedded numbers numerically ("frame2" < "frame10")."""
    return [int(p) if p.isdigit() else p for p in _NUM.split(s)]


def list_files(folder: Path) -> set[str]:
    """Names of the entries of ``folder`` (one ``os.listdir``; cheap existence checks)."""
    try:
        return set(os.listdir(folder))
    except FileNotFoundError:
        raise ScanError(f"{folder}: folder not found") from None
    except NotADirectoryError:
        raise ScanError(f"{folder}: not a folder") from None
    except PermissionError:
        raise ScanError(f"{folder}: permission denied") from None


def read_key_values(path: Path) -> dict[str, str]:
    """Parse a ``key = value`` text file (ScanNet ``<scene>.txt``); empty dict if absent."""
    out: dict[str, str] = {}
    try:
        text = Path(path).read_text(errors="replace")
    except FileNotFoundError:
        return out
    except OSError as e:
        raise ScanError(f"{path}: cannot read metadata ({e})") from None
    for line in text.splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            out[k.strip()] = v.strip()
    return out


@dataclass
class FrameEntry:
    """What a reader found for one frame before validation."""

    frame_id: str
    index: int
    color_path: Path | None  # None: no colour file found
    pose: Path | np.ndarray | None  # a pose file, an already read 4×4, or None (missing)
    depth_path: Path | None = None
    depth_expected: bool = False  # the layout has depth, so a missing depth file drops the frame
    K: np.ndarray | None = None  # per-frame intrinsics override
    K_size: Size | None = None
    distortion: Distortion | None = None  # lens distortion of this frame's camera (None: pinhole)


def build_frames(
    entries: Iterable[FrameEntry],
    K: np.ndarray | None,
    K_size: Size | None,
    depth_scale: float = 1000.0,
    depth_K: np.ndarray | None = None,
    depth_K_size: Size | None = None,
    pose_transform: Callable[[np.ndarray], np.ndarray] | None = None,
    color_T_depth: np.ndarray | None = None,
    color_resample: str = "bilinear",
) -> tuple[list[Frame], list[tuple[str, str]]]:
    """Validate entries into :class:`Frame` s; returns (frames, dropped (frame_id, reason)).

    A frame is dropped when its colour file is missing, its depth file is missing although the
    layout has depth, or its pose is missing / unreadable / not 4×4 / non-finite / not rigid.
    ``pose_transform`` (e.g. a world rotation) is applied to every valid ``world_T_cam``.
    """
    frames: list[Frame] = []
    dropped: list[tuple[str, str]] = []
    for e in entries:
        if e.color_path is None:
            dropped.append((e.frame_id, "missing colour image"))
            continue
        if e.depth_expected and e.depth_path is None:
            dropped.append((e.frame_id, "missing depth image"))
            continue
        if e.pose is None:
            dropped.append((e.frame_id, "missing pose file"))
            continue
        try:
            if isinstance(e.pose, np.ndarray):
                T = check_pose(e.pose, f"{e.color_path} (pose)")
            else:
                T = read_pose_file(e.pose)
        except ScanError as err:
            dropped.append((e.frame_id, str(err)))
            continue
        if pose_transform is not None:
            T = pose_transform(T)
        fK, fsize = (e.K, e.K_size) if e.K is not None else (K, K_size)
        if fK is None or fsize is None:
            dropped.append((e.frame_id, "no intrinsics"))
            continue
        frames.append(
            Frame(
                frame_id=e.frame_id,
                color_path=e.color_path,
                K=np.asarray(fK, dtype=np.float64),
                K_size=(int(fsize[0]), int(fsize[1])),
                world_T_cam=T,
                depth_path=e.depth_path,
                depth_scale=depth_scale,
                depth_K=depth_K,
                depth_K_size=depth_K_size,
                index=e.index,
                color_T_depth=color_T_depth,
                color_resample=color_resample,
                distortion=e.distortion,
            )
        )
    return frames, dropped
