"""Poses for captures without them: frame sampling, COLMAP registration, fragment joining, metric scale,
non-metric captures caught."""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageFilter

from simplerecon.core.errors import SimpleReconWarning, UserError
from simplerecon.data.formats import load_scan
from simplerecon.data.scan import scale_scan
from simplerecon.sfm.config import PoseConfig
from simplerecon.sfm.frames import blurred, sample_folder, sample_video, sharpness
from simplerecon.sfm.merge import apply_similarity, fit_similarity, join_fragments

cv2 = pytest.importorskip("cv2")


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = np.radians(deg)
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _images(scan_dir: Path) -> list[np.ndarray]:
    return [np.asarray(Image.open(f.color_path).convert("RGB")) for f in load_scan(scan_dir)]


def _blur(img: np.ndarray, r: float = 3) -> np.ndarray:
    return np.asarray(Image.fromarray(img).filter(ImageFilter.GaussianBlur(r)))


def write_video(path: Path, frames: list[np.ndarray], fps: float) -> Path:
    """An mp4 written with OpenCV (mp4v), as a user's own tools would write one."""
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(np.ascontiguousarray(f[..., ::-1]))
    vw.release()
    return path


def test_sharpness_falls_with_blur_and_blurred_flags_the_outlier(synthetic_scan_dir):
    img = _images(synthetic_scan_dir)[0]
    assert sharpness(_blur(img, 2)) < 0.5 * sharpness(img)
    assert blurred([10, 11, 2, 10, 12, 9], 0.5) == [False, False, True, False, False, False]
    assert blurred([10, 11, 2], 0.0) == [False, False, False]


def test_sample_video_keeps_the_sharpest_frame_of_each_window(synthetic_scan_dir, tmp_path):
    sharp = _images(synthetic_scan_dir)[:8]
    frames = []
    for img in sharp:  # windows of 4 frames at 20 fps sampled at 5 fps: 3 blurred copies, the sharp one third
        frames += [_blur(img, 3), _blur(img, 2), img, _blur(img, 3)]
    video = write_video(tmp_path / "walk.mp4", frames, fps=20)
    kept = sample_video(video, tmp_path / "scan" / "images", PoseConfig(fps=5, blur_ratio=0.5))
    assert [f.index for f in kept] == [4 * i + 2 for i in range(8)]
    assert [f.name for f in kept] == [f"frame_{4 * i + 2:06d}.jpg" for i in range(8)]
    assert np.allclose([f.time_s for f in kept], [(4 * i + 2) / 20 for i in range(8)], atol=1e-3)
    assert sorted(p.name for p in (tmp_path / "scan" / "images").iterdir()) == [f.name for f in kept]
    rows = (tmp_path / "scan" / "frames.txt").read_text().splitlines()
    assert len(rows) == 9 and rows[1].split()[:2] == ["frame_000002.jpg", "2"]


def test_sample_folder_keeps_names_skips_blurred_and_thins(synthetic_scan_dir, tmp_path):
    src = tmp_path / "photos"
    src.mkdir()
    imgs = _images(synthetic_scan_dir)[:12]
    for i, img in enumerate(imgs):
        Image.fromarray(_blur(img, 4) if i == 5 else img).save(src / f"IMG_{i + 1}.png")
    kept = sample_folder(src, tmp_path / "scan" / "images", PoseConfig(blur_ratio=0.5))
    names = [f.name for f in kept]
    assert "IMG_6.png" not in names and len(names) == 11
    assert names[:3] == ["IMG_1.png", "IMG_2.png", "IMG_3.png"] and names[-1] == "IMG_12.png"  # natural order
    thin = sample_folder(src, tmp_path / "thin" / "images", PoseConfig(blur_ratio=0.0, max_frames=4))
    assert len(thin) == 4
    few = tmp_path / "few"
    few.mkdir()
    for i in range(2):
        Image.fromarray(imgs[i]).save(few / f"{i}.png")
    with pytest.raises(UserError, match=r"few: 2 images found .*need at least 3"):
        sample_folder(few, tmp_path / "x" / "images")


def test_sample_video_unreadable_file_names_it(tmp_path):
    bad = tmp_path / "broken.mp4"
    bad.write_bytes(b"not a video at all")
    with pytest.raises(UserError, match=r"broken\.mp4"):
        sample_video(bad, tmp_path / "o" / "images")


def test_fit_similarity_recovers_a_similarity_despite_outliers():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(60, 3))
    R, s, t = _rot([1, 2, 3], 40), 2.5, np.array([1.0, -2.0, 0.5])
    y = s * x @ R.T + t
    y[:5] += 3.0  # outliers
    s2, R2, t2 = fit_similarity(x, y)
    assert s2 == pytest.approx(s, rel=1e-6) and np.allclose(R2, R, atol=1e-6) and np.allclose(t2, t, atol=1e-6)


def _trajectory(n: int = 60) -> dict[str, np.ndarray]:
    out = {}
    for i in range(n):
        T = np.eye(4)
        T[:3, :3] = _rot([0, 1, 0.2], 3 * i)
        T[:3, 3] = [0.08 * i, 0.02 * np.sin(i / 5), 0.5 * np.sin(i / 15)]
        out[f"{i:04d}"] = T
    return out


def _moved(poses: dict[str, np.ndarray], names, deg: float, s: float, t) -> dict[str, np.ndarray]:
    return {n: apply_similarity(poses[n], s, _rot([0.3, 1, 0.1], deg), np.asarray(t, float)) for n in names}


def _ate(poses: dict[str, np.ndarray], gt: dict[str, np.ndarray]) -> float:
    ns = sorted(poses)
    x, y = np.stack([poses[n][:3, 3] for n in ns]), np.stack([gt[n][:3, 3] for n in ns])
    s, R, t = fit_similarity(x, y, rounds=0)
    return float(np.sqrt((np.linalg.norm(s * x @ R.T + t - y, axis=1) ** 2).mean()))


def test_join_fragments_restores_one_trajectory():
    gt = _trajectory()
    names = sorted(gt)
    a = _moved(gt, names[:34], 0, 1.0, [0, 0, 0])  # the largest fragment: the frame results are in
    b = _moved(gt, names[32:], 70, 3.0, [5, 1, 2])  # its own frame and units, 2 frames shared
    rng = np.random.default_rng(1)
    scaffold = _moved(gt, names, -20, 0.4, [1, 2, 3])
    for T in scaffold.values():  # a global model: every frame, a few cm off
        T[:3, 3] += rng.normal(scale=0.4 * 0.03, size=3)
    joined, placed = join_fragments([b, a], scaffold)
    assert [p.frames for p in placed] == [34, 28] and sorted(joined) == names
    assert [p.index for p in placed] == [1, 0] and [p.tie for p in placed] == ["largest", "scaffold"]
    assert placed[1].scale == pytest.approx(1 / 3.0, rel=0.02)  # b's units -> a's
    assert _ate(joined, gt) < 0.01  # metres: the fragments' own accuracy, not the scaffold's (3 cm)
    assert _ate(scaffold, gt) > 0.02
    for n in names[:34]:  # the largest fragment's poses are kept exactly
        assert np.allclose(joined[n], a[n])
    only_a, placed = join_fragments([a], scaffold)  # frames no fragment holds come from the scaffold
    assert [p.frames for p in placed] == [34] and sorted(only_a) == names and _ate(only_a, gt) < 0.05


def _bent(gt: dict[str, np.ndarray], names: list[str], split: int, factor: float) -> dict[str, np.ndarray]:
    """A global model whose frames after ``split`` are ``factor`` times too far apart (a scale error at a
    fast turn)."""
    out = {n: gt[n].copy() for n in names}
    c0 = gt[names[split]][:3, 3]
    for n in names[split:]:
        out[n][:3, 3] = c0 + factor * (gt[n][:3, 3] - c0)
    return out


def test_join_fragments_takes_given_scales_over_a_bent_scaffold():
    gt = _trajectory()
    names = sorted(gt)
    a = _moved(gt, names[:34], 0, 1.0, [0, 0, 0])
    b = _moved(gt, names[32:], 70, 3.0, [5, 1, 2])  # 3 units per metre
    scaffold = _bent(gt, names, 33, 1.25)
    joined, placed = join_fragments([b, a], scaffold)
    assert placed[1].scale == pytest.approx(1.25 / 3.0, rel=0.02)  # the scaffold's error is inherited
    assert _ate(joined, gt) > 0.05
    # metres per unit of each fragment, e.g. the network's estimates: b's scale comes from them
    fixed, placed = join_fragments([b, a], scaffold, scales=[1 / 3.0, 1.0])
    assert placed[1].tie == "given" and placed[1].scale == pytest.approx(1 / 3.0, rel=1e-9)
    assert _ate(fixed, gt) < 0.005
    for n in names[:34]:
        assert np.allclose(fixed[n], a[n])
    half, placed = join_fragments([b, a], scaffold, scales=[None, 1.0])  # unknown: the scaffold again
    assert placed[1].tie == "scaffold" and _ate(half, gt) > 0.05
    apart = {n: T for n, T in b.items() if n >= names[34]}  # no frame shared: placed by the scaffold's positions
    alone, placed = join_fragments([apart, a], scaffold, scales=[1 / 3.0, 1.0])
    assert placed[1].tie == "given" and placed[1].scale == pytest.approx(1 / 3.0, rel=1e-9)
    nb = sorted(apart)
    x, y = (np.stack([P[n][:3, 3] for n in nb]) for P in (alone, gt))
    assert fit_similarity(x, y, rounds=0)[0] == pytest.approx(1.0, rel=1e-6)  # the given scale, not 1.25


def _write_colmap_model(root: Path, imgs, poses: dict[str, np.ndarray], K: np.ndarray, where: Path) -> None:
    """A COLMAP model of the given world_T_cam poses (names without extension) at ``where``."""
    from simplerecon.data.formats.writers import write_colmap_text

    names = sorted(poses)
    write_colmap_text(root, [imgs[n] for n in names], np.stack([poses[n] for n in names]), K, stems=names)
    where.parent.mkdir(parents=True, exist_ok=True)
    (root / "sparse" / "0").rename(where)


def test_rejoin_rewrites_the_model_with_the_fragments_scales(synthetic_scan_dir, tmp_path):
    """The mappers' saved models joined again with known fragment scales: the scan folder's model is then
    one trajectory in the largest fragment's units, the scaffold's bent scale gone."""
    pytest.importorskip("pycolmap")
    from simplerecon.data.formats.colmap import read_colmap
    from simplerecon.sfm.mapping import _join, rejoin

    scan = load_scan(synthetic_scan_dir)
    ids = [f.frame_id for f in scan.frames]
    gt = dict(zip(ids, scan.poses()))
    imgs = dict(zip(ids, _images(synthetic_scan_dir)))
    K = scan[0].K
    work, out = tmp_path / "scan" / "colmap", tmp_path / "scan"
    a = _moved(gt, ids[:17], 0, 1.0, [0, 0, 0])
    b = _moved(gt, ids[15:], 50, 3.0, [1, 2, 0])  # 3 units per metre, 2 frames shared with a
    _write_colmap_model(tmp_path / "w0", imgs, a, K, work / "incremental" / "0")
    _write_colmap_model(tmp_path / "w1", imgs, b, K, work / "incremental" / "1")
    _write_colmap_model(tmp_path / "w2", imgs, _bent(gt, ids, 16, 1.25), K, work / "global" / "0")
    _write_colmap_model(tmp_path / "w3", imgs, a, K, out / "sparse" / "0")  # the scan folder as register left it
    (out / "images").mkdir()
    for n in ids:
        Image.fromarray(imgs[n]).save(out / "images" / f"{n}.png")

    def b_scale() -> float:  # metres per model unit along b's own frames (1: right)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # no scale.txt: units are the largest fragment's (metres here)
            got = {f.frame_id: f.world_T_cam for f in read_colmap(out).frames}
        x, y = (np.stack([P[n][:3, 3] for n in ids[17:]]) for P in (got, gt))
        return fit_similarity(x, y, rounds=0)[0]

    _, placed, core = _join(work, ["incremental/0", "incremental/1"], "global/0")
    assert [(p["model"], p["tie"]) for p in placed] == [("incremental/0", "largest"), ("incremental/1", "scaffold")]
    assert placed[1]["scale"] == pytest.approx(1.25 / 3.0, rel=0.03) and core == {f"{n}.png" for n in ids[:17]}
    rejoin(out, placed, {})  # nothing known: the scaffold's relative scale, bent
    assert b_scale() == pytest.approx(1 / 1.25, rel=0.03)
    again = rejoin(out, placed, {"incremental/0": 1.0, "incremental/1": 1 / 3.0})
    assert again[1]["tie"] == "given" and again[1]["scale"] == pytest.approx(1 / 3.0, rel=1e-6)
    assert b_scale() == pytest.approx(1.0, rel=1e-4)
    assert not list((out / "sparse").glob(".0.*"))  # no temporary or old model left behind


def test_colmap_without_scale_is_non_metric_and_scale_scan(synthetic_scan_dir, tmp_path):
    from simplerecon.data.formats.writers import write_colmap_text

    scan = load_scan(synthetic_scan_dir)
    root = write_colmap_text(tmp_path / "c", _images(synthetic_scan_dir), scan.poses(), scan[0].K, pose_scale=0.25)
    with pytest.warns(SimpleReconWarning, match="no scale.txt"):
        s = load_scan(root)
    assert s.metric is False and "sparse" in s.metric_note
    assert np.allclose(scale_scan(s, 4.0).poses()[:, :3, 3], scan.poses()[:, :3, 3], atol=1e-6)
    assert scale_scan(s, 4.0).metric is True
    (root / "scale.txt").write_text("4.0\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error", SimpleReconWarning)
        m = load_scan(root)
    assert m.metric is True and np.allclose(m.poses()[:, :3, 3], scan.poses()[:, :3, 3], atol=1e-6)


def _write_transforms(root: Path, scan, extra: dict, scale: float) -> Path:
    root.mkdir(parents=True)
    (root / "images").mkdir()
    frames = []
    for f in scan.frames:
        name = f"images/{f.frame_id}.png"
        Image.open(f.color_path).save(root / name)
        T = f.world_T_cam.copy()
        T[:3, 3] *= scale
        frames.append({"file_path": name, "transform_matrix": (T @ np.diag([1, -1, -1, 1])).tolist()})
    K = scan[0].K
    w, h = scan[0].K_size
    meta = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2], "cy": K[1, 2], "w": w, "h": h, "frames": frames, **extra}
    (root / "transforms.json").write_text(json.dumps(meta))
    return root


@pytest.mark.parametrize(
    "extra, scale, why",
    [
        ({"aabb_scale": 4, "scale": 0.33, "offset": [0.5, 0.5, 0.5]}, 1.0, "instant-ngp normalisation keys"),
        ({}, "unit", "inside the unit cube"),
        ({}, 1.0, None),
    ],
    ids=["instant-ngp", "unit-cube", "metric"],
)
def test_normalised_transforms_json_warns(synthetic_scan_dir, tmp_path, extra, scale, why):
    scan = load_scan(synthetic_scan_dir)
    if scale == "unit":  # the whole walk packed into [-1, 1]
        scale = 0.9 / np.abs(scan.poses()[:, :3, 3]).max()
    root = _write_transforms(tmp_path / "ns", scan, extra, scale)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        s = load_scan(root)
    msgs = [str(w.message) for w in rec if issubclass(w.category, SimpleReconWarning)]
    if why is None:
        assert s.metric and not msgs
    else:
        assert not s.metric and any(str(root / "transforms.json") in m and why in m for m in msgs), msgs


def test_pose_fails_clearly_on_frames_that_do_not_match(tmp_path):
    pytest.importorskip("pycolmap")
    from simplerecon.pipeline.posing import pose_capture

    rng = np.random.default_rng(0)
    src = tmp_path / "noise"
    src.mkdir()
    for i in range(6):
        Image.fromarray(rng.integers(0, 255, (96, 128, 3), dtype=np.uint8)).save(src / f"{i}.png")
    with pytest.raises(UserError, match=r"registered \d+ of 6 frames .*stop matching at 5 places"):
        pose_capture(src, tmp_path / "out", PoseConfig(blur_ratio=0), scale=1.0)


@pytest.fixture(scope="module")
def shipped_model():
    from simplerecon.pipeline.weights import load_pipeline_model

    return load_pipeline_model(None)


@pytest.mark.slow  # three estimates, 90 s on 2 cores
def test_estimate_scale_recovers_a_known_factor(synthetic_scan_dir, shipped_model):
    """The same walk in two unknown units (poses x 0.25 and x 3): the estimate recovers the factor between
    them within 5 % (it answers in metres whatever the input units) and is within 2x of the truth on this
    small, low-resolution render (on the real HoloLens walk: within 2 %, docs/experiments.md)."""
    from simplerecon.pipeline.scale import ensure_metric, estimate_scale

    scan = load_scan(synthetic_scan_dir)
    a = estimate_scale(shipped_model, scale_scan(scan, 0.25), n_views=4)
    b = estimate_scale(shipped_model, scale_scan(scan, 3.0), n_views=4)
    assert a.scale * 0.25 == pytest.approx(b.scale * 3.0, rel=0.05)
    assert 0.5 < a.scale * 0.25 < 2.0
    errs = dict(a.candidates)
    assert errs[min(errs, key=errs.get)] < 0.8 * max(errs.values())  # a clear minimum, not a flat curve
    shrunk = replace(scale_scan(scan, 0.25), metric=False, metric_note="test.json (normalised)")
    with pytest.warns(
        SimpleReconWarning, match=r"test\.json \(normalised\): the poses are not in metres; estimated scale"
    ):
        fixed, info = ensure_metric(shipped_model, shrunk)
    assert fixed.metric and info["scale"] == pytest.approx(a.scale, rel=0.05)  # 8 views there, 4 here


def test_ensure_metric_applies_a_given_scale_and_leaves_metric_scans(synthetic_scan_dir):
    from simplerecon.pipeline.scale import ensure_metric

    scan = load_scan(synthetic_scan_dir)
    shrunk = replace(scale_scan(scan, 0.25), metric=False, metric_note="x")
    same, info = ensure_metric(None, shrunk, scale=4.0)  # no network needed for a given scale
    assert info == {"scale": 4.0, "method": "given"} and same.metric
    assert np.allclose(same.poses(), scan.poses(), atol=1e-6)
    kept, info = ensure_metric(None, scan)
    assert info is None and kept is scan


@pytest.mark.slow
def test_video_goes_through_pose_and_reconstruct(tmp_path, capsys):
    """A rendered walk written as an mp4 with OpenCV: `simplerecon reconstruct VIDEO` poses it (pycolmap),
    estimates the scale with the network, reconstructs; the poses match the renderer's within 2 % of the walk."""
    pytest.importorskip("pycolmap")
    import pycolmap

    from simplerecon.cli import main
    from simplerecon.data.synthetic import generate_scan
    from simplerecon.sfm.merge import poses_of

    scan_dir = generate_scan(tmp_path / "render", seed=0, n_frames=60, width=320, height=240)
    scan = load_scan(scan_dir)
    video = write_video(tmp_path / "walk.mp4", _images(scan_dir), fps=10)
    out = tmp_path / "out"
    assert main(["reconstruct", str(video), "--out", str(out), "--fps", "10", "--no-report", "-q"]) == 0
    printed = capsys.readouterr().out
    assert "registered" in printed and (out / "mesh.ply").is_file()
    record = json.loads((out / "scan" / "pose.json").read_text())
    assert record["sfm"]["registered"] >= 0.9 * len(scan)
    est = poses_of(pycolmap.Reconstruction(str(out / "scan" / "sparse" / "0")))
    gt = {f"frame_{i:06d}.jpg": T for i, T in enumerate(scan.poses())}
    names = sorted(est)
    x, y = np.stack([est[n][:3, 3] for n in names]), np.stack([gt[n][:3, 3] for n in names])
    s, R, t = fit_similarity(x, y, rounds=0)
    ate = float(np.sqrt((np.linalg.norm(s * x @ R.T + t - y, axis=1) ** 2).mean()))
    length = float(np.linalg.norm(np.diff(y, axis=0), axis=1).sum())
    assert ate < 0.02 * length  # 1.3 cm over a 1.2 m walk measured
    scale = json.loads((out / "scale.json").read_text())["scale"]
    assert 0.5 < scale / s < 2.0  # the network's estimate; a render this small pins it only loosely
    depth = sorted((out / "depth").glob("*.npz"))
    assert len(depth) > 10


def test_known_distance_sets_the_scale(synthetic_scan_dir, tmp_path):
    from simplerecon.data.formats.writers import write_colmap_text
    from simplerecon.pipeline.posing import scale_from_distance

    scan = load_scan(synthetic_scan_dir)
    root = write_colmap_text(tmp_path / "c", _images(synthetic_scan_dir), scan.poses(), scan[0].K, pose_scale=0.2)
    c = scan.poses()[:, :3, 3]
    metres = float(np.linalg.norm(c[0] - c[20]))
    assert scale_from_distance(root, "00000", "00020", metres) == pytest.approx(5.0, rel=1e-6)
    with pytest.raises(UserError, match="frame nope is not registered"):
        scale_from_distance(root, "00000", "nope", 1.0)
