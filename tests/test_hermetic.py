"""The tests' own environment: every cache the package or a library would put under ``$HOME`` goes to the
session's temporary folder (tests/conftest.py), so a test run leaves nothing in ``$HOME``."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from simplerecon.core.native import _cache_dir as kernel_cache_dir
from simplerecon.core.paths import user_cache_dir


def test_caches_resolve_under_the_session_temp_folder(session_home_caches: Path):
    root = session_home_caches
    assert root.parent == Path(tempfile.gettempdir()) and root.name.startswith("simplerecon-test-home-")
    assert not root.is_relative_to(Path.home())
    assert user_cache_dir() == root / "cache" / "simplerecon"
    assert user_cache_dir("weights") == root / "cache" / "simplerecon" / "weights"
    assert Path(kernel_cache_dir()) == root / "cache" / "simplerecon" / "kernels"
    for var, sub in {
        "XDG_CACHE_HOME": "cache",
        "XDG_CONFIG_HOME": "config",
        "MPLCONFIGDIR": "matplotlib",
        "TORCH_HOME": "torch",
        "HF_HOME": "huggingface",
    }.items():
        assert os.environ[var] == str(root / sub), var
    assert os.environ["OPENVINO_TELEMETRY_OPTOUT"] == "1"
    assert "SIMPLERECON_CACHE" not in os.environ and "SIMPLERECON_WEIGHTS_DIR" not in os.environ


def test_weights_exports_and_demo_caches_derive_from_the_package_cache(session_home_caches: Path):
    from simplerecon.model import registry, runtimes
    from simplerecon.pipeline.demo import cache_root

    cache = session_home_caches / "cache" / "simplerecon"
    assert registry.weights_dir() == cache / "weights"
    assert runtimes.export_cache_dir() == cache / "exported"
    assert cache_root() == cache  # the demo's scan cache honours XDG_CACHE_HOME too (it used ~/.cache before)
