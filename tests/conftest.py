"""Shared fixtures: small synthetic scans in the ScanNet exported layout (generated once per session)."""

from __future__ import annotations

import os

# Before torch loads: busy-waiting OpenMP threads make torch 10-30x slower on a shared 2-core CI machine.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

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
