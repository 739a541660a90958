"""ARKit readers: an ios_logger capture as SimpleRecon's preprocessing leaves it (``format="arkit"``) and an
ARKitScenes video (``format="arkitscenes"``).

**ios_logger** (``format="arkit"``), the folder after nianticlabs/simplerecon
``data_scripts/ios_logger_preprocessing.py`` (which runs ``process_data`` of ``datasets/arkit_dataset.py``)::

    <scan>/Frames.m4v, Frames.txt, ARposes.txt   what ios_logger recorded (Frames.txt: "timestamp, frame index,
                                                 fx, fy, cx, cy" at 1920x1440; ARposes.txt: "timestamp, tx, ty,
                                                 tz, qw, qx, qy, qz")
    <scan>/SyncedPoses.txt                       written by the preprocessing: each video frame's nearest pose
    <scan>/images/00000.png ...                  video frames resized to 640x480 (cv2.resize, bilinear)
    <scan>/intrinsics/00000.txt                  3x3 K of that frame, scaled from 1920x1440 to the images' size
    <scan>/poses/00000.txt                       4x4 camera-to-world, already converted (below)

Conventions (``datasets/arkit_dataset.py``): ``load_camera_pose`` turns each ARKit pose (camera-to-world, OpenGL
camera axes, y-up gravity world) into OpenCV camera axes (``R @ diag(1, -1, -1)``) and rotates the world by
``rotx(pi / 2)`` (``utils/geometry_utils.py``) into a z-up world, so ``poses/`` hold ``world_T_cam`` in OpenCV
axes, metres, which ``ARKitDataset.load_pose`` reads as they are; this reader does the same. The intrinsics are
"already scaled at preprocess" (``load_intrinsics``) to the size the frames were resized to (``size=(640, 480)``),
so they are used at the images' own size. Frame ids are the image stems; the dataset skips frames whose pose
holds NaN/inf (``get_valid_frame_ids``). The loader resizes colour bicubic (``image_resampling_mode``), as
here. It has no depth ("This class does not load depth"), nor this layout. Cached resized copies
(``images/00000_512.png``, ``get_color_filepath``) are not frames. Portrait: the preprocessing assumes a
landscape 1920x1440 video (``ori_size`` of ``process_data``) and rotates nothing; images taller than wide give
a :class:`~simplerecon.core.errors.SimpleReconWarning`.

**ARKitScenes** (``format="arkitscenes"``), a video folder of the raw dataset (apple/ARKitScenes ``raw/README.md``,
``DATA.md``, ``download_data.py``: ``raw/<Training|Validation>/<video_id>/``; the 3DOD ``<video_id>_frames/``
folders have the same files)::

    <video>/lowres_wide/<video_id>_<timestamp>.png               RGB, 256x192 (60 FPS)
    <video>/lowres_depth/<video_id>_<timestamp>.png              optional LiDAR depth, uint16 millimetres
    <video>/lowres_wide_intrinsics/<video_id>_<timestamp>.pincam one line "w h fx fy cx cy"
    <video>/lowres_wide.traj                                     "timestamp rx ry rz tx ty tz" per line
    raw/metadata.csv                                             optional: sky_direction per video_id

Conventions (``threedod/benchmark_scripts/utils/tenFpsDataLoader.py``): ``TrajStringToMatrix`` reads the
axis-angle (radians, ``cv2.Rodrigues``) and translation (metres) as world-to-camera ("r_w_to_p", "t_w_to_p")
and inverts them into the camera-to-world pose; ``generate_point`` back-projects ``(u d, v d, d)`` through
``K`` with it, i.e. OpenCV camera axes; the world is z-up (``rectify_im.py``'s ``decide_pose`` reads the
pose's third row as the up direction). Each image takes the pose whose timestamp, rounded to 3 decimals as the
loader keys them, is closest, within 0.005 s (the loader's lookup tolerance); other images are dropped with the
reason (with a trajectory sampled less often than the 60 FPS images, most are). Intrinsics come from the pincam
of the same name, else of the timestamp +-0.001 s (as the loader looks them up). Depth is used as published
(registered to ``lowres_wide``); ``confidence/`` is not used (the loader ignores it too). Images are not
rotated upright: ARKitScenes rotates images by ``sky_direction`` (``depth_upsampling/dataset.py``
``rotate_image``: Left = 90 degrees clockwise, Right = counter-clockwise, Down = 180) or by ``decide_pose``;
this reader reads ``metadata.csv`` (in a folder above the video), else the poses as ``decide_pose`` does, and
warns when the sky is not up. Colour is resized bilinear (SimpleRecon has no ARKitScenes loader). The
ARKit mesh (``<video_id>_3dod_mesh.ply``) is not ground truth and is not used.
"""

from __future__ import annotations

import csv
import math
import re
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.core.geometry import make_K, rotation_matrix
from simplerecon.data.formats._common import FrameEntry, build_frames, list_files
from simplerecon.data.scan import (
    Frame,
    Scan,
    assemble_scan,
    image_size,
    read_intrinsics_file,
    read_matrix_file,
    read_text_file,
)

__all__ = [
    "is_arkit",
    "read_arkit",
    "is_arkitscenes",
    "read_arkitscenes",
    "ARKIT_WORLD_ROTATION",
    "sky_direction_from_pose",
]

#: World rotation the official preprocessing applies to ARKit poses (``rotx(pi / 2)``: y-up to z-up), 4×4.
ARKIT_WORLD_ROTATION = np.eye(4)
ARKIT_WORLD_ROTATION[:3, :3] = rotation_matrix([1.0, 0.0, 0.0], math.pi / 2)
#: Files that ios_logger and its preprocessing leave next to ``images/``, ``poses/``, ``intrinsics/``.
IOS_LOGGER_FILES = ("SyncedPoses.txt", "Frames.txt", "ARposes.txt", "Frames.m4v")
_IOS_FRAME = re.compile(r"(\d+)\.png$")

#: Largest gap between an image's timestamp and its pose's (s): ``TenFpsDataLoader``'s lookup tolerance.
MAX_POSE_DT = 0.005
#: Pincam timestamps tried besides the image's own (s): ``TenFpsDataLoader``'s fallbacks.
PINCAM_OFFSETS = (-0.001, 0.001)
_SCENES_FRAME = re.compile(r"(.+)_(\d+(?:\.\d+)?)\.png$")
#: Up direction of the world in camera axes for each sky direction (``rectify_im.py`` ``decide_pose``).
SKY_DIRECTIONS = {"Up": (0.0, -1.0, 0.0), "Left": (-1.0, 0.0, 0.0), "Down": (0.0, 1.0, 0.0), "Right": (1.0, 0.0, 0.0)}


# ---------------------------------------------------------------------------------------------- ios_logger


def is_arkit(path: Path) -> bool:
    """True if ``path`` holds ``images/``, ``poses/`` and ``intrinsics/`` and an ios_logger file
    (``SyncedPoses.txt``, ``Frames.txt``, ``ARposes.txt`` or ``Frames.m4v``)."""
    p = Path(path)
    if not all((p / d).is_dir() for d in ("images", "poses", "intrinsics")):
        return False
    return any((p / f).is_file() for f in IOS_LOGGER_FILES)


def read_arkit(path: Path) -> Scan:
    """Read an ios_logger capture preprocessed by SimpleRecon (see the module docstring)."""
    root = Path(path)
    names = list_files(root / "images")
    poses, intrinsics = list_files(root / "poses"), list_files(root / "intrinsics")
    stems = sorted((m.group(1) for n in names if (m := _IOS_FRAME.match(n))), key=int)
    if not stems:
        raise ScanError(f"{root / 'images'}: no frames named 00000.png, 00001.png, ... (ios_logger preprocessing)")
    size = image_size(root / "images" / f"{stems[0]}.png")
    if size[1] > size[0]:
        warnings.warn(
            f"{root / 'images'}: images are portrait ({size[0]}x{size[1]}); the official preprocessing assumes a "
            "landscape 1920x1440 video and rotates nothing: check that the images are not squashed and that "
            "intrinsics/ match them (record in landscape)",
            SimpleReconWarning,
            stacklevel=2,
        )
    entries, dropped = [], []
    for s in stems:
        if f"{s}.txt" not in intrinsics:
            dropped.append((s, f"missing intrinsics file {root / 'intrinsics' / f'{s}.txt'}"))
            continue
        entries.append(
            FrameEntry(
                frame_id=s,
                index=int(s),
                color_path=root / "images" / f"{s}.png",
                pose=root / "poses" / f"{s}.txt" if f"{s}.txt" in poses else None,
                K=read_intrinsics_file(root / "intrinsics" / f"{s}.txt"),
                K_size=size,
            )
        )
    frames, bad = build_frames(entries, None, None, color_resample="bicubic")
    return assemble_scan(root.name, root, frames, dropped + bad, "arkit")


# --------------------------------------------------------------------------------------------- ARKitScenes


def is_arkitscenes(path: Path) -> bool:
    """True if ``path`` holds ``lowres_wide/`` and ``lowres_wide.traj``."""
    p = Path(path)
    return (p / "lowres_wide").is_dir() and (p / "lowres_wide.traj").is_file()


def _read_traj(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps (rounded to 3 decimals, as ``TenFpsDataLoader`` keys them) and camera-to-world poses."""
    stamps, poses = [], []
    for n, line in enumerate(read_text_file(path, "ARKitScenes trajectory").splitlines(), 1):
        tok = line.split()
        if not tok:
            continue
        try:
            vals = [float(t) for t in tok]
        except ValueError:
            vals = []
        if len(vals) != 7:
            raise ScanError(f"{path}:{n}: expected 'timestamp rx ry rz tx ty tz' (7 numbers), got {line[:80]!r}")
        cam_T_world = np.eye(4)
        cam_T_world[:3, :3] = Rotation.from_rotvec(vals[1:4]).as_matrix()  # = cv2.Rodrigues
        cam_T_world[:3, 3] = vals[4:7]
        stamps.append(round(vals[0], 3))
        poses.append(np.linalg.inv(cam_T_world))
    if not poses:
        raise ScanError(f"{path}: ARKitScenes trajectory file is empty")
    order = np.argsort(stamps, kind="stable")
    return np.asarray(stamps)[order], [poses[i] for i in order]


def _nearest(stamps: np.ndarray, t: float) -> int | None:
    """Index of the timestamp closest to ``t`` if within :data:`MAX_POSE_DT`, else None."""
    j = int(np.searchsorted(stamps, t))
    best = min((k for k in (j - 1, j) if 0 <= k < len(stamps)), key=lambda k: abs(stamps[k] - t))
    return best if abs(stamps[best] - t) < MAX_POSE_DT else None


def _pincam(folder: Path, names: set[str], video: str, stamp: str) -> tuple[np.ndarray, tuple[int, int]] | None:
    """K and (w, h) of the pincam of ``stamp`` (or +-1 ms); None if none exists; ScanError if malformed."""
    t = float(stamp)
    for cand in [stamp] + [f"{t + d:.3f}" for d in PINCAM_OFFSETS]:
        name = f"{video}_{cand}.pincam"
        if name in names:
            f = folder / name
            M = read_matrix_file(f, "intrinsics")
            if M.shape != (1, 6) or not np.all(np.isfinite(M)) or min(M[0, :4]) <= 0:
                raise ScanError(f"{f}: expected one line 'width height fx fy cx cy' (positive), got {M.tolist()}")
            w, h, fx, fy, cx, cy = M[0]
            return make_K(fx, fy, cx, cy, size4=False), (int(round(w)), int(round(h)))
    return None


def read_arkitscenes(path: Path) -> Scan:
    """Read an ARKitScenes video folder (see the module docstring)."""
    root = Path(path)
    names = list_files(root / "lowres_wide")
    frames_found = sorted(
        (float(m.group(2)), m.group(1), m.group(2), n) for n in names if (m := _SCENES_FRAME.match(n))
    )
    if not frames_found:
        raise ScanError(f"{root / 'lowres_wide'}: no images named <video_id>_<timestamp>.png")
    stamps, poses = _read_traj(root / "lowres_wide.traj")
    pincams = list_files(root / "lowres_wide_intrinsics")
    has_depth = (root / "lowres_depth").is_dir()
    depths = list_files(root / "lowres_depth") if has_depth else set()
    entries, dropped = [], []
    for i, (t, video, stamp, name) in enumerate(frames_found):
        cam = _pincam(root / "lowres_wide_intrinsics", pincams, video, stamp)
        k = _nearest(stamps, t)
        if cam is None:
            dropped.append((stamp, f"no intrinsics file lowres_wide_intrinsics/{video}_{stamp}.pincam"))
        elif k is None:
            dropped.append((stamp, f"no pose within {MAX_POSE_DT} s of {stamp} in {root / 'lowres_wide.traj'}"))
        else:
            entries.append(
                FrameEntry(
                    frame_id=stamp,
                    index=i,
                    color_path=root / "lowres_wide" / name,
                    pose=poses[k],
                    depth_path=root / "lowres_depth" / name if name in depths else None,
                    depth_expected=has_depth,
                    K=cam[0],
                    K_size=cam[1],
                )
            )
    frames, bad = build_frames(entries, None, None, depth_scale=1000.0)
    video = frames_found[0][1]
    if frames:
        _warn_sky(root, video, frames)
    return assemble_scan(video, root, frames, dropped + bad, "arkitscenes")


def sky_direction_from_pose(world_T_cam: np.ndarray) -> str:
    """Where the sky is in the image of a camera-to-world pose in ARKitScenes' z-up world: "Up", "Left", "Down"
    or "Right" (``rectify_im.py`` ``decide_pose``: the world's up axis in camera axes)."""
    up = np.asarray(world_T_cam, np.float64)[2, :3]
    return max(SKY_DIRECTIONS, key=lambda d: float(np.dot(SKY_DIRECTIONS[d], up)))


def _metadata_sky(root: Path, video: str) -> tuple[str, Path] | None:
    """(sky_direction, metadata.csv) for ``video`` from a ``metadata.csv`` in a folder above ``root``."""
    for folder in list(root.parents)[:3]:
        f = folder / "metadata.csv"
        if not f.is_file():
            continue
        try:
            rows = list(csv.DictReader(read_text_file(f, "ARKitScenes metadata").splitlines()))
        except csv.Error as e:
            raise ScanError(f"{f}: cannot read ARKitScenes metadata ({e})") from None
        for row in rows:
            try:
                same = float(row.get("video_id") or "nan") == float(video)
            except ValueError:
                same = False
            if same and row.get("sky_direction"):
                return row["sky_direction"].strip(), f
    return None


def _warn_sky(root: Path, video: str, frames: list[Frame]) -> None:
    """A SimpleReconWarning when the video's images do not have the sky up (they are not rotated)."""
    found = _metadata_sky(root, video)
    if found is not None:
        sky, source = found
        where = f"{source} (sky_direction)"
    else:
        votes = [sky_direction_from_pose(f.world_T_cam) for f in frames]
        sky = max(SKY_DIRECTIONS, key=votes.count)
        where = f"the poses of {root / 'lowres_wide.traj'} ({votes.count(sky)} of {len(votes)} frames)"
    if sky == "Up":
        return
    turn = {"Left": "90 degrees clockwise", "Right": "90 degrees counter-clockwise", "Down": "180 degrees"}
    warnings.warn(
        f"{root / 'lowres_wide'}: ARKitScenes video {video} has the sky {sky.lower()} in its images (from {where}); "
        f"they are read as stored, not rotated upright, so the network sees them sideways and predicts worse "
        f"depth; to fix, rotate lowres_wide/ and lowres_depth/ {turn.get(sky, 'upright')} with their intrinsics "
        f"and poses",
        SimpleReconWarning,
        stacklevel=3,
    )
