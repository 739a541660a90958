"""User API: predict / predict_batch (resizing, intrinsics, source ordering and filling, caching, precision)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from simplerecon.core import geometry
from simplerecon.model import MatchingFeatureCache, build_model, order_sources, prepare_image

torch.set_num_threads(2)


def _pose(t, angle=0.0):
    T = np.eye(4)
    T[:3, :3] = geometry.rotation_matrix([0.0, 1.0, 0.0], angle)
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("lite", image_width=128, image_height=96)


@pytest.fixture(scope="module")
def frames():
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (120, 160, 3), dtype=np.uint8) for _ in range(5)]
    K = np.array([[140.0, 0, 80.0], [0, 141.0, 60.0], [0, 0, 1]])
    ref_T = _pose([0.0, 0.0, 0.0])
    src_T = [_pose([0.3, 0, 0]), _pose([0.05, 0, 0]), _pose([0.1, 0.02, 0], 0.05), _pose([-0.2, 0, 0.1])]
    return imgs, K, ref_T, src_T


@pytest.fixture(scope="module")
def base_pred(model, frames):
    imgs, K, ref_T, src_T = frames
    return model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T)


def test_order_sources_sorts_and_fills():
    ref = _pose([0, 0, 0])
    src = np.stack([_pose([0.3, 0, 0]), _pose([0.05, 0, 0]), _pose([0.1, 0, 0], 0.1)])
    # distances: 0.3, 0.05, sqrt(0.01 + R(0.1)^2) with R = sqrt(2 (1 - (1 + 2 cos 0.1)/3)) ~ 0.0816 -> 0.129
    assert order_sources(ref, src, 3) == [1, 2, 0]
    filled = order_sources(ref, src, 7)
    assert filled == [1, 1, 1, 2, 2, 0, 0]
    assert order_sources(ref, src[:1], 7) == [0] * 7
    with pytest.raises(ValueError, match="at least one source"):
        order_sources(ref, src[:0], 7)
    with pytest.raises(ValueError, match="got 3 source frames but the model takes 2"):
        order_sources(ref, src, 2)


def test_prepare_image_forms_agree():
    rng = np.random.default_rng(1)
    u8 = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    a = prepare_image(u8, (64, 48))
    b = prepare_image(torch.from_numpy(u8), (64, 48))
    c = prepare_image(torch.from_numpy(u8).permute(2, 0, 1).float() / 255.0, (64, 48))
    assert a.shape == (3, 48, 64) and torch.equal(a, b) and torch.allclose(a, c, atol=1e-6)
    assert a[0, 0, 0].item() == pytest.approx((u8[0, 0, 0] / 255.0 - 0.485) / 0.229, abs=1e-5)
    small = prepare_image(u8, (32, 24))
    assert small.shape == (3, 24, 32)
    with pytest.raises(ValueError, match="3 colour channels"):
        prepare_image(np.zeros((10, 10, 4), np.uint8), (32, 24))


def test_predict_matches_low_level_forward(model, frames, base_pred):
    imgs, K, ref_T, src_T = frames
    pred = base_pred
    assert pred.depth.shape == (48, 64) and pred.depth.dtype == torch.float32
    assert pred.argmax_depth.shape == (24, 32) and pred.mask.shape == (24, 32)
    # K of the output: 160x120 -> 64x48
    assert pred.K[0, 0].item() == pytest.approx(140.0 * 64 / 160) and pred.K[1, 2].item() == pytest.approx(
        60.0 * 48 / 120
    )
    assert pred.K_argmax[0, 2].item() == pytest.approx(80.0 * 32 / 160)
    # sources sorted by pose distance (0.05, 0.1+rot, 0.22, 0.3) and padded to 7
    assert pred.source_order == [1, 1, 2, 2, 3, 3, 0]
    order = [0] + [1 + i for i in pred.source_order]
    images = torch.stack([prepare_image(imgs[i], (128, 96)) for i in order])[None]
    Ks = torch.from_numpy(
        np.stack([geometry.scale_intrinsics(geometry.make_K(140.0, 141.0, 80.0, 60.0), (160, 120), (128, 96))] * 8)
    )[None].float()
    Ts = torch.from_numpy(np.stack([ref_T] + [src_T[i - 1] for i in order[1:]]))[None].float()
    with torch.inference_mode():
        out = model(images, Ks, Ts)
    assert torch.allclose(out["depth_s0"][0, 0], pred.depth, atol=1e-5, rtol=1e-5)
    assert torch.isfinite(pred.depth).all() and (pred.depth > 0).all()


def test_predict_batch_equals_single(model, frames):
    imgs, K, ref_T, src_T = frames
    one = model.predict(imgs[0], K, ref_T, imgs[1:3], [K, K], src_T[:2])
    two = model.predict(imgs[1], K, src_T[0], [imgs[0], imgs[3]], np.stack([K, K]), [ref_T, src_T[2]])
    batch = model.predict_batch(
        [imgs[0], imgs[1]],
        [K, K],
        [ref_T, src_T[0]],
        [imgs[1:3], [imgs[0], imgs[3]]],
        [[K, K], [K, K]],
        [src_T[:2], [ref_T, src_T[2]]],
    )
    assert batch.depth.shape == (2, 48, 64)
    assert torch.allclose(batch.depth[0], one.depth, atol=1e-5, rtol=1e-5)
    assert torch.allclose(batch.depth[1], two.depth, atol=1e-5, rtol=1e-5)
    assert batch.source_order[1] == two.source_order


def test_feature_cache_reuses_frames(model, frames, base_pred):
    imgs, K, ref_T, src_T = frames
    cache = MatchingFeatureCache(capacity=16)
    plain = base_pred
    cached = model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, feature_cache=cache, frame_ids=[0, 1, 2, 3, 4])
    assert len(cache) == 5  # 5 distinct frames encoded once (8 views with repeats)
    assert torch.allclose(plain.depth, cached.depth, atol=1e-5, rtol=1e-5)
    model.predict(imgs[2], K, src_T[1], [imgs[1]], [K], [src_T[0]], feature_cache=cache, frame_ids=[2, 1])
    assert len(cache) == 5  # both frames were cached
    feats = cache.get(2)
    assert feats.shape == (16, 24, 32)


def test_flip_average_is_geometric_mean_with_the_mirrored_tuple(model, frames):
    """flip_average = sqrt(depth · mirror(depth of the tuple mirrored by hand at the input resolution)),
    and the mirrored half of the batch carries the mirrored geometry."""
    imgs, _, ref_T, src_T = frames
    K = np.array([[140.0, 0, 70.0], [0, 141.0, 55.0], [0, 0, 1]])  # off-centre: the cx flip matters
    W = imgs[0].shape[1]
    seen = []
    forward = model.forward

    def spy(images, K_bv44, T_bv44, **kw):
        seen.append((images, K_bv44, T_bv44, kw["cam_T_world_bv44"]))
        return forward(images, K_bv44, T_bv44, **kw)

    model.forward = spy
    try:
        plain = model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T)
        mirrored = [np.ascontiguousarray(im[:, ::-1]) for im in imgs]
        fK = geometry.flip_K(K, W)
        flipped = model.predict(
            mirrored[0], fK, geometry.flip_pose(ref_T), mirrored[1:], [fK] * 4, [geometry.flip_pose(T) for T in src_T]
        )
        avg = model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, flip_average=True)
    finally:
        del model.forward
    (i1, K1, T1, C1), (i2, K2, T2, C2), (i3, K3, T3, C3) = seen
    assert i3.shape[0] == 2 and torch.equal(i3[:1], i1) and torch.equal(K3[:1], K1) and torch.equal(T3[:1], T1)
    # the mirrored half equals the tuple mirrored by hand before resizing (same images, K, poses)
    assert torch.allclose(i3[1:], i2, atol=1e-6)
    assert torch.allclose(K3[1:], K2, atol=1e-5) and K3[1, 0, 0, 2] != K3[0, 0, 0, 2]
    assert torch.allclose(T3[1:], T2, atol=1e-6) and torch.allclose(C3[1:], C2, atol=1e-5)
    assert flipped.source_order == plain.source_order  # mirroring keeps pose distances
    want = torch.sqrt(plain.depth * flipped.depth.flip(-1))
    assert avg.depth.shape == plain.depth.shape
    assert torch.allclose(avg.depth, want, rtol=1e-5, atol=1e-6)
    assert (avg.depth - plain.depth).abs().max() > 1e-3  # the mirrored pass really changes the result
    assert torch.equal(avg.argmax_depth, plain.argmax_depth) and torch.equal(avg.K, plain.K)
    cache = MatchingFeatureCache(capacity=32)
    cached = model.predict(
        imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, flip_average=True, feature_cache=cache, frame_ids=[0, 1, 2, 3, 4]
    )
    assert len(cache) == 10  # plain and mirrored features kept apart
    assert torch.allclose(cached.depth, avg.depth, rtol=1e-5, atol=1e-5)


def test_precision_options(model, frames, base_pred):
    imgs, K, ref_T, src_T = frames
    fp32 = base_pred
    bf16 = model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, precision="bf16")
    assert bf16.depth.dtype == torch.float32
    err = (torch.log(bf16.depth) - torch.log(fp32.depth)).abs()
    assert 0 < err.max().item() < 0.5  # bf16 differs from fp32, but only slightly
    with pytest.raises(ValueError, match="fp16 is only supported on CUDA"):
        model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, precision="fp16")
    with pytest.raises(ValueError, match="precision must be"):
        model.predict(imgs[0], K, ref_T, imgs[1:], [K] * 4, src_T, precision="int8")


def test_predict_input_errors(model, frames):
    imgs, K, ref_T, src_T = frames
    with pytest.raises(ValueError, match="at least one source"):
        model.predict(imgs[0], K, ref_T, [], np.zeros((0, 3, 3)), np.zeros((0, 4, 4)))
    with pytest.raises(ValueError, match="2 source images but 1 intrinsics"):
        model.predict(imgs[0], K, ref_T, imgs[1:3], [K], src_T[:1])
    bad = src_T[0].copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        model.predict(imgs[0], K, ref_T, imgs[1:2], [K], [bad])
