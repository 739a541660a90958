"""Precision policy: which parts run in fp32 under bf16, the automatic choice and its record in the weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from simplerecon.model import build_model, load_model, save_model
from simplerecon.model import precision as prec
from simplerecon.model.precision import BF16_FP32_PARTS, META_BF16_CHECK, PrecisionChoice, choose_precision


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_model("lite", image_width=128, image_height=96).eval()


def _inputs(model, V: int = 8):
    g = torch.Generator().manual_seed(1)
    images = torch.randn(1, V, 3, 96, 128, generator=g)
    K = torch.tensor([[110.0, 0, 64.0, 0], [0, 110.0, 48.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]).expand(1, V, 4, 4)
    T = torch.eye(4).repeat(1, V, 1, 1)
    T[0, :, 0, 3] = torch.linspace(0, 0.35, V)
    return images, K.clone(), T


def _output_dtypes(model, parts: frozenset[str]) -> dict[str, torch.dtype]:
    """dtype of what each part returns under bf16 autocast with ``parts`` kept fp32."""
    seen: dict[str, torch.dtype] = {}
    mods = {
        "image_encoder": model.encoder,
        "cost_volume": model.cost_volume,
        "cv_encoder": model.cost_volume_net,
        "decoder_body": model.depth_decoder.convs["in_conv_04"][1],
        "head_s0": model.depth_decoder.convs["output_0"][1],
    }

    def hook(name):
        def f(_m, _i, out):
            t = out[0] if isinstance(out, (tuple, list)) else out
            seen[name] = t.dtype

        return f

    handles = [m.register_forward_hook(hook(n)) for n, m in mods.items()]
    try:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            out = model(*_inputs(model), fast=True, fp32_parts=parts)
    finally:
        for h in handles:
            h.remove()
    seen["log_depth_s0"] = out["log_depth_s0"].dtype
    return seen


def test_bf16_keeps_the_cost_volume_and_heads_in_fp32(model):
    mixed = _output_dtypes(model, BF16_FP32_PARTS)
    assert mixed["cost_volume"] == torch.float32 and mixed["head_s0"] == torch.float32
    assert mixed["decoder_body"] == torch.bfloat16 and mixed["cv_encoder"] == torch.bfloat16
    everything = _output_dtypes(model, frozenset())
    assert everything["head_s0"] == torch.bfloat16 and everything["decoder_body"] == torch.bfloat16
    assert all(v == torch.float32 for k, v in _output_dtypes(model, frozenset(prec.PARTS)).items() if k != "x")


def test_fp32_parts_change_nothing_without_autocast(model):
    x = _inputs(model)
    with torch.inference_mode():
        a = model(*x, fast=True)["log_depth_s0"]
        b = model(*x, fast=True, fp32_parts=frozenset())["log_depth_s0"]
    assert torch.equal(a, b)


def test_every_part_in_fp32_under_autocast_equals_fp32(model):
    x = _inputs(model)
    with torch.inference_mode():
        ref = model(*x, fast=True)["log_depth_s0"]
        with torch.autocast("cpu", dtype=torch.bfloat16):
            all32 = model(*x, fast=True, fp32_parts=frozenset(prec.PARTS))["log_depth_s0"]
            mixed = model(*x, fast=True, fp32_parts=BF16_FP32_PARTS)["log_depth_s0"]
    assert (all32 - ref).abs().max().item() < 1e-5
    assert (mixed - ref).abs().max().item() > 1e-4  # the other parts did run in bf16


def test_auto_picks_bf16_only_with_native_bf16_and_validated_weights(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(prec, "cpu_has_native_bf16", lambda: False)
    c = choose_precision("auto", cpu, bf16_validated=True)
    assert c.name == "fp32" and c.dtype is None and "no avx512_bf16" in c.reason
    monkeypatch.setattr(prec, "cpu_has_native_bf16", lambda: True)
    c = choose_precision("auto", cpu, bf16_validated=False)
    assert c.name == "fp32" and "not validated" in c.reason
    c = choose_precision("auto", cpu, bf16_validated=True)
    assert c.name == "bf16" and c.dtype == torch.bfloat16 and c.fp32_parts == BF16_FP32_PARTS
    assert choose_precision("fp32", cpu, True).dtype is None  # an explicit choice overrides auto
    assert choose_precision("bf16-all", cpu).fp32_parts == frozenset()
    assert choose_precision("auto", torch.device("cuda"), True).name == "fp32"
    with pytest.raises(ValueError, match="fp16 is only supported on CUDA"):
        choose_precision("fp16", cpu)
    with pytest.raises(ValueError, match="precision must be one of"):
        choose_precision("int8", cpu)


def _check(rise: float, parts=BF16_FP32_PARTS) -> dict[str, str]:
    rec = {"fp32_abs_rel": 0.0300, "bf16_abs_rel": 0.0300 * (1 + rise), "fp32_parts": sorted(parts)}
    return {META_BF16_CHECK: json.dumps(rec)}


def test_weights_record_of_the_bf16_check(model, tmp_path):
    assert prec.bf16_check_holds(_check(0.015))
    assert not prec.bf16_check_holds(_check(0.025))  # more than 2 % worse
    assert not prec.bf16_check_holds(_check(0.0, parts={"heads"}))  # measured with another policy
    assert not prec.bf16_check_holds({META_BF16_CHECK: "not json"}) and not prec.bf16_check_holds({})
    ok = load_model(save_model(model, tmp_path / "ok.safetensors", metadata=_check(0.01)))
    bad = load_model(save_model(model, tmp_path / "bad.safetensors", metadata=_check(0.05)))
    plain = load_model(save_model(model, tmp_path / "plain.safetensors"))
    assert ok.bf16_validated and not bad.bf16_validated and not plain.bf16_validated
    for m in (ok, bad, plain):  # same tensors whatever the record says
        for k, v in model.state_dict().items():
            assert torch.equal(m.state_dict()[k], v)


def test_predict_accepts_a_resolved_choice(model):
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(3)]
    K = np.array([[110.0, 0, 64.0], [0, 110.0, 48.0], [0, 0, 1]])
    T = [np.eye(4) for _ in range(3)]
    for i, t in enumerate(T):
        t[0, 3] = 0.1 * i

    def run(precision):
        return model.predict(imgs[0], K, T[0], imgs[1:], [K] * 2, T[1:], precision=precision).depth

    a = run("fp32")
    b = run(PrecisionChoice("fp32", None, frozenset(), ""))
    c = run("auto")  # fp32 for weights without a bf16 record
    d = run("bf16")
    assert (b - a).abs().max().item() < 1e-6 and (c - a).abs().max().item() < 1e-6
    assert (d - a).abs().max().item() > 1e-4


def test_precision_names_agree_with_the_torch_free_config():
    from simplerecon.pipeline.config import PRECISIONS, LiveConfig, ReconstructConfig

    assert PRECISIONS == prec.PRECISIONS
    assert ReconstructConfig().precision == LiveConfig().precision == "auto"
    with pytest.raises(ValueError, match="--precision must be one of"):
        ReconstructConfig(precision="int8").validate()
