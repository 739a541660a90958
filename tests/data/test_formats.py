"""Readers of every layout, built on the fly as tiny 16x12 scans in tmp_path."""

import math
import warnings

import numpy as np
import pytest
from PIL import Image

from simplerecon import load_scan as top_level_load_scan
from simplerecon.core.errors import SimpleReconWarning
from simplerecon.core.geometry import make_K, rotation_matrix
from simplerecon.data.formats import detect_format, list_scans, load_scan
from simplerecon.data.formats.sevenscenes import WORLD_ROTATION
from simplerecon.data.formats.writers import (
    write_generic,
    write_matrix,
    write_scannet,
    write_sensreader,
    write_sevenscenes,
)
from simplerecon.data.scan import FrameDroppedWarning, ScanError

W, H = 16, 12
K = make_K(10.0, 11.0, 8.0, 6.0, size4=False)


def data(n=4):
    ramp = np.linspace(0, 200, W)[None, :, None]  # smooth, so JPEG keeps it
    colors = [np.broadcast_to(ramp + [10 * i, 20, 40], (H, W, 3)).astype(np.uint8) for i in range(n)]
    depths = [np.full((H, W), 1.0 + 0.25 * i) for i in range(n)]
    poses = np.stack([np.eye(4)] * n)
    for i in range(n):
        poses[i, :3, :3] = rotation_matrix([0, 1, 0], 0.1 * i)
        poses[i, :3, 3] = [0.1 * i, 0.0, 0.05 * i]
    return colors, depths, poses


def quiet(fn, *a, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FrameDroppedWarning)
        return fn(*a, **kw)


# ----------------------------------------------------------------- ScanNet exported layout


def test_scannet_exported_layout_round_trip(tmp_path):
    colors, depths, poses = data()
    d = write_scannet(tmp_path, "scene0000_00", colors, poses, K, depths)
    (d / "scene0000_00_vh_clean_2.ply").write_text("ply\n")
    assert detect_format(d) == "scannet"
    s = top_level_load_scan(d)
    assert s.format == "scannet" and s.name == "scene0000_00" and s.frame_ids == ["0", "1", "2", "3"]
    assert s.gt_mesh_path == d / "scene0000_00_vh_clean_2.ply" and s.dropped == []
    np.testing.assert_allclose(s.poses(), poses, atol=1e-8)
    f = s[2]
    assert f.K_size == (W, H) and f.index == 2 and f.depth_scale == 1000.0
    np.testing.assert_allclose(f.K, K)
    depth, Kd = f.load_depth()
    np.testing.assert_allclose(depth, 1.5, atol=1e-6)
    img, Kc = f.load_color()
    assert img.shape == (H, W, 3) and np.abs(img.astype(int) - colors[2]).mean() < 4  # JPEG
    img, Kc = f.load_color((8, 6))
    np.testing.assert_allclose(Kc, [[5, 0, 4], [0, 5.5, 3], [0, 0, 1]])


def test_scannet_bad_frames_dropped_with_warnings(tmp_path):
    colors, depths, poses = data(6)
    d = write_scannet(tmp_path, "scene0001_00", colors, poses, K, depths)
    sd = d / "sensor_data"
    write_matrix(sd / "frame-000001.pose.txt", np.full((4, 4), -np.inf))  # ScanNet lost tracking
    write_matrix(sd / "frame-000002.pose.txt", np.eye(4)[:3])  # 3x4
    (sd / "frame-000003.depth.png").unlink()
    (sd / "frame-000004.color.jpg").unlink()
    with pytest.warns(FrameDroppedWarning) as rec:
        s = load_scan(d)
    msgs = " | ".join(str(r.message) for r in rec)
    assert "frame-000002.pose.txt: pose must be 4x4" in msgs and "pose contains NaN or inf" in msgs
    assert s.frame_ids == ["0", "5"]
    assert [fid for fid, _ in s.dropped] == ["1", "2", "3", "4"]
    assert "missing depth" in dict(s.dropped)["3"] and "missing colour" in dict(s.dropped)["4"]


def test_scannet_num_color_frames_and_missing_metadata(tmp_path):
    colors, depths, poses = data(3)
    d = write_scannet(tmp_path, "scene0002_00", colors, poses, K, depths)
    meta = d / "scene0002_00.txt"
    meta.write_text(meta.read_text().replace("numColorFrames = 3", "numColorFrames = 5"))
    s = quiet(load_scan, d)
    assert len(s) == 3 and [f for f, _ in s.dropped] == ["3", "4"]
    meta.unlink()  # size now comes from the first depth image header
    s = load_scan(d)
    assert s[0].K_size == (W, H) and len(s) == 3


def test_scannet_all_poses_invalid_is_an_error(tmp_path):
    colors, depths, poses = data(2)
    poses[:] = np.inf
    d = write_scannet(tmp_path, "scene0003_00", colors, poses, K, depths)
    with pytest.raises(ScanError, match=r"scene0003_00: scan scene0003_00 has no usable frames \(2 dropped"):
        quiet(load_scan, d)


def test_scannet_missing_intrinsics_and_bad_metadata(tmp_path):
    colors, depths, poses = data(2)
    d = write_scannet(tmp_path, "scene0004_00", colors, poses, K, depths)
    (d / "intrinsic" / "intrinsic_depth.txt").unlink()
    with pytest.raises(ScanError, match="intrinsic_depth.txt: intrinsics file not found"):
        load_scan(d)
    d = write_scannet(tmp_path, "scene0005_00", colors, poses, K, depths)
    meta = d / "scene0005_00.txt"
    meta.write_text(meta.read_text().replace(f"depthWidth = {W}", "depthWidth = wide"))
    with pytest.raises(ScanError, match="scene0005_00.txt: depthWidth/depthHeight must be integers"):
        load_scan(d)


def test_load_scan_does_not_read_images(tmp_path):
    colors, depths, poses = data(3)
    d = write_scannet(tmp_path, "scene0006_00", colors, poses, K, depths)
    for p in (d / "sensor_data").glob("*.color.jpg"):
        p.write_bytes(b"garbage")  # only existence is checked at load time
    s = load_scan(d)
    assert len(s) == 3
    with pytest.raises(ScanError, match="frame-000000.color.jpg: cannot read colour image"):
        s[0].load_color()


# ----------------------------------------------------------------- SensReader layout


def test_sensreader_layout(tmp_path):
    colors, depths, poses = data()
    d = write_sensreader(tmp_path, "scene0010_00", colors, poses, K, depths)
    assert detect_format(d) == "sensreader"
    s = load_scan(d)
    assert s.format == "sensreader" and s.frame_ids == ["0", "1", "2", "3"]
    np.testing.assert_allclose(s.poses(), poses, atol=1e-8)
    np.testing.assert_allclose(s[3].load_depth()[0], 1.75, atol=1e-6)
    assert s[0].K_size == (W, H)
    # without depth: intrinsic_color.txt at the colour resolution
    d2 = write_sensreader(tmp_path, "scene0011_00", colors, poses, 2 * K, None)
    s2 = load_scan(d2)
    assert not s2.has_depth and s2[0].K[0, 0] == 20.0
    (d / "pose" / "2.txt").unlink()
    with pytest.warns(FrameDroppedWarning, match="frame 2 dropped: missing pose file"):
        assert load_scan(d).frame_ids == ["0", "1", "3"]


# ----------------------------------------------------------------- 7-Scenes


def test_sevenscenes_world_rotation_and_fixed_intrinsics(tmp_path):
    colors, depths, poses = data(3)
    raw = poses.copy()
    raw[1, :3, :3] = np.eye(3)
    raw[1, :3, 3] = [0.0, 1.0, 0.0]  # camera at y = 1 in the raw 7-Scenes world
    d = write_sevenscenes(tmp_path, "chess", "seq-01", colors, raw, depths, undo_world_rotation=False)
    assert detect_format(d) == "7scenes"
    s = load_scan(d)
    assert s.name == "chess/seq-01" and s.format == "7scenes" and s.frame_ids == ["000000", "000001", "000002"]
    # Rx(pi/2) maps y to z: the camera is now 1 m up the z axis, and its rotation is Rx(pi/2)
    np.testing.assert_allclose(s[1].world_T_cam[:3, 3], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(s[1].world_T_cam[:3, :3], [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-12)
    np.testing.assert_allclose(WORLD_ROTATION[:3, :3], rotation_matrix([1, 0, 0], math.pi / 2))
    f = s[0]
    assert f.K_size == (640, 480)
    np.testing.assert_allclose(f.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    assert f.depth_path.name.endswith(".depth.proj.png") and f.depth_K is None
    img, Ks = f.load_color((W, H), resample="bicubic")
    assert img.shape == (H, W, 3)
    # the official 7-Scenes loader resizes bicubic: so does this reader by default (others: bilinear)
    assert f.color_resample == "bicubic" and np.array_equal(
        f.load_color((W // 2, H // 2))[0], f.load_color((W // 2, H // 2), resample="bicubic")[0]
    )
    assert not np.array_equal(f.load_color((W // 2, H // 2))[0], f.load_color((W // 2, H // 2), resample="bilinear")[0])
    np.testing.assert_allclose(Ks[0, 0], 525 * W / 640)
    np.testing.assert_allclose(f.load_depth((W, H))[0], 1.0, atol=1e-6)


def test_sevenscenes_raw_depth_fallback_and_roundtrip(tmp_path):
    colors, depths, poses = data(2)
    d = write_sevenscenes(tmp_path, "fire", "seq-02", colors, poses, depths, projected=False)
    s = load_scan(d)
    np.testing.assert_allclose(s.poses(), poses, atol=1e-8)  # writer undid the rotation
    f = s[1]
    assert f.depth_path.name.endswith(".depth.png")
    np.testing.assert_allclose(f.depth_K[0, 0], 585.0)
    depth, Kd = f.load_depth((320, 240))
    np.testing.assert_allclose(Kd[0, 0], 292.5)
    # raw Kinect invalid value 65535 (65.5 m) loads as NaN
    Image.fromarray(np.full((H, W), 65535, np.uint16)).save(d / "frame-000000.depth.png")
    assert np.isnan(s[0].load_depth()[0]).all()
    # when both exist, .depth.proj.png wins
    Image.fromarray(np.full((H, W), 3000, np.uint16)).save(d / "frame-000000.depth.proj.png")
    Image.fromarray(np.full((H, W), 3000, np.uint16)).save(d / "frame-000001.depth.proj.png")
    s = load_scan(d)
    np.testing.assert_allclose(s[0].load_depth()[0], 3.0)


# ----------------------------------------------------------------- generic


@pytest.mark.parametrize("single", [False, True])
def test_generic_layout(tmp_path, single):
    colors, depths, poses = data()
    d = write_generic(tmp_path / "mine", colors, poses, K, depths, single_pose_file=single)
    assert detect_format(d) == "generic"
    s = load_scan(d)
    assert s.format == "generic" and s.name == "mine" and s.frame_ids == ["00000", "00001", "00002", "00003"]
    np.testing.assert_allclose(s.poses(), poses, atol=1e-8)
    np.testing.assert_allclose(s[1].load_depth()[0], 1.25, atol=1e-6)
    np.testing.assert_allclose(s[0].K, K)
    assert s[0].K_size == (W, H)


def test_generic_pose_rows_4n_by_4_natural_order_npy_depth_per_frame_K(tmp_path):
    colors, depths, poses = data(3)
    d = write_generic(tmp_path / "g", colors, poses, K, None, stems=["f2", "f10", "f1"])
    # natural order: f1, f2, f10 -> poses.txt rows in that order
    np.savetxt(d / "poses.txt", np.concatenate([poses[2], poses[0], poses[1]]))
    for p in (d / "poses").iterdir():
        p.unlink()
    (d / "poses").rmdir()
    (d / "depth").mkdir()
    for s_, dep in zip(["f2", "f10", "f1"], depths):
        np.save(d / "depth" / f"{s_}.npy", dep.astype(np.float32))
    (d / "intrinsics").mkdir()
    (d / "intrinsics" / "f10.txt").write_text("20 22 8 6\n")
    s = load_scan(d)
    assert s.frame_ids == ["f1", "f2", "f10"]
    np.testing.assert_allclose(s[2].world_T_cam, poses[1], atol=1e-8)
    assert s[0].depth_scale == 1.0
    np.testing.assert_allclose(s[0].load_depth()[0], 1.5, atol=1e-6)  # f1 = third written
    assert s[2].K[0, 0] == 20.0 and s[0].K[0, 0] == 10.0


def test_generic_images_of_other_sizes_need_their_own_intrinsics(tmp_path):
    colors, _, poses = data(4)
    d = write_generic(tmp_path / "g", colors, poses, K, None)
    big = np.zeros((24, 32, 3), np.uint8)  # 32x24: same aspect ratio, twice the size
    wide = np.zeros((12, 20, 3), np.uint8)  # 20x12: another aspect ratio
    Image.fromarray(big).save(d / "images" / "00001.png")
    Image.fromarray(wide).save(d / "images" / "00003.png")
    with pytest.warns(SimpleReconWarning) as rec:
        s = load_scan(d)
    msg = " ".join(str(w.message) for w in rec if issubclass(w.category, SimpleReconWarning))
    assert "2 images differ in size from the first image (16x12)" in msg
    assert "00001 (32x24), 00003 (20x12)" in msg and "resized to 16x12" in msg
    assert "1 of them have another aspect ratio" in msg and "intrinsics/<stem>.txt" in msg
    assert s[1].K_size == (W, H) and s[1].load_color()[0].shape == (H, W, 3)  # behaviour unchanged
    # per-frame intrinsics at their own size: no warning, each frame keeps its resolution
    (d / "intrinsics").mkdir()
    (d / "intrinsics" / "00001.txt").write_text("20 22 16 12\n")
    (d / "intrinsics" / "00003.txt").write_text("10 11 10 6\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = load_scan(d)
    assert s[1].K_size == (32, 24) and s[1].K[0, 0] == 20.0 and s[3].K_size == (20, 12)
    assert s[1].load_color()[0].shape == (24, 32, 3)
    # same-size scans read no warning at all (and a corrupt image is left to fail when it is loaded)
    d2 = write_generic(tmp_path / "h", colors, poses, K, None)
    (d2 / "images" / "00002.png").write_bytes(b"junk")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s2 = load_scan(d2)
    with pytest.raises(ScanError, match="00002.png: cannot read colour image"):
        s2[2].load_color()


def test_generic_8bit_depth_png_is_an_error_naming_the_file(tmp_path):
    colors, depths, poses = data(2)
    d = write_generic(tmp_path / "g", colors, poses, K, depths)
    Image.fromarray(np.full((H, W), 120, np.uint8)).save(d / "depth" / "00001.png")
    s = load_scan(d)
    np.testing.assert_allclose(s[0].load_depth()[0], 1.0, atol=1e-6)
    with pytest.raises(ScanError, match=r"depth/00001.png: depth image is 8-bit .*depth PNGs must be 16-bit"):
        s[1].load_depth()


def test_generic_bad_inputs(tmp_path):
    colors, depths, poses = data(3)
    d = write_generic(tmp_path / "g", colors, poses, K, None, single_pose_file=True)
    np.savetxt(d / "poses.txt", poses[:2].reshape(2, 16))
    with pytest.raises(ScanError, match="poses.txt: holds 2 poses but images/ holds 3 images"):
        load_scan(d)
    np.savetxt(d / "poses.txt", np.zeros((3, 12)))
    with pytest.raises(ScanError, match="poses.txt: poses must be N rows of 16"):
        load_scan(d)
    d2 = write_generic(tmp_path / "h", colors, poses, K, None)
    write_matrix(d2 / "poses" / "00001.txt", np.full((4, 4), np.nan))
    with pytest.warns(FrameDroppedWarning, match="00001.txt: pose contains NaN or inf"):
        assert load_scan(d2).frame_ids == ["00000", "00002"]
    (d2 / "K.txt").unlink()
    assert detect_format(d2) is None
    with pytest.raises(ScanError, match="unknown scan layout"):
        load_scan(d2)
    d3 = write_generic(tmp_path / "k", colors, poses, K, None)
    (d3 / "K.txt").write_text("1 2 3\n")
    with pytest.raises(ScanError, match="K.txt: intrinsics must be"):
        load_scan(d3)


# ----------------------------------------------------------------- detection, roots


def test_unknown_missing_and_wrong_format(tmp_path):
    with pytest.raises(ScanError, match="nothing_here: scan folder not found"):
        load_scan(tmp_path / "nothing_here")
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / ".DS_Store").write_text("")  # hidden files do not make a folder a capture
    with pytest.raises(ScanError) as e:
        load_scan(tmp_path / "empty")
    assert (
        str(e.value)
        == f"{tmp_path / 'empty'}: the folder is empty (a scan folder holds the images and poses of a capture)"
    )
    (tmp_path / "empty" / "notes.txt").write_text("x")
    with pytest.raises(ScanError, match=r"empty: unknown scan layout"):
        load_scan(tmp_path / "empty")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(ScanError, match="file.txt: not a folder"):
        load_scan(tmp_path / "file.txt")
    colors, depths, poses = data(2)
    d = write_sensreader(tmp_path, "scene0020_00", colors, poses, K, depths)
    with pytest.raises(ScanError, match="sensor_data: folder not found"):
        load_scan(d, format="scannet")
    with pytest.raises(ScanError, match="unknown scan format 'nosuchformat'"):
        load_scan(d, format="nosuchformat")


def test_dataset_root_and_list_scans(tmp_path):
    colors, depths, poses = data(2)
    root = tmp_path / "root"
    a = write_scannet(root / "scans", "scene0001_00", colors, poses, K, depths)
    b = write_scannet(root / "scans", "scene0000_00", colors, poses, K, depths)
    c = write_sevenscenes(root / "7scenes", "chess", "seq-01", colors, poses, depths)
    (root / ".hidden" / "x").mkdir(parents=True)
    assert list_scans(root) == sorted([a, b, c])
    assert list_scans(a) == [a]
    assert list_scans(root / "scans") == [b, a]
    with pytest.raises(ScanError, match=r"root: is a dataset root holding 3 scans"):
        load_scan(root)
    with pytest.raises(ScanError) as e:  # one scan: singular, and the scan to pass instead
        load_scan(root / "7scenes")
    assert str(e.value) == f"{root / '7scenes'}: is a dataset root holding 1 scan ({c}); pass that scan folder"
    with pytest.raises(ScanError, match="folder not found"):
        list_scans(tmp_path / "nope")
