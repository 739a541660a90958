"""Mesh metrics (TransformerFusion protocol) on analytic cases."""

import numpy as np
import pytest
import trimesh
from eval_scene import grid_plane

from simplerecon.core.errors import ScanError
from simplerecon.evaluation import MESH_METRIC_KEYS, VisibilityVolume, mesh_metrics
from simplerecon.evaluation.mesh import average_meshes, evaluate_mesh, point_metrics, sample_surface

N = 50_000


def test_mesh_against_itself(plane):
    m = mesh_metrics(plane, plane, n_points=N)
    assert list(m) == [*MESH_METRIC_KEYS, "pred_points", "gt_points", "gt_culled", "gt_kept_fraction"]
    assert m["gt_culled"] is False and m["gt_kept_fraction"] == 1.0  # no --cull-gt: the full GT
    assert m["pred_points"] == "50,000 surface samples of a mesh (80,000 faces)" and m["gt_points"] == "vertices"
    # GT points are the vertices (2.5 mm grid): sampled points are at most 1.8 mm from one
    assert m["acc"] < 0.0015 and m["comp"] < 0.0015
    assert m["precision"] == 1.0 and m["recall"] == 1.0 and m["fscore"] == 1.0
    pts = sample_surface(plane.vertices, plane.faces, 1000, seed=3)
    exact = point_metrics(pts, pts)
    assert exact["acc"] == 0.0 and exact["comp"] == 0.0 and exact["chamfer"] == 0.0 and exact["fscore"] == 1.0


def test_plane_shifted_by_3cm(plane):
    shifted = grid_plane(z=0.03)
    m5 = mesh_metrics(shifted, plane, n_points=N, threshold=0.05)
    assert m5["acc"] == pytest.approx(0.03, abs=3e-4)
    assert m5["comp"] == pytest.approx(0.03, abs=3e-4)
    assert m5["chamfer"] == pytest.approx(0.03, abs=3e-4)
    assert m5["fscore"] == 1.0 and m5["precision"] == 1.0 and m5["recall"] == 1.0
    m2 = mesh_metrics(shifted, plane, n_points=N, threshold=0.02)
    assert m2["fscore"] == 0.0 and m2["precision"] == 0.0 and m2["recall"] == 0.0
    assert m2["acc"] == m5["acc"]  # same seed -> same points


def test_prediction_missing_half(plane):
    half = grid_plane(size_x=0.25)  # x in [0, 0.25] of the GT's [0, 0.5]
    m = mesh_metrics(half, plane, n_points=N)
    gx = np.asarray(plane.vertices)[:, 0]
    gap = np.maximum(gx - 0.25, 0.0)  # distance of each GT vertex to the predicted half
    assert m["comp"] == pytest.approx(gap.mean(), abs=1e-3)  # = 0.5 / 8 for a continuous plane
    assert m["comp"] == pytest.approx(0.0625, abs=2e-3)
    assert m["recall"] == pytest.approx(np.mean(gap < 0.05), abs=5e-3)  # 0.6
    assert m["precision"] == 1.0 and m["acc"] < 0.0015
    assert m["fscore"] == pytest.approx(2 * m["recall"] / (1 + m["recall"]))


def test_distances_clamped_at_1m(plane):
    far = grid_plane(z=2.5)
    m = mesh_metrics(far, plane, n_points=N)
    assert m["acc"] == 1.0 and m["comp"] == 1.0 and m["fscore"] == 0.0
    unclamped = mesh_metrics(far, plane, n_points=N, clamp=None)
    assert unclamped["acc"] == pytest.approx(2.5, abs=1e-3)


def metrics_only(m):
    return {k: m[k] for k in MESH_METRIC_KEYS}


def test_empty_and_missing_prediction_quirk(plane, tmp_path, caplog):
    quirk = {"acc": 1.0, "comp": 1.0, "chamfer": 1.0, "precision": 1.0, "recall": 0.0, "fscore": 0.0}
    empty = trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    degenerate = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    said = {
        None: "no prediction: scored as the protocol's empty result",
        tmp_path / "nope.ply": f"missing prediction ({tmp_path / 'nope.ply'}): scored as the protocol's empty result",
        "empty": "empty prediction (no vertices): scored as the protocol's empty result",
        "degenerate": "empty prediction (1 faces without area): scored as the protocol's empty result",
    }
    for key, text in said.items():
        pred = {"empty": empty, "degenerate": degenerate}.get(key, key)
        caplog.clear()
        with caplog.at_level("WARNING", logger="simplerecon.evaluation.mesh"):
            m = mesh_metrics(pred, plane)
        assert metrics_only(m) == quirk
        assert m["pred_points"] == text and m["gt_points"] == "not used (empty prediction)"
        assert text.split(":")[0] in caplog.text  # also logged
    with pytest.raises(ScanError, match="gt.ply: GT mesh not found"):
        mesh_metrics(plane, tmp_path / "gt.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(ScanError, match="bad.ply"):
        mesh_metrics(plane, bad)


def test_paths_and_point_cloud_prediction(plane, tmp_path):
    shifted = grid_plane(z=0.03)
    plane.export(tmp_path / "gt.ply")
    shifted.export(tmp_path / "pred.ply")
    a = mesh_metrics(tmp_path / "pred.ply", str(tmp_path / "gt.ply"), n_points=N)
    b = mesh_metrics(shifted, plane, n_points=N)
    for k in MESH_METRIC_KEYS:
        assert a[k] == pytest.approx(b[k], abs=1e-6)
    # a point-cloud prediction is evaluated on its points, and the result says so
    trimesh.PointCloud(np.asarray(shifted.vertices)).export(tmp_path / "pc.ply")
    c = mesh_metrics(tmp_path / "pc.ply", plane)
    assert c["acc"] == pytest.approx(0.03, abs=1e-6) and c["fscore"] == 1.0
    assert c["pred_points"] == (
        "40,401 points of a point cloud (no faces): points used directly instead of surface samples"
    )


def test_sampling_is_area_weighted_and_repeatable():
    # two triangles, areas 3 : 1
    V = np.array([[0, 0, 0], [3, 0, 0], [0, 2, 0], [10, 0, 0], [11, 0, 0], [10, 2, 0]], float)
    Fc = np.array([[0, 1, 2], [3, 4, 5]])
    p = sample_surface(V, Fc, 40_000, seed=0)
    frac_big = np.mean(p[:, 0] < 5)
    assert frac_big == pytest.approx(0.75, abs=0.01)
    big = p[p[:, 0] < 5]
    assert np.all(big[:, 0] / 3 + big[:, 1] / 2 <= 1 + 1e-12)  # inside the triangle
    assert np.mean(big[:, 0] < 1.5) == pytest.approx(0.75, abs=0.015)  # uniform within it: 1 - (1/2)^2
    np.testing.assert_array_equal(p, sample_surface(V, Fc, 40_000, seed=0))
    assert not np.array_equal(p, sample_surface(V, Fc, 40_000, seed=1))


def test_visibility_culling_of_predicted_points(plane):
    half_gt = grid_plane(size_x=0.25)
    # prediction covers the full plane; only x < 0.25 exists in the GT
    no_cull = mesh_metrics(plane, half_gt, n_points=N)
    assert no_cull["precision"] == pytest.approx(0.6, abs=0.01)
    # visibility volume seeing only x <= 0.2 (2 cm voxels, z in [-0.1, 0.1])
    vs = 0.02
    grid = np.zeros((41, 41, 11), bool)
    xs = np.arange(41) * vs - 0.2
    grid[xs <= 0.2 + 1e-9] = True
    vol = VisibilityVolume.from_origin(grid, (-0.2, -0.2, -0.1), vs)
    culled = mesh_metrics(plane, half_gt, visibility=vol, n_points=N)
    assert culled["precision"] == 1.0 and culled["acc"] < 0.0015
    # completion and recall are not affected by culling
    assert culled["comp"] == no_cull["comp"] and culled["recall"] == no_cull["recall"]
    # nothing visible -> every point kept
    nothing = VisibilityVolume.from_origin(np.zeros_like(grid), (-0.2, -0.2, -0.1), vs)
    assert mesh_metrics(plane, half_gt, visibility=nothing, n_points=N) == no_cull
    # DoubleTake rule (> 0.5) keeps points half-way into the invisible voxels that TF (>= 1 - 1e-5) drops
    # (GT up to x = 0.2, the visible edge: TF keeps x <= 0.2, DoubleTake x < 0.21)
    gt02 = grid_plane(size_x=0.2)
    tf = evaluate_mesh(plane, gt02, protocol="transformerfusion", visibility=vol, n_points=N, threshold=0.005)
    dt = evaluate_mesh(plane, gt02, protocol="doubletake", visibility=vol, n_points=N, threshold=0.005)
    assert tf["precision"] == 1.0
    assert 0.95 < dt["precision"] < 1.0 and dt["acc"] > tf["acc"]
    with pytest.raises(ScanError, match="doubletake"):
        evaluate_mesh(plane, gt02, protocol="doubletake")


def test_average_meshes():
    a = {"acc": 0.02, "comp": 0.04, "chamfer": 0.03, "precision": 0.5, "recall": 1.0, "fscore": 2 / 3}
    b = {"acc": 1.0, "comp": 1.0, "chamfer": 1.0, "precision": 1.0, "recall": 0.0, "fscore": 0.0}
    avg = average_meshes({"a": a, "b": b})
    assert avg["acc"] == pytest.approx(0.51) and avg["fscore"] == pytest.approx(1 / 3) and avg["n_scenes"] == 2


# ----------------------------------------------------------------- GT point set (coarse GT meshes)


def box(extents=(4.0, 3.0, 2.5)):
    """A room as a box of 12 triangles: 8 vertices over 59 m² (the coarsest GT mesh)."""
    return trimesh.creation.box(extents)


def test_coarse_gt_mesh_is_sampled_on_its_surface(caplog):
    gt = box()
    pred = box().subdivide_to_size(0.05)  # a dense prediction of exactly the GT surface
    with caplog.at_level("WARNING", logger="simplerecon.evaluation.points"):
        auto = mesh_metrics(pred, gt, n_points=N)
    exact = mesh_metrics(pred, gt, n_points=N, gt_points="vertices")
    # vertices: the 8 corners are the GT: almost no predicted point is within 5 cm of one
    assert exact["gt_points"] == "vertices"
    assert exact["precision"] < 0.01 and exact["recall"] == 1.0 and exact["fscore"] < 0.02
    # auto: the GT surface sampled at ~1.7 cm: the perfect prediction scores ~1
    assert auto["fscore"] > 0.99 and auto["precision"] > 0.99 and auto["recall"] > 0.99
    assert auto["acc"] < 0.01 and auto["comp"] < 0.02  # (50,000 predicted points over 59 m²)
    assert auto["gt_points"].startswith("surface samples (")
    assert "GT mesh too coarse for the 0.05 m threshold" in auto["gt_points"]
    assert "median vertex spacing 2.5 m" in auto["gt_points"]
    assert "too coarse" in caplog.text and "--gt-points vertices" in caplog.text
    # repeatable; "surface" always samples, the same points as auto's
    again = mesh_metrics(pred, gt, n_points=N)
    assert metrics_only(again) == metrics_only(auto)
    surf = mesh_metrics(pred, gt, n_points=N, gt_points="surface")
    assert metrics_only(surf) == metrics_only(auto) and surf["gt_points"].endswith("; requested)")


def test_dense_gt_mesh_keeps_its_vertices_bit_identical(plane):
    # ScanNet-like: vertices a few cm apart. A 4 x 3 x 2.5 m room subdivided to <= 12 cm edges (vertices
    # ~5 cm apart; edges > 5 cm, so coverage is measured) and a plane at 2.5 mm (no edge > 5 cm).
    room = box().subdivide_to_size(0.12)
    jitter = np.random.default_rng(0).normal(0, 0.003, room.vertices.shape)
    room = trimesh.Trimesh(room.vertices + jitter, room.faces, process=False)
    pred = box().subdivide_to_size(0.05)
    pred.vertices += 0.01
    for gt, p in ((room, pred), (plane, grid_plane(z=0.03))):
        auto = mesh_metrics(p, gt, n_points=N)
        exact = mesh_metrics(p, gt, n_points=N, gt_points="vertices")
        assert auto == exact and auto["gt_points"] == "vertices"
    assert 0.5 < auto["fscore"] <= 1.0


def test_gt_points_option_is_checked_and_reaches_every_protocol(plane):
    with pytest.raises(ValueError, match="unknown gt_points 'faces'"):
        mesh_metrics(plane, plane, gt_points="faces")
    with pytest.raises(ValueError, match="unknown gt_points"):
        evaluate_mesh(plane, plane, gt_points="faces")
    gt, pred = box(), box().subdivide_to_size(0.05)
    a = evaluate_mesh(pred, gt, n_points=N)
    v = evaluate_mesh(pred, gt, n_points=N, gt_points="vertices")
    assert a["fscore"] > 0.99 and v["fscore"] < 0.02
