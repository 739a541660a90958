"""nerfstudio and COLMAP captures: files written here from a synthetic ScanNet-layout scan, following each
format's own documentation (not the readers' inverse), must give the network exactly what the ScanNet copy
gives it: the same K at the same size, the same camera-to-world pose in OpenCV axes, the same pixels and the
same depth prediction. Distorted cameras are undistorted as OpenCV does."""

from __future__ import annotations

import json
import shutil
import struct
import warnings
import zlib

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from simplerecon.core.camera import Distortion, undistort_image
from simplerecon.core.errors import SimpleReconWarning
from simplerecon.data.formats import detect_format, load_scan
from simplerecon.model import build_model
from simplerecon.pipeline.engine import model_input

SIZE = (96, 64)  # network input of the test model
GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@pytest.fixture(scope="module")
def reference(synthetic_scan_dir):
    return load_scan(synthetic_scan_dir)


def _copy_images(scan, folder, n=8):
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    names = []
    for f in scan.frames[:n]:
        name = f"frame_{int(f.frame_id):05d}"
        Image.open(f.color_path).save(folder / "images" / f"{name}.png")
        shutil.copy(f.depth_path, folder / "depth" / f"{name}.png")
        names.append(name)
    return names


def _write_nerfstudio(scan, folder, applied_scale=1.0, distortion=None):
    names = _copy_images(scan, folder)
    K, (w, h) = scan.frames[0].K, scan.frames[0].K_size
    meta = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": w, "h": h}
    meta.update({"camera_model": "OPENCV", **(distortion or {})})
    meta["applied_scale"] = applied_scale
    frames = []
    for f, name in zip(scan.frames, names):
        c2w = np.asarray(f.world_T_cam) @ GL_FROM_CV  # OpenGL camera axes, as nerfstudio stores them
        c2w[:3, 3] *= applied_scale
        frames.append(
            {
                "file_path": f"images/{name}.png",
                "depth_file_path": f"depth/{name}.png",
                "transform_matrix": c2w.tolist(),
            }
        )
    meta["frames"] = frames[::-1]  # order in the file is not capture order
    (folder / "transforms.json").write_text(json.dumps(meta))
    return folder


def _colmap_records(scan, model_units_per_metre):
    """(qvec wxyz, tvec) of cam_from_world for each frame, in model units."""
    out = []
    for f in scan.frames[:8]:
        cam_from_world = np.linalg.inv(f.world_T_cam)
        x, y, z, w = Rotation.from_matrix(cam_from_world[:3, :3]).as_quat()
        out.append(((w, x, y, z), cam_from_world[:3, 3] * model_units_per_metre))
    return out


def _write_colmap(scan, folder, binary: bool, units_per_metre=2.0):
    names = _copy_images(scan, folder)
    model = folder / "sparse" / "0"
    model.mkdir(parents=True)
    K, (w, h) = scan.frames[0].K, scan.frames[0].K_size
    recs = _colmap_records(scan, units_per_metre)
    if binary:
        with open(model / "cameras.bin", "wb") as fh:
            fh.write(struct.pack("<Q", 1) + struct.pack("<iiQQ", 1, 1, w, h))  # model id 1 = PINHOLE
            fh.write(struct.pack("<4d", K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
        with open(model / "images.bin", "wb") as fh:
            fh.write(struct.pack("<Q", len(recs)))
            for i, ((q, t), name) in enumerate(zip(recs, names)):
                fh.write(struct.pack("<i7di", i + 1, *q, *t, 1) + f"{name}.png".encode() + b"\x00")
                fh.write(struct.pack("<Q", 1) + struct.pack("<ddq", 10.0, 20.0, -1))  # one 2D point
        (model / "points3D.bin").write_bytes(struct.pack("<Q", 0))
    else:
        (model / "cameras.txt").write_text(f"# comment\n1 PINHOLE {w} {h} {K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
        lines = ["# Image list with two lines of data per image:"]
        for i, ((q, t), name) in enumerate(zip(recs, names)):
            lines += [
                f"{i + 1} {' '.join(repr(float(v)) for v in q)} {' '.join(repr(float(v)) for v in t)} 1 {name}.png",
                "10.0 20.0 -1",
            ]
        (model / "images.txt").write_text("\n".join(lines) + "\n")
        (model / "points3D.txt").write_text("# empty\n")
    (folder / "scale.txt").write_text(f"{1.0 / units_per_metre}\n")
    return folder


def _predict(model, frames):
    """The model's depth for ``frames[0]`` from the other frames, with the network inputs of each."""
    ref, *src = [model_input(f, SIZE) for f in frames]
    return model.predict(
        ref.image, ref.K, ref.world_T_cam, [i.image for i in src], [i.K for i in src], [i.world_T_cam for i in src]
    )


def _assert_same_inputs(ref, other, fmt):
    assert other.format == fmt and len(other) == 8
    model = build_model("lite", image_width=SIZE[0], image_height=SIZE[1]).eval()
    for a, b in zip(ref.frames[:8], other.frames):
        np.testing.assert_allclose(b.K, a.K, atol=1e-6)
        assert b.K_size == a.K_size
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-6)
        ia, ib = model_input(a, SIZE), model_input(b, SIZE)
        np.testing.assert_array_equal(ib.image, ia.image)
        np.testing.assert_allclose(ib.K, ia.K, atol=1e-6)
        np.testing.assert_array_equal(b.load_depth()[0], a.load_depth()[0])
    pa, pb = _predict(model, ref.frames[:4]), _predict(model, other.frames[:4])
    np.testing.assert_allclose(pb.depth.numpy(), pa.depth.numpy(), rtol=0, atol=1e-6)


def test_nerfstudio_gives_the_network_what_scannet_gives(reference, tmp_path):
    scan = load_scan(_write_nerfstudio(reference, tmp_path / "ns", applied_scale=2.5))
    assert detect_format(tmp_path / "ns") == "nerfstudio"
    _assert_same_inputs(reference, scan, "nerfstudio")


@pytest.mark.parametrize("binary", [False, True], ids=["text", "binary"])
def test_colmap_gives_the_network_what_scannet_gives(reference, tmp_path, binary):
    folder = _write_colmap(reference, tmp_path / "colmap", binary)
    assert detect_format(folder) == "colmap"
    _assert_same_inputs(reference, load_scan(folder), "colmap")


def test_colmap_without_a_scale_warns_naming_the_fix(reference, tmp_path):
    folder = _write_colmap(reference, tmp_path / "colmap", binary=False, units_per_metre=3.0)
    (folder / "scale.txt").unlink()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        scan = load_scan(folder)
    msgs = [str(x.message) for x in w if issubclass(x.category, SimpleReconWarning)]
    assert any("scale.txt" in m and "no metric scale" in m for m in msgs)
    t_model = scan.frames[1].world_T_cam[:3, 3] - scan.frames[0].world_T_cam[:3, 3]
    t_metric = reference.frames[1].world_T_cam[:3, 3] - reference.frames[0].world_T_cam[:3, 3]
    np.testing.assert_allclose(t_model, 3.0 * t_metric, atol=1e-6)  # model units, as the warning says


def test_distorted_frames_are_undistorted_as_opencv_does(reference, tmp_path):
    cv2 = pytest.importorskip("cv2")
    dist = {"k1": -0.12, "k2": 0.03, "k3": 0.0, "p1": 0.001, "p2": -0.0015}
    scan = load_scan(_write_nerfstudio(reference, tmp_path / "ns", distortion=dist))
    f = scan.frames[2]
    assert f.distortion == Distortion("OPENCV5", (-0.12, 0.03, 0.001, -0.0015, 0.0))
    raw = np.asarray(Image.open(f.color_path).convert("RGB"))
    K_cv = f.K.copy()
    K_cv[:2, 2] -= 0.5  # OpenCV puts pixel centres at integers
    ref = cv2.undistort(raw, K_cv, np.array([-0.12, 0.03, 0.001, -0.0015, 0.0]))
    ours = f.load_color()[0]
    inside = (ref.sum(-1) > 0) & (ours.sum(-1) > 0)
    assert inside.mean() > 0.8
    diff = np.abs(ours.astype(int) - ref.astype(int))[inside]
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 2
    assert not np.array_equal(ours, raw)  # the undistortion did something


@pytest.mark.parametrize(
    "model, params",
    [
        ("RADIAL", (-0.1, 0.02)),
        ("FULL_OPENCV", (-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, 0.01, 0.005)),
        ("OPENCV_FISHEYE", (0.05, -0.01, 0.002, 0.0)),
    ],
)
def test_undistortion_matches_opencv_for_every_model(model, params):
    cv2 = pytest.importorskip("cv2")
    rng = np.random.default_rng(0)
    img = (np.kron(rng.integers(0, 256, (16, 24, 3)), np.ones((8, 8, 1)))).astype(np.uint8)  # 128 x 192
    H, W = img.shape[:2]
    K = np.array([[150.0, 0, W / 2 + 3], [0, 155.0, H / 2 - 2], [0, 0, 1]])
    K_cv = K.copy()
    K_cv[:2, 2] -= 0.5
    d = Distortion(model, params)
    if model == "OPENCV_FISHEYE":
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(
            K_cv, d.opencv_coefficients(), np.eye(3), K_cv, (W, H), cv2.CV_32FC1
        )
        ref = cv2.remap(img, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    else:
        ref = cv2.undistort(img, K_cv, d.opencv_coefficients())
    ours = undistort_image(img, K, d)
    inside = (ref.sum(-1) > 0) & (ours.sum(-1) > 0)
    diff = np.abs(ours.astype(int) - ref.astype(int))[inside]
    assert (
        inside.mean() > 0.8 and np.median(diff) <= 1 and np.percentile(diff, 95) <= 8
    )  # sharp edges: bilinear rounding


def _write_tum(scan, folder, k_txt=True):
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    t0 = 1305031102.0
    rgb, depth, gt = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth maps"], ["# ground truth"]
    for i, f in enumerate(scan.frames[:8]):
        t = t0 + i / 30
        Image.open(f.color_path).convert("RGB").save(folder / "rgb" / f"{t:.6f}.png")
        d = f.load_depth()[0]
        mm5000 = np.where(np.isfinite(d), np.round(d * 5000), 0).astype(np.uint16)
        Image.fromarray(mm5000).save(folder / "depth" / f"{t + 0.007:.6f}.png")
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth.append(f"{t + 0.007:.6f} depth/{t + 0.007:.6f}.png")
        T = np.asarray(f.world_T_cam)
        qx, qy, qz, qw = Rotation.from_matrix(T[:3, :3]).as_quat()
        gt.append(f"{t:.6f} {T[0, 3]:.9f} {T[1, 3]:.9f} {T[2, 3]:.9f} {qx:.12f} {qy:.12f} {qz:.12f} {qw:.12f}")
    for name, lines in (("rgb.txt", rgb), ("depth.txt", depth), ("groundtruth.txt", gt)):
        (folder / name).write_text("\n".join(lines) + "\n")
    if k_txt:
        K = scan.frames[0].K
        (folder / "K.txt").write_text(" ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])) + "\n")
    return folder


def test_tum_associates_timestamps_and_reads_depth_at_5000(reference, tmp_path):
    scan = load_scan(_write_tum(reference, tmp_path / "rgbd_dataset_freiburg3_synth"))
    assert scan.format == "tum" and len(scan) == 8
    for a, b in zip(reference.frames[:8], scan.frames):
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-6)
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_array_equal(model_input(b, SIZE).image, model_input(a, SIZE).image)
        np.testing.assert_allclose(b.load_depth()[0], a.load_depth()[0], atol=1e-4, equal_nan=True)


def test_tum_uses_the_published_camera_of_the_recording(reference, tmp_path):
    scan = load_scan(_write_tum(reference, tmp_path / "rgbd_dataset_freiburg1_desk", k_txt=False))
    f = scan.frames[0]
    np.testing.assert_allclose([f.K[0, 0], f.K[1, 1], f.K[0, 2], f.K[1, 2]], [517.3, 516.5, 318.6, 255.3])
    assert f.K_size == (640, 480) and f.distortion == Distortion("OPENCV5", (0.2624, -0.9531, -0.0054, 0.0026, 1.1633))


def test_tum_pose_between_two_ground_truth_samples_is_interpolated():
    from simplerecon.data.formats.tum import _interpolated_poses

    r0, r1 = Rotation.from_euler("z", 0.0), Rotation.from_euler("z", 0.2)
    gt = np.array([[10.0, 0, 0, 0, *r0.as_quat()], [10.02, 1.0, 2.0, 0, *r1.as_quat()]])
    T = _interpolated_poses(np.array([10.005, 10.5]), gt)
    np.testing.assert_allclose(T[0][:3, 3], [0.25, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_matrix(T[0][:3, :3]).as_euler("xyz")[2], 0.05, atol=1e-9)
    assert T[1] is None  # no ground truth within 0.05 s: no pose


def test_replica_layout_with_its_depth_scale(reference, tmp_path):
    root = tmp_path / "Replica"
    scene = root / "room0"
    (scene / "results").mkdir(parents=True)
    K, (w, h) = reference.frames[0].K, reference.frames[0].K_size
    cam = {"w": w, "h": h, "fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "scale": 6553.5}
    (root / "cam_params.json").write_text(json.dumps({"camera": cam}))
    traj = []
    for i, f in enumerate(reference.frames[:8]):
        shutil.copy(f.color_path, scene / "results" / f"frame{i:06d}.jpg")
        d = f.load_depth()[0]
        Image.fromarray(np.where(np.isfinite(d), np.round(d * 6553.5), 0).astype(np.uint16)).save(
            scene / "results" / f"depth{i:06d}.png"
        )
        traj.append(" ".join(f"{v:.12e}" for v in np.asarray(f.world_T_cam).ravel()))
    (scene / "traj.txt").write_text("\n".join(traj) + "\n")
    scan = load_scan(scene)
    assert scan.format == "replica" and len(scan) == 8
    for a, b in zip(reference.frames[:8], scan.frames):
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-9)
        np.testing.assert_allclose(b.K, a.K, atol=1e-9)
        np.testing.assert_array_equal(model_input(b, SIZE).image, model_input(a, SIZE).image)
        np.testing.assert_allclose(b.load_depth()[0], a.load_depth()[0], atol=1e-4, equal_nan=True)


def _write_sens(scan, path, lost=()):
    """A ScanNet .sens stream (version 4, JPEG colour, zlib depth) as ScanNet's SensReader documents it."""
    f0 = scan.frames[0]
    w, h = f0.K_size
    K4 = np.eye(4)
    K4[:3, :3] = f0.K
    head = struct.pack("<I", 4) + struct.pack("<Q", 6) + b"kinect"
    head += struct.pack("<64f", *K4.ravel(), *np.eye(4).ravel(), *K4.ravel(), *np.eye(4).ravel())
    head += struct.pack("<ii", 2, 1) + struct.pack("<IIII", w, h, w, h) + struct.pack("<f", 1000.0)
    frames = scan.frames[:8]
    body = b""
    for i, f in enumerate(frames):
        pose = np.full((4, 4), -np.inf) if i in lost else np.asarray(f.world_T_cam)
        color = f.color_path.read_bytes()  # the scan's JPEG as it is
        d = np.asarray(Image.open(f.depth_path), dtype="<u2")
        depth = zlib.compress(d.tobytes())
        body += struct.pack("<16f", *pose.ravel()) + struct.pack("<QQQQ", i, i, len(color), len(depth)) + color + depth
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(head + struct.pack("<Q", len(frames)) + body)
    return path.parent


def test_sens_stream_gives_the_network_what_the_export_gives(reference, tmp_path):
    folder = _write_sens(reference, tmp_path / "scene0001_00" / "scene0001_00.sens")
    assert detect_format(folder) == "sens"
    scan = load_scan(folder)
    assert scan.format == "sens" and len(scan) == 8
    for a, b in zip(reference.frames[:8], scan.frames):
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-6)  # float32 in the stream
        np.testing.assert_allclose(b.K, a.K, atol=1e-4)
        np.testing.assert_array_equal(model_input(b, SIZE).image, model_input(a, SIZE).image)
        np.testing.assert_array_equal(b.load_depth()[0], a.load_depth()[0])


def test_sens_lost_tracking_frames_are_dropped(reference, tmp_path):
    folder = _write_sens(reference, tmp_path / "scene0002_00" / "scene0002_00.sens", lost=(3,))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        scan = load_scan(folder)
    assert len(scan) == 7 and [fid for fid, _ in scan.dropped] == ["3"]


@pytest.mark.parametrize("layout", ["generic", "scannet"])
def test_convert_writes_a_capture_that_reads_back_with_the_same_cameras(reference, tmp_path, layout, capsys):
    from simplerecon.cli import main

    src = load_scan(_write_nerfstudio(reference, tmp_path / "ns", applied_scale=2.0))
    assert main(["convert", str(tmp_path / "ns"), str(tmp_path / "out"), "--to", layout, "--quiet"]) == 0
    assert f"written as {layout}" in capsys.readouterr().out
    back = load_scan(tmp_path / "out" / "ns")
    assert back.format == layout and len(back) == len(src)
    for a, b in zip(src.frames, back.frames):
        np.testing.assert_allclose(b.K, a.K, atol=1e-6)
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-6)
        ia, ib = model_input(a, SIZE).image.astype(int), model_input(b, SIZE).image.astype(int)
        if layout == "generic":  # PNG: the same pixels
            np.testing.assert_array_equal(ib, ia)
        else:  # JPEG quality 95
            assert np.abs(ib - ia).mean() < 2.0
        np.testing.assert_allclose(b.load_depth()[0], a.load_depth()[0], atol=1e-3, equal_nan=True)


def test_colmap_scale_is_estimated_from_metric_depth(reference, tmp_path):
    units = 2.0
    folder = _write_colmap(reference, tmp_path / "colmap", binary=False, units_per_metre=units)
    (folder / "scale.txt").unlink()
    pts = []  # sparse points in model units: pixel centres of a few frames' depth, back-projected
    for f in reference.frames[:8:3]:
        d, K = f.load_depth()
        v, u = np.nonzero(np.isfinite(d))
        sel = slice(None, None, 97)
        z = d[v, u][sel]
        X = np.stack([(u[sel] + 0.5 - K[0, 2]) / K[0, 0] * z, (v[sel] + 0.5 - K[1, 2]) / K[1, 1] * z, z], 1)
        T = np.asarray(f.world_T_cam)
        pts.append((X @ T[:3, :3].T + T[:3, 3]) * units)
    P = np.concatenate(pts)
    lines = [f"{i + 1} {x!r} {y!r} {z!r} 128 128 128 0.5 1 0" for i, (x, y, z) in enumerate(P.tolist())]
    (folder / "sparse" / "0" / "points3D.txt").write_text("# points\n" + "\n".join(lines) + "\n")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        scan = load_scan(folder)
    assert any("estimated from the capture's metric depth" in str(x.message) for x in w)
    for a, b in zip(reference.frames[:8], scan.frames):
        np.testing.assert_allclose(b.world_T_cam, a.world_T_cam, atol=1e-5)
