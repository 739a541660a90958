"""Live mode (streaming API and CLI) and the built-in demo at a reduced setting."""

from __future__ import annotations

import json
import re

import numpy as np

from simplerecon.cli import main
from simplerecon.data.formats import load_scan
from simplerecon.data.keyframes import KeyframeSelector
from simplerecon.model import load_model
from simplerecon.pipeline.live import LiveReconstructor


def _stream(scan, size):
    for f in scan.frames:
        img, K = f.load_color(size)
        yield f.frame_id, img, K, f.world_T_cam


def test_live_reuses_features_and_matches_recomputation(tiny_scan_dir, tiny_weights, tmp_path):
    scan = load_scan(tiny_scan_dir)
    model = load_model(tiny_weights)
    sel = KeyframeSelector(num_sources=model.config.num_sources)
    expected_kf = [fid for fid, T in ((f.frame_id, f.world_T_cam) for f in scan.frames) if sel.push(fid, T)[0]]
    cached = LiveReconstructor(model, mesh_every=3)
    plain = LiveReconstructor(model, mesh_every=0, use_feature_cache=False)
    kfs, updates, n_compared = [], [], 0
    for fid, img, K, T in _stream(scan, model.image_size):
        a = cached.add_frame(img, K, T, frame_id=fid)
        b = plain.add_frame(img, K, T, frame_id=fid)
        assert a.is_keyframe == b.is_keyframe
        if a.is_keyframe:
            kfs.append(fid)
        if a.depth is not None:
            assert a.source_ids == b.source_ids and len(a.source_ids) >= 1
            np.testing.assert_allclose(a.depth, b.depth, rtol=1e-4, atol=1e-4)
            n_compared += 1
        updates.append(a.mesh_updated)
    assert kfs == expected_kf
    assert n_compared == cached.n_predicted == len(kfs) - 1  # the first keyframe has no sources
    assert sum(updates) == cached.n_predicted // 3
    assert len(cached.cache) >= len(kfs) - 1  # one feature map per frame, reused as a source later
    mesh = cached.finish(tmp_path / "live")
    assert len(mesh.faces) > 0 and (tmp_path / "live" / "mesh.ply").is_file()
    lat = json.loads((tmp_path / "live" / "latency.json").read_text())
    for stage in ("depth", "fusion"):
        assert lat[stage]["n"] == n_compared
        assert 0 < lat[stage]["p50_ms"] <= lat[stage]["p95_ms"]
    assert lat["feature_cache"] is True


def test_live_cli(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    out = tmp_path / "live"
    assert main(["live", str(tiny_scan_dir), "--every", "4", "--out", str(out), "--weights", str(tiny_weights)]) == 0
    text = capsys.readouterr().out
    assert "p50_ms" in text and "p95_ms" in text and "depth" in text and "fusion" in text
    lat = json.loads((out / "latency.json").read_text())
    assert lat["frames"] == 12 and lat["depth"]["n"] == lat["predicted"] > 0
    assert (out / "mesh.ply").stat().st_size > 0


def test_demo_reduced_setting(tmp_path, tiny_weights, capsys, monkeypatch):
    monkeypatch.setenv("SIMPLERECON_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "demo"
    args = ["demo", "--out", str(out), "--frames", "20", "--size", "128x96", "--weights", str(tiny_weights)]
    assert main(args) == 0
    text = capsys.readouterr().out
    report = out / "report.html"
    assert f"report: {report.resolve()}" in text
    html = report.read_text()
    scores = json.loads((out / "recon" / "scores.json").read_text())
    k = min(4, scores["depth"]["n_frames"])
    n_img = len(re.findall(r'src="data:image/png;base64,', html))
    assert n_img == k * (1 + 3 + 1)  # per keyframe: input, pred/GT/error, normals
    for needle in (
        "SimpleRecon demo",
        "Model:",
        "3D viewer",
        "sr-viewer-data",
        "ground truth",
        "|error|",
        "normals",
        "abs_rel",
        "fscore",
        "p50_ms",
        "p95_ms",
    ):
        assert needle in html, needle
    assert k >= 2 and scores["mesh"] is not None
    assert (out / "recon" / "mesh.glb").stat().st_size > 0 and 'href="recon/mesh.glb"' in html
    # The synthetic scan is rendered once and then reused from the cache.
    cached = sorted((tmp_path / "cache").rglob("*.color.jpg"))
    assert len(cached) == 20
    mtimes = [p.stat().st_mtime_ns for p in cached]
    assert main(args) == 0
    assert [p.stat().st_mtime_ns for p in cached] == mtimes
    assert "resumed" in capsys.readouterr().out


def test_demo_without_shipped_weights_says_how(tmp_path, monkeypatch, capsys):
    import simplerecon.pipeline.weights as rec

    monkeypatch.setattr(rec, "DEFAULT_WEIGHTS", tmp_path / "none" / "default.safetensors")
    assert main(["demo", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "no shipped weights" in err and "--weights" in err
