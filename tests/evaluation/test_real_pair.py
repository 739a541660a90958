"""The real-photograph validation pair (Middlebury 2014 Motorcycle of scikit-image): calibration, GT, SGBM, model path."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simplerecon.evaluation.real_pair import (
    crop_to_aspect,
    fill_invalid_along_rows,
    motorcycle_pair,
    pair_metrics,
    predict_pair_depth,
    resize_pair,
    sgbm_depth,
)


@pytest.fixture(scope="module")
def pair():
    return motorcycle_pair()


def test_pair_images_and_calibration(pair):
    assert pair.size == (741, 500)
    assert pair.left.shape == pair.right.shape == (500, 741, 3) and pair.left.dtype == np.uint8
    assert pair.gt_depth_hw.shape == (500, 741)
    assert pair.K_left_44.shape == pair.K_right_44.shape == (4, 4)
    assert pair.baseline_m == pytest.approx(0.193001)
    assert pair.doffs_px == pytest.approx(31.086)
    assert np.array_equal(pair.left_world_T_cam_44, np.eye(4))
    assert pair.right_world_T_cam_44[0, 3] == pytest.approx(0.193001)  # right camera at +x (OpenCV: x right)


def test_gt_depth_has_the_scene_magnitude(pair):
    valid = np.isfinite(pair.gt_depth_hw)
    assert 0.85 < valid.mean() < 0.99  # NaN where Middlebury has no ground truth
    d = pair.gt_depth_hw[valid]
    assert 2.5 < float(np.median(d)) < 3.0  # measured 2.75 m (the 1-4 m of an indoor scene)
    assert 2.0 < d.min() and d.max() < 5.1


def test_gt_scored_against_itself_is_perfect(pair):
    m = pair_metrics(pair.gt_depth_hw, pair.gt_depth_hw)
    assert m["abs_rel"] == 0 and m["rmse"] == 0 and m["a5"] == 100.0
    assert m["pred_valid_pct"] == 100.0 and m["n_scored"] == np.isfinite(pair.gt_depth_hw).sum()
    ranged = pair_metrics(pair.gt_depth_hw, pair.gt_depth_hw, (0.25, 5.0))
    assert 0 < m["n_scored"] - ranged["n_scored"] < 100  # a few GT pixels lie beyond 5 m


def _reproject_columns(pair, step: int = 7) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(left column, right-camera column, GT disparity) of valid left pixel centres, reprojected with GT depth."""
    v, u = np.nonzero(np.isfinite(pair.gt_depth_hw))
    v, u = v[::step], u[::step]
    z = pair.gt_depth_hw[v, u].astype(np.float64)
    pix_3n = np.stack([u + 0.5, v + 0.5, np.ones_like(z)])
    cam_4n = np.vstack([np.linalg.inv(pair.K_left_44[:3, :3]) @ pix_3n * z, np.ones_like(z)])
    right_T_left = np.linalg.inv(pair.right_world_T_cam_44) @ pair.left_world_T_cam_44
    proj_3n = pair.K_right_44[:3, :3] @ (right_T_left @ cam_4n)[:3]
    return u + 0.5, proj_3n[0] / proj_3n[2], pair.gt_disparity_hw[v, u]


def test_left_pixels_reproject_to_x_minus_disparity(pair):
    x_left, x_right, disp = _reproject_columns(pair)
    assert np.abs(x_right - (x_left - disp)).max() < 0.5
    # and the right image shows the same colour there (the direction of the disparity is right)
    v, u = np.nonzero(np.isfinite(pair.gt_depth_hw))
    u_r = np.round(u - pair.gt_disparity_hw[v, u]).astype(int)
    ok = u_r >= 0
    gray_l, gray_r = pair.left.mean(-1), pair.right.mean(-1)
    err = np.abs(gray_l[v[ok], u[ok]] - gray_r[v[ok], u_r[ok]]).mean()
    u_w = np.round(u + pair.gt_disparity_hw[v, u]).astype(int)
    ok_w = u_w < pair.size[0]
    err_wrong = np.abs(gray_l[v[ok_w], u[ok_w]] - gray_r[v[ok_w], u_w[ok_w]]).mean()
    assert err < 12 and err_wrong > 3 * err  # measured 7.8 vs 45 grey levels


def test_crop_and_resize_keep_the_geometry(pair):
    small = resize_pair(crop_to_aspect(pair, (256, 192)), (256, 192))
    assert small.size == (256, 192) and small.left.shape == (192, 256, 3)
    x_left, x_right, disp = _reproject_columns(small, step=3)
    ok = np.isfinite(disp)
    assert np.abs(x_right[ok] - (x_left[ok] - disp[ok])).max() < 0.5


def test_fill_invalid_along_rows():
    row = np.array([[np.nan, 1.0, np.nan, np.nan, 4.0, np.nan], [np.nan] * 6], dtype=np.float32)
    out = fill_invalid_along_rows(row)
    assert out[0].tolist() == [1.0, 1.0, 1.0, 4.0, 4.0, 4.0] and np.isnan(out[1]).all()


def test_sgbm_recovers_the_scene(pair):
    res = sgbm_depth(pair)
    assert res.depth_hw.shape == pair.gt_depth_hw.shape and res.size == pair.size
    assert 0.8 < res.density < 0.95  # measured 0.86
    m = pair_metrics(res.depth_hw, pair.gt_depth_hw, (0.25, 5.0))
    assert m["pred_valid_pct"] == 100.0  # filled
    assert m["abs_rel"] < 0.06 and m["a25"] > 88  # measured 0.027 and 94.8 %
    small = sgbm_depth(pair, (256, 172))
    assert small.size == (256, 172) and small.depth_hw.shape == pair.gt_depth_hw.shape
    assert pair_metrics(small.depth_hw, pair.gt_depth_hw, (0.25, 5.0))["abs_rel"] < 0.10


def test_model_path_on_a_random_lite_model(pair):
    from simplerecon.model import build_model

    torch.manual_seed(0)
    model = build_model("lite", num_views=3)  # fewer views and a small input size: cheap on CPU
    model.set_image_size(128, 96)
    cropped = crop_to_aspect(pair, model.image_size)
    depth_hw = predict_pair_depth(model, cropped)
    assert depth_hw.shape == cropped.gt_depth_hw.shape == (500, 667) and depth_hw.dtype == np.float32
    assert np.isfinite(depth_hw).all() and (depth_hw > 0).all()
    m = pair_metrics(depth_hw, cropped.gt_depth_hw, (model.config.min_depth, model.config.max_depth))
    assert np.isfinite(m["abs_rel"]) and m["pred_valid_pct"] == 100.0
