"""``reconstruct --cull-gt``: the flag reaches the config, the mesh scores and the report's line on the GT."""

import numpy as np
import trimesh

from simplerecon.cli import build_parser
from simplerecon.cli import reconstruct as reconstruct_cli
from simplerecon.core.mesh import crop_to_observed
from simplerecon.data.scan import Frame, Scan
from simplerecon.evaluation.raycast import MeshRaycaster
from simplerecon.pipeline.config import ReconstructConfig
from simplerecon.pipeline.reconstruct import _scores
from simplerecon.pipeline.report import _gt_used

K = np.array([[50.0, 0, 32.0], [0, 50.0, 24.0], [0, 0, 1]])  # 64 x 48


def test_flag_reaches_the_config():
    parser = build_parser()
    assert ReconstructConfig().cull_gt is False  # the published protocols by default
    args = parser.parse_args(["reconstruct", "scan", "--out", "o", "--cull-gt"])
    assert reconstruct_cli.config_from_args(args).cull_gt is True


def test_scores_and_report_say_which_gt(tmp_path):
    room = trimesh.creation.box(extents=(4.0, 3.0, 4.0))  # whole room; the camera sees one wall
    room.export(tmp_path / "gt.ply")
    scan = Scan("room", tmp_path, [Frame("0", None, K, (64, 48), np.eye(4))], gt_mesh_path=tmp_path / "gt.ply")
    depth = MeshRaycaster(room).render_depth(K, np.eye(4), (64, 48))
    pred = crop_to_observed(room, [depth], [K], [np.eye(4)], max_edge=0.05)
    full = _scores(scan, pred, {}, 20_000)["mesh"]
    culled = _scores(scan, pred, {}, 20_000, cull_max_depth=3.0)["mesh"]
    assert full["recall"] < 0.2 and culled["recall"] > 0.95
    assert full["precision"] == culled["precision"]
    assert _gt_used(full) == "GT: full GT mesh."
    frac = round(100 * culled["gt_kept_fraction"])
    assert (
        _gt_used(culled)
        == f"GT: GT mesh culled to the cameras' view ({frac} % of the GT surface kept), for completion and recall."
    )
