"""The Scan / Frame model: lazy loading at a resolution, validation helpers, bad input."""

import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from simplerecon.core.errors import SimpleReconWarning
from simplerecon.core.geometry import make_K
from simplerecon.data.scan import (
    Frame,
    FrameDroppedWarning,
    Scan,
    ScanError,
    assemble_scan,
    check_pose,
    image_size,
    read_intrinsics_file,
    read_matrix_file,
    read_pose_file,
    resize_nearest,
)


def _frame(tmp_path, depth=None, depth_scale=1000.0, **kw):
    img = np.zeros((12, 16, 3), np.uint8)
    img[:, 8:] = 200  # right half bright
    cp = tmp_path / "c.png"
    Image.fromarray(img).save(cp)
    dp = None
    if depth is not None:
        dp = tmp_path / "d.png"
        Image.fromarray(depth.astype(np.uint16)).save(dp)
    return Frame("7", cp, make_K(10, 10, 8, 6, size4=False), (16, 12), np.eye(4), dp, depth_scale, **kw)


def test_load_color_native_and_resized(tmp_path):
    f = _frame(tmp_path)
    img, K = f.load_color()
    assert img.shape == (12, 16, 3) and img.dtype == np.uint8
    np.testing.assert_allclose(K, [[10, 0, 8], [0, 10, 6], [0, 0, 1]])
    img, K = f.load_color((8, 6))
    assert img.shape == (6, 8, 3)
    np.testing.assert_allclose(K, [[5, 0, 4], [0, 5, 3], [0, 0, 1]])
    assert img[0, 0, 0] == 0 and img[0, 7, 0] == 200
    img, _ = f.load_color((32, 24), resample="bicubic")
    assert img.shape == (24, 32, 3)
    with pytest.raises(ValueError, match="resample"):
        f.load_color((8, 6), resample="lanczos9")


def test_load_depth_mm_to_metres_nan_invalid_nearest(tmp_path):
    raw = np.full((12, 16), 1500, np.uint16)
    raw[0, 0] = 0  # invalid
    raw[0, 1] = 12000  # 12 m: beyond the 10 m limit
    raw[11, 15] = 2500
    f = _frame(tmp_path, depth=raw)
    d, K = f.load_depth()
    assert d.dtype == np.float32 and d.shape == (12, 16)
    assert np.isnan(d[0, 0]) and np.isnan(d[0, 1])
    assert d[5, 5] == pytest.approx(1.5) and d[11, 15] == pytest.approx(2.5)
    d2, K2 = f.load_depth((8, 6))
    # nearest: output (5, 7) samples input floor((7.5) * 2) = 15, floor(5.5 * 2) = 11
    assert d2.shape == (6, 8) and d2[5, 7] == pytest.approx(2.5)
    np.testing.assert_allclose(K2[0], [5, 0, 4])
    # separate depth calibration
    f2 = _frame(tmp_path, depth=raw, depth_K=make_K(20, 20, 16, 12, size4=False), depth_K_size=(32, 24))
    _, K3 = f2.load_depth()
    np.testing.assert_allclose(K3[0], [20, 0, 16])


def test_load_depth_without_file_and_unreadable_files(tmp_path):
    f = _frame(tmp_path)
    with pytest.raises(ScanError, match="no depth file"):
        f.load_depth()
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    f = Frame("0", bad, np.eye(3), (16, 12), np.eye(4))
    with pytest.raises(ScanError, match="bad.jpg"):
        f.load_color()
    f = Frame("0", tmp_path / "missing.jpg", np.eye(3), (16, 12), np.eye(4))
    with pytest.raises(ScanError, match="missing.jpg: colour image not found"):
        f.load_color()
    rgb_depth = tmp_path / "rgbdepth.png"
    Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(rgb_depth)
    f = Frame("0", bad, np.eye(3), (4, 4), np.eye(4), depth_path=rgb_depth)
    with pytest.raises(ScanError, match="one channel"):
        f.load_depth()


def test_8bit_depth_png_is_refused_naming_the_file(tmp_path):
    d8 = tmp_path / "depth8.png"
    Image.fromarray(np.full((12, 16), 150, np.uint8)).save(d8)  # a visualisation, not millimetres
    f = Frame("0", tmp_path / "c.png", make_K(10, 10, 8, 6, size4=False), (16, 12), np.eye(4), d8, 1000.0)
    with pytest.raises(
        ScanError, match=r"depth8.png: depth image is 8-bit .* beyond 0.255 m; depth PNGs must be 16-bit"
    ):
        f.load_depth()
    with pytest.raises(ScanError, match="depth8.png: depth image is 8-bit"):
        f.load_depth(in_color=True)
    # at a scale where 8 bits reach far enough (4 cm units: 10.2 m) it is depth
    coarse = Frame("0", f.color_path, f.K, f.K_size, np.eye(4), d8, 25.0)
    assert coarse.load_depth()[0][0, 0] == pytest.approx(6.0)
    # a 16-bit file with a scale it cannot hold, a 1-bit image, an 8-bit colour image
    d16 = tmp_path / "d16.png"
    Image.fromarray(np.full((12, 16), 1500, np.uint16)).save(d16)
    with pytest.raises(ScanError, match="d16.png: a 16-bit depth image at 100000 units per metre"):
        Frame("0", f.color_path, f.K, f.K_size, np.eye(4), d16, 1e5).load_depth()
    d1 = tmp_path / "d1.png"
    Image.fromarray(np.ones((12, 16), bool)).save(d1)
    with pytest.raises(ScanError, match="d1.png: depth image has values of type bool"):
        Frame("0", f.color_path, f.K, f.K_size, np.eye(4), d1).load_depth()
    rgb = tmp_path / "rgb.png"
    Image.fromarray(np.zeros((12, 16, 3), np.uint8)).save(rgb)
    with pytest.raises(ScanError, match="rgb.png: .*one channel.*an 8-bit colour image; depth images must be 16-bit"):
        Frame("0", f.color_path, f.K, f.K_size, np.eye(4), rgb).load_depth()


def test_depth_values_that_cannot_be_depth_at_the_scale_warn_once_per_folder(tmp_path):
    K = make_K(10, 10, 8, 6, size4=False)
    (tmp_path / "mm").mkdir()
    for i in range(2):
        np.save(tmp_path / "mm" / f"{i}.npy", np.full((12, 16), 1500.0 + i, np.float32))  # millimetres
    frames = [
        Frame(str(i), tmp_path / "c.png", K, (16, 12), np.eye(4), tmp_path / "mm" / f"{i}.npy", 1.0) for i in range(2)
    ]
    with pytest.warns(SimpleReconWarning) as rec:
        d, _ = frames[0].load_depth()
        frames[1].load_depth()  # same folder: not reported again
    assert np.isnan(d).all()
    msgs = [str(w.message) for w in rec if issubclass(w.category, SimpleReconWarning)]
    assert len(msgs) == 1
    assert "mm/0.npy: depth values 1500..1500 m" in msgs[0] and "all over 65.535 m" in msgs[0]
    assert "the depth scale is likely 1000 (millimetres; generic scans: write 1000 to depth_scale.txt)" in msgs[0]
    # metres read as millimetres: 1.5 m / 1000 = 1.5 mm
    np.save(tmp_path / "m.npy", np.full((12, 16), 1.5, np.float32))
    with pytest.warns(
        SimpleReconWarning,
        match=r"m.npy: .*all under 0.02 m: not depth in millimetres; the depth scale is likely 1 \(metres",
    ):
        Frame("0", tmp_path / "c.png", K, (16, 12), np.eye(4), tmp_path / "m.npy", 1000.0).load_depth()
    # ordinary depth (and far or empty frames) say nothing
    raw = np.zeros((12, 16), np.uint16)
    raw[0, :4] = [500, 1500, 12000, 65535]
    (tmp_path / "ok").mkdir()
    Image.fromarray(raw).save(tmp_path / "ok" / "d.png")
    Image.fromarray(np.zeros((12, 16), np.uint16)).save(tmp_path / "ok" / "empty.png")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("d.png", "empty.png"):
            Frame("0", tmp_path / "c.png", K, (16, 12), np.eye(4), tmp_path / "ok" / name).load_depth()


def test_resize_nearest_pixel_centres():
    a = np.arange(4 * 6).reshape(4, 6)
    b = resize_nearest(a, (3, 2))
    # rows floor((0.5, 1.5) * 2) = 1, 3; cols floor((0.5, 1.5, 2.5) * 2) = 1, 3, 5
    np.testing.assert_array_equal(b, a[[1, 3]][:, [1, 3, 5]])


def test_read_pose_file_valid_and_bad(tmp_path):
    p = tmp_path / "ok.txt"
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    np.savetxt(p, T)
    np.testing.assert_allclose(read_pose_file(p), T)
    bad = tmp_path / "three_by_four.txt"
    np.savetxt(bad, T[:3])
    with pytest.raises(ScanError, match=r"three_by_four.txt: pose must be 4x4, got shape \(3, 4\)"):
        read_pose_file(bad)
    inf = tmp_path / "inf.txt"
    inf.write_text("\n".join(["-inf -inf -inf -inf"] * 4))
    with pytest.raises(ScanError, match="inf.txt: pose contains NaN or inf"):
        read_pose_file(inf)
    with pytest.raises(ScanError, match="nope.txt: pose file not found"):
        read_pose_file(tmp_path / "nope.txt")
    txt = tmp_path / "words.txt"
    txt.write_text("1 0 0 0\n0 1 0 x\n")
    with pytest.raises(ScanError, match="words.txt:2: pose file holds a non-number"):
        read_pose_file(txt)
    ragged = tmp_path / "ragged.txt"
    ragged.write_text("1 0 0 0\n0 1 0\n")
    with pytest.raises(ScanError, match="ragged.txt: pose file has rows of different lengths"):
        read_pose_file(ragged)


def test_check_pose_rejects_non_rigid_and_bad_last_row():
    T = np.eye(4)
    T[:3, :3] *= 2.0
    with pytest.raises(ScanError, match="cam.txt: pose rotation is not orthonormal"):
        check_pose(T, "cam.txt")
    T = np.eye(4)
    T[3, 0] = 1
    with pytest.raises(ScanError, match="last row"):
        check_pose(T, "x")


def test_read_intrinsics_file_forms(tmp_path):
    expect = [[500, 0, 320], [0, 510, 240], [0, 0, 1]]
    (tmp_path / "a.txt").write_text("500 510 320 240\n")
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "a.txt"), expect)
    np.savetxt(tmp_path / "b.txt", np.array(expect))
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "b.txt"), expect)
    K4 = np.eye(4)
    K4[:3, :3] = expect
    np.savetxt(tmp_path / "c.txt", K4)
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "c.txt"), expect)
    (tmp_path / "d.txt").write_text("1 2\n")
    with pytest.raises(ScanError, match=r"d.txt: intrinsics must be 3x3"):
        read_intrinsics_file(tmp_path / "d.txt")
    (tmp_path / "e.txt").write_text("")
    with pytest.raises(ScanError, match="e.txt: intrinsics file is empty"):
        read_intrinsics_file(tmp_path / "e.txt")
    (tmp_path / "f.txt").write_text("-5 5 1 1\n")
    with pytest.raises(ScanError, match="positive focal"):
        read_intrinsics_file(tmp_path / "f.txt")


def test_image_size_reads_header(tmp_path):
    Image.fromarray(np.zeros((12, 16), np.uint16)).save(tmp_path / "d.png")
    assert image_size(tmp_path / "d.png") == (16, 12)
    np.save(tmp_path / "d.npy", np.zeros((5, 7), np.float32))
    assert image_size(tmp_path / "d.npy") == (7, 5)
    with pytest.raises(ScanError, match="x.png: image not found"):
        image_size(tmp_path / "x.png")
    assert read_matrix_file.__doc__  # documented helper


def _scan(n=3):
    frames = [Frame(str(i), Path(f"/nonexistent/{i}.jpg"), np.eye(3), (16, 12), np.eye(4), index=i) for i in range(n)]
    return Scan("s", Path("/nonexistent"), frames)


def test_scan_container_and_drop_and_validate_files(tmp_path):
    s = _scan(3)
    assert len(s) == 3 and s.frame_ids == ["0", "1", "2"] and s.index_of("2") == 2
    assert s.poses().shape == (3, 4, 4) and not s.has_depth
    sub = s.subset([2, 0])
    assert sub.frame_ids == ["2", "0"] and s.frame_ids == ["0", "1", "2"]
    with pytest.warns(FrameDroppedWarning, match="frame 1 dropped: bad"):
        s.drop("1", "bad")
    assert s.frame_ids == ["0", "2"] and s.index_of("2") == 1 and s.dropped == [("1", "bad")]
    with (
        pytest.warns(FrameDroppedWarning, match="missing colour image"),
        pytest.raises(ScanError, match="no usable frames"),
    ):
        s.validate_files()


def test_assemble_scan_warnings_and_empty(tmp_path):
    f = _scan(1).frames
    dropped = [(str(i), f"reason {i}") for i in range(8)]
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        s = assemble_scan("s", tmp_path, f, dropped, "scannet")
    msgs = [str(x.message) for x in w if issubclass(x.category, FrameDroppedWarning)]
    assert len(msgs) == 6 and "3 more frames dropped" in msgs[-1]
    assert s.dropped == dropped and s.format == "scannet"
    with pytest.raises(ScanError, match=r"has no usable frames \(1 dropped; first: frame 0: pose contains NaN"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assemble_scan("s", tmp_path, [], [("0", "pose contains NaN or inf")], "scannet")
