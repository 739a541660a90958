"""A model whose weights were created under ``torch.inference_mode`` still runs its fast path; CPU allocator tuning."""

import pytest
import torch

from simplerecon.model import build_model


def test_fast_matching_encoder_with_inference_tensors():
    torch.manual_seed(0)
    with torch.inference_mode():
        model = build_model("lite").eval()
        x = torch.randn(2, 3, 64, 96)
        fast = model.matching_features(x, batched=True)
        ref = model.matching_model.net(x)
    assert fast.shape == ref.shape and fast.shape[-2:] == (16, 24)
    assert torch.allclose(fast, ref, atol=1e-4)


def test_cpu_allocator_tuning_is_idempotent(monkeypatch):
    import sys

    from simplerecon.model import depth_model

    if not sys.platform.startswith("linux"):
        pytest.skip("glibc malloc tuning is Linux-only")
    monkeypatch.delenv("SIMPLERECON_NO_MALLOC_TUNING", raising=False)
    first = depth_model.tune_cpu_allocator()
    assert depth_model.tune_cpu_allocator() == first  # repeated calls: same answer, nothing re-applied
    monkeypatch.setattr(depth_model, "_ALLOCATOR_TUNED", False)
    monkeypatch.setenv("SIMPLERECON_NO_MALLOC_TUNING", "1")
    assert depth_model.tune_cpu_allocator() is False  # opt-out
    monkeypatch.setattr(depth_model, "_ALLOCATOR_TUNED", first)
