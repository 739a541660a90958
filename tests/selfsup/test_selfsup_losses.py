"""The self-supervised losses on a rendered room: exact depth and poses give a near-zero photometric error,
a wrong depth scale a larger one; brightness changes, static cameras and consistency behave as documented."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from simplerecon.core.geometry import invert_pose
from simplerecon.selfsup.losses import (
    consistency_loss,
    identity_error,
    match_brightness,
    photometric_loss,
    smoothness_loss,
)
from simplerecon.viz.render import look_at, render_mesh

W, H = 128, 96


def _textured_room():
    """A 4 x 3 x 2.5 m box seen from inside, finely subdivided with random vertex colours (texture)."""
    rng = np.random.default_rng(3)
    room = trimesh.creation.box((4.0, 3.0, 2.5)).subdivide_to_size(0.05)
    V = np.asarray(room.vertices) + [0.0, 0.0, 1.25]
    F = np.asarray(room.faces)[:, ::-1]
    C = rng.integers(0, 256, size=(len(V), 3), dtype=np.uint8)
    return V, F, C


@pytest.fixture(scope="module")
def views():
    """A reference and three sources 8-15 cm apart: images [N, 3, H, W] in [0, 1], depth, K 4x4, poses."""
    V, F, C = _textured_room()
    K = np.array([[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]])
    imgs, deps, poses = [], [], []
    for dx, dy in [(0.0, 0.0), (0.12, 0.0), (-0.1, 0.04), (0.05, -0.08)]:
        eye = np.array([0.2 + dx, 0.1 + dy, 1.3])
        T = look_at(eye, eye + np.array([1.0, 0.3, -0.1]))
        c, d = render_mesh(V, F, K, T, (W, H), vertex_colors_n3=C, return_depth=True)
        imgs.append(torch.from_numpy(c).permute(2, 0, 1).float() / 255)
        deps.append(torch.from_numpy(d).float()[None])
        poses.append(T)
    K44 = np.eye(4)
    K44[:3, :3] = K
    return torch.stack(imgs), torch.stack(deps), torch.from_numpy(K44).float(), np.stack(poses)


def _loss(views, depth_scale=1.0, gain=1.0, offset=0.0, brightness=True, automask=False):
    imgs, deps, K, poses = views
    ref, srcs = imgs[:1], imgs[1:][None] * gain + offset
    src_T_ref = torch.from_numpy(np.stack([invert_pose(p) @ poses[0] for p in poses[1:]])).float()[None]
    Ks = K.expand(1, 3, 4, 4)
    loss, parts = photometric_loss(
        ref, srcs, deps[:1] * depth_scale, K[None], Ks, src_T_ref, automask=automask, brightness=brightness
    )
    return float(loss), parts


def test_photometric_loss_is_near_zero_at_the_true_depth_and_grows_with_a_wrong_scale(views):
    true, parts = _loss(views)
    assert np.isfinite(true) and true < 0.03
    assert float(parts["masked_fraction"]) < 0.05  # nearly every pixel is seen by a source
    wrong = {s: _loss(views, depth_scale=s)[0] for s in (0.7, 0.85, 1.2, 1.5)}
    assert all(v > 2 * true for v in wrong.values()), (true, wrong)
    assert wrong[0.7] > wrong[0.85] and wrong[1.5] > wrong[1.2]  # farther from the truth, larger


def test_brightness_fit_absorbs_an_exposure_change(views):
    plain = _loss(views)[0]
    fitted = _loss(views, gain=0.7, offset=0.08)[0]
    unfitted = _loss(views, gain=0.7, offset=0.08, brightness=False)[0]
    assert fitted < plain + 0.01
    assert unfitted > fitted + 0.03


def test_match_brightness_recovers_gain_and_offset():
    rng = torch.Generator().manual_seed(0)
    target = torch.rand(2, 3, 20, 30, generator=rng)
    warped = (target - 0.05) / 1.3
    valid = torch.ones(2, 1, 20, 30, dtype=torch.bool)
    torch.testing.assert_close(match_brightness(warped, target, valid), target, atol=1e-5, rtol=0)


def test_automask_drops_pixels_that_match_better_unwarped(views):
    imgs, deps, K, poses = views
    ref = imgs[:1]
    # the images did not change although the poses say the camera moved (a frozen frame, an object moving
    # with the camera): every pixel matches better unwarped, so auto-masking keeps (almost) none of them
    same = ref[None].expand(1, 3, 3, H, W)
    src_T_ref = torch.from_numpy(np.stack([invert_pose(p) @ poses[0] for p in poses[1:]])).float()[None]
    _, parts = photometric_loss(ref, same, deps[:1], K[None], K.expand(1, 3, 4, 4), src_T_ref, automask=True)
    assert float(parts["masked_fraction"]) > 0.95
    assert float(identity_error(ref, same).max()) < 1e-6
    # with the real sources the mask keeps most pixels
    assert float(_loss(views, automask=True)[1]["masked_fraction"]) < 0.3


def test_consistency_is_zero_for_true_depths_and_positive_for_a_scaled_one(views):
    _, deps, K, poses = views
    b_T_a = torch.from_numpy(invert_pose(poses[1]) @ poses[0]).float()[None]
    exact = float(consistency_loss(deps[:1], deps[1:2], K[None], K[None], b_T_a))
    scaled = float(consistency_loss(deps[:1] * 1.1, deps[1:2], K[None], K[None], b_T_a))
    assert exact < 5e-3
    assert scaled == pytest.approx(np.log(1.1), rel=0.15)


def test_smoothness_is_scale_free_and_zero_for_a_flat_depth(views):
    imgs, deps, _, _ = views
    assert float(smoothness_loss(torch.full_like(deps[:1], 2.0), imgs[:1])) == 0.0
    s1 = float(smoothness_loss(deps[:1], imgs[:1]))
    s3 = float(smoothness_loss(3 * deps[:1], imgs[:1]))
    assert s1 > 0 and s3 == pytest.approx(s1, rel=1e-4)


def test_gradients_reach_the_depth(views):
    imgs, deps, K, poses = views
    depth = (deps[:1] * 1.2).requires_grad_(True)
    src_T_ref = torch.from_numpy(np.stack([invert_pose(p) @ poses[0] for p in poses[1:]])).float()[None]
    loss, _ = photometric_loss(imgs[:1], imgs[1:][None], depth, K[None], K.expand(1, 3, 4, 4), src_T_ref)
    loss.backward()
    assert depth.grad is not None and torch.isfinite(depth.grad).all() and float(depth.grad.abs().sum()) > 0


def test_default_step_count_follows_the_scan_length():
    from simplerecon.selfsup.config import AdaptConfig

    cfg = AdaptConfig()  # steps=None: a fixed number of passes over the keyframes
    short, long = cfg.steps_for(8), cfg.steps_for(400)
    assert short == cfg.min_steps
    assert long == round(cfg.epochs * 400 / cfg.batch) and long > 10 * short
    assert AdaptConfig(steps=7).steps_for(400) == 7 and not AdaptConfig(steps=0).enabled
