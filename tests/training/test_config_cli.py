"""Config sections, overrides, flat configs of older versions, config round trip, CLI errors and defaults,
the missing training extra, ImageNet init of the lite prior."""

import argparse
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import timm
import torch

from simplerecon.cli import main
from simplerecon.cli.train import add_parser, build_config
from simplerecon.core.errors import ConfigError as CoreConfigError
from simplerecon.training.config import (
    LEGACY_KEYS,
    ConfigError,
    DataConfig,
    ModelSection,
    OptimConfig,
    TrainConfig,
    apply_overrides,
    config_from_dict,
    data_config_names,
    load_data_config,
)
from simplerecon.training.init import WeightsUnavailable, init_from_lite0_imagenet, lite0_imagenet_state_dict

SRC = Path(__file__).resolve().parents[2] / "src"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    return p


def _flat(cfg: TrainConfig) -> dict:
    """``cfg`` as an older version stored it: the model and optim settings at the top level."""
    d = cfg.to_dict()
    for section in ("model", "optim"):
        d.update(d.pop(section))
    return d


def test_overrides_and_roundtrip():
    cfg = apply_overrides(
        TrainConfig(),
        [
            "data.batch_size=4",
            "optim.lr_steps=[700,800]",
            "optim.lr=3e-4",
            "data.cache_dir=none",
            "model.model_overrides.num_planes=16",
            "model.image_prior_flip=false",
        ],
    )
    assert cfg.data.batch_size == 4 and cfg.optim.lr_steps == [700, 800] and cfg.optim.lr == 3e-4
    assert cfg.data.cache_dir is None and cfg.model.model_overrides == {"num_planes": 16}
    assert cfg.model.image_prior_flip is False
    d = json.loads(json.dumps(cfg.to_dict()))
    assert d["optim"]["lr"] == 3e-4 and d["model"]["model_overrides"] == {"num_planes": 16} and "lr" not in d
    back = config_from_dict(d)
    assert back == cfg
    with pytest.raises(ConfigError, match="unknown config key 'data.batchsize'"):
        apply_overrides(TrainConfig(), ["data.batchsize=3"])
    with pytest.raises(ConfigError, match="unknown config key 'optim.lrr'"):
        apply_overrides(TrainConfig(), ["optim.lrr=3"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides(TrainConfig(), ["lr"])
    with pytest.raises(ConfigError, match="lr_steps must be increasing"):
        apply_overrides(TrainConfig(), ["optim.lr_steps=[5,2]"]).validate()


def test_flat_keys_of_older_configs_map_to_their_sections():
    """Overrides, JSON configs and the configs stored in existing checkpoints used flat keys: they still work."""
    flat = apply_overrides(
        TrainConfig(),
        ["lr_steps=[700,800]", "lr=3e-4", "model_overrides.num_planes=16", "image_prior_flip=false", "preset=hero"],
    )
    nested = apply_overrides(
        TrainConfig(),
        [
            "optim.lr_steps=[700,800]",
            "optim.lr=3e-4",
            "model.model_overrides.num_planes=16",
            "model.image_prior_flip=false",
            "model.preset=hero",
        ],
    )
    assert flat == nested
    # a whole config as an older version saved it (config.json, hyper_parameters["config"] of a checkpoint)
    cfg = apply_overrides(TrainConfig(), ["optim.max_steps=5", "model.init_imagenet=false", "data.num_views=3"])
    old = _flat(cfg)
    assert "max_steps" in old and "model" not in old and "optim" not in old
    assert config_from_dict(json.loads(json.dumps(old))) == cfg
    # the mapping is the sections' fields, no more
    assert set(LEGACY_KEYS) == {f.name for s in (ModelSection, OptimConfig) for f in dataclasses.fields(s)}
    assert LEGACY_KEYS["lr"] == "optim" and LEGACY_KEYS["preset"] == "model"
    with pytest.raises(ConfigError, match="'lr' given twice: as lr and as optim.lr"):
        config_from_dict({"lr": 1e-3, "optim": {"lr": 1e-4}})
    with pytest.raises(ConfigError, match=r"unknown config keys \['bogus'\]"):
        config_from_dict({**old, "bogus": 1})
    with pytest.raises(ConfigError, match=r"unknown config keys \['optim.bogus'\]"):
        config_from_dict({"optim": {"bogus": 1}})
    with pytest.raises(ConfigError, match="optim: expected an object"):
        config_from_dict({"optim": 3})
    with pytest.raises(ConfigError, match="unknown config key 'bogus'"):
        apply_overrides(TrainConfig(), ["bogus=1"])


def test_official_defaults():
    c = TrainConfig()
    o = c.optim
    assert (o.lr, o.weight_decay, o.lr_steps, o.lr_gamma, o.max_steps, c.seed) == (
        1e-4,
        1e-4,
        [70000, 80000],
        0.1,
        110000,
        0,
    )
    assert c.data.num_views == 8 and c.data.batch_size == 16 and c.data.flip_prob == 0.5 and c.data.color_jitter == 0.2
    assert o.loss_weights == {"grad": 1.0, "normals": 1.0, "mv": 0.2}
    assert c.model == ModelSection() and c.model.preset == "lite" and c.model.init_imagenet and c.model.channels_last
    assert ConfigError is CoreConfigError  # re-exported from the one hierarchy


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r")]) == 2
    assert "--data or --self-supervised is required" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    assert "training data folder not found" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--set", "bogus=1"]) == 2
    assert "unknown config key 'bogus'" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--image-size", "100x3"]) == 2
    assert "multiple of 32" in capsys.readouterr().err
    assert main(["train", "--export", str(tmp_path / "none.ckpt"), "--to", str(tmp_path / "m.safetensors")]) == 2
    assert "checkpoint not found" in capsys.readouterr().err


def test_cli_defaults_are_the_configs(tmp_path):
    """Flags not given leave the dataclass defaults; the help texts show those defaults."""
    p = _parser()
    cfg = build_config(p.parse_args(["train", "--data", str(tmp_path), "--out", str(tmp_path / "r")]))
    want = TrainConfig(out_dir=str(tmp_path / "r"))
    want.data.train_root = str(tmp_path)
    assert cfg == want
    flags = [
        *("--steps", "7", "--lr", "0.5", "--lr-steps", "3,5", "--batch-size", "3", "--num-workers", "0"),
        *("--val-interval", "9", "--val-batches", "4", "--accelerator", "cpu", "--devices", "2"),
        *("--num-nodes", "2", "--strategy", "ddp", "--precision", "bf16-mixed", "--threads", "1", "--seed", "5"),
        *("--preset", "hero", "--planes", "16", "--max-depth", "8", "--image-size", "128x96", "--no-imagenet-init"),
        *("--init-weights", "w.safetensors", "--cache-dir", "c", "--val-data", str(tmp_path)),
    ]
    cfg = build_config(p.parse_args(["train", "--data", str(tmp_path), "--out", "o", *flags]))
    o, m, d = cfg.optim, cfg.model, cfg.data
    assert (o.max_steps, o.lr, o.lr_steps, d.batch_size, d.num_workers) == (7, 0.5, [3, 5], 3, 0)
    assert (cfg.val_interval, cfg.val_batches, cfg.accelerator, cfg.devices, cfg.num_nodes) == (9, 4, "cpu", 2, 2)
    assert (cfg.strategy, cfg.precision, cfg.threads, cfg.seed) == ("ddp", "bf16-mixed", 1, 5)
    assert (m.preset, m.model_overrides, m.init_imagenet, m.init_weights) == (
        "hero",
        {"num_planes": 16, "max_depth": 8.0},
        False,
        "w.safetensors",
    )
    assert (d.image_width, d.image_height, d.cache_dir, d.val_root) == (128, 96, "c", str(tmp_path))
    sub = add_parser(argparse.ArgumentParser().add_subparsers())
    helps = {a.dest: a.help for a in sub._actions}
    dflt = TrainConfig()
    assert (
        f"default {dflt.optim.max_steps}" in helps["steps"] and f"default {dflt.data.batch_size}" in helps["batch_size"]
    )
    assert f"{dflt.optim.lr:g}" in helps["lr"] and f"default {dflt.val_interval}" in helps["val_interval"]


def test_cli_module_has_no_default_of_its_own():
    """cli/train.py reads the defaults from the config: none of its numbers restates one (the examples of
    its docstring aside)."""
    text = (SRC / "simplerecon" / "cli" / "train.py").read_text().split('"""', 2)[2]
    for literal in ("110000", "1e-4", "70000", "80000", "default 16", "default 1000"):
        assert literal not in text, literal


def _run_without_lightning(code: str) -> subprocess.CompletedProcess:
    """Run ``code`` in a fresh interpreter where ``import pytorch_lightning`` fails as if it were not installed."""
    prelude = "import sys\nsys.modules['pytorch_lightning'] = None  # as if the train extra were not installed\n"
    env = {**os.environ, "PYTHONPATH": str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run([sys.executable, "-c", prelude + code], capture_output=True, text=True, timeout=300, env=env)


def test_train_without_the_training_extra_says_what_to_install(tmp_path):
    code = (
        "from simplerecon.cli import main\n"
        f"sys.exit(main(['train', '--data', {str(tmp_path)!r}, '--out', {str(tmp_path / 'r')!r}]))\n"
    )
    r = _run_without_lightning(code)
    assert r.returncode == 2, r.stderr
    err = r.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert "pytorch_lightning is not installed" in err and "pip install 'simplerecon[train]'" in err
    # --help needs neither the extra nor torch
    r = _run_without_lightning(
        "import simplerecon.cli.train, simplerecon.training.config\n"
        "assert 'torch' not in sys.modules, 'torch imported'\n"
        "from simplerecon.cli import main\n"
        "main(['train', '--help'])\n"
    )
    assert r.returncode == 0 and "--data-config" in r.stdout, r.stderr


def test_lite_prior_imagenet_init_copies_every_backbone_tensor():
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
    assert cfg.precision == 16 and cfg.model.channels_last is False
    o = cfg.optim
    assert o.lr_steps == [5000] and o.max_steps == 100000 and isinstance(o.max_steps, int)
    assert cfg.data.train_scans == ["scene0000_00"] and o.lr == 1.0 and o.loss_weights == {"mv": 1.0}
    bad = {
        "loss_weights=0.2": "optim.loss_weights: expected dict",
        "data.batch_size=abc": "data.batch_size: expected int",
        "data.num_views=2.5": "data.num_views: expected int",
        "image_prior_flip=2": "model.image_prior_flip: expected bool",
        'lr_steps=[1,"x"]': r"optim.lr_steps\[1\]: expected int",
        "val_interval=0": "val_interval must be >= 1",
        "data=5": "data: expected a section",
        "optim=5": "optim: expected a section",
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
    p = _parser()
    flat = {"preset": "hero", "data": {"train_root": str(tmp_path)}, "out_dir": str(tmp_path / "r")}  # older layout
    nested = {"model": {"preset": "hero"}, "data": {"train_root": str(tmp_path)}, "out_dir": str(tmp_path / "r")}
    for i, content in enumerate((flat, nested)):
        cfg_file = tmp_path / f"config{i}.json"
        cfg_file.write_text(json.dumps(content))
        assert build_config(p.parse_args(["train", "--config", str(cfg_file)])).model.preset == "hero"
        args = ["train", "--config", str(cfg_file), "--preset", "dot_product"]
        assert build_config(p.parse_args(args)).model.preset == "dot_product"
    args = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "r")]
    assert build_config(p.parse_args(args)).model.preset == "lite"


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
    assert {"scannet", "7scenes", "synthetic"} <= set(data_config_names())
    for name in data_config_names():
        DataConfig(**load_data_config(name))  # every shipped one holds only DataConfig fields
    assert load_data_config("scannet")["format"] == "scannet" and load_data_config("scannet")["batch_size"] == 16
    p = _parser()
    args = ["train", "--data", str(tmp_path), "--out", str(tmp_path / "r"), "--data-config", "7scenes"]
    cfg = build_config(p.parse_args(args + ["--batch-size", "3"]))
    assert cfg.data.format == "7scenes" and cfg.data.batch_size == 3  # flags apply after the data config
    mine = tmp_path / "mine.json"
    mine.write_text(json.dumps({"_about": "x", "num_views": 4, "batchsize": 2}))
    with pytest.raises(ConfigError, match=r"unknown data config keys \['batchsize'\]"):
        load_data_config(mine)
    assert main(args[:-1] + ["nope"]) == 2
