"""The confidence filter through reconstruct: maps saved with the depth, reused on resume, CLI flag."""

from __future__ import annotations

import numpy as np

from simplerecon import load_model
from simplerecon.cli import build_parser
from simplerecon.cli.reconstruct import config_from_args
from simplerecon.data.formats import load_scan
from simplerecon.pipeline.reconstruct import load_depth_npz, reconstruct_scan


def test_confidence_is_saved_filters_fusion_and_is_reused_on_resume(tiny_scan_dir, tiny_weights, tmp_path):
    model = load_model(tiny_weights)
    out = tmp_path / "out"
    kw = dict(evaluate=False, progress=False, report=False, max_depth=5.0)
    first = reconstruct_scan(load_scan(tiny_scan_dir), out, model, confidence_ratio=0.9, **kw)
    recs = [load_depth_npz(p) for p in sorted((out / "depth").glob("*.npz"))]
    assert len(recs) == first.n_predicted > 0
    for rec in recs:
        c = rec["confidence"]
        assert c is not None and c.shape == rec["depth"].shape and np.isfinite(c).all() and (c >= 0).all()
    # a cut at 0.9 x the running median drops a large share of every run's pixels
    assert len(first.consistency_kept) == first.n_predicted
    assert 0.05 < float(np.mean(first.consistency_kept)) < 0.8
    plain = reconstruct_scan(load_scan(tiny_scan_dir), tmp_path / "plain", model, confidence_ratio=0.0, **kw)
    assert np.mean(plain.consistency_kept) > np.mean(first.consistency_kept) + 0.1
    # resumed: the saved maps are read back, so the same pixels are dropped
    again = reconstruct_scan(load_scan(tiny_scan_dir), out, model, confidence_ratio=0.9, **kw)
    assert again.n_resumed == first.n_predicted and again.n_predicted == 0
    np.testing.assert_allclose(again.consistency_kept, first.consistency_kept)


def test_the_flag_reaches_the_fusion_config(tiny_scan_dir, tmp_path):
    args = build_parser().parse_args(
        ["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path), "--confidence-ratio", "0.3"]
    )
    assert config_from_args(args).fusion.confidence_ratio == 0.3
    args = build_parser().parse_args(["live", str(tiny_scan_dir), "--confidence-ratio", "0"])
    assert args.confidence_ratio == 0.0
