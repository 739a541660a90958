"""``--cull-gt``: GT surface kept where the scan's cameras saw it (GT mesh renders, no GT depth).

The scene: a closed box room 4 x 3 x 4 m (a synthetic / Replica-style GT: every wall, seen or not);
three cameras near its centre look at one wall only. The prediction is the GT cropped to what the
cameras saw within the fusion depth: a perfect reconstruction of the capture.
"""

import json

import numpy as np
import pytest
import trimesh

from simplerecon.cli import main
from simplerecon.core.errors import ScanError
from simplerecon.core.mesh import crop_to_observed
from simplerecon.data.formats.writers import write_scannet
from simplerecon.data.scan import Frame, Scan
from simplerecon.evaluation import GTCull, atlas_metrics, evaluate_mesh
from simplerecon.evaluation.raycast import MeshRaycaster
from simplerecon.evaluation.visibility import camera_visible_mask, view_cameras

K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])  # 64 x 48, 65 degrees wide
SIZE = (64, 48)
MAX_DEPTH = 3.0  # m, the fusion depth


def room() -> trimesh.Trimesh:
    """Closed box x in [-2, 2], y in [-1.5, 1.5], z in [-2, 2] (m)."""
    return trimesh.creation.box(extents=(4.0, 3.0, 4.0))


def yaw(deg: float, x: float = 0.0) -> np.ndarray:
    """world_T_cam at (x, 0, 0), OpenCV axes, turned ``deg`` about the vertical (y) axis."""
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [x, 0.0, 0.0]
    return T


def poses() -> list[np.ndarray]:
    return [yaw(-20, -0.3), yaw(0), yaw(20, 0.3)]  # all look at the z = 2 wall, 2 m away


def scan(ps=None) -> Scan:
    return Scan("room", None, [Frame(str(i), None, K, SIZE, T) for i, T in enumerate(ps or poses())])


def seen_part(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The GT the cameras saw within MAX_DEPTH (as the synthetic scans crop their GT meshes)."""
    caster = MeshRaycaster(mesh)
    depths = [caster.render_depth(K, T, SIZE) for T in poses()]
    depths = [np.where(d <= MAX_DEPTH, d, np.nan) for d in depths]
    return crop_to_observed(mesh, depths, [K] * len(depths), poses(), max_edge=0.05)


@pytest.fixture(scope="module")
def pred() -> trimesh.Trimesh:
    return seen_part(room())


def test_visible_mask_rules():
    cams = view_cameras(scan())
    assert len(cams) == 3 and cams[0][2] == SIZE  # already below the cull width: not resized
    pts = np.array(
        [
            [0.0, 0.0, 2.0],  # front wall, 2 m straight ahead: seen
            [0.0, 0.0, -2.0],  # back wall, behind every camera
            [2.0, 0.0, 0.0],  # side wall, outside every image
            [0.0, 0.0, 2.3],  # behind the front wall by 0.3 m: hidden by it
            [0.0, 0.0, 2.04],  # 4 cm behind it: within the 5 cm tolerance
        ]
    )
    np.testing.assert_array_equal(camera_visible_mask(pts, room(), cams, MAX_DEPTH), [1, 0, 0, 0, 1])
    # the fusion depth: the middle camera has the front wall 2 m deep
    middle = view_cameras(scan([yaw(0)]))
    assert not camera_visible_mask(pts, room(), middle, 1.99).any()
    np.testing.assert_array_equal(camera_visible_mask(pts, room(), middle, 2.01), [1, 0, 0, 0, 0])


def test_cull_restores_recall_and_leaves_precision(pred):
    gt = room()
    cull = GTCull.from_scan(scan(), max_depth=MAX_DEPTH)
    full = evaluate_mesh(pred, gt, n_points=50_000)
    culled = evaluate_mesh(pred, gt, n_points=50_000, gt_cull=cull)
    # without culling the unseen walls count as missed; with it recall is that of the capture
    assert full["recall"] < 0.2 and full["gt_culled"] is False and full["gt_kept_fraction"] == 1.0
    assert culled["recall"] > 0.95 and culled["fscore"] > 0.95
    assert culled["precision"] == full["precision"] and culled["acc"] == full["acc"]  # same prediction, same GT
    assert culled["precision"] > 0.99
    assert culled["gt_culled"] is True
    # the seen patch of the front wall: about 2.6 x 1.9 m of the room's 80 m²
    assert culled["gt_kept_fraction"] == pytest.approx(pred.area / gt.area, abs=0.01)
    assert "culled to the cameras' view" in culled["gt_points"]
    # every protocol: doubletake and atlas measure recall on the culled GT too
    at = atlas_metrics(pred, gt, scan(), gt_cull=cull)
    assert at["recall"] > 0.95 and atlas_metrics(pred, gt, scan())["recall"] < 0.2


def test_cull_needs_the_gt_in_view():
    far = [yaw(180)]  # looks at the back wall, 2 m away; only 1 m allowed
    with pytest.raises(ScanError, match="in view"):
        evaluate_mesh(room(), room(), n_points=5000, gt_cull=GTCull.from_scan(scan(far), max_depth=1.0))


def _write(tmp_path, pred):
    """A ScanNet-layout scan **without depth** (cameras only), the whole-room GT and the prediction."""
    colors = [np.zeros((48, 64, 3), np.uint8) for _ in poses()]
    root = write_scannet(tmp_path / "scans", "room", colors, np.stack(poses()), K)
    room().export(tmp_path / "gt.ply")
    pred.export(tmp_path / "pred.ply")
    return root


def test_cli_cull_gt(tmp_path, capsys, pred):
    root = _write(tmp_path, pred)
    out = tmp_path / "out"
    base = ["evaluate", "mesh", "--pred", str(tmp_path / "pred.ply"), "--gt", str(tmp_path / "gt.ply")]
    base += ["--out", str(out), "--n-points", "20000"]
    assert main(base + ["--scan", str(root), "--cull-gt", "--cull-max-depth", "3"]) == 0
    res = json.loads((out / "mesh_metrics_transformerfusion.json").read_text())
    s = res["scenes"]["pred"]
    assert res["cull_gt"] is True and res["cull_max_depth_m"] == 3.0
    assert s["gt_culled"] is True and s["recall"] > 0.95 and 0.1 < s["gt_kept_fraction"] < 0.2
    md = (out / "mesh_metrics_transformerfusion.md").read_text()
    assert "GT culled to the cameras' view" in md
    assert main(base) == 0
    res = json.loads((out / "mesh_metrics_transformerfusion.json").read_text())
    assert res["cull_gt"] is False and res["scenes"]["pred"]["recall"] < 0.2
    capsys.readouterr()
    # --cull-gt needs the scan's cameras: one line, exit code 2
    assert main(base + ["--cull-gt"]) == 2
    err = capsys.readouterr().err
    assert "--cull-gt needs --scan" in err and len(err.strip().splitlines()) == 1
    assert main(base + ["--scan", str(root), "--cull-max-depth", "3"]) == 2
    assert "--cull-max-depth" in capsys.readouterr().err


def test_synthetic_scan_full_room_against_its_observed_part(synthetic_scan_dir):
    """The issue's case: a rendered room's whole mesh as GT, the capture's observed part as prediction."""
    from simplerecon.data.formats import load_scan
    from simplerecon.data.synthetic.writer import full_mesh_path, gt_mesh_path

    sc = load_scan(synthetic_scan_dir)
    full, seen = full_mesh_path(synthetic_scan_dir), gt_mesh_path(synthetic_scan_dir)
    plain = evaluate_mesh(seen, full, n_points=50_000)
    culled = evaluate_mesh(seen, full, n_points=50_000, gt_cull=GTCull.from_scan(sc))  # scan's poses + K only
    assert plain["recall"] < 0.5 and culled["recall"] > 0.95  # seed 0: 0.22 -> 0.99
    assert culled["precision"] == plain["precision"]
    assert 0.05 < culled["gt_kept_fraction"] < 0.5
