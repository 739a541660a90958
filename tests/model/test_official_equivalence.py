"""The network reproduces the official SimpleRecon outputs (fixture: random weights, 8 views, 512x384).

One full hero forward (fast path, matching features precomputed as in streaming use) is compared
with the official outputs; the straightforward path is compared at the cost-volume level (its
per-plane loop is the expensive part), against the official cost volume too.
"""

from __future__ import annotations

import pytest
import torch
from fixture_weights import load_fixture, normalised_images, official_state_dict

from simplerecon import load_model

SCALES = (0, 1, 2, 3)


def same_plane(ours_bhw: torch.Tensor, official_bhw: torch.Tensor) -> float:
    """Fraction of pixels whose arg-max depth is the official plane.

    Compared to 1e-6 relative, not bit for bit: the plane depths exp(log 0.25 + log 20 * ramp) are a
    float32 exp, whose last bit depends on the CPU's vector exp kernel (one plane of the fixture is
    1 ulp apart on some machines); neighbouring planes are 4.9 % apart.
    """
    return torch.isclose(ours_bhw, official_bhw, rtol=1e-6, atol=0.0).float().mean().item()


@pytest.fixture(scope="module")
def fx():
    return load_fixture()


@pytest.fixture(scope="module")
def hero(fx):
    torch.set_num_threads(2)
    sd = official_state_dict(fx["weights"])
    model = load_model(sd)  # plain state dict: preset inferred from the keys
    return model, sd


@pytest.fixture(scope="module")
def inputs(fx):
    I = fx["inputs"]
    return normalised_images(I["images_u8"])[None], I["K_full"][None], I["world_T_cam"][None]


@pytest.fixture(scope="module")
def feats(hero, inputs):
    model, _ = hero
    with torch.inference_mode():
        return model.matching_features(inputs[0][0]).unsqueeze(0)  # [1, 8, 16, 96, 128]


@pytest.fixture(scope="module")
def fast_out(hero, inputs, feats):
    model, _ = hero
    with torch.inference_mode():
        return model(*inputs, matching_feats_bvchw=feats, fast=True)


def test_inferred_config_and_keys(hero, fx):
    model, sd = hero
    assert model.config.name == "hero"
    assert model.config.volume == "mlp"
    assert (model.config.image_width, model.config.image_height) == (512, 384)
    assert model.config.num_views == 8 and model.config.num_planes == 64
    assert list(model.state_dict()) == fx["weights"]["keys"]  # same keys, same order
    assert sum(p.numel() for p in model.parameters()) == 49_138_469
    for k in ("cost_volume_net.convs.conv_3.0.conv1.weight", "depth_decoder.convs.output_0.1.weight"):
        assert torch.equal(model.state_dict()[k], sd[k])


def test_matching_features_match_official(feats, fx, hero, inputs):
    assert (feats[0, 0] - fx["extras"]["matching_feats_ref"][0]).abs().max().item() < 1e-4
    model, _ = hero
    with torch.inference_mode():  # unbatched (official test.py) == batched
        one = model.matching_features(inputs[0][0, 1:3], batched=False)
    assert (one - feats[0, 1:3]).abs().max().item() < 1e-4


def test_fast_forward_matches_official_outputs(fast_out, fx):
    out, ref = fast_out, fx["outputs"]
    assert set(out) == {*(f"log_depth_s{i}" for i in SCALES), *(f"depth_s{i}" for i in SCALES), "argmax_depth", "mask"}
    for i in SCALES:
        ours, theirs = out[f"log_depth_s{i}"], ref[f"log_depth_pred_s{i}_b1hw"]
        assert ours.shape == theirs.shape == (1, 1, 192 >> i, 256 >> i)
        assert (ours - theirs).abs().max().item() <= 1e-4, f"log depth s{i}"
        assert torch.allclose(out[f"depth_s{i}"], torch.exp(ours))
    assert out["argmax_depth"].shape == (1, 96, 128)
    assert same_plane(out["argmax_depth"], ref["lowest_cost_bhw"]) >= 0.999
    assert out["mask"].dtype == torch.bool
    assert torch.equal(out["mask"], ref["overall_mask_bhw"])
    assert 0.05 < out["mask"].float().mean().item() < 1.0  # the mask is informative here


@pytest.fixture(scope="module")
def volumes(hero, inputs, feats):
    model, _ = hero
    _, K, T = inputs
    geo = model.prepare_geometry(K, T)
    args = (
        feats[:, 0],
        feats[:, 1:],
        geo["src_T_ref_bm44"],
        geo["ref_T_src_bm44"],
        geo["K_s1_bv44"][:, 1:],
        geo["ref_invK_s1_b44"],
    )
    with torch.inference_mode():
        return {fast: model.cost_volume(*args, return_mask=True, fast=fast) for fast in (False, True)}


@pytest.mark.parametrize("fast", [False, True], ids=["straightforward", "fast"])
def test_cost_volume_matches_official(volumes, fx, fast):
    cost, argmax_depth, mask = volumes[fast]
    assert cost.shape == (1, 64, 96, 128)
    sub = cost[:, :, 4::8, 4::8]
    official = fx["extras"]["cost_volume_sub8"]
    assert (sub - official).abs().max().item() <= 1e-4 * max(1.0, official.abs().max().item())
    assert same_plane(argmax_depth, fx["outputs"]["lowest_cost_bhw"]) >= 0.999
    assert torch.equal(mask, fx["outputs"]["overall_mask_bhw"])


def test_fast_cost_volume_matches_straightforward(volumes):
    (c0, a0, m0), (c1, a1, m1) = volumes[False], volumes[True]
    assert (c0 - c1).abs().max().item() <= 1e-4 * max(1.0, c0.abs().max().item())
    assert (a0 == a1).float().mean().item() >= 0.999
    assert torch.equal(m0, m1)


def test_world_frame_invariance(hero, inputs, feats, volumes):
    """Only relative poses matter: a rigid change of world frame leaves the cost volume unchanged;
    a wrong pose convention (cam_T_world passed as world_T_cam) changes it a lot."""
    from simplerecon.core.geometry import rotation_matrix

    model, _ = hero
    _, K, T = inputs
    G = torch.eye(4, dtype=torch.float64)
    G[:3, :3] = torch.from_numpy(rotation_matrix([0.3, -1.0, 0.5], 0.7))
    G[:3, 3] = torch.tensor([1.5, -2.0, 0.25])
    ref = volumes[True][0]
    for T2, same in (((G @ T.double()).float(), True), (torch.linalg.inv(T), False)):
        geo = model.prepare_geometry(K, T2)
        with torch.inference_mode():
            cost, _, _ = model.cost_volume(
                feats[:, 0],
                feats[:, 1:],
                geo["src_T_ref_bm44"],
                geo["ref_T_src_bm44"],
                geo["K_s1_bv44"][:, 1:],
                geo["ref_invK_s1_b44"],
                fast=True,
            )
        diff = (cost - ref).abs().max().item() / max(1.0, ref.abs().max().item())
        assert (diff <= 1e-4) if same else (diff > 1e-2), (same, diff)


def test_other_resolution_regenerates_buffers(hero, inputs):
    """A 512x384 checkpoint runs at 256x192: pix_coords buffers are regenerated."""
    _, sd = hero
    small = load_model(sd, image_size=(256, 192))
    assert small.cost_volume.backprojector.pix_coords_13N.shape == (1, 3, 64 * 48)
    assert small.mv_depth_loss.backproject.pix_coords_13N.shape == (1, 3, 128 * 96)
    assert small.cost_volume.backprojector.pix_coords_13N[0, :, 65].tolist() == [1.5, 1.5, 1.0]
    images, K, T = inputs
    img = torch.nn.functional.interpolate(images[0], size=(192, 256), mode="bilinear", align_corners=False)[None]
    K2 = K.clone()
    K2[..., :2, :] /= 2
    with torch.inference_mode():
        out = small(img, K2, T)
    assert out["log_depth_s0"].shape == (1, 1, 96, 128)
    assert out["argmax_depth"].shape == (1, 48, 64)
    assert torch.isfinite(out["depth_s0"]).all()
    key = "depth_decoder.convs.output_0.1.weight"
    assert torch.equal(small.state_dict()[key], sd[key])
