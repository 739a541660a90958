import pytest
from eval_scene import grid_plane


@pytest.fixture
def plane():
    return grid_plane()
