"""Config overrides, config round trip through checkpoints, CLI errors, ImageNet init of the lite prior."""

import json

import pytest
import torch

from simplerecon.cli import main
from simplerecon.training.config import ConfigError, TrainConfig, apply_overrides, config_from_dict


def test_overrides_and_roundtrip():
    cfg = apply_overrides(
        TrainConfig(),
        [
            "data.batch_size=4",
            "lr_steps=[700,800]",
            "lr=3e-4",
            "data.cache_dir=none",
            "model_overrides.num_planes=16",
            "image_prior_flip=false",
        ],
    )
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
    assert (c.lr, c.weight_decay, c.lr_steps, c.lr_gamma, c.max_steps, c.seed) == (
        1e-4,
        1e-4,
        [70000, 80000],
        0.1,
        110000,
        0,
    )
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


def test_config_values_are_type_checked_and_converted():
    cfg = apply_overrides(
        TrainConfig(),
        [
            "lr_steps=5000",
            "max_steps=1e5",
            "data.train_scans=scene0000_00",
            "lr=1",
            'loss_weights={"mv": 1}',
            "precision=16",
            "channels_last=0",
        ],
    ).validate()
    assert cfg.precision == 16 and cfg.channels_last is False
    assert cfg.lr_steps == [5000] and cfg.max_steps == 100000 and isinstance(cfg.max_steps, int)
    assert cfg.data.train_scans == ["scene0000_00"] and cfg.lr == 1.0 and cfg.loss_weights == {"mv": 1.0}
    bad = {
        "loss_weights=0.2": "loss_weights: expected dict",
        "data.batch_size=abc": "data.batch_size: expected int",
        "data.num_views=2.5": "data.num_views: expected int",
        "image_prior_flip=2": "image_prior_flip: expected bool",
        'lr_steps=[1,"x"]': r"lr_steps\[1\]: expected int",
        "val_interval=0": "val_interval must be >= 1",
        "data=5": "data: expected a section",
        "data.max_val_tuples=0": "max_val_tuples >= 1",
    }
    for override, msg in bad.items():
        with pytest.raises(ConfigError, match=msg):
            apply_overrides(TrainConfig(), [override]).validate()
    with pytest.raises(ConfigError, match=r"unknown config keys \['data.batchsize'\]"):
        config_from_dict({"data": {"batchsize": 3}})
    with pytest.raises(ConfigError, match="JSON object"):
        config_from_dict(["a"])


def test_cli_config_file_keeps_its_preset_unless_a_flag_overrides_it(tmp_path):
    import argparse

    from simplerecon.cli.train import add_parser, build_config

    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    cfg_file = tmp_path / "config.json"
    cfg_file.write_text(
        json.dumps({"preset": "hero", "data": {"train_root": str(tmp_path)}, "out_dir": str(tmp_path / "r")})
    )
    assert build_config(p.parse_args(["train", "--config", str(cfg_file)])).preset == "hero"
    assert (
        build_config(p.parse_args(["train", "--config", str(cfg_file), "--preset", "dot_product"])).preset
        == "dot_product"
    )
    assert build_config(p.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r")])).preset == "lite"


def test_cli_bad_checkpoint_and_devices_are_one_line_errors(tmp_path, capsys):
    junk = tmp_path / "junk.ckpt"
    junk.write_bytes(b"garbage\n" * 10)
    assert main(["train", "--export", str(junk), "--to", str(tmp_path / "m.safetensors")]) == 2
    err = capsys.readouterr().err
    assert f"{junk}: unreadable checkpoint" in err and "Traceback" not in err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--set", "lr_steps=[1,x]"]) == 2
    assert "lr_steps: expected list[int], got '[1,x]'" in capsys.readouterr().err
    assert main(["train", "--validate", str(junk)]) == 2
    assert "--validate needs --val-data" in capsys.readouterr().err


def test_shipped_data_configs_load_and_apply(tmp_path):
    import argparse

    from simplerecon.cli.train import add_parser, build_config
    from simplerecon.training.config import DataConfig, data_config_names, load_data_config

    assert {"scannet", "7scenes", "synthetic"} <= set(data_config_names())
    for name in data_config_names():
        DataConfig(**load_data_config(name))  # every shipped one holds only DataConfig fields
    assert load_data_config("scannet")["format"] == "scannet" and load_data_config("scannet")["batch_size"] == 16
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    args = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--data-config", "7scenes"]
    cfg = build_config(p.parse_args(args + ["--batch-size", "3"]))
    assert cfg.data.format == "7scenes" and cfg.data.batch_size == 3  # flags apply after the data config
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"_about": "x", "num_views": 4, "batchsize": 2}))
    with pytest.raises(ConfigError, match=r"unknown data config keys \['batchsize'\]"):
        load_data_config(mine)
    assert main(args[:-1] + ["nope"]) == 2
