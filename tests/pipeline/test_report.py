"""What every reconstruction leaves to look at: report.html (checked in headless Chromium), mesh.glb /
mesh.obj, the Rerun live view recorded to .rrd and read back, quiet progress bars."""

from __future__ import annotations

import io
import json
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from simplerecon.cli import main
from simplerecon.data.formats import load_scan
from simplerecon.pipeline.reconstruct import reconstruct_scan

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "viz"))
from chromium import Browser, find_chromium  # noqa: E402

LOADED = "document.body && document.body.dataset.meshLoaded"


@pytest.fixture(scope="module")
def colour_run(tiny_scan_dir, tmp_path_factory, oracle_model_class):
    """A coloured reconstruction with exact depth (oracle), GLB + OBJ, report."""
    out = tmp_path_factory.mktemp("colour_run") / "out"
    res = reconstruct_scan(
        load_scan(tiny_scan_dir), out, oracle_model_class(), mesh_eval_points=5000, progress=False, color=True,
        exports=("glb", "obj"),
    )  # fmt: skip
    return res


def _rrd_rows(path: Path) -> dict[str, int]:
    """Rows per entity path of a Rerun recording, read back with the SDK."""
    rr_chunk = pytest.importorskip("rerun.chunk", reason="rerun-sdk with rerun.chunk.RrdReader needed")
    rows: dict[str, int] = {}
    for ch in rr_chunk.RrdReader(str(path)).stream().to_chunks():
        rows[str(ch.entity_path)] = rows.get(str(ch.entity_path), 0) + int(ch.num_rows)
    return rows


def test_report_is_self_contained_with_viewer_strips_metrics_latency(colour_run):
    html = (colour_run.out_dir / "report.html").read_text()
    assert colour_run.report_path == colour_run.out_dir / "report.html"
    # nothing loaded from elsewhere: no external script, stylesheet, image or fetch
    assert not re.search(r"""(src|href)\s*=\s*["'](https?:)?//""", html)
    assert "<link" not in html and "fetch(" not in html and "XMLHttpRequest" not in html
    for needle in ("sr-viewer-data", "meshLoaded", "prediction", "ground truth", "camera path", "keyframes"):
        assert needle in html, needle
    data = json.loads(re.search(r'class="sr-viewer-data">(.*?)</script>', html, re.S).group(1).replace("<\\/", "</"))
    names = [m["name"] for m in data["meshes"]]
    assert names == ["prediction", "ground truth"] and "colors" in data["meshes"][0]  # fused with colour
    assert [m["visible"] for m in data["meshes"]] == [True, False]
    for needle in ("Summary", "input", "predicted", "|error|", "normals", "abs_rel", "fscore", "p50_ms", "<svg"):
        assert needle in html, needle
    n_img = len(re.findall(r'src="data:image/png;base64,', html))
    assert n_img == 4 * 5  # 4 keyframes x (input, predicted, GT, error, normals)
    assert 'href="mesh.glb"' in html and 'href="mesh.ply"' in html


def test_glb_round_trip_keeps_vertices_and_colours(colour_run):
    out = colour_run.out_dir
    ply = trimesh.load(out / "mesh.ply", process=False)
    scene = trimesh.load(out / "mesh.glb", process=False)
    assert isinstance(scene, trimesh.Scene) and len(scene.geometry) == 1
    glb = next(iter(scene.geometry.values()))
    assert len(glb.vertices) == len(ply.vertices) and len(glb.faces) == len(ply.faces) > 500
    np.testing.assert_allclose(glb.vertices, ply.vertices, atol=1e-5)  # metres, the scan's world frame
    np.testing.assert_array_equal(glb.faces, ply.faces)
    assert glb.visual.kind == "vertex"
    np.testing.assert_array_equal(
        np.asarray(glb.visual.vertex_colors)[:, :3], np.asarray(ply.visual.vertex_colors)[:, :3]
    )
    # the node turns the scan's z-up world to glTF's y-up, so Blender and phones show it upright
    T, _ = scene.graph[scene.graph.nodes_geometry[0]]
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [0, 1, 0], atol=1e-9)
    obj = trimesh.load(out / "mesh.obj", process=False)
    assert len(obj.vertices) == len(ply.vertices) and len(obj.faces) == len(ply.faces)


@pytest.mark.skipif(find_chromium() is None, reason="no chromium (scripts/setup.sh installs Debian's chromium)")
def test_report_in_headless_chromium_without_network(colour_run):
    with Browser() as b:
        b.open(colour_run.report_path)
        assert b.wait_for(LOADED, timeout=90) == "true", b.evaluate(".sr-viewer-error") or b.messages
        time.sleep(0.3)
        first = np.asarray(Image.open(io.BytesIO(b.screenshot("canvas.sr-viewer"))).convert("RGB")).astype(float)
        assert first.shape[0] > 300 and first.shape[1] > 300
        # not blank: the mesh covers part of the canvas in many colours
        background = np.all(np.abs(first - first[2, 2]) < 6, axis=-1)
        assert first.std() > 8 and 0.01 < 1 - background.mean() < 0.99
        assert len(np.unique(first.reshape(-1, 3)[::7], axis=0)) > 200
        r = b.evaluate("(() => { const r = document.querySelector('canvas.sr-viewer').getBoundingClientRect(); "
                       "return [r.left, r.top, r.width, r.height]; })()")  # fmt: skip
        cx, cy = r[0] + r[2] / 2, r[1] + r[3] / 2
        b.drag(cx, cy, cx + 200, cy + 40)  # orbit
        time.sleep(0.3)
        second = np.asarray(Image.open(io.BytesIO(b.screenshot("canvas.sr-viewer"))).convert("RGB")).astype(float)
        h, w = min(first.shape[0], second.shape[0]), min(first.shape[1], second.shape[1])
        assert np.abs(second[:h, :w] - first[:h, :w]).mean() > 1.0  # the view turned
        labels = b.evaluate(
            "[...document.querySelectorAll('.sr-viewer-controls label')].map(l => l.textContent.trim())"
        )
        assert {"prediction", "ground truth", "camera path", "keyframes", "vertex colours"} <= set(labels)
        assert b.errors == []


def test_rerun_recording_of_reconstruct_is_read_back(tiny_scan_dir, tmp_path, oracle):
    pytest.importorskip("rerun", reason="rerun-sdk (the rerun extra) not installed")
    rrd = tmp_path / "rec" / "scan.rrd"
    res = reconstruct_scan(
        load_scan(tiny_scan_dir), tmp_path / "out", oracle, evaluate=False, progress=False, rerun_save=rrd,
        rerun_mesh_every=4, report=False, exports=(),
    )  # fmt: skip
    assert res.rerun_path == rrd and rrd.stat().st_size > 0
    assert not (tmp_path / "out" / "report.html").exists() and not (tmp_path / "out" / "mesh.glb").exists()
    rows = _rrd_rows(rrd)
    n = res.n_predicted
    for entity in ("world/camera/image/rgb", "world/camera/image/depth", "world/camera/image", "world/camera"):
        assert rows.get(f"/{entity}") == n, (entity, rows)
    assert rows["/latency/depth_ms"] == n and rows["/world/trajectory"] == n
    assert rows["/world/mesh"] == n // 4 + 1  # every 4 keyframes, and the final mesh


def test_live_cli_rerun_save_glb_and_quiet(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    pytest.importorskip("rerun", reason="rerun-sdk (the rerun extra) not installed")
    out, rrd = tmp_path / "live", tmp_path / "live.rrd"
    args = ["live", str(tiny_scan_dir), "--every", "3", "--out", str(out), "--weights", str(tiny_weights)]
    assert main([*args, "--rerun-save", str(rrd), "--export", "obj", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert "it/s" not in cap.err and "frame/s" not in cap.err  # no progress bar
    lat = json.loads((out / "latency.json").read_text())
    rows = _rrd_rows(rrd)
    assert rows["/world/camera/image/depth"] == rows["/world/camera/image/rgb"] == lat["predicted"] > 0
    assert rows["/world/mesh"] == lat["predicted"] // 3 + 1
    for name in ("mesh.ply", "mesh.glb", "mesh.obj"):
        assert (out / name).stat().st_size > 0
    assert f"rerun recording: {rrd}" in cap.out


def test_cli_reconstruct_export_quiet_and_bad_flags(tiny_scan_dir, tiny_weights, tmp_path, capsys):
    out = tmp_path / "cli"
    w = ["--weights", str(tiny_weights), "--no-eval"]
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(out), *w, "--export", "obj", "-q"]) == 0
    cap = capsys.readouterr()
    for name in ("mesh.ply", "mesh.glb", "mesh.obj", "report.html"):
        assert (out / name).stat().st_size > 0, name
        assert str(out / name) in cap.out
    assert "frame/s" not in cap.err and "it/s" not in cap.err
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path / "b"), *w, "--export", "fbx"]) == 2
    assert "--export fbx" in capsys.readouterr().err
    assert main(["reconstruct", str(tiny_scan_dir), "--out", str(tmp_path / "c"), *w, "--rerun-save", "x.txt"]) == 2
    assert ".rrd" in capsys.readouterr().err


def test_progress_bars_only_in_a_terminal_and_never_with_quiet(monkeypatch):
    import argparse

    from simplerecon.cli.options import bar_disable, show_progress

    assert show_progress(argparse.Namespace(quiet=False)) and not show_progress(argparse.Namespace(quiet=True))
    assert bar_disable(False) is True and bar_disable(True) is None  # None: tqdm draws only on a terminal
    pl = pytest.importorskip("pytorch_lightning", reason="train extra not installed")
    assert pl is not None
    from simplerecon.training.train import progress_bar_enabled

    monkeypatch.setenv("SIMPLERECON_PROGRESS", "0")
    assert progress_bar_enabled() is False
    monkeypatch.setenv("SIMPLERECON_PROGRESS", "1")
    assert progress_bar_enabled() is True
    monkeypatch.delenv("SIMPLERECON_PROGRESS")

    class _Tty:
        def __init__(self, tty):
            self.tty = tty

        def isatty(self):
            return self.tty

    monkeypatch.setattr(sys, "stderr", _Tty(True))
    assert progress_bar_enabled() is True
    monkeypatch.setattr(sys, "stderr", _Tty(False))
    assert progress_bar_enabled() is False


def test_a_report_that_fails_is_a_warning_not_a_lost_run(tiny_scan_dir, tmp_path, oracle, monkeypatch):
    import simplerecon.pipeline.reconstruct as rec

    def broken(*a, **k):
        raise ValueError("no room for pictures")

    monkeypatch.setattr(rec, "write_report", broken)
    from simplerecon.core.errors import SimpleReconWarning

    with pytest.warns(SimpleReconWarning, match="report.html not written: ValueError: no room for pictures"):
        res = reconstruct_scan(load_scan(tiny_scan_dir), tmp_path / "out", oracle, evaluate=False, progress=False)
    assert res.report_path is None and (tmp_path / "out" / "mesh.glb").is_file()
    assert not (tmp_path / "out" / "report.html").exists()
