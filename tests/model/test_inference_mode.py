"""Inference without process-wide side effects: a model made under ``torch.inference_mode`` still runs its
fast path; ``predict`` leaves torch's threads and glibc's allocator alone; opt-in allocator tuning."""

import json
import subprocess
import sys
import textwrap

import pytest
import torch

from simplerecon.core import cache, runtime
from simplerecon.model import MatchingFeatureCache, build_model, depth_model


def test_fast_matching_encoder_with_inference_tensors():
    torch.manual_seed(0)
    with torch.inference_mode():
        model = build_model("lite").eval()
        x = torch.randn(2, 3, 64, 96)
        fast = model.matching_features(x, batched=True)
        ref = model.matching_model.net(x)
    assert fast.shape == ref.shape and fast.shape[-2:] == (16, 24)
    assert torch.allclose(fast, ref, atol=1e-4)


_PREDICT_SCRIPT = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import torch
    from simplerecon.core import runtime
    from simplerecon.model import build_model, depth_model

    torch.set_num_threads(int(sys.argv[1]))
    before = torch.get_num_threads()
    calls = []
    set_threads = torch.set_num_threads
    torch.set_num_threads = lambda n: (calls.append(n), set_threads(n))[1]
    tuning = []  # (any caller of the allocator tuning, under its old name too)
    for mod in (runtime, depth_model):
        mod.tune_cpu_allocator = lambda *a, _f=mod.tune_cpu_allocator, **k: (tuning.append(1), _f(*a, **k))[1]
    torch.manual_seed(0)
    model = build_model("lite", image_width=64, image_height=64)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
    K = np.array([[60.0, 0, 32.0], [0, 60.0, 24.0], [0, 0, 1]])
    poses = [np.eye(4) for _ in range(3)]
    for i, T in enumerate(poses):
        T[0, 3] = 0.1 * i
    pred = model.predict(imgs[0], K, poses[0], imgs[1:], [K, K], poses[1:])
    model.optimize_for_inference()
    print(json.dumps({"before": before, "after": torch.get_num_threads(), "set_calls": calls,
                      "allocator_tuned": runtime.allocator_tuned(), "tuning_calls": len(tuning), "shape": list(pred.depth.shape)}))
    """
)


@pytest.mark.parametrize("threads", [1, 2])
def test_predict_changes_no_process_settings(threads):
    """In a fresh process, ``predict`` (and ``optimize_for_inference``) on CPU neither tunes glibc's
    allocator nor sets torch's thread count (not even temporarily)."""
    res = subprocess.run(
        [sys.executable, "-c", _PREDICT_SCRIPT, str(threads)], capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["shape"] == [32, 32]
    assert out["before"] == out["after"] == threads
    assert out["set_calls"] == []
    assert out["allocator_tuned"] is False and out["tuning_calls"] == 0


def test_tune_cpu_allocator_lives_in_core_runtime():
    """``simplerecon.model.depth_model.tune_cpu_allocator`` is the core function (re-export)."""
    assert depth_model.tune_cpu_allocator is runtime.tune_cpu_allocator


def test_cpu_allocator_tuning_is_idempotent(monkeypatch):
    if not sys.platform.startswith("linux"):
        pytest.skip("glibc malloc tuning is Linux-only")
    monkeypatch.delenv("SIMPLERECON_NO_MALLOC_TUNING", raising=False)
    first = runtime.tune_cpu_allocator()
    assert runtime.tune_cpu_allocator() == first  # repeated calls: same answer, nothing re-applied
    assert runtime.allocator_tuned() == first
    monkeypatch.setattr(runtime, "_ALLOCATOR_TUNED", False)
    monkeypatch.setenv("SIMPLERECON_NO_MALLOC_TUNING", "1")
    assert runtime.tune_cpu_allocator() is False  # opt-out
    monkeypatch.setattr(runtime, "_ALLOCATOR_TUNED", first)


def test_matching_feature_cache_is_an_lru_cache():
    """MatchingFeatureCache keeps its API (get, put, len, in, capacity) on the package's one LRUCache."""
    c = MatchingFeatureCache(capacity=2)
    assert isinstance(c, cache.LRUCache) and c.capacity == 2 and len(c) == 0
    a, b, d = torch.zeros(1), torch.ones(1), torch.full((1,), 2.0)
    c.put("a", a)
    c.put("b", b)
    assert c.get("a") is a  # "a" is now the most recent
    c.put("d", d)  # evicts "b", the least recently used
    assert "b" not in c and "a" in c and "d" in c and len(c) == 2
    assert c.get("b") is None
    assert MatchingFeatureCache().capacity == 64
