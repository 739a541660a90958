"""Confidence filter before fusion: the cost volume's contrast, the running-median cut, the engine."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simplerecon.core.errors import UserError
from simplerecon.fusion import FusionConfig
from simplerecon.fusion.confidence import ConfidenceFilter
from simplerecon.model import build_model, get_preset
from simplerecon.model.cost_volume import matching_contrast
from simplerecon.pipeline.engine import ReconstructionEngine


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    return build_model(get_preset("lite", image_width=96, image_height=64, num_views=4)).eval()


def test_contrast_is_the_spread_over_planes_and_follows_the_cost_scale():
    g = torch.Generator().manual_seed(0)
    cost = torch.randn(2, 16, 5, 7, generator=g)
    c = matching_contrast(cost)
    assert c.shape == (2, 5, 7) and c.dtype == torch.float32
    np.testing.assert_allclose(c.numpy(), np.std(cost.numpy(), axis=1, ddof=1), rtol=1e-5)
    np.testing.assert_allclose(matching_contrast(3 * cost + 5).numpy(), 3 * c.numpy(), rtol=1e-5)
    flat = torch.full((1, 16, 3, 3), 2.5)  # the same cost on every plane: no evidence
    assert float(matching_contrast(flat).abs().max()) == 0.0
    peaked = flat.clone()
    peaked[:, 4] += 1.0
    np.testing.assert_allclose(matching_contrast(peaked).numpy(), np.sqrt(15 / 16 / 16 * 16 / 15), rtol=1e-5)


def test_the_cut_is_relative_to_the_running_median_of_the_run():
    filt = ConfidenceFilter(0.5)
    depth = np.full((4, 6), 2.0, np.float32)
    depth[0, 0] = np.nan  # invalid pixels are neither kept nor counted
    conf = np.full((4, 6), 1.0, np.float32)
    conf[:, 3:] = 0.1
    conf[0, 0] = 50.0  # ... nor enter the median
    out, kept = filt.apply(depth, conf)
    # median of the valid contrasts (11 at 1.0, 12 at 0.1) = 0.1 -> cut 0.05: all kept
    assert kept == 1.0 and np.isfinite(out).sum() == 23
    out, kept = filt.apply(depth, np.where(np.arange(6) < 3, 1.0, 0.3).astype(np.float32)[None].repeat(4, 0))
    # medians so far [0.1, 1.0] -> 0.55, cut 0.275: the 0.3 half stays
    assert kept == 1.0
    low = np.full((4, 6), 0.2, np.float32)
    low[:, :2] = 2.0
    out, kept = filt.apply(depth, low)
    # medians [0.1, 1.0, 0.2] -> 0.2, cut 0.1: kept
    assert kept == 1.0
    tiny = np.full((4, 6), 0.04, np.float32)
    tiny[:, :2] = 1.0
    out, kept = filt.apply(depth, tiny)
    # medians [0.1, 1.0, 0.2, 0.04] -> 0.15, cut 0.075: only the first two columns pass
    assert np.isfinite(out[:, 2:]).sum() == 0 and np.isfinite(out[1:, :2]).all() and np.isnan(out[0, 0])
    assert kept == pytest.approx(7 / 23)
    assert filt.threshold(tiny, np.isfinite(depth)) == pytest.approx(0.5 * np.median([0.1, 1.0, 0.2, 0.04, 0.04]))


def test_off_or_without_a_map_nothing_changes_and_bad_values_are_refused():
    depth = np.random.default_rng(0).uniform(1, 3, (5, 5)).astype(np.float32)
    conf = np.zeros((5, 5), np.float32)
    for filt, c in ((ConfidenceFilter(0.0), conf), (ConfidenceFilter(0.5), None)):
        out, kept = filt.apply(depth, c)
        assert out is depth and kept == 1.0
    with pytest.raises(ValueError, match="does not match"):
        ConfidenceFilter(0.5).apply(depth, np.ones((4, 5), np.float32))
    for bad in (1.0, -0.1, float("nan"), True):
        with pytest.raises(UserError, match="confidence_ratio"):
            FusionConfig(confidence_ratio=bad).validate()


def test_engine_drops_low_confidence_pixels_before_the_consistency_filter(sweep_scene, tiny_model):
    model = tiny_model
    views = sweep_scene[1]
    cfg = FusionConfig(confidence_ratio=0.5, max_depth=5.0)
    engine = ReconstructionEngine(model, cfg)
    plain = ReconstructionEngine(model, FusionConfig(max_depth=5.0, confidence_ratio=0.0))
    for i, (d, K, T) in enumerate(views):
        conf = np.ones(d.shape, np.float32)
        conf[20:40, 30:70] = 0.01  # a patch without matching evidence
        kf = engine.fuse(i, d, K, T, confidence=conf)
        ref = plain.fuse(i, d, K, T, confidence=conf)  # ratio 0: the map is ignored
        valid = np.isfinite(d) & (d > 0)
        assert np.isnan(kf.fused_depth[20:40, 30:70]).all()
        outside = valid.copy()
        outside[20:40, 30:70] = False
        # outside the patch exactly what the consistency filter alone keeps (neighbours: their own
        # unfiltered depth), which for GT depth is almost everything
        np.testing.assert_array_equal(kf.fused_depth[outside], ref.fused_depth[outside])
        assert i == 0 or np.isfinite(kf.fused_depth[outside]).mean() > 0.98
        patch_share = (valid & ~outside).sum() / valid.sum()
        assert kf.kept == pytest.approx(ref.kept * (1 - patch_share), abs=0.01)
        np.testing.assert_array_equal(kf.depth, d)  # the keyframe's own depth is untouched


def test_predict_returns_the_contrast_of_its_cost_volume(tiny_model):
    model = tiny_model
    rng = np.random.default_rng(0)
    W, H = model.image_size
    imgs = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(4)]
    K = np.array([[70.0, 0, W / 2], [0, 70.0, H / 2], [0, 0, 1]])
    poses = [np.eye(4) for _ in range(4)]
    for j in range(1, 4):
        poses[j][0, 3] = 0.05 * j
    pred = model.predict(imgs[0], K, poses[0], imgs[1:], np.stack([K] * 3), np.stack(poses[1:]), precision="fp32")
    assert pred.confidence.shape == pred.depth.shape
    assert torch.isfinite(pred.confidence).all() and float(pred.confidence.min()) >= 0
    assert "cost_volume" not in pred.outputs  # consumed, not kept around
    # the same numbers as the forward's own cost volume, each cell over its 2 x 2 depth pixels
    images, K_v44, T_v44, _, _ = model._tuple_views(
        0, imgs[0], K, poses[0], imgs[1:], np.stack([K] * 3), poses[1:], None
    )
    with torch.inference_mode():
        out = model.forward(images[None], K_v44[None].float(), T_v44[None].float(), return_cost_volume=True)
    expect = matching_contrast(out["cost_volume"])[0]
    assert float(expect.std()) > 0
    torch.testing.assert_close(pred.confidence[::2, ::2], expect, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(pred.confidence[1::2, 1::2], expect, rtol=1e-4, atol=1e-5)
