"""Config overrides, config round trip through checkpoints, CLI errors, ImageNet init of the lite prior."""

import json

import pytest
import torch

from simplerecon.cli import main
from simplerecon.training.config import ConfigError, TrainConfig, apply_overrides, config_from_dict


def test_overrides_and_roundtrip():
    cfg = apply_overrides(TrainConfig(), ["data.batch_size=4", "lr_steps=[700,800]", "lr=3e-4", "data.cache_dir=none",
                                          "model_overrides.num_planes=16", "image_prior_flip=false"])
    assert cfg.data.batch_size == 4 and cfg.lr_steps == [700, 800] and cfg.lr == 3e-4
    assert cfg.data.cache_dir is None and cfg.model_overrides == {"num_planes": 16} and cfg.image_prior_flip is False
    back = config_from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    with pytest.raises(ConfigError, match="unknown config key 'data.batchsize'"):
        apply_overrides(TrainConfig(), ["data.batchsize=3"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(TrainConfig(), ["lr"])
    with pytest.raises(ConfigError, match="lr_steps must be increasing"):
        apply_overrides(TrainConfig(), ["lr_steps=[5,2]"]).validate()


def test_official_defaults():
    c = TrainConfig()
    assert (c.lr, c.weight_decay, c.lr_steps, c.lr_gamma, c.max_steps, c.seed) == (1e-4, 1e-4, [70000, 80000], 0.1, 110000, 0)
    assert c.data.num_views == 8 and c.data.batch_size == 16 and c.data.flip_prob == 0.5 and c.data.color_jitter == 0.2
    assert c.loss_weights == {"grad": 1.0, "normals": 1.0, "mv": 0.2}


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r")]) == 2
    assert "--data is required" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    assert "training data folder not found" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--set", "bogus=1"]) == 2
    assert "unknown config key 'bogus'" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--image-size", "100x3"]) == 2
    assert "multiple of 32" in capsys.readouterr().err
    assert main(["train", "--export", str(tmp_path / "none.ckpt"), "--to", str(tmp_path / "m.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_lite_prior_imagenet_init_copies_every_backbone_tensor():
    import timm

    from simplerecon.training.init import init_from_lite0_imagenet, lite0_imagenet_state_dict

    enc = timm.create_model("efficientnet_lite0", pretrained=False, features_only=True)
    src = lite0_imagenet_state_dict()
    n = init_from_lite0_imagenet(enc)
    assert n == len(src) == len(enc.state_dict()) == 288
    dst = enc.state_dict()
    for (sk, sv), (dk, dv) in zip(src.items(), dst.items()):
        assert torch.equal(sv, dv), (sk, dk)
    # ImageNet statistics, not a fresh init: BN running variance differs from 1
    assert not torch.allclose(dst["bn1.running_var"], torch.ones_like(dst["bn1.running_var"]))
    # the wrong backbone is refused with a clear message
    from simplerecon.training.init import WeightsUnavailable

    with pytest.raises(WeightsUnavailable, match="do not match"):
        init_from_lite0_imagenet(timm.create_model("resnet18", pretrained=False, features_only=True))
