"""Shared fixtures: small synthetic scans in the ScanNet exported layout (generated once per session)."""

from __future__ import annotations

import os

# Before torch loads: busy-waiting OpenMP threads make torch 10-30x slower on a shared 2-core CI machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import contextlib
import signal
import subprocess
import sys
from pathlib import Path

import pytest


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
