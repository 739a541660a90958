"""ATLAS protocol (render + re-fuse + 2 cm downsampling) and the `simplerecon evaluate` command."""

import json

import numpy as np
import pytest
import trimesh
from eval_scene import grid_plane
from PIL import Image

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


def test_cli_mesh_says_what_it_scored_for_point_clouds_and_empty_predictions(tmp_path, capsys, caplog):
    gt = tmp_path / "gt"
    pred = tmp_path / "pred"
    gt.mkdir()
    pred.mkdir()
    for s in ("cloud", "empty", "mesh"):
        wall_gt().export(gt / f"{s}.ply")
    trimesh.PointCloud(np.asarray(wall_gt().vertices)[::7]).export(pred / "cloud.ply")
    trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)).export(pred / "empty.ply")
    wall_gt().export(pred / "mesh.ply")
    out = tmp_path / "out"
    with caplog.at_level("INFO"):
        argv = ["evaluate", "mesh", "--pred", str(pred), "--gt", str(gt), "--out", str(out), "--n-points", "20000"]
        assert main(argv) == 0
    res = json.loads((out / "mesh_metrics_transformerfusion.json").read_text())
    n_cloud = len(np.asarray(wall_gt().vertices)[::7])
    cloud, empty, mesh = (res["scenes"][s] for s in ("cloud", "empty", "mesh"))
    assert cloud["pred_points"] == (
        f"{n_cloud:,} points of a point cloud (no faces): points used directly instead of surface samples"
    )
    assert cloud["precision"] == 1.0 and cloud["gt_points"] == "vertices"
    assert empty["pred_points"].endswith(": scored as the protocol's empty result")
    assert (empty["acc"], empty["precision"], empty["fscore"]) == (1.0, 1.0, 0.0)
    assert mesh["pred_points"] == "20,000 surface samples of a mesh (64,000 faces)" and mesh["fscore"] == 1.0
    assert res["gt_points"] == "auto"
    md = (out / "mesh_metrics_transformerfusion.md").read_text()
    assert "Scored differently from the protocol:" in md
    assert f"- cloud: prediction: {n_cloud:,} points of a point cloud (no faces)" in md
    assert "- empty: prediction: empty prediction" in md and "- mesh:" not in md
    assert "points of a point cloud (no faces)" in caplog.text and "empty result" in caplog.text
    # the atlas protocol cannot render a point cloud: it says it scored it as empty
    scan = Scan("wall", None, [Frame(str(i), None, K, (64, 48), T) for i, T in enumerate(poses())])
    at = atlas_metrics(pred / "cloud.ply", gt / "cloud.ply", scan)
    assert at["fscore"] == 0.0 and "point cloud (no faces): the atlas protocol renders a mesh" in at["pred_points"]


def test_cli_mesh_gt_points_on_a_coarse_gt(tmp_path, capsys):
    room = trimesh.creation.box((2.0, 1.5, 1.2))  # 8 vertices over 14 m²
    room.export(tmp_path / "gt.ply")
    room.subdivide_to_size(0.05).export(tmp_path / "pred.ply")
    out = tmp_path / "out"
    base = ["evaluate", "mesh", "--pred", str(tmp_path / "pred.ply"), "--gt", str(tmp_path / "gt.ply")]
    base += ["--out", str(out), "--n-points", "50000"]

    def read():
        return json.loads((out / "mesh_metrics_transformerfusion.json").read_text())

    assert main(base) == 0
    auto = read()
    assert auto["average"]["fscore"] > 0.99
    assert auto["scenes"]["pred"]["gt_points"].startswith("surface samples (")
    assert "- pred: GT: surface samples (" in (out / "mesh_metrics_transformerfusion.md").read_text()
    assert main(base + ["--gt-points", "vertices"]) == 0
    exact = read()
    assert exact["average"]["fscore"] < 0.05 and exact["scenes"]["pred"]["gt_points"] == "vertices"
    assert exact["gt_points"] == "vertices"
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(base + ["--gt-points", "faces"])
    assert "invalid choice" in capsys.readouterr().err


def test_cli_depth_refuses_an_8bit_prediction_png(tmp_path, capsys):
    root, _ = _write_scan(tmp_path)
    pred = tmp_path / "pred"
    pred.mkdir()
    Image.fromarray(np.full((48, 64), 200, np.uint8)).save(pred / "0.png")
    assert main(["evaluate", "depth", "--pred", str(pred), "--scan", str(root), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "0.png: depth image is 8-bit" in err and "16-bit" in err
