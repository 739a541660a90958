"""Reading back what a reconstruction saved: depth maps paired with their scan's GT."""

from __future__ import annotations

import logging
import shutil

import numpy as np

from simplerecon import load_scan
from simplerecon.pipeline.outputs import save_depth, saved_depth_and_gt


def test_saved_depth_is_paired_with_gt_of_the_same_frame(synthetic_scan_dir, tmp_path, caplog):
    scan = load_scan(synthetic_scan_dir)
    run = tmp_path / "run"
    depth_dir = run / synthetic_scan_dir.name / "depth"
    depth_dir.mkdir(parents=True)
    for i in (3, 11):
        f = scan[i]
        gt, _ = f.load_depth((80, 60))
        save_depth(depth_dir, f.frame_id, 1.1 * gt, np.eye(3), np.eye(4))
    (run / "elsewhere" / "depth").mkdir(parents=True)  # a scan that is not under the roots
    shutil.copy(next(depth_dir.glob("*.npz")), run / "elsewhere" / "depth")
    (depth_dir / "zz.npz").write_bytes(b"not a zip")  # damaged: skipped, named
    with caplog.at_level(logging.WARNING):
        got = list(saved_depth_and_gt(run, [tmp_path / "empty", synthetic_scan_dir.parent]))
    assert sorted((s, fid) for s, fid, _, _ in got) == sorted(
        (synthetic_scan_dir.name, scan[i].frame_id) for i in (3, 11)
    )
    for _, _, pred, gt in got:
        assert pred.shape == gt.shape == (60, 80)
        ok = np.isfinite(gt) & (gt > 0)
        assert ok.mean() > 0.9
        np.testing.assert_allclose(pred[ok] / gt[ok], 1.1, rtol=1e-3)
    assert "elsewhere" in caplog.text and "zz.npz" in caplog.text
