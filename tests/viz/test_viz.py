"""Behaviour of the picture helpers: colour scales, normal maps, headless renders, video, report."""

from __future__ import annotations

import base64
import re
from io import BytesIO

import imageio.v2 as imageio
import numpy as np
import pytest
import trimesh
from PIL import Image

import simplerecon.viz.video as video
from simplerecon.viz import (
    HtmlReport,
    apply_cmap,
    colour_bar,
    depth_normals_rgb,
    depth_to_rgb,
    error_to_rgb,
    label_image,
    look_at,
    normals_to_rgb,
    orbit_cameras,
    ratio_to_rgb,
    render_mesh,
    render_mesh_views,
    write_video,
)
from simplerecon.viz.colormaps import CMAPS, INVALID_RGB


def test_cmap_fixed_scale_and_invalid():
    v = np.array([[0.0, 5.0, 10.0, np.nan], [-1.0, 20.0, np.inf, 2.5]])
    rgb = apply_cmap(v, 0.0, 10.0, "turbo")
    lut = CMAPS["turbo"]
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 4, 3)
    np.testing.assert_array_equal(rgb[0, 0], lut[0])
    np.testing.assert_array_equal(rgb[0, 2], lut[255])
    np.testing.assert_array_equal(rgb[0, 1], lut[128])  # round(0.5 * 255) = 128
    np.testing.assert_array_equal(rgb[1, 0], lut[0])  # clipped below
    np.testing.assert_array_equal(rgb[1, 1], lut[255])  # clipped above
    np.testing.assert_array_equal(rgb[0, 3], INVALID_RGB)
    np.testing.assert_array_equal(rgb[1, 2], INVALID_RGB)
    # The scale is fixed: a pixel's colour does not depend on the other pixels.
    a = depth_to_rgb(np.full((8, 8), 2.0), 0, 5, bar=False)
    b = np.full((8, 8), 2.0)
    b[0, 0] = 4.9
    np.testing.assert_array_equal(depth_to_rgb(b, 0, 5, bar=False)[4, 4], a[4, 4])
    with pytest.raises(ValueError, match="vmax > vmin"):
        apply_cmap(v, 1.0, 1.0)
    with pytest.raises(ValueError, match="unknown colour map"):
        apply_cmap(v, 0.0, 1.0, "nope")


def test_colour_bar_orientation_and_label():
    bar = colour_bar(0.0, 5.0, 200, "depth [m]", "turbo", width=90)
    assert bar.shape == (200, 90, 3)
    col = bar[:, 10].astype(int)  # inside the ramp
    lut = CMAPS["turbo"].astype(int)
    # Find ramp rows (non-white) and check the top is the max colour and the bottom the min.
    rows = np.arange(200)
    ramp = rows[(rows > 25) & (np.abs(col - 255).sum(1) > 30) & (np.abs(col).sum(1) > 0)]
    top, bottom = col[ramp[0] + 1], col[ramp[-1] - 1]
    nearest = lambda c: int(np.argmin(np.abs(lut - c).sum(1)))  # noqa: E731
    assert nearest(top) >= 225 and nearest(bottom) <= 5
    assert nearest(col[(ramp[0] + ramp[-1]) // 2]) in range(110, 146)
    # Text (tick labels, title) is drawn in black to the right of / above the ramp.
    assert (bar[:, 30:] < 60).all(axis=2).sum() > 50
    assert (bar[:12] < 60).all(axis=2).sum() > 10
    img = depth_to_rgb(np.full((100, 120), 1.0), 0, 5)
    assert img.shape[0] == 100 and img.shape[1] > 120 + 60


def test_error_map():
    gt = np.full((10, 10), 2.0, np.float32)
    pred = gt.copy()
    pred[:, 5:] += 0.125
    gt[0, 0] = np.nan
    rgb = error_to_rgb(pred, gt, vmax=0.25, bar=False)
    lut = CMAPS["magma"]
    np.testing.assert_array_equal(rgb[5, 0], lut[0])
    np.testing.assert_array_equal(rgb[5, 9], lut[128])
    np.testing.assert_array_equal(rgb[0, 0], INVALID_RGB)
    # Lower-resolution prediction is nearest-upsampled to the GT.
    small = np.full((5, 5), 2.5, np.float32)
    np.testing.assert_array_equal(error_to_rgb(small, gt, vmax=0.2, bar=False)[5, 5], lut[255])


def test_ratio_map_is_signed_and_centred_on_exact_depth():
    gt = np.full((10, 10), 2.0, np.float32)
    pred = gt.copy()
    pred[:, 3:6] = 2.0 * np.exp(0.125)  # too far by half the scale
    pred[:, 6:] = 2.0 * np.exp(-1.0)  # too near, beyond the scale: clipped
    gt[0, 0] = np.nan
    pred[1, 1] = 0.0
    rgb = ratio_to_rgb(pred, gt, vmax=0.25, bar=False)
    lut = CMAPS["diverging"]
    np.testing.assert_array_equal(rgb[5, 0], lut[128])  # ln 1 = 0: the middle of the scale
    np.testing.assert_array_equal(rgb[5, 4], lut[191])  # +0.125 of [-0.25, 0.25]: 3/4 of the way
    np.testing.assert_array_equal(rgb[5, 8], lut[0])
    np.testing.assert_array_equal(rgb[0, 0], INVALID_RGB)
    np.testing.assert_array_equal(rgb[1, 1], INVALID_RGB)
    assert lut[0][2] > lut[0][0] and lut[255][0] > lut[255][2]  # near: blue, far: red
    assert ratio_to_rgb(pred[::2, ::2], gt, vmax=0.25).shape[1] > 10  # upsampled to the GT, bar appended


def _plane_depth(K, n_cam, d0, H, W):
    """z-depth of the plane n·X = d0 (camera frame)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 0)
    return (d0 / np.tensordot(n_cam, rays, 1)).astype(np.float32)


def test_normal_maps():
    K = np.array([[100.0, 0, 32], [0, 100.0, 24], [0, 0, 1]])
    wall = np.full((48, 64), 2.0, np.float32)
    rgb = depth_normals_rgb(wall, K)
    np.testing.assert_allclose(rgb[24, 32].astype(int), [128, 128, 255], atol=2)
    # A floor 1 m below the camera (y down): n pointing away from the camera = +y.
    K2 = np.array([[50.0, 0, 32], [0, 50.0, 4], [0, 0, 1]])
    floor = _plane_depth(K2, np.array([0.0, 1.0, 0.0]), 1.0, 48, 64)
    rgbf = depth_normals_rgb(floor, K2)
    np.testing.assert_allclose(rgbf[30, 32].astype(int), [128, 255, 128], atol=3)
    n = np.zeros((3, 2, 2))
    n[0] = 1.0
    n[:, 1, 1] = np.nan
    out = normals_to_rgb(n)
    np.testing.assert_array_equal(out[0, 0], [0, 128, 128])
    np.testing.assert_array_equal(out[1, 1], INVALID_RGB)


def test_look_at_convention():
    T = look_at([0, -3, 0], [0, 0, 0], up=[0, 0, 1])
    np.testing.assert_allclose(T[:3, 2], [0, 1, 0], atol=1e-12)  # z forward towards target
    np.testing.assert_allclose(T[:3, 1], [0, 0, -1], atol=1e-12)  # y down
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) > 0


def test_render_depth_colours_and_culling():
    # Square at z = 0 spanning [-1, 1]^2; camera 2 m above looking down.
    V = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])  # normal +z (towards the camera)
    T = look_at([0, 0, 2.0], [0, 0, 0], up=[0, 1, 0])
    W, H = 64, 48
    K = np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]])
    red = np.tile([255, 0, 0], (4, 1))
    img, depth = render_mesh(V, F, K, T, (W, H), vertex_colors_n3=red, return_depth=True)
    assert img.shape == (H, W, 3)
    np.testing.assert_allclose(depth[24, 32], 2.0, atol=1e-4)
    # Square covers |u - 32| < 40 * 1 / 2 = 20 pixels.
    assert np.isfinite(depth[24, 13]) and np.isnan(depth[24, 11])
    assert img[24, 32, 0] > 200 and img[24, 32, 1] == 0 and img[24, 32, 2] == 0
    np.testing.assert_array_equal(img[2, 2], [255, 255, 255])
    # Seen from behind, the face is culled when asked, visible otherwise.
    Tb = look_at([0, 0, -2.0], [0, 0, 0], up=[0, 1, 0])
    _, db = render_mesh(V, F, K, Tb, (W, H), return_depth=True)
    _, dc = render_mesh(V, F, K, Tb, (W, H), return_depth=True, cull_back_faces=True)
    assert np.isfinite(db[24, 32]) and np.isnan(dc[24, 32])
    # Culling passes through to a front face behind the back face.
    V2 = np.concatenate([V, V + [0, 0, 1.0]])
    F2 = np.concatenate([F, F[:, ::-1] + 4])  # upper square faces down (away from a camera above)
    _, d2 = render_mesh(V2, F2, K, T, (W, H), return_depth=True, cull_back_faces=True)
    np.testing.assert_allclose(d2[24, 32], 2.0, atol=1e-3)


def test_room_views_see_inside():
    room = trimesh.creation.box((4.0, 3.0, 2.5))  # outward normals
    views = render_mesh_views(room, n_views=3, size=(96, 72), inside_point=(0, 0, 0), elevation_deg=60)
    assert len(views) == 3 and all(v.shape == (72, 96, 3) for v in views)
    cams = orbit_cameras(room.vertices, 3, (96, 72), elevation_deg=60)
    for (K, T), img in zip(cams, views):
        _, d_cull = render_mesh(
            room.vertices, room.faces[:, ::-1], K, T, (96, 72), return_depth=True, cull_back_faces=True
        )
        _, d_all = render_mesh(room.vertices, room.faces, K, T, (96, 72), return_depth=True)
        c = (36, 48)
        # Without culling the camera sees the ceiling; with culling it sees the floor further away.
        assert d_cull[c] > d_all[c] + 1.0
        assert (img != 255).any(axis=2).mean() > 0.1


def test_video_mp4_roundtrip(tmp_path):
    frames = [depth_to_rgb(np.full((31, 41), d), 0, 5) for d in np.linspace(0.5, 4.5, 6)]
    out = write_video(frames, tmp_path / "depth.mp4", fps=5)
    assert out.exists() and out.stat().st_size > 0
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp left
    if out.suffix == ".mp4":
        import imageio_ffmpeg  # lazy: present only when write_video could write MP4

        gen = imageio_ffmpeg.read_frames(str(out))
        w, h = next(gen)["size"]
        got = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]
        assert len(got) == 6
        assert (h, w) == tuple(s + s % 2 for s in frames[0].shape[:2])
        # First frame is blue-ish (near), last red-ish (far) on the turbo scale.
        assert got[0][15, 20, 2] > got[0][15, 20, 0]
        assert got[-1][15, 20, 0] > got[-1][15, 20, 2]


def test_html_report_self_contained(tmp_path):
    img = np.zeros((4, 5, 3), np.uint8)
    img[1, 2] = [10, 200, 30]
    rep = HtmlReport("Demo <1>")
    rep.heading("Depth").images([("pred & gt", img)]).table([{"metric": "abs_rel", "value": 0.0512345}])
    path = rep.write(tmp_path / "r" / "report.html")
    text = path.read_text()
    assert "Demo &lt;1&gt;" in text and "pred &amp; gt" in text and "0.0512" in text
    assert 'src="http' not in text and "<link" not in text
    b64 = re.search(r'src="data:image/png;base64,([^"]+)"', text).group(1)
    back = np.asarray(Image.open(BytesIO(base64.b64decode(b64))))
    np.testing.assert_array_equal(back, img)


def test_video_falls_back_to_gif_without_ffmpeg(tmp_path, monkeypatch):
    monkeypatch.setattr(video, "has_mp4_writer", lambda: False)
    frames = [np.full((20, 30, 3), 40 * i, np.uint8) for i in range(5)]
    out = video.write_video(frames, tmp_path / "depth.mp4", fps=5)
    assert out == tmp_path / "depth.gif"
    back = imageio.mimread(out)
    assert len(back) == 5 and back[3].shape[:2] == (20, 30)
    assert abs(int(back[3][..., :3].mean()) - 120) <= 2


def test_label_image_draws_text_box():
    img = np.full((60, 120, 3), 90, np.uint8)
    out = label_image(img, "frame 12")
    assert out.shape == img.shape and (img == 90).all()  # input untouched
    box = out[:20, :70]
    assert (box == 255).all(axis=2).sum() > 100 and (box < 60).all(axis=2).sum() > 20
    np.testing.assert_array_equal(out[40:, 80:], img[40:, 80:])
