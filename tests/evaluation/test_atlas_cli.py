"""ATLAS protocol (render + re-fuse + 2 cm downsampling) and the `simplerecon evaluate` command."""

import json

import numpy as np
import pytest
import trimesh
from eval_scene import grid_plane

from simplerecon.cli import main
from simplerecon.data.formats.writers import write_depth_png, write_scannet
from simplerecon.data.scan import Frame, Scan
from simplerecon.evaluation import atlas_metrics, mesh_metrics
from simplerecon.evaluation.atlas import voxel_downsample
from simplerecon.evaluation.raycast import MeshRaycaster

K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])  # 64 x 48


def poses():
    out = []
    for x in (-0.3, 0.0, 0.3):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 0.0]
        out.append(T)
    return out


def wall_gt():
    return grid_plane(size_x=2.0, size_y=1.6, spacing=0.01, z=2.0, x0=-1.0, y0=-0.8)


def test_voxel_downsample_averages_per_voxel():
    p = np.array([[0.001, 0.001, 0.0], [0.009, 0.001, 0.0], [0.5, 0.5, 0.5]])
    d = voxel_downsample(p, 0.02)
    np.testing.assert_allclose(d, [[0.005, 0.001, 0.0], [0.5, 0.5, 0.5]])
    assert len(voxel_downsample(np.random.default_rng(0).random((5000, 3)) * 0.1, 0.02)) <= 6**3


def test_atlas_refusion_removes_unseen_geometry():
    gt = wall_gt()
    hidden = grid_plane(size_x=0.4, size_y=0.4, spacing=0.05, z=2.6, x0=-0.2, y0=-0.2)  # behind the wall
    pred = trimesh.util.concatenate([wall_gt(), hidden])
    scan = Scan("wall", None, [Frame(str(i), None, K, (64, 48), T) for i, T in enumerate(poses())])
    tf = mesh_metrics(pred, gt, n_points=50_000)
    assert tf["precision"] < 0.99  # the hidden square counts against the plain protocol
    at = atlas_metrics(pred, gt, scan)
    assert at["precision"] > 0.99 and at["acc"] < 0.01
    assert at["recall"] > 0.9 and at["fscore"] > 0.95
    assert at["chamfer"] == pytest.approx(0.5 * (at["acc"] + at["comp"]))


def _write_scan(tmp_path):
    depth = MeshRaycaster(wall_gt()).render_depth(K, poses()[0], (64, 48))
    depths = [MeshRaycaster(wall_gt()).render_depth(K, T, (64, 48)) for T in poses()]
    depths[0][0, 0] = np.nan
    colors = [np.zeros((48, 64, 3), np.uint8) for _ in poses()]
    root = write_scannet(tmp_path / "scans", "scene0000_00", colors, np.stack(poses()), K, depths)
    wall_gt().export(root / "scene0000_00_vh_clean_2.ply")
    return root, depth


def test_cli_depth(tmp_path, capsys):
    root, depth = _write_scan(tmp_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    np.savez(pred / "0.npz", depth=np.full((24, 32), 2.2, np.float32))  # low-res, +10 %
    write_depth_png(pred / "000001.png", np.full((48, 64), 2.0))  # exact, uint16 mm
    out = tmp_path / "out"
    assert main(["evaluate", "depth", "--pred", str(pred), "--scan", str(root), "--out", str(out)]) == 0
    res = json.loads((out / "depth_metrics.json").read_text())
    s = res["scenes"]["scene0000_00"]
    assert s["n_frames"] == 2
    assert s["abs_rel"] == pytest.approx(0.05, abs=1e-3) and s["abs_diff"] == pytest.approx(0.1, abs=2e-3)
    assert res["frame_average"]["a5"] == pytest.approx(50.0)
    assert "| scene0000_00 | 2 |" in (out / "depth_metrics.md").read_text()
    # bad input: one line, exit code 2, names the file
    (pred / "2.npz").write_bytes(b"junk")
    assert main(["evaluate", "depth", "--pred", str(pred), "--scan", str(root), "--out", str(out)]) == 2
    assert "2.npz" in capsys.readouterr().err


def test_cli_mesh_protocols(tmp_path, capsys):
    root, _ = _write_scan(tmp_path)
    gt = root / "scene0000_00_vh_clean_2.ply"
    shifted = wall_gt()
    shifted.vertices[:, 2] += 0.03
    shifted.export(tmp_path / "pred.ply")
    out = tmp_path / "out"
    base = [
        "evaluate",
        "mesh",
        "--pred",
        str(tmp_path / "pred.ply"),
        "--gt",
        str(gt),
        "--out",
        str(out),
        "--n-points",
        "20000",
    ]
    assert main(base) == 0
    res = json.loads((out / "mesh_metrics_transformerfusion.json").read_text())
    assert res["scenes"]["pred"]["acc"] == pytest.approx(0.03, abs=1e-3)
    assert res["average"]["fscore"] == 1.0
    assert "| pred | 3.0" in (out / "mesh_metrics_transformerfusion.md").read_text()  # cm
    assert main(base + ["--protocol", "doubletake", "--scan", str(root)]) == 0
    dt = json.loads((out / "mesh_metrics_doubletake.json").read_text())["average"]
    assert dt["acc"] == pytest.approx(0.03, abs=1e-3) and dt["fscore"] == 1.0
    assert main(base + ["--protocol", "atlas", "--scan", str(root)]) == 0
    at = json.loads((out / "mesh_metrics_atlas.json").read_text())["average"]
    assert at["acc"] == pytest.approx(0.03, abs=0.01) and at["precision"] > 0.95
    capsys.readouterr()
    assert main(base + ["--protocol", "atlas"]) == 2
    assert "--scan" in capsys.readouterr().err
    assert (
        main(
            [
                "evaluate",
                "mesh",
                "--pred",
                str(tmp_path / "pred.ply"),
                "--gt",
                str(tmp_path / "no.ply"),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "no.ply" in capsys.readouterr().err
