"""The report's WebGL viewer: display decimation, frustum glyphs, the page, SVG plots, a big mesh in Chromium."""

from __future__ import annotations

import io
import json
import re
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from simplerecon.viz import HtmlReport, decimate_for_display, frustum_lines, line_plot_svg, look_at, viewer_html

sys.path.insert(0, str(Path(__file__).resolve().parent))
from chromium import Browser, find_chromium  # noqa: E402


def _wavy_grid(n: int) -> trimesh.Trimesh:
    """A coloured 4 x 3 m height field with 2 (n - 1)^2 faces."""
    x, y = np.meshgrid(np.linspace(0, 4, n), np.linspace(0, 3, n))
    z = 0.3 * np.sin(3 * x) * np.cos(2 * y)
    V = np.stack([x, y, z], -1).reshape(-1, 3)
    i = np.arange(n * n).reshape(n, n)
    a, b, c, d = i[:-1, :-1].ravel(), i[:-1, 1:].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    C = (np.stack([x / 4, y / 3, 0.5 + z], -1).reshape(-1, 3) * 255).clip(0, 255).astype(np.uint8)
    return trimesh.Trimesh(V, F, vertex_colors=C, process=False)


def test_decimation_keeps_shape_and_colours_under_the_budget():
    m = _wavy_grid(1100)  # 2.4 M faces
    d = decimate_for_display(m, 300_000, "prediction")
    assert 100_000 < len(d.faces) <= 300_000 and d.decimated and d.source_faces == len(m.faces)
    assert d.faces.max() < len(d.vertices) and d.colors.shape == (len(d.vertices), 3)
    np.testing.assert_allclose(d.vertices.min(0), m.vertices.min(0), atol=0.05)
    np.testing.assert_allclose(d.vertices.max(0), m.vertices.max(0), atol=0.05)
    # every kept vertex still lies on the surface (z = f(x, y)), with its colour from its neighbourhood
    z = 0.3 * np.sin(3 * d.vertices[:, 0]) * np.cos(2 * d.vertices[:, 1])
    assert np.abs(d.vertices[:, 2] - z).max() < 0.03
    r_expected = d.vertices[:, 0] / 4 * 255
    assert np.abs(d.colors[:, 0] - r_expected).mean() < 3
    small = decimate_for_display(trimesh.creation.icosphere(2), 300_000)
    assert not small.decimated and len(small.faces) == 320 and small.colors is None


def test_frustum_glyphs_point_along_the_optical_axis():
    T = look_at(np.array([1.0, 2.0, 1.5]), np.array([1.0, 4.0, 1.5]))  # looking along +y
    K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    seg = frustum_lines([T, T], K, (128, 96), 0.5)
    assert seg.shape == (16, 2, 3)
    far = seg[1::2].reshape(-1, 3)  # the rectangle at 0.5 m
    np.testing.assert_allclose(far[:, 1], 2.5, atol=1e-5)
    np.testing.assert_allclose(seg[0, 0], [1.0, 2.0, 1.5], atol=1e-6)


def test_viewer_page_is_self_contained_and_says_when_decimated(tmp_path):
    big = decimate_for_display(_wavy_grid(300), 50_000, "prediction")
    gt = decimate_for_display(trimesh.creation.box((4, 3, 1)), 50_000, "ground truth")
    frag = viewer_html([big, gt], trajectory=np.random.default_rng(0).normal(size=(10, 3)), up=np.array([0, 0, 1.0]))
    assert f"prediction: decimated from {big.source_faces:,} to {len(big.faces):,} faces for display" in frag
    assert "ground truth: 12 faces" in frag
    data = json.loads(re.search(r'class="sr-viewer-data">(.*?)</script>', frag, re.S).group(1).replace("<\\/", "</"))
    assert data["meshes"][0]["index_type"] == "uint32" or len(big.vertices) < 65536
    assert data["up"] == [0.0, 0.0, 1.0] and [ln["name"] for ln in data["lines"]] == ["camera path"]
    assert "http" not in frag.lower().replace("http://www.w3.org", "")


def test_line_plot_svg_is_valid_xml_with_one_line_per_series():
    svg = line_plot_svg({"depth": [10.0, 12.0, float("nan"), 11.0], "fusion": [1.0, 2.0, 1.5]}, "latency")
    root = ET.fromstring(svg)
    ns = "{http://www.w3.org/2000/svg}"
    assert len(root.findall(f"{ns}polyline")) == 2
    assert "depth (p50 11.0)" in svg and "fusion (p50 1.5)" in svg


@pytest.mark.skipif(find_chromium() is None, reason="no chromium (scripts/setup.sh installs Debian's chromium)")
def test_a_multi_million_face_mesh_stays_responsive_in_chromium(tmp_path):
    m = _wavy_grid(1100)  # 2.4 M faces, decimated to the default display budget
    rep = HtmlReport("big mesh")
    rep.viewer([decimate_for_display(m, name="prediction")], up=np.array([0, 0, 1.0]))
    page = rep.write(tmp_path / "big.html")
    assert page.stat().st_size < 20e6
    with Browser() as b:
        t0 = time.time()
        b.open(page)
        assert b.wait_for("document.body && document.body.dataset.meshLoaded", timeout=120) == "true"
        load_s = time.time() - t0
        # one redraw (software GL, 2 shared cores): well under a second or two
        ms = b.evaluate(
            "(() => { const v = document.querySelector('.sr-viewer-root').viewer; const t = performance.now();"
            " v.draw(); v.gl.finish(); return performance.now() - t; })()"
        )
        img = np.asarray(Image.open(io.BytesIO(b.screenshot("canvas.sr-viewer"))).convert("RGB")).astype(float)
        assert b.errors == []
    assert load_s < 60 and ms < 3000, (load_s, ms)
    assert img.std() > 8
    assert "decimated from 2,415,602 to" in page.read_text()


@pytest.mark.skipif(find_chromium() is None, reason="no chromium (scripts/setup.sh installs Debian's chromium)")
def test_an_empty_scene_still_loads_without_errors(tmp_path):
    rep = HtmlReport("empty")
    rep.viewer([], trajectory=np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0]]))
    with Browser() as b:
        b.open(rep.write(tmp_path / "empty.html"))
        assert b.wait_for("document.body && document.body.dataset.meshLoaded", timeout=60) == "true"
        assert b.errors == []
