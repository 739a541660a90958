"""A model whose weights were created under ``torch.inference_mode`` still runs its fast path."""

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
