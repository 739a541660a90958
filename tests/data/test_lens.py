"""Camera variety of the ``wide`` generator style: intrinsics, motion blur, defocus, gloss."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simplerecon.data.synthetic import SynthConfig, generate_scan, scannet_intrinsics
from simplerecon.data.synthetic.lens import HFOV_RANGE_DEG, defocus, motion_blur, scene_camera
from simplerecon.data.synthetic.render import available_backends, make_renderer
from simplerecon.data.synthetic.room import make_room
from simplerecon.data.synthetic.textures import gloss_table
from simplerecon.data.synthetic.trajectory import make_trajectory


def _stripes(h: int = 40, w: int = 60) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[:, ::6] = 255
    return img


def test_wide_cameras_span_the_field_of_view_range_and_base_is_scannet():
    hfov = []
    for seed in range(40):
        K = scene_camera("wide", seed, 256, 192, 577.87).K_33
        assert K[0, 0] == K[1, 1] and abs(K[0, 2] - 128) <= 0.02 * 256 + 1e-9 and abs(K[1, 2] - 96) <= 0.02 * 192
        hfov.append(math.degrees(2 * math.atan(128 / K[0, 0])))
    lo, hi = HFOV_RANGE_DEG
    assert lo <= min(hfov) < lo + 5 and hi - 5 < max(hfov) <= hi
    base = scene_camera("base", 3, 256, 192, 577.87)
    np.testing.assert_array_equal(base.K_33, scannet_intrinsics(256, 192, 577.87))
    assert base.exposure_fraction == 0 and base.coc_px_m == 0
    with pytest.raises(ValueError, match="style"):
        scene_camera("fisheye", 0, 64, 48, 577.87)


def test_motion_blur_smears_along_the_flow_only():
    img, depth = _stripes(), np.full((40, 60), 2.0, np.float32)
    K = scannet_intrinsics(60, 40)
    sideways = np.eye(4)
    sideways[0, 3] = -0.1  # camera moves 10 cm to the right: points move left by f * 0.1 / 2 px
    shift = K[0, 0] * 0.1 / 2.0
    out = motion_blur(img, depth, K, sideways, fraction=6.0 / shift)  # a 6-pixel smear = one stripe period
    assert out.shape == img.shape and out.dtype == np.uint8
    col = out[20, 10:50, 0].astype(float)
    assert col.std() < 0.1 * img[20, 10:50, 0].std()  # vertical stripes averaged out along x
    forward = np.eye(4)
    forward[2, 3] = -0.1  # straight ahead: the image centre does not move
    still = motion_blur(img, depth, K, forward, fraction=0.5)
    assert np.abs(still[18:22, 28:32].astype(int) - img[18:22, 28:32]).max() <= 40
    assert motion_blur(img, depth, K, sideways, 0.0) is img


def test_defocus_blurs_with_distance_from_the_focus_plane():
    img = _stripes()
    depth = np.full((40, 60), 1.0, np.float32)
    depth[:, 30:] = 4.0
    out = defocus(img, depth, coc_px_m=6.0, focus_m=1.0)
    left, right = out[:, 3:27, 0].astype(float), out[:, 33:57, 0].astype(float)
    assert np.abs(left - img[:, 3:27, 0]).max() <= 1  # in focus: unchanged
    assert right.std() < 0.5 * img[:, 33:57, 0].std()  # 4.5 px circle of confusion: stripes washed out
    assert abs(right.mean() - img[:, 33:57, 0].mean()) < 8  # blur keeps the mean brightness


def test_gloss_adds_highlights_and_matte_equals_no_gloss():
    room = make_room(2, 64)
    K = scannet_intrinsics(80, 60)
    pose = make_trajectory(room, 5, np.random.default_rng(0))[2]
    ks, e = gloss_table(room.library, np.random.default_rng(1))
    assert (ks > 0).sum() >= 3 and (ks == 0).sum() >= 3 and np.all(e >= 1)
    for backend in [b for b in ("gl", "raycast") if b in available_backends()]:
        matte = make_renderer(room, 80, 60, K, backend).render(pose)[0]
        zeros = make_renderer(room, 80, 60, K, backend, (np.zeros_like(ks), e)).render(pose)[0]
        shiny = make_renderer(room, 80, 60, K, backend, (ks * 0 + 0.8, e * 0 + 50)).render(pose)[0]
        np.testing.assert_array_equal(matte, zeros)
        gain = shiny.mean(-1) - matte.mean(-1)
        assert gain.min() >= -1e-6 and gain.max() > 0.2 * matte.mean()  # highlights add light, never remove it


def test_wide_style_scan_records_its_camera_and_base_stamp_is_unchanged(tmp_path):
    d = generate_scan(tmp_path, seed=5, n_frames=3, width=64, height=48, style="wide")
    K = np.loadtxt(d / "intrinsic" / "intrinsic_color.txt")[:3, :3]
    np.testing.assert_allclose(K, scene_camera("wide", 5, 64, 48, 577.87).K_33, atol=1e-5)
    assert "style" not in SynthConfig(0, 4).stamp() and SynthConfig(0, 4, style="wide").stamp()["style"] == "wide"
