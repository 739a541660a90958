"""ARKit (ios_logger after SimpleRecon's preprocessing, ARKitScenes raw) and VDR captures written here from a
synthetic ScanNet-layout scan, composing each format's pose convention as its own code describes it (not the
readers' inverse), must give the reference cameras, poses, network input pixels and depth.

ios_logger and VDR poses are ARKit camera-to-world transforms (OpenGL camera axes) in ARKit's y-up world; the
official code turns them into OpenCV axes and rotates the world by rotx(pi / 2) (z-up). These tests take the
reference world as ARKit's world, so the poses read back are rotx(pi / 2) @ reference: that fixed rotation is
checked, and the relative poses between frames must equal the reference's."""

from __future__ import annotations

import json
import math
import shutil
import warnings
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from simplerecon.core.errors import ScanError, SimpleReconWarning
from simplerecon.data.formats import detect_format, load_scan
from simplerecon.data.formats.arkit import (
    is_arkit,
    is_arkitscenes,
    read_arkit,
    read_arkitscenes,
    sky_direction_from_pose,
)
from simplerecon.data.formats.vdr import is_vdr, read_vdr
from simplerecon.pipeline.engine import model_input

SIZE = (96, 64)  # network input of the test model
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes (ARKit cameras are OpenGL)


def _rotx(t: float) -> np.ndarray:
    """rotx of nianticlabs/simplerecon utils/geometry_utils.py, 3x3."""
    c, s = math.cos(t), math.sin(t)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


RX = np.eye(4)
RX[:3, :3] = _rotx(math.pi / 2)


@pytest.fixture(scope="module")
def reference(synthetic_scan_dir):
    return load_scan(synthetic_scan_dir)


def _same_input(frame, ref_frame, resample: str) -> None:
    got = model_input(frame, SIZE)
    want = model_input(replace(ref_frame, color_resample=resample), SIZE)
    assert np.array_equal(got.image, want.image), frame.frame_id
    assert np.allclose(got.K, want.K, rtol=0, atol=1e-6), frame.frame_id


def _check_poses_rotated(frames, refs) -> None:
    """Poses equal rotx(pi / 2) @ reference (the official world rotation) and relative poses equal."""
    for f, r in zip(frames, refs):
        assert np.allclose(f.world_T_cam, RX @ r.world_T_cam, atol=1e-6), f.frame_id
    T0, R0 = frames[0].world_T_cam, refs[0].world_T_cam
    for f, r in zip(frames, refs):
        rel = np.linalg.inv(T0) @ f.world_T_cam
        assert np.allclose(rel, np.linalg.inv(R0) @ r.world_T_cam, atol=1e-6), f.frame_id


def _check_cameras(frames, refs) -> None:
    for f, r in zip(frames, refs):
        assert tuple(f.K_size) == tuple(r.K_size)
        assert np.allclose(f.K, r.K, rtol=0, atol=1e-6), f.frame_id


# ------------------------------------------------------------------------------------------- ios_logger


def _write_ios_logger(scan, folder, nan_frame: int = 4):
    """The folder ``process_data`` (datasets/arkit_dataset.py) leaves, at size = the reference images' size."""
    for d in ("images", "poses", "intrinsics"):
        (folder / d).mkdir(parents=True)
    (folder / "Frames.m4v").write_bytes(b"")  # the video the preprocessing extracted (not read)
    w, h = scan.frames[0].K_size
    sx, sy = 1920 / w, 1440 / h
    frames_txt, arposes, synced = [], [], []
    for i, f in enumerate(scan.frames):
        s = f"{i:05d}"
        Image.open(f.color_path).convert("RGB").save(folder / "images" / f"{s}.png")
        K = f.K
        frames_txt.append(
            f"{i / 60:.6f},{i},{K[0, 0] * sx:.17g},{K[1, 1] * sy:.17g},{K[0, 2] * sx:.17g},{K[1, 2] * sy:.17g}"
        )
        np.savetxt(folder / "intrinsics" / f"{s}.txt", K, delimiter=" ")  # K scaled to `size` at preprocess
        arkit = f.world_T_cam @ GL_FROM_CV  # ARKit camera-to-world: OpenGL camera axes, reference world
        qx, qy, qz, qw = Rotation.from_matrix(arkit[:3, :3]).as_quat()
        t = arkit[:3, 3]
        arposes.append(f"{i / 60:.6f},{t[0]:.17g},{t[1]:.17g},{t[2]:.17g},{qw:.17g},{qx:.17g},{qy:.17g},{qz:.17g}")
        synced.append(f"{s} {t[0]:.17g} {t[1]:.17g} {t[2]:.17g} {qx:.17g} {qy:.17g} {qz:.17g} {qw:.17g}")
        # load_camera_pose: quat2mat(w, x, y, z) @ diag(1, -1, -1), then rotx(pi / 2) on rotation and translation
        R = Rotation.from_quat([qx, qy, qz, qw]).as_matrix() @ np.diag([1.0, -1.0, -1.0])
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rotx(math.pi / 2) @ R, _rotx(math.pi / 2) @ t
        if i == nan_frame:
            T[:3, 3] = np.nan
        np.savetxt(folder / "poses" / f"{s}.txt", T, delimiter=" ")
    (folder / "Frames.txt").write_text("\n".join(frames_txt) + "\n")
    (folder / "ARposes.txt").write_text("\n".join(arposes) + "\n")
    (folder / "SyncedPoses.txt").write_text("\n".join(synced) + "\n")
    Image.open(scan.frames[0].color_path).resize(SIZE).save(folder / "images" / f"00000_{SIZE[0]}.png")  # a cache
    return folder


def test_ios_logger_matches_reference(reference, tmp_path):
    folder = _write_ios_logger(reference, tmp_path / "scans" / "neucon_demo")
    assert is_arkit(folder)
    with pytest.warns(SimpleReconWarning, match="frame 00004 dropped"):
        scan = read_arkit(folder)
    assert scan.format == "arkit" and scan.name == "neucon_demo"
    refs = [f for i, f in enumerate(reference.frames) if i != 4]
    assert [f.frame_id for f in scan.frames] == [f"{i:05d}" for i in range(len(reference)) if i != 4]
    assert [fid for fid, _ in scan.dropped] == ["00004"]
    _check_cameras(scan.frames, refs)
    _check_poses_rotated(scan.frames, refs)
    for f, r in zip(scan.frames, refs):
        assert f.color_resample == "bicubic" and f.depth_path is None  # as ARKitDataset: bicubic, no depth
        _same_input(f, r, "bicubic")


def test_ios_logger_detected_before_generic(reference, tmp_path):
    folder = _write_ios_logger(reference, tmp_path / "cap")
    assert detect_format(folder) == "arkit"


def test_ios_logger_bad_intrinsics_is_one_error(reference, tmp_path):
    folder = _write_ios_logger(reference, tmp_path / "cap")
    bad = folder / "intrinsics" / "00002.txt"
    bad.write_text("1 2\n3\n")
    with pytest.raises(ScanError, match="00002.txt"):
        read_arkit(folder)


# ------------------------------------------------------------------------------------------- ARKitScenes

VIDEO = "41069021"


def _stamp(i: int) -> str:
    return f"{300 + 0.1 * i:.3f}"


def _write_arkitscenes(scan, root, sky: str | None = "Up"):
    """raw/Training/<video>/ as download_data.py unpacks it (raw/README.md, DATA.md); poses as TrajStringToMatrix
    reads them: axis-angle + translation of the world-to-camera transform; traj timestamps a little off."""
    folder = root / "raw" / "Training" / VIDEO
    for d in ("lowres_wide", "lowres_depth", "lowres_wide_intrinsics"):
        (folder / d).mkdir(parents=True)
    traj = []
    for i, f in enumerate(scan.frames):
        name = f"{VIDEO}_{_stamp(i)}"
        Image.open(f.color_path).convert("RGB").save(folder / "lowres_wide" / f"{name}.png")
        shutil.copy(f.depth_path, folder / "lowres_depth" / f"{name}.png")  # uint16 mm
        (w, h), K = f.K_size, f.K
        pincam = name if i != 3 else f"{VIDEO}_{float(_stamp(i)) + 0.001:.3f}"  # the loader's +1 ms fallback
        (folder / "lowres_wide_intrinsics" / f"{pincam}.pincam").write_text(
            f"{w} {h} {K[0, 0]:.17g} {K[1, 1]:.17g} {K[0, 2]:.17g} {K[1, 2]:.17g}\n"
        )
        cam_T_world = np.linalg.inv(f.world_T_cam)
        rx, ry, rz = Rotation.from_matrix(cam_T_world[:3, :3]).as_rotvec()
        tx, ty, tz = cam_T_world[:3, 3]
        traj.append(f"{300 + 0.1 * i + 0.0004:.8f} {rx:.17g} {ry:.17g} {rz:.17g} {tx:.17g} {ty:.17g} {tz:.17g}")
    # an image between trajectory samples: no pose within 5 ms
    extra = f"{VIDEO}_{float(_stamp(5)) + 0.05:.3f}"
    Image.open(scan.frames[5].color_path).convert("RGB").save(folder / "lowres_wide" / f"{extra}.png")
    shutil.copy(scan.frames[5].depth_path, folder / "lowres_depth" / f"{extra}.png")
    shutil.copy(
        folder / "lowres_wide_intrinsics" / f"{VIDEO}_{_stamp(5)}.pincam",
        folder / "lowres_wide_intrinsics" / f"{extra}.pincam",
    )
    (folder / "lowres_wide.traj").write_text("\n".join(traj[::-1]) + "\n")  # order in the file: not relied on
    if sky is not None:
        (root / "raw" / "metadata.csv").write_text(f"video_id,visit_id,sky_direction\n123,1,Up\n{VIDEO}.0,2,{sky}\n")
    return folder


def test_arkitscenes_matches_reference(reference, tmp_path):
    folder = _write_arkitscenes(reference, tmp_path)
    assert is_arkitscenes(folder) and not is_arkit(folder) and not is_vdr(folder)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scan = read_arkitscenes(folder)
    msgs = [str(w.message) for w in caught]
    assert not any("has the sky" in m for m in msgs), msgs
    assert any("no pose within 0.005 s" in m for m in msgs), msgs
    assert scan.format == "arkitscenes" and scan.name == VIDEO
    assert [f.frame_id for f in scan.frames] == [_stamp(i) for i in range(len(reference))]
    assert len(scan.dropped) == 1 and "no pose" in scan.dropped[0][1]
    _check_cameras(scan.frames, reference.frames)
    for f, r in zip(scan.frames, reference.frames):
        assert np.allclose(f.world_T_cam, r.world_T_cam, atol=1e-6), f.frame_id  # same world, OpenCV axes
        _same_input(f, r, r.color_resample)
        d, K = f.load_depth()
        dr, Kr = r.load_depth()
        assert np.array_equal(d, dr, equal_nan=True) and np.allclose(K, Kr)  # uint16 mm both: exact


def test_arkitscenes_detected(reference, tmp_path):
    assert detect_format(_write_arkitscenes(reference, tmp_path)) == "arkitscenes"


def test_arkitscenes_sky_direction_warns(reference, tmp_path):
    folder = _write_arkitscenes(reference, tmp_path, sky="Left")
    with pytest.warns(SimpleReconWarning, match=r"sky left .*metadata.csv"):
        read_arkitscenes(folder)


def test_arkitscenes_sky_from_poses_warns(reference, tmp_path):
    """Without metadata.csv the sky direction comes from the poses (rectify_im.py decide_pose)."""
    roll = np.eye(4)
    roll[:3, :3] = Rotation.from_euler("z", 90, degrees=True).as_matrix()  # camera rolled about its optical axis
    rolled = SimpleNamespace(frames=[replace(f, world_T_cam=f.world_T_cam @ roll) for f in reference.frames])
    folder = _write_arkitscenes(rolled, tmp_path, sky=None)
    with pytest.warns(SimpleReconWarning, match=r"sky (left|right) .*the poses of .*lowres_wide.traj"):
        read_arkitscenes(folder)
    upright = _write_arkitscenes(reference, tmp_path / "upright", sky=None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        read_arkitscenes(upright)
    assert not any("has the sky" in str(w.message) for w in caught)


def test_sky_direction_from_pose():
    upright = np.eye(4)
    upright[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # camera x = world x, camera y (down) = world -z
    assert sky_direction_from_pose(upright) == "Up"
    assert sky_direction_from_pose(upright @ np.diag([-1.0, -1.0, 1.0, 1.0])) == "Down"  # rolled 180 degrees


@pytest.mark.parametrize("which", ["traj", "pincam"])
def test_arkitscenes_bad_file_is_one_error(reference, tmp_path, which):
    folder = _write_arkitscenes(reference, tmp_path)
    if which == "traj":
        bad = folder / "lowres_wide.traj"
        bad.write_text(bad.read_text() + "301.5 0.1 0.2\n")
    else:
        bad = folder / "lowres_wide_intrinsics" / f"{VIDEO}_{_stamp(7)}.pincam"
        bad.write_text("160 120 100 100\n")
    with pytest.raises(ScanError, match=bad.name):
        read_arkitscenes(folder)


def test_arkitscenes_missing_traj(reference, tmp_path):
    folder = _write_arkitscenes(reference, tmp_path)
    (folder / "lowres_wide.traj").unlink()
    with pytest.raises(ScanError, match="lowres_wide.traj"):
        read_arkitscenes(folder)


# --------------------------------------------------------------------------------------------------- VDR

DEPTH_SIZE = (256, 192)  # VDRDataset native_depth_width, native_depth_height


def _write_vdr(scan, folder, nan_frame: int = 3):
    """A VDR scan as VDRDataset reads it: capture.json (pose4x4 column-major ARKit camera-to-world, OpenGL camera
    axes), frame_<i>.jpg, depth_<i>.bin float32 metres, depthConfidence_<i>.bin uint8 (0 invalid)."""
    folder.mkdir(parents=True)
    frames, expected = [], []
    for i, f in enumerate(scan.frames):
        shutil.copy(f.color_path, folder / f"frame_{i}.jpg")  # the reference's own JPEG bytes
        arkit = f.world_T_cam @ GL_FROM_CV
        if i == nan_frame:
            arkit = np.full((4, 4), np.nan)
        K, (w, h) = f.K, f.K_size
        frames.append(
            {
                "pose4x4": arkit.flatten(order="F").tolist(),
                "resolution": [w, h],
                "intrinsics": [K[0, 0], K[1, 1], K[0, 2], K[1, 2], 0.0],
            }
        )
        depth, _ = f.load_depth(DEPTH_SIZE)
        conf = np.where(np.isfinite(depth), 2, 0).astype(np.uint8)
        conf[10:40, 20:90] = 0  # low confidence over valid depth: must read as invalid
        np.nan_to_num(depth, nan=0.0).astype("<f4").tofile(folder / f"depth_{i}.bin")
        conf.tofile(folder / f"depthConfidence_{i}.bin")
        want = depth.copy()
        want[conf == 0] = np.nan
        expected.append(want)
    (folder / "capture.json").write_text(json.dumps({"frames": frames}))
    shutil.copy(scan.frames[0].color_path, folder / f"frame.{SIZE[0]}_0.jpg")  # a cached copy: not a frame
    return folder, expected


def test_vdr_matches_reference(reference, tmp_path):
    folder, expected = _write_vdr(reference, tmp_path / "scans" / "house")
    assert is_vdr(folder) and not is_arkit(folder) and not is_arkitscenes(folder)
    with pytest.warns(SimpleReconWarning, match="frame 3 dropped"):
        scan = read_vdr(folder)
    assert scan.format == "vdr" and scan.name == "house"
    keep = [i for i in range(len(reference)) if i != 3]
    refs = [reference.frames[i] for i in keep]
    assert [f.frame_id for f in scan.frames] == [str(i) for i in keep] and [f for f, _ in scan.dropped] == ["3"]
    _check_cameras(scan.frames, refs)
    _check_poses_rotated(scan.frames, refs)
    for f, r, i in zip(scan.frames, refs, keep):
        assert f.color_resample == "bicubic"
        _same_input(f, r, "bicubic")
        d, K = f.load_depth(DEPTH_SIZE)
        assert np.array_equal(d, expected[i], equal_nan=True), f.frame_id  # float32 metres: exact
        assert np.allclose(K, r.K_at(DEPTH_SIZE))
        assert f.load_depth()[0].shape == (r.K_size[1], r.K_size[0])  # default: the colour size


def test_vdr_detected(reference, tmp_path):
    folder, _ = _write_vdr(reference, tmp_path / "house")
    assert detect_format(folder) == "vdr"


def test_vdr_bad_capture_json_is_one_error(reference, tmp_path):
    folder, _ = _write_vdr(reference, tmp_path / "house")
    (folder / "capture.json").write_text('{"frames": [{"pose4x4": [1, 2')
    with pytest.raises(ScanError, match="capture.json"):
        read_vdr(folder)
    (folder / "capture.json").write_text(json.dumps({"frames": [{"pose4x4": [1.0] * 16, "resolution": [160]}]}))
    with pytest.raises(ScanError, match=r"capture.json: frames\[0\]"):
        read_vdr(folder)


def test_vdr_truncated_depth_is_one_error(reference, tmp_path):
    folder, _ = _write_vdr(reference, tmp_path / "house")
    bad = folder / "depth_5.bin"
    bad.write_bytes(bad.read_bytes()[:1000])
    scan = read_vdr(folder)
    frame = next(f for f in scan.frames if f.frame_id == "5")
    with pytest.raises(ScanError, match="depth_5.bin"):
        frame.load_depth()
    (folder / "depthConfidence_6.bin").unlink()
    with pytest.warns(SimpleReconWarning, match="depthConfidence_6.bin"):
        scan = read_vdr(folder)
    assert "6" in [fid for fid, _ in scan.dropped]
