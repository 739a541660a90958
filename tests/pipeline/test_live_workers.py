"""Live mode with depth workers: the same keyframes, depth, fusion order and mesh as one worker."""

from __future__ import annotations

import json

import numpy as np
import pytest

from simplerecon.cli import main
from simplerecon.core.errors import UserError
from simplerecon.data.formats import load_scan
from simplerecon.model import load_model
from simplerecon.pipeline.config import LiveConfig
from simplerecon.pipeline.live import LiveReconstructor


def _run(scan, model, workers: int, lazy: bool = False):
    live = LiveReconstructor(model, mesh_every=2, workers=workers)
    results, completed, pending_at_return = [], [], []
    for f in scan.frames:
        img, K = f.load_color(model.image_size)
        image = (lambda img=img: img) if lazy else img
        r = live.add_frame(image, K, f.world_T_cam, frame_id=f.frame_id)
        results.append(r)
        pending_at_return.append(r.pending)
        completed += [c.frame_id for c in r.completed]
    mesh = live.finish()
    return live, results, completed, mesh, pending_at_return


def test_workers_give_the_same_depth_and_mesh(tiny_scan_dir, tiny_weights):
    scan = load_scan(tiny_scan_dir)
    model = load_model(tiny_weights)
    one, r1, done1, mesh1, pend1 = _run(scan, model, 1)
    two, r2, done2, mesh2, pend2 = _run(scan, model, 2, lazy=True)
    predicted = [r.frame_id for r in r1 if r.depth is not None]
    assert len(predicted) >= 4
    # one worker: each keyframe completes in its own call; two: in keyframe order, some later
    assert done1 == predicted
    assert done2[: len(predicted) - 2] == predicted[: len(predicted) - 2]
    assert not any(pend1) and any(pend2)
    by_id = {r.frame_id: r for r in r2}
    for r in r1:
        if r.depth is not None:
            q = by_id[r.frame_id]  # filled in when its prediction was fused (finish fuses the last)
            assert not q.pending and q.source_ids == r.source_ids
            np.testing.assert_array_equal(q.depth, r.depth)
    assert two.n_predicted == one.n_predicted == len(predicted)
    assert sum(r.mesh_updated for r in r2) == sum(r.mesh_updated for r in r1) == len(predicted) // 2
    np.testing.assert_array_equal(np.asarray(mesh1.vertices), np.asarray(mesh2.vertices))
    assert len(mesh1.faces) > 0


def test_workers_setting_is_checked():
    with pytest.raises(UserError, match="--workers"):
        LiveConfig(workers=0).validate()


def test_live_cli_workers(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    out = tmp_path / "live"
    argv = ["live", str(tiny_scan_dir), "--out", str(out), "--weights", str(tiny_weights), "--workers", "2"]
    assert main([*argv, "--threads", "2", "--precision", "fp32"]) == 0
    assert "precision: fp32 (requested)" in capsys.readouterr().out
    lat = json.loads((out / "latency.json").read_text())
    assert lat["frames"] == 12 and lat["depth"]["n"] == lat["predicted"] > 0
    assert (out / "mesh.ply").stat().st_size > 0
