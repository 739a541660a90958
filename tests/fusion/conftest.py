"""Fixtures for the fusion tests (scene helpers live in ``fusion_scene``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from fusion_scene import make_scene

torch.set_num_threads(1)  # the test machine is shared; one thread avoids OpenMP oversubscription


@pytest.fixture(scope="session")
def room_scene():
    return make_scene()


@pytest.fixture(scope="session")
def sweep_scene():
    """8 frames over a 60 degree arc: every surface point is seen by several views."""
    return make_scene(8, arc=np.pi / 3)
