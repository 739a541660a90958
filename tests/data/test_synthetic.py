"""Synthetic scenes: layout, geometric consistency, GT mesh, determinism, resume, CLI."""

from __future__ import annotations

import hashlib
import itertools
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import trimesh

from simplerecon import load_scan
from simplerecon.cli import main
from simplerecon.core.errors import UserError
from simplerecon.core.geometry import relative_pose, reproject_depth
from simplerecon.data.synthetic import SynthConfig, generate_scan, scannet_intrinsics
from simplerecon.data.synthetic.render import available_backends, camera_effects, make_renderer
from simplerecon.data.synthetic.room import make_room
from simplerecon.data.synthetic.trajectory import free_space, make_trajectory
from simplerecon.data.synthetic.writer import full_mesh_path, gt_mesh_path
from simplerecon.evaluation.visibility import observed_vertex_mask


def _digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_scannet_layout_is_read_by_load_scan(synthetic_scan_dir):
    scan = load_scan(synthetic_scan_dir)
    assert scan.format == "scannet" and len(scan) == 30 and scan.name == "synth_00000"
    assert scan.gt_mesh_path is not None and scan.gt_mesh_path.name == "synth_00000_vh_clean_2.ply"
    meta = dict(line.split(" = ", 1) for line in (synthetic_scan_dir / "synth_00000.txt").read_text().splitlines())
    assert (meta["colorWidth"], meta["colorHeight"], meta["depthWidth"], meta["depthHeight"]) == (
        "160",
        "120",
        "160",
        "120",
    )
    assert meta["numColorFrames"] == meta["numDepthFrames"] == "30"
    K4 = np.loadtxt(synthetic_scan_dir / "intrinsic" / "intrinsic_depth.txt")
    assert K4.shape == (4, 4)
    np.testing.assert_allclose(K4[:3, :3], scannet_intrinsics(160, 120), atol=1e-5)
    img, _ = scan[0].load_color()
    assert img.shape == (120, 160, 3) and img.dtype == np.uint8 and img.std() > 10
    depth, _ = scan[0].load_depth()
    assert depth.shape == (120, 160)
    assert np.isfinite(depth).mean() > 0.99  # closed room: every pixel sees a surface
    assert 0.1 < np.nanmin(depth) and np.nanmax(depth) < 10.0
    centre = []
    for f in scan:  # rigid camera -> world poses; closed room: (almost) every pixel valid
        R = f.world_T_cam[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.linalg.det(R) > 0.999
        d, _ = f.load_depth()
        assert np.isfinite(d).mean() > 0.999
        centre.append(np.nanmedian(d[50:70, 70:90]))
    # the camera looks at surfaces 0.5-5 m away
    assert 0.5 < np.median(centre) < 5.0 and np.mean((np.array(centre) > 0.3) & (np.array(centre) < 6.0)) > 0.9


def _bilinear_inverse_depth(depth_hw: torch.Tensor, pix_2n: torch.Tensor) -> torch.Tensor:
    """Sample 1/depth bilinearly (exact for planes) at pixel-corner coordinates; NaN where any
    of the 4 neighbours is invalid or outside."""
    H, W = depth_hw.shape
    inv = torch.where(torch.isfinite(depth_hw), 1.0 / depth_hw, torch.full_like(depth_hw, float("nan")))
    grid = torch.stack([pix_2n[0] / W * 2 - 1, pix_2n[1] / H * 2 - 1], -1).view(1, 1, -1, 2)
    s = F.grid_sample(inv[None, None], grid, mode="bilinear", align_corners=False, padding_mode="zeros")
    inside = (pix_2n[0] > 0.5) & (pix_2n[0] < W - 0.5) & (pix_2n[1] > 0.5) & (pix_2n[1] < H - 0.5)
    out = 1.0 / s.view(-1)
    out[~inside] = float("nan")
    return out


@pytest.mark.parametrize("gap", [5, 12])
def test_frames_are_geometrically_consistent(synthetic_scan_dir, gap):
    scan = load_scan(synthetic_scan_dir)
    errors, visible_frac = [], []
    for i in range(0, len(scan) - gap, 6):
        j = i + gap
        di, Ki = scan[i].load_depth()
        dj, Kj = scan[j].load_depth()
        K4i, K4j = np.eye(4), np.eye(4)
        K4i[:3, :3], K4j[:3, :3] = Ki, Kj
        t = lambda a: torch.tensor(a, dtype=torch.float64)[None]  # noqa: E731
        pix, z = reproject_depth(
            t(di)[:, None], t(np.linalg.inv(K4i)), t(scan[i].world_T_cam), t(K4j), t(scan[j].world_T_cam)
        )
        sampled = _bilinear_inverse_depth(t(dj)[0], pix[0])
        zz = z[0, 0]
        ok = torch.isfinite(sampled) & torch.isfinite(zz) & (zz > 0.1)
        diff = (zz - sampled)[ok].abs()
        vis = diff < 0.05  # the rest is occluded in frame j
        assert ok.sum() > 0.3 * di.size
        visible_frac.append(float(vis.float().mean()))
        errors.append(diff[vis].numpy())
    err = np.concatenate(errors)
    assert np.median(visible_frac) > 0.8
    assert np.median(err) < 0.002, f"median reprojection error {np.median(err) * 1000:.2f} mm"
    assert np.percentile(err, 90) < 0.01


def test_gt_mesh_agrees_with_rendered_depth(synthetic_scan_dir):
    import open3d as o3d  # lazy: the optional `open3d` extra

    scan = load_scan(synthetic_scan_dir)
    mesh = trimesh.load(scan.gt_mesh_path, process=False)
    assert len(mesh.faces) > 1000
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)), o3d.core.Tensor(np.asarray(mesh.faces, np.uint32))
    )
    for f in scan.frames[::10]:
        depth, K = f.load_depth()
        H, W = depth.shape
        v, u = np.mgrid[0:H, 0:W]
        rays_c = np.stack([u + 0.5, v + 0.5, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T  # z = 1
        d = rays_c @ f.world_T_cam[:3, :3].T
        o = np.broadcast_to(f.world_T_cam[:3, 3], d.shape)
        t_hit = (
            rc.cast_rays(o3d.core.Tensor(np.concatenate([o, d], 1).astype(np.float32)))["t_hit"].numpy().reshape(H, W)
        )
        ok = np.isfinite(depth) & np.isfinite(t_hit)
        assert ok.mean() > 0.99
        diff = np.abs(t_hit[ok] - depth[ok])
        assert np.median(diff) < 0.001
        assert np.mean(diff < 0.005) > 0.97  # only pixels on depth edges differ
    # like ScanNet's, the GT mesh is the observed part of the room; the whole room is beside it
    full = trimesh.load(full_mesh_path(scan.root if hasattr(scan, "root") else synthetic_scan_dir), process=False)
    assert full.area > 1.5 * mesh.area
    frames = scan.frames
    depths_Ks = [f.load_depth() for f in frames]
    seen = observed_vertex_mask(
        mesh.vertices, [d for d, _ in depths_Ks], [K for _, K in depths_Ks], [f.world_T_cam for f in frames]
    )
    assert seen.mean() > 0.8  # faces need 2 of 3 seen vertices: border vertices may be unseen
    seen_full = observed_vertex_mask(
        full.vertices, [d for d, _ in depths_Ks], [K for _, K in depths_Ks], [f.world_T_cam for f in frames]
    )
    assert seen_full.mean() < 0.7


def test_same_seed_gives_identical_files_and_resume_keeps_frames(tmp_path):
    a = generate_scan(tmp_path / "a", seed=7, n_frames=4, width=64, height=48)
    b = generate_scan(tmp_path / "b", seed=7, n_frames=4, width=64, height=48)
    da, db = _digest(a), _digest(b)
    assert len(da) == 3 * 4 + 9 and da == db  # frames, 4 calibration files, metadata, 2 meshes, settings, summary
    # interrupt: lose frame 2 and the completion marker; frame 0 must not be rewritten
    for p in a.glob("sensor_data/frame-000002.*"):
        p.unlink()
    (a / f"{a.name}.txt").unlink()
    f0 = a / "sensor_data" / "frame-000000.color.jpg"
    before = f0.stat().st_mtime_ns
    done = []
    generate_scan(tmp_path / "a", seed=7, n_frames=4, width=64, height=48, progress=done.append)
    assert f0.stat().st_mtime_ns == before
    assert _digest(a) == db
    assert sum(done) == 4  # 3 reported as already done, 1 rendered


def test_different_seeds_give_different_rooms():
    rooms = [make_room(s) for s in range(4)]
    sizes = {tuple(round(v, 3) for v in r.size) for r in rooms}
    assert len(sizes) == 4
    for r in rooms:
        W, D, H = r.size
        assert 3.0 <= W <= 8.0 and 3.0 <= D <= 8.0 and 2.4 <= H <= 3.0
        assert r.mesh.n_triangles > 500 and len(r.obstacles) >= 3 and 1 <= len(r.lights) <= 4
    assert not np.array_equal(rooms[0].library.images, rooms[1].library.images)


# Layouts recorded from the generator: held-out tables are computed on these scenes, so a change
# of the random draws (their order, count or ranges) must show up here. A numpy Generator or
# scikit-image release that changes the bundled photos would change them too.
_LAYOUTS = {
    0: (
        "Bedroom / Hotel",
        (6.184808, 4.348934, 2.424584),
        "bed wardrobe cabinet desk shelf plant floor_lamp boxes plant shelf cabinet painting",
        4,
        "door window window",
    ),
    1: (
        "Apartment",
        (3.720798, 7.743247, 2.587099),
        "sofa table chair bed shelf cabinet plant floor_lamp boxes boxes boxes cabinet boxes painting" + " clutter" * 4,
        4,
        "door window",
    ),
    2: (
        "Office",
        (4.308061, 4.492456, 2.888535),
        "desk desk shelf shelf cabinet plant boxes boxes boxes cabinet plant painting" + " clutter" * 4,
        4,
        "door window window",
    ),
}


@pytest.mark.parametrize("seed", sorted(_LAYOUTS))
def test_room_layout_of_a_seed_does_not_change(seed):
    room = make_room(seed)
    got = (
        room.scene_type,
        tuple(round(v, 6) for v in room.size),
        " ".join(b.kind for b in room.obstacles),
        len(room.lights),
        " ".join(op["kind"] for op in room.openings),
    )
    assert got == _LAYOUTS[seed]


def test_bad_settings_are_user_errors():
    with pytest.raises(UserError, match="n_frames must be >= 1"):
        SynthConfig(0, 0).validate()
    with pytest.raises(UserError, match="image size"):
        SynthConfig(0, 4, width=8).validate()
    with pytest.raises(UserError, match="unknown renderer backend"):
        make_renderer(make_room(0, 16), 32, 24, scannet_intrinsics(32, 24), "vulkan")


@pytest.mark.parametrize("seed", range(6))
def test_furniture_does_not_interpenetrate(seed):
    room = make_room(seed)
    W, D, H = room.size
    boxes = room.obstacles
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b), (a, b)
    for b in boxes:
        c = b.corners2d()
        assert c.min() >= -1e-6 and c[:, 0].max() <= W + 1e-6 and c[:, 1].max() <= D + 1e-6 and b.z1 <= H
    # the mesh stays inside the room (plus the wall recesses of doors and windows)
    assert room.mesh.pos[:, 2].min() >= -1e-4 and room.mesh.pos[:, 2].max() <= H + 1e-4


@pytest.mark.parametrize("seed", [0, 3, 8])
def test_trajectory_is_handheld_like_and_in_free_space(seed):
    room = make_room(seed)
    poses = make_trajectory(room, 240, np.random.default_rng(seed))
    rel = relative_pose(poses[:-1], poses[1:])
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert 0.01 <= np.median(step) <= 0.03 and step.max() < 0.04
    assert 0.5 <= np.median(ang) <= 2.5 and ang.max() < 4.0
    fs = free_space(room, 0.0)
    assert fs.clearance_at(poses[:, :2, 3]).min() > 0.25  # never inside (or brushing) an object
    z = poses[:, 2, 3]
    assert z.min() > 0.8 and z.max() < room.size[2] - 0.3


def test_cli_writes_scenes_and_rejects_bad_input(tmp_path, capsys):
    out = tmp_path / "out"
    assert (
        main(
            [
                "synth",
                str(out),
                "--scenes",
                "2",
                "--frames",
                "2",
                "--seed",
                "3",
                "--width",
                "48",
                "--height",
                "36",
                "--workers",
                "1",
                "--no-progress",
            ]
        )
        == 0
    )
    assert sorted(p.name for p in out.iterdir()) == ["synth_00003", "synth_00004"]
    assert load_scan(out / "synth_00004").frames[1].load_depth()[0].shape == (36, 48)
    assert main(["synth", str(out), "--frames", "0"]) == 2
    assert "n_frames must be >= 1" in capsys.readouterr().err
    # resuming with other settings would mix resolutions: refused with a one-line error
    assert (
        main(["synth", str(out), "--frames", "2", "--seed", "3", "--width", "64", "--height", "48", "--no-progress"])
        == 2
    )
    assert "other settings" in capsys.readouterr().err
    (tmp_path / "foreign" / "synth_00000").mkdir(parents=True)
    (tmp_path / "foreign" / "synth_00000" / "notes.txt").write_text("mine")
    assert main(["synth", str(tmp_path / "foreign"), "--frames", "1", "--no-progress"]) == 2
    assert "not written by this generator" in capsys.readouterr().err


def test_raycast_backend_depth_matches_gl():
    room = make_room(2)
    K = scannet_intrinsics(96, 72)
    pose = make_trajectory(room, 5, np.random.default_rng(0))[2]
    backends = available_backends()
    assert "raycast" in backends
    ray = make_renderer(room, 96, 72, K, "raycast")
    col_r, dep_r = ray.render(pose)
    assert np.isfinite(dep_r).mean() > 0.99 and col_r.shape == (72, 96, 3) and col_r.mean() > 0
    if "gl" in backends:
        gl = make_renderer(room, 96, 72, K, "gl")
        col_g, dep_g = gl.render(pose)
        gl.close()
        ok = np.isfinite(dep_r) & np.isfinite(dep_g)
        assert ok.mean() > 0.99
        diff = np.abs(dep_r[ok] - dep_g[ok])
        assert np.median(diff) < 1e-4 and np.mean(diff < 1e-3) > 0.97
        # shading agrees roughly (same model, shadows approximated differently)
        ratio = np.median(col_g[ok].mean(-1)) / np.median(col_r[ok].mean(-1))
        assert 0.6 < ratio < 1.6
    assert math.isfinite(float(col_r.sum()))


def test_gpu_camera_effects_match_numpy_reference():
    room = make_room(1)
    backend = "gl" if "gl" in available_backends() else "raycast"  # raycast: photo() is the numpy path itself
    r = make_renderer(room, 80, 60, scannet_intrinsics(80, 60), backend)
    pose = make_trajectory(room, 3, np.random.default_rng(1))[1]
    fx = dict(exposure_bias=1.1, vignetting=0.3, blur_sigma_px=0.6, noise=0.01, white_balance=(1.0, 0.95, 1.05))
    img, depth = r.photo(pose, np.random.default_rng(5), **fx)
    rad, depth2 = r.render(pose)
    ref = camera_effects(rad, np.random.default_rng(5), **fx)
    r.close()
    assert img.shape == ref.shape == (60, 80, 3) and img.dtype == np.uint8
    np.testing.assert_array_equal(np.isfinite(depth), np.isfinite(depth2))
    assert np.abs(img.astype(int) - ref).mean() < 6.0  # same exposure, tone curve, vignetting; noise differs
    assert 40 < img.mean() < 200 and img.std() > 10  # auto exposure gives a usable photo


def test_torch_compiler_stack_imports_after_a_gl_context():
    """Mesa's LLVM (EGL) and triton's LLVM must coexist: torchvision.ops (-> torch._dynamo -> triton)
    imported after a GL context used to segfault. Run in a fresh process so the import order is real."""
    code = (
        "from simplerecon.data.synthetic.render import available_backends\n"
        "assert 'gl' in available_backends(), 'no EGL context'\n"
        "import torchvision.ops\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().endswith("ok")


def test_old_layout_whole_room_gt_is_converted_on_rerun(tmp_path):
    a = generate_scan(tmp_path, seed=3, n_frames=4, width=64, height=48)
    full, gt = full_mesh_path(a), gt_mesh_path(a)
    observed_area = trimesh.load(gt, process=False).area
    # older versions: the whole room in vh_clean_2, no _full.ply
    shutil.copyfile(full, gt)
    full.unlink()
    generate_scan(tmp_path, seed=3, n_frames=4, width=64, height=48)
    assert full.is_file()
    assert trimesh.load(full, process=False).area > 2 * observed_area
    assert trimesh.load(gt, process=False).area == pytest.approx(observed_area)


def test_no_synthetic_material_uses_a_validation_only_image():
    """The Middlebury Motorcycle pair is the real-photograph validation pair: no room texture may come from it."""
    import skimage.data as skd
    from PIL import Image

    from simplerecon.data.synthetic.textures import (
        NATURAL_IMAGES,
        VALIDATION_ONLY_IMAGES,
        is_validation_only,
        make_library,
    )

    assert "motorcycle_left" in VALIDATION_ONLY_IMAGES and not any(is_validation_only(n) for n in NATURAL_IMAGES)
    left, right, _ = skd.stereo_motorcycle()
    for seed in (0, 1, 7):
        lib = make_library(np.random.default_rng(seed), size=32)
        names = list(lib.materials)
        assert names and not any(is_validation_only(n) or "motorcycle" in n for n in names)
        assert len(lib.names("image_")) >= 6  # the photo textures are still there
        # no layer is the motorcycle photo under another name (same centre crop and resize as the library)
        for photo in (left, right):
            h, w = photo.shape[:2]
            s = min(h, w)
            crop = photo[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
            small = np.asarray(Image.fromarray(crop).resize((32, 32), Image.Resampling.BILINEAR)).astype(np.int16)
            diffs = np.abs(lib.images.astype(np.int16) - small[None]).mean(axis=(1, 2, 3))
            assert diffs.min() > 10
