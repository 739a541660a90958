"""simplerecon.core.native: kernels build once into the cache, and every failure means "use torch"."""

from __future__ import annotations

import ctypes
import shutil

import numpy as np
import pytest
import torch

from simplerecon import native

SRC = r"""
void sr_axpy(const float *x, float *y, float a, int n) { for (int i = 0; i < n; ++i) y[i] += a * x[i]; }
"""
ARGS = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_float, ctypes.c_int]
HAVE_CC = bool(shutil.which("cc") or shutil.which("gcc") or shutil.which("clang"))


@pytest.fixture()
def fresh(monkeypatch, tmp_path):
    """An empty in-process cache and kernel folder."""
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setenv("SIMPLERECON_KERNEL_DIR", str(tmp_path / "kernels"))
    monkeypatch.delenv("SIMPLERECON_NO_CKERNEL", raising=False)
    return tmp_path / "kernels"


def test_builds_once_and_runs(fresh, monkeypatch):
    if not HAVE_CC:
        pytest.skip("no C compiler")
    fn = native.load_kernel("axpy", SRC, "sr_axpy", ARGS)
    assert fn is not None
    x, y = torch.arange(5, dtype=torch.float32), torch.ones(5)
    fn(x.data_ptr(), y.data_ptr(), 2.0, 5)
    assert torch.equal(y, 1 + 2 * torch.arange(5.0))
    libs = sorted(fresh.glob("axpy_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    # a new process (empty in-process cache) loads the cached library instead of compiling again
    monkeypatch.setattr(native, "_cache", {})
    monkeypatch.setenv("CC", "/nonexistent/cc")  # (a rebuild would fail)
    fn2 = native.load_kernel("axpy", SRC, "sr_axpy", ARGS)
    # CC is part of the cache key: another compiler means another library, which cannot be built
    assert fn2 is None
    monkeypatch.delenv("CC")
    monkeypatch.setattr(native, "_cache", {})
    assert native.load_kernel("axpy", SRC, "sr_axpy", ARGS) is not None
    assert libs[0].stat().st_mtime_ns == mtime and len(list(fresh.glob("axpy_*.so"))) == 1


@pytest.mark.parametrize("how", ["disabled", "broken-compiler", "bad-source"])
def test_unavailable_kernel_is_none_and_tsdf_falls_back(fresh, monkeypatch, how):
    """No kernel (disabled, a compiler that fails, source that does not compile): load_kernel gives
    None, and the TSDF volume fuses with its tensor ops, to the same values as with the kernels."""
    from simplerecon.fusion import tsdf_torch

    src = SRC
    if how == "disabled":
        monkeypatch.setenv("SIMPLERECON_NO_CKERNEL", "1")
    elif how == "broken-compiler":
        monkeypatch.setenv("CC", "false")
    else:
        src = SRC + "\nthis is not C;\n"
    assert native.load_kernel("axpy", src, "sr_axpy", ARGS) is None
    if how == "bad-source":
        return
    assert tsdf_torch._update_kernel() is None and tsdf_torch._alloc_kernel() is None
    H, W = 48, 64
    K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
    depth = torch.full((H, W), 1.5)
    depth[:, :20] = 2.0
    v = tsdf_torch.TorchTSDFVolume()
    assert v.integrate(depth, K, np.eye(4)) > 0
    monkeypatch.delenv("SIMPLERECON_NO_CKERNEL", raising=False)
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setattr(native, "_cache", {})
    if not HAVE_CC:
        return
    assert tsdf_torch._update_kernel() is not None
    w = tsdf_torch.TorchTSDFVolume()
    w.integrate(depth, K, np.eye(4))
    n = v.n_blocks
    assert n == w.n_blocks and torch.equal(v.tw[:n], w.tw[:n]) and (v.weight[:n] > 0).sum() > 1000
