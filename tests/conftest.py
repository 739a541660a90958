"""Shared fixtures: small synthetic scans in the ScanNet exported layout (generated once per session).

The tests leave nothing in ``$HOME``: before any library is imported, every cache and config folder
the libraries derive from it (and the package's own cache) is pointed into one temporary folder of the
session, :data:`SESSION_HOME_CACHES`, removed when the session ends. Temporary folders of passing tests
are removed as soon as each test ends (``tmp_path_retention_policy`` in pyproject.toml).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest  # (already loaded: it is running this file; the environment below is for what tests import)

# Before torch loads: busy-waiting OpenMP threads make torch 10-30x slower on a shared 2-core CI machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

#: The session's stand-in for the caches under ``$HOME`` (also inherited by the subprocesses tests start).
SESSION_HOME_CACHES = Path(tempfile.mkdtemp(prefix="simplerecon-test-home-"))

# Set, not setdefault: a developer's own cache must neither be filled nor read by the tests.
for _var, _sub in {
    "XDG_CACHE_HOME": "cache",  # the package cache (user_cache_dir: weights, exports, kernels, demo), Mesa shaders
    "XDG_CONFIG_HOME": "config",
    "XDG_DATA_HOME": "data",
    "MPLCONFIGDIR": "matplotlib",
    "TORCH_HOME": "torch",  # torch.hub / timm downloads
    "HF_HOME": "huggingface",
    "TRITON_CACHE_DIR": "triton",  # torch.compile kernels on CUDA (~/.triton otherwise)
    "TORCHINDUCTOR_CACHE_DIR": "torchinductor",  # (<tmp>/torchinductor_<user> otherwise, kept across sessions)
}.items():
    os.environ[_var] = str(SESSION_HOME_CACHES / _sub)
# The package's overrides of single caches would bypass XDG_CACHE_HOME: every cache derives from it.
for _var in ("SIMPLERECON_CACHE", "SIMPLERECON_WEIGHTS_DIR", "SIMPLERECON_EXPORT_DIR", "SIMPLERECON_KERNEL_DIR"):
    os.environ.pop(_var, None)
# OpenVINO's telemetry writes ~/intel/openvino_telemetry unless opted out (openvino_telemetry.main.Telemetry).
os.environ["OPENVINO_TELEMETRY_OPTOUT"] = "1"


def pytest_unconfigure(config: pytest.Config) -> None:
    """Remove the session's cache folder (compiled kernels and exports are rebuilt next session: seconds)."""
    shutil.rmtree(SESSION_HOME_CACHES, ignore_errors=True)


@pytest.fixture(scope="session")
def session_home_caches() -> Path:
    """The folder standing in for the caches under ``$HOME`` this session (see the module docstring)."""
    return SESSION_HOME_CACHES


@pytest.fixture(scope="session")
def synthetic_scan_dir(tmp_path_factory) -> Path:
    """Folder of one synthetic scan (seed 0, 30 frames, 160x120, ScanNet layout with GT mesh).

    Load it with ``simplerecon.load_scan(synthetic_scan_dir)``. Poses: camera -> world, metres.
    """
    from simplerecon.data.synthetic import generate_scan

    return generate_scan(tmp_path_factory.mktemp("synth"), seed=0, n_frames=30, width=160, height=120)


@pytest.fixture(scope="session")
def synthetic_scan_dir_large(tmp_path_factory) -> Path:
    """A longer, larger synthetic scan (seed 1, 80 frames, 320x240); slower, use sparingly."""
    from simplerecon.data.synthetic import generate_scan

    return generate_scan(tmp_path_factory.mktemp("synth_large"), seed=1, n_frames=80, width=320, height=240)


# An atomic write (simplerecon.core.io.atomic_path, as AtomicCheckpointIO and save_config use) that
# stops half-way, for a test to kill or keep alive.
_SLOW_WRITER = """
import sys, time
from simplerecon.core.io import atomic_path
with atomic_path(sys.argv[1]) as tmp, open(tmp, "wb") as f:
    f.write(b"half a file")
    f.flush()
    print(tmp, flush=True)
    time.sleep(600)
"""


def _start_writer(target: Path) -> tuple[subprocess.Popen, Path]:
    p = subprocess.Popen([sys.executable, "-c", _SLOW_WRITER, str(target)], stdout=subprocess.PIPE, text=True)
    tmp = Path(p.stdout.readline().strip())
    assert tmp.parent == target.parent and tmp.is_file(), tmp
    return p, tmp


def _stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGKILL)
    p.wait()
    p.stdout.close()


@pytest.fixture
def killed_writer():
    """``make(target)``: the temporary file of a real process SIGKILLed while writing ``target``."""

    def make(target: Path) -> Path:
        p, tmp = _start_writer(target)
        _stop(p)
        assert tmp.is_file()
        return tmp

    return make


@pytest.fixture
def live_writer():
    """``with make(target) as tmp``: a real process writing ``target`` meanwhile; ``tmp`` its temporary file."""

    @contextlib.contextmanager
    def make(target: Path):
        p, tmp = _start_writer(target)
        try:
            yield tmp
        finally:
            _stop(p)

    return make
