"""simplerecon.core.native: kernels build once into the cache, and every failure means "use torch"."""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from simplerecon import native
from simplerecon.fusion import tsdf_torch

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


# -D macros each packaged kernel is built with (every combination is compiled by the warning test).
KERNEL_DEFINES = {"dot_volume.c": [{"NC": 16}, {"NC": 32}]}
# flag sets of the warning test: the optimised build of load_kernel, and a portable unoptimised one
WARNING_BUILDS = [["-O3", "-march=native", "-fno-math-errno"], ["-O0"]]


def test_kernel_sources_are_packaged_files():
    """The kernels live in simplerecon/core/kernels/*.c, shipped as package data, read by kernel_source."""
    files = native.kernel_files()
    assert {"dot_volume.c", "tsdf.c"} <= set(files)
    folder = Path(native.__file__).with_name("kernels")
    for f in files:
        assert native.kernel_source(f) == (folder / f).read_text()
    with pytest.raises(FileNotFoundError):
        native.kernel_source("../native.py")
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    data = pyproject.split("[tool.setuptools.package-data]", 1)[1].split("\n[", 1)[0]
    assert '"core/kernels/*.c"' in data  # shipped in wheels


@pytest.mark.parametrize("filename", native.kernel_files())
def test_kernels_compile_without_warnings(filename, tmp_path):
    """Every packaged kernel compiles with the system C compiler under -Wall -Wextra -Werror, with no
    diagnostic at all on stderr (optimised with -march=native as load_kernel builds it, and at -O0)."""
    cc = native.compiler()
    if not cc or shutil.which(cc[0]) is None:
        pytest.skip("no C compiler (set CC or install cc / gcc / clang)")
    src = Path(native.__file__).with_name("kernels") / filename
    for defines in KERNEL_DEFINES.get(filename, [{}]):
        for opt in WARNING_BUILDS:
            cmd = [*cc, *opt, "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror"]
            cmd += [f"-D{k}={v}" for k, v in defines.items()]
            res = subprocess.run(
                [*cmd, str(src), "-o", str(tmp_path / "k.so"), "-lm"], capture_output=True, text=True, timeout=120
            )
            if res.returncode != 0 and "-march=native" in opt and "march" in res.stderr:
                continue  # a compiler without -march=native (load_kernel then builds the portable flags)
            assert res.returncode == 0 and not res.stderr.strip(), f"{' '.join(cmd)} {src.name}:\n{res.stderr}"


def test_packaged_kernels_load(fresh):
    """Both kernels of the package build from their files (when a compiler is present) and are built once."""
    if not HAVE_CC:
        pytest.skip("no C compiler")
    vp, i, dbl = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    dot = native.load_kernel_file("dot_volume.c", "sr_dot_volume", [vp] * 5 + [i] * 6 + [dbl, vp], {"NC": 16})
    assert dot is not None
    assert tsdf_torch._update_kernel() is not None
    alloc = tsdf_torch._alloc_kernel()
    assert alloc is not None and alloc.restype is ctypes.c_int64
    assert tsdf_torch._alloc_kernel() is alloc  # (cached per process)
    assert len(list(fresh.glob("tsdf_*.so"))) == 1 and len(list(fresh.glob("dot_volume_*.so"))) == 1
    assert native.load_kernel_file("missing.c", "f", []) is None
