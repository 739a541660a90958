"""Checkpoint formats: official Lightning ckpt (safe unpickling), state dicts, own safetensors format."""

from __future__ import annotations

import dataclasses
import os
import pickle
import sys
import types
from pathlib import Path

import pytest
import torch

from simplerecon import load_model
from simplerecon.model import CheckpointError, ModelConfig, build_model, save_model
from simplerecon.model.checkpoints import OfficialOptions, infer_config


@pytest.fixture(scope="module")
def lite():
    torch.manual_seed(0)
    return build_model("lite", image_width=128, image_height=96)


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert list(sa) == list(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def _write_official_ckpt(path, state_dict, model_name="lite_model"):
    """Write a checkpoint like the official strip_checkpoint.py output: its hyper_parameters pickle an
    ``options.Options`` dataclass; the ``options`` module exists only while writing."""
    mod = types.ModuleType("options")

    @dataclasses.dataclass
    class Options:
        name: str = model_name
        feature_volume_type: str = "mlp_feature_volume"
        image_width: int = 128
        image_height: int = 96
        min_matching_depth: float = 0.25
        max_matching_depth: float = 5.0
        lr_steps: list = dataclasses.field(default_factory=lambda: [70000, 80000])

    Options.__module__ = "options"
    Options.__qualname__ = "Options"
    mod.Options = Options
    sys.modules["options"] = mod
    try:
        torch.save({"state_dict": state_dict, "hparams_name": "opts", "hyper_parameters": {"opts": Options()}}, path)
    finally:
        del sys.modules["options"]


def test_official_lightning_checkpoint_loads_without_options_module(tmp_path, lite):
    p = tmp_path / "lite_model.ckpt"
    _write_official_ckpt(p, lite.state_dict())
    assert "options" not in sys.modules
    with pytest.raises(pickle.UnpicklingError):  # the plain weights-only loader refuses it
        torch.load(p, weights_only=True)
    model = load_model(p)
    _same_weights(model, lite)
    assert model.config.image_encoder == "efficientnet_lite0"
    assert (model.config.image_width, model.config.image_height) == (128, 96)
    assert not model.training
    assert "options" not in sys.modules  # nothing imported or executed


class _Evil:
    def __reduce__(self):
        return (os.getcwd, ())


def test_malicious_pickle_is_refused(tmp_path, lite):
    p = tmp_path / "evil.ckpt"
    torch.save({"state_dict": lite.state_dict(), "hyper_parameters": {"x": _Evil()}}, p)
    with pytest.raises(CheckpointError, match=r"evil\.ckpt.*refusing.*getcwd"):
        load_model(p)


def test_plain_and_wrapped_state_dicts(tmp_path, lite):
    sd = lite.state_dict()
    _same_weights(load_model(dict(sd)), lite)
    _same_weights(load_model({"state_dict": sd}), lite)
    _same_weights(load_model({"state_dict": {"model." + k: v for k, v in sd.items()}}), lite)  # Lightning wrapper
    p = tmp_path / "plain.pt"
    torch.save(sd, p)
    _same_weights(load_model(p), lite)


def test_own_format_roundtrip(tmp_path, lite):
    cfg = lite.config.replace(min_depth=0.3, max_depth=4.0)  # not inferable from keys: stored in metadata
    model = build_model(cfg)
    model.load_state_dict(lite.state_dict())
    f = save_model(model, tmp_path / "m.safetensors")
    assert f.is_file() and not list(tmp_path.glob("*.tmp"))
    back = load_model(f)
    assert back.config == cfg
    _same_weights(back, model)
    d = save_model(model, tmp_path / "folder")
    assert (tmp_path / "folder" / "config.json").is_file()
    assert load_model(tmp_path / "folder").config == cfg
    assert d.name == "model.safetensors"


def test_float16_file_loads_exact_constant_buffers_and_keeps_learned_ones(tmp_path, lite):
    """An all-float16 file (as older ``export --half`` wrote): the constant buffers come back exact
    (epsilon 1e-8, not 0; the float32 plane ramp), learned buffers (BatchNorm statistics) come from the file."""
    sd = {k: v.clone() for k, v in lite.state_dict().items()}
    bn = next(k for k in sd if k.endswith("running_mean"))
    sd[bn] = sd[bn] + 0.5  # a learned buffer that differs from a fresh model's
    half = {k: v.half() if v.is_floating_point() else v for k, v in sd.items()}
    f = save_model(lite, tmp_path / "x.safetensors")
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    with safe_open(str(f), "pt") as fh:
        meta = fh.metadata()
    save_file(half, str(f), metadata=meta)
    assert load_file(str(f))["cost_volume.projector.eps"].item() == 0.0  # what float16 storage does to 1e-8
    back = load_model(f).state_dict()
    ref = lite.state_dict()
    n_const = 0
    for k, v in back.items():
        if k.rsplit(".", 1)[-1] in ("pix_coords_13N", "linear_ramp_1d11", "eps", "filt"):
            assert torch.equal(v, ref[k]), k
            n_const += 1
    assert n_const >= 6
    assert back["cost_volume.projector.eps"].item() == pytest.approx(1e-8, rel=1e-6)
    assert torch.equal(back[bn], sd[bn].half().float())
    assert not torch.equal(back[bn], ref[bn])
    # The same when the model is loaded as a submodule (Lightning resume, checkpoint averaging).
    wrapper = torch.nn.Module()
    wrapper.model = build_model(lite.config)
    wrapper.load_state_dict({"model." + k: v.float() if v.is_floating_point() else v for k, v in half.items()})
    inner = wrapper.model.state_dict()
    assert inner["cost_volume.projector.eps"].item() == pytest.approx(1e-8, rel=1e-6)
    assert torch.equal(inner["cost_volume.linear_ramp_1d11"], ref["cost_volume.linear_ramp_1d11"])
    assert torch.equal(inner[bn], sd[bn].half().float())


def test_other_architecture_lists_missing_and_unexpected_keys(lite):
    sd = dict(lite.state_dict())
    sd.pop("cost_volume_net.convs.conv_0.1.conv1.weight")
    sd["decoder.extra.weight"] = torch.zeros(3)
    with pytest.raises(
        CheckpointError,
        match=r"1 missing keys \(cost_volume_net\.convs\.conv_0\.1\.conv1\.weight\).*"
        r"1 unexpected keys \(decoder\.extra\.weight\)",
    ):
        load_model(sd)
    with pytest.raises(CheckpointError, match="missing keys"):
        load_model({"fc.weight": torch.zeros(2, 2)})
    resnet_like = {"conv1.weight": torch.zeros(64, 3, 7, 7), "fc.bias": torch.zeros(10)}
    with pytest.raises(CheckpointError, match="unexpected keys"):
        load_model({"state_dict": resnet_like})


def test_bad_files_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_model(tmp_path / "missing.ckpt")
    bad = tmp_path / "garbage.ckpt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="garbage.ckpt"):
        load_model(bad)
    bad2 = tmp_path / "garbage.safetensors"
    bad2.write_bytes(b"\x00" * 16)
    with pytest.raises(CheckpointError, match="garbage.safetensors"):
        load_model(bad2)


def test_infer_config_from_keys(lite):
    cfg = infer_config(lite.state_dict())
    assert cfg.image_encoder == "efficientnet_lite0" and cfg.volume == "mlp"
    assert cfg.num_planes == 32 and cfg.num_views == 8 and cfg.mlp_hidden == (64, 64)
    assert cfg.cv_channels == (32, 64, 128, 192) and cfg.dec_channels == (32, 32, 64, 128)
    assert (cfg.image_width, cfg.image_height) == (128, 96)


def test_dot_product_preset_keys_and_inference():
    """The dot-product model has the hero key list minus the six MLP keys (official checkpoint layout)."""
    with torch.device("meta"):
        from simplerecon.model import DepthModel, get_preset

        hero = DepthModel(get_preset("hero"))
        dot = DepthModel(get_preset("dot_product"))
    hk, dk = list(hero.state_dict()), list(dot.state_dict())
    assert len(hk) == 1127 and len(dk) == 1121
    assert [k for k in hk if k not in dk] == [
        f"cost_volume.mlp.net.{i}.{p}" for i in (0, 2, 4) for p in ("weight", "bias")
    ]
    cfg = infer_config({k: torch.empty(v.shape, device="meta") for k, v in dot.state_dict().items()})
    assert cfg.volume == "dot_product" and cfg.name == "dot_product"


def test_model_config_validation():
    with pytest.raises(ValueError, match="multiples of 32"):
        ModelConfig(image_width=500)
    with pytest.raises(ValueError, match="volume"):
        ModelConfig(volume="cnn")
    with pytest.raises(ValueError, match="unknown ModelConfig fields"):
        ModelConfig.from_dict({"nope": 1})
    with pytest.raises(ValueError, match="unknown model preset"):
        build_model("resnet")
    assert OfficialOptions(a=1).a == 1


def test_model_config_differences_list_changed_fields_in_order_except_ignored():
    a = ModelConfig(name="lite", num_planes=32)
    b = a.replace(num_planes=37, max_depth=8.0, image_width=256)
    assert a.differences(b) == [("image_width", 512, 256), ("num_planes", 32, 37), ("max_depth", 5.0, 8.0)]
    assert b.differences(a, ignore={"image_width", "max_depth"}) == [("num_planes", 37, 32)]
    assert a.differences(a.replace()) == []


def test_saved_model_file_is_world_readable(tmp_path):
    """Shipped weights must be readable by other users (not mkstemp's 0600)."""
    import os
    import stat

    from simplerecon.model import build_model, save_model

    old = os.umask(0o022)
    try:
        p = save_model(build_model("lite"), tmp_path / "m.safetensors")
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644
    assert not [q for q in tmp_path.iterdir() if q.name != "m.safetensors"]


# ----------------------------------------------------------------------------- safe loading paths
@pytest.fixture(scope="module")
def official_ckpt(tmp_path_factory, lite) -> Path:
    """An official-layout ``hero_model.ckpt`` of ``lite``'s weights, written once for the tests that only read it."""
    p = tmp_path_factory.mktemp("official") / "hero_model.ckpt"
    _write_official_ckpt(p, lite.state_dict())
    return p


def test_official_checkpoint_is_read_by_torch_weights_only_loader(official_ckpt, lite, monkeypatch):
    """torch.load(weights_only=True) + safe_globals does the job; the restricted unpickler is not used."""
    from simplerecon.model import checkpoints

    p = official_ckpt

    def boom(path):
        raise AssertionError("restricted unpickler used although torch can read the file")

    monkeypatch.setattr(checkpoints, "_read_with_safe_unpickler", boom)
    ck = checkpoints.read_checkpoint(p)
    assert isinstance(ck["hyper_parameters"]["opts"], OfficialOptions)
    assert ck["hyper_parameters"]["opts"].image_width == 128
    _same_weights(load_model(p), lite)


def test_restricted_unpickler_fallback_without_safe_globals(tmp_path, official_ckpt, lite, monkeypatch):
    """Where torch has no safe_globals (torch < 2.5) the restricted unpickler reads official files and refuses
    everything else."""
    p = official_ckpt
    evil = tmp_path / "evil.ckpt"
    torch.save({"state_dict": lite.state_dict(), "hyper_parameters": {"x": _Evil()}}, evil)
    monkeypatch.delattr(torch.serialization, "safe_globals")
    _same_weights(load_model(p), lite)
    with pytest.raises(CheckpointError, match=r"evil\.ckpt.*refusing.*getcwd"):
        load_model(evil)


def test_malicious_object_inside_the_options_is_refused(tmp_path, lite):
    mod = types.ModuleType("options")

    @dataclasses.dataclass
    class Options:
        name: str = "hero_model"
        payload: object = None

    Options.__module__, Options.__qualname__ = "options", "Options"
    mod.Options = Options
    sys.modules["options"] = mod
    try:
        p = tmp_path / "sneaky.ckpt"
        torch.save({"state_dict": lite.state_dict(), "hyper_parameters": {"opts": Options(payload=_Evil())}}, p)
    finally:
        del sys.modules["options"]
    with pytest.raises(CheckpointError, match=r"sneaky\.ckpt.*refusing to load global '(posix|nt)\.getcwd'"):
        load_model(p)


# ----------------------------------------------------------------------------- DoubleTake's SimpleRecon
def _write_doubletake_ckpt(
    path, state_dict, *, kind="depth_model", volume="mlp_feature_volume", attribute_dict=False, extra=None
):
    """A checkpoint in the layout of DoubleTake's simplerecon_model.ckpt: Lightning 2 (``lightning`` package)
    hyper-parameters ``{"opts": doubletake.options.Options(...)}`` (a plain dict as Lightning 2 writes them,
    or its ``AttributeDict``), the SimpleRecon module names (``sr_depth_model.DepthModel``), and, unless
    stripped, Lightning 2 training state."""
    volume_type = volume
    pkg, opt_mod = types.ModuleType("doubletake"), types.ModuleType("doubletake.options")
    lmods = {n: types.ModuleType(n) for n in ("lightning", "lightning.fabric", "lightning.fabric.utilities")}
    data_mod = types.ModuleType("lightning.fabric.utilities.data")

    @dataclasses.dataclass
    class Options:
        name: str = "simplerecon_model"
        model_type: str = kind
        feature_volume_type: str = volume_type
        image_width: int = 128
        image_height: int = 96
        min_matching_depth: float = 0.25
        max_matching_depth: float = 5.0
        matching_num_depth_bins: int = 32
        model_num_views: int = 8

    class AttributeDict(dict):
        pass

    Options.__module__, Options.__qualname__ = "doubletake.options", "Options"
    AttributeDict.__module__, AttributeDict.__qualname__ = "lightning.fabric.utilities.data", "AttributeDict"
    opt_mod.Options, data_mod.AttributeDict, pkg.options = Options, AttributeDict, opt_mod
    new = {"doubletake": pkg, "doubletake.options": opt_mod, "lightning.fabric.utilities.data": data_mod, **lmods}
    saved = {k: sys.modules.get(k) for k in new}
    sys.modules.update(new)
    try:
        ck = {
            "state_dict": state_dict,
            "hparams_name": "kwargs",
            "hyper_parameters": AttributeDict(opts=Options()) if attribute_dict else {"opts": Options()},
            "epoch": 7,
            "global_step": 80000,
            "pytorch-lightning_version": "2.0.0",
            "optimizer_states": [{"state": {0: {"exp_avg": torch.zeros(3)}}, "param_groups": [{"lr": 1e-4}]}],
            "lr_schedulers": [{"last_epoch": 7, "base_lrs": [1e-4]}],
            **(extra or {}),
        }
        torch.save(ck, path)
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


@pytest.mark.parametrize("attribute_dict", [False, True], ids=["dict", "AttributeDict"])
def test_doubletake_simplerecon_checkpoint_loads_into_the_same_architecture(
    tmp_path, lite, attribute_dict, monkeypatch
):
    from simplerecon.model import checkpoints

    p = tmp_path / "simplerecon_model.ckpt"
    _write_doubletake_ckpt(p, lite.state_dict(), attribute_dict=attribute_dict)
    used = []
    real = checkpoints._read_with_safe_unpickler
    monkeypatch.setattr(checkpoints, "_read_with_safe_unpickler", lambda path: used.append(path) or real(path))
    assert "doubletake" not in sys.modules
    model = load_model(p)
    _same_weights(model, lite)
    assert (model.config.image_width, model.config.image_height) == (128, 96)
    assert "doubletake" not in sys.modules and "lightning.fabric.utilities.data" not in sys.modules
    # torch's weights-only loader reads the plain-dict layout; only a dict subclass needs the fallback
    assert bool(used) == attribute_dict


def test_doubletake_training_only_modules_are_dropped(tmp_path, lite):
    """DoubleTake's model adds ``color_aug`` (kornia ColorJiggle); should it carry state, it is not the network's."""
    sd = {**lite.state_dict(), "color_aug.transform._param_generator.brightness": torch.tensor([0.8, 1.2])}
    p = tmp_path / "simplerecon_model.ckpt"
    _write_doubletake_ckpt(p, sd)
    _same_weights(load_model(p), lite)


def test_doubletake_mesh_hint_model_is_refused_by_name(tmp_path, lite):
    p = tmp_path / "doubletake_model.ckpt"
    _write_doubletake_ckpt(p, lite.state_dict(), kind="cv_hint_depth_model", volume="mlp_mesh_hint_feature_volume")
    with pytest.raises(
        CheckpointError, match=r"doubletake_model\.ckpt.*cv_hint_depth_model.*mesh-hint.*simplerecon_model"
    ):
        load_model(p)


# ----------------------------------------------------------------------------- convert / describe
def test_convert_official_checkpoint_to_safetensors_records_the_source(tmp_path, lite):
    from safetensors import safe_open

    from simplerecon.core.download import sha256_file
    from simplerecon.model.checkpoints import convert_checkpoint, describe_checkpoint

    src = tmp_path / "hero_model.ckpt"
    _write_official_ckpt(src, lite.state_dict(), model_name="hero_model")
    out = convert_checkpoint(src, tmp_path / "out" / "hero.safetensors")
    with safe_open(str(out), "pt") as f:
        meta = f.metadata()
    assert meta["source_file"] == "hero_model.ckpt" and meta["source_sha256"] == sha256_file(src)
    assert "source_registry_name" not in meta  # neither a recorded hash nor a cached name: unknown
    assert meta["source_official_name"] == "hero_model"
    assert not [p for p in out.parent.iterdir() if p != out]  # atomic: no temp files
    back = load_model(out)
    _same_weights(back, lite)
    assert back.config == load_model(src).config
    info = describe_checkpoint(out)
    assert info["architecture"] == "lite" and info["image_size"] == "128x96"
    assert info["parameters"] == sum(p.numel() for p in lite.parameters())
    assert info["source_sha256"] == meta["source_sha256"] and info["format"] == "simplerecon-model-v1"
    ck_info = describe_checkpoint(src)
    assert ck_info["format"] == "torch checkpoint (Lightning)" and ck_info["official_name"] == "hero_model"
    with pytest.raises(CheckpointError, match="overwrite"):
        convert_checkpoint(out, out)
