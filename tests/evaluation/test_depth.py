"""Depth metrics: hand-computed values, the official nearest upsampling, NaN/empty handling, averaging."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from simplerecon.evaluation import DEPTH_METRIC_KEYS, average_frames, average_scenes, depth_metrics
from simplerecon.evaluation.depth import depth_edge_mask, upsample_nearest


def test_known_perturbation_matches_hand_computed():
    gt = np.array([[1.0, 2.0], [4.0, 0.4]])  # 0.4 m is below the 0.5 m validity threshold
    pred = np.array([[1.08, 2.0], [3.0, 9.0]])
    m = depth_metrics(pred, gt)
    assert list(m) == list(DEPTH_METRIC_KEYS)
    # valid pixels: (d, p) = (1, 1.08), (2, 2), (4, 3)
    assert m["abs_diff"] == pytest.approx((0.08 + 0 + 1.0) / 3)
    assert m["abs_rel"] == pytest.approx((0.08 / 1 + 0 + 1.0 / 4) / 3)
    assert m["sq_rel"] == pytest.approx((0.0064 / 1 + 0 + 1.0 / 4) / 3)
    assert m["rmse"] == pytest.approx(math.sqrt((0.0064 + 0 + 1.0) / 3))
    assert m["rmse_log"] == pytest.approx(math.sqrt((math.log(1 / 1.08) ** 2 + math.log(4 / 3) ** 2) / 3))
    # deltas 1.08, 1.0, 1.333
    assert m["a5"] == pytest.approx(100 / 3)
    assert m["a10"] == pytest.approx(200 / 3)
    assert m["a25"] == pytest.approx(200 / 3)
    assert m["a2"] == pytest.approx(100.0)
    assert m["a3"] == pytest.approx(100.0)


def test_perfect_prediction_and_no_upper_cap():
    gt = np.array([[0.6, 25.0], [80.0, 3.0]])  # far depths are kept: no upper cap
    m = depth_metrics(gt * 1.2, gt)
    assert m["abs_rel"] == pytest.approx(0.2)
    assert m["abs_diff"] == pytest.approx(np.mean(gt * 0.2))
    assert m["a25"] == pytest.approx(100.0) and m["a10"] == 0.0
    p = depth_metrics(gt, gt)
    assert p["abs_diff"] == 0 and p["rmse_log"] == 0 and p["a5"] == 100.0


@pytest.mark.parametrize("src,dst", [((192, 256), (480, 640)), ((2, 3), (5, 7)), ((4, 4), (8, 8)), ((6, 5), (3, 2))])
def test_upsampling_is_torch_nearest(src, dst):
    x = np.random.default_rng(0).random(src).astype(np.float32)
    ref = F.interpolate(torch.from_numpy(x)[None, None], size=dst, mode="nearest")[0, 0].numpy()
    np.testing.assert_array_equal(upsample_nearest(x, dst), ref)


def test_low_res_prediction_is_upsampled_before_comparison():
    gt = np.full((4, 4), 2.0)
    gt[:, 2:] = 4.0
    pred = np.array([[2.0, 4.0], [2.0, 4.0]])  # each pred pixel covers a 2x2 GT block
    m = depth_metrics(pred, gt)
    assert m["abs_diff"] == 0.0
    # torch-tensor input with leading dims works the same
    assert depth_metrics(torch.tensor(pred)[None, None], gt)["abs_diff"] == 0.0


def test_nan_handling():
    gt = np.array([[np.nan, 2.0], [np.inf, 0.0]])
    pred = np.array([[5.0, 2.4], [5.0, 5.0]])
    m = depth_metrics(pred, gt)  # only the 2.0 pixel is valid
    assert m["abs_diff"] == pytest.approx(0.4)
    assert m["a25"] == 100.0
    # invalid prediction at a valid GT pixel: excluded from errors, counted as a delta failure
    gt2 = np.array([[2.0, 2.0]])
    m2 = depth_metrics(np.array([[2.0, np.nan]]), gt2)
    assert m2["abs_diff"] == 0.0 and m2["a5"] == pytest.approx(50.0)
    m3 = depth_metrics(np.array([[np.nan, -1.0]]), gt2)
    assert math.isnan(m3["abs_diff"]) and m3["a5"] == 0.0


def test_no_valid_gt_and_empty_inputs_are_nan_and_skipped():
    all_nan = depth_metrics(np.ones((3, 3)), np.full((3, 3), np.nan))
    assert all(math.isnan(v) for v in all_nan.values())
    too_close = depth_metrics(np.ones((3, 3)), np.full((3, 3), 0.5))  # strictly > 0.5 required
    assert all(math.isnan(v) for v in too_close.values())
    empty = depth_metrics(np.zeros((0, 0)), np.zeros((0, 0)))
    assert all(math.isnan(v) for v in empty.values())
    empty_pred = depth_metrics(np.zeros((0, 0)), np.full((2, 2), 2.0))
    assert math.isnan(empty_pred["rmse"]) and empty_pred["a3"] == 0.0
    good = depth_metrics(np.full((2, 2), 2.2), np.full((2, 2), 2.0))
    avg = average_frames([all_nan, good, too_close])
    assert avg["n_frames"] == 1
    assert avg["abs_diff"] == pytest.approx(0.2)
    nothing = average_frames([])
    assert nothing["n_frames"] == 0 and math.isnan(nothing["abs_rel"])
    with pytest.raises(ValueError, match="depth map"):
        depth_metrics(np.ones((2, 2, 2)), np.ones((2, 2)))


def test_frame_and_scene_averages():
    gt = np.full((2, 2), 2.0)
    s1 = [depth_metrics(np.full((2, 2), 2.2), gt), depth_metrics(np.full((2, 2), 2.4), gt)]  # 0.2, 0.4
    s2 = [depth_metrics(np.full((2, 2), 2.0), gt), depth_metrics(np.ones((2, 2)), np.full((2, 2), np.nan))]
    res = average_scenes({"a": s1, "b": s2})
    assert res["scenes"]["a"]["abs_diff"] == pytest.approx(0.3)
    assert res["scenes"]["b"]["abs_diff"] == pytest.approx(0.0) and res["scenes"]["b"]["n_frames"] == 1
    assert res["frame_average"]["abs_diff"] == pytest.approx(0.2)  # (0.2 + 0.4 + 0) / 3
    assert res["frame_average"]["n_frames"] == 3
    assert res["scene_average"]["abs_diff"] == pytest.approx(0.15)  # (0.3 + 0) / 2
    assert res["scene_average"]["n_scenes"] == 2


def test_depth_edge_mask_marks_jumps_and_holes_within_the_radius_only():
    gt = np.full((20, 30), 2.0)
    gt[:, 15:] = 2.0 * math.exp(0.2)  # a 22 % step between columns 14 and 15
    gt[:, :15] = 2.0 * np.exp(np.linspace(-0.5, 0.0, 15))  # a ramp of 3.6 % per pixel: no edge
    gt[10, 25] = np.nan  # a GT hole
    e0 = depth_edge_mask(gt, 0)
    assert e0[:, 14].all() and e0[:, 15].all()
    assert e0[10, 24] and e0[10, 26] and e0[9, 25] and e0[10, 25]
    assert e0.sum() == 2 * 20 + 5  # both columns of the step, the hole and its 4 neighbours
    e2 = depth_edge_mask(gt, 2)
    assert e2[:, 12:18].all() and not e2[:, 11].any() and not e2[:, :11].any()
    assert e2[8:13, 22:29].all() and e2[7, 25] and not e2[6, 25] and not e2[10, 21]
    assert not depth_edge_mask(gt, 2, log_jump=0.25)[:, :12].any()  # the step is below this threshold
    assert depth_edge_mask(gt, 2, log_jump=0.25)[10, 25]  # holes are edges whatever the threshold
