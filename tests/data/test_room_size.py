"""Room size of the synthetic generator: standard rooms and ``--rooms large`` open-plan spaces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from simplerecon.cli import main
from simplerecon.core.errors import UserError
from simplerecon.data.synthetic import SynthConfig
from simplerecon.data.synthetic.room import ROOM_SIZES, make_room
from simplerecon.data.synthetic.trajectory import free_space, make_trajectory

SEEDS = range(6)


@pytest.mark.parametrize("size", ROOM_SIZES)
def test_room_sizes_span_their_ranges_and_the_mesh_fills_them(size):
    lo, hi, diag, (h0, h1) = {"standard": (3.0, 8.0, 9.5, (2.4, 3.0)), "large": (5.0, 12.0, 14.0, (2.6, 3.6))}[size]
    rooms = [make_room(s, 16, size) for s in SEEDS]
    for r in rooms:
        W, D, H = r.size
        assert lo <= W <= hi and lo <= D <= hi and math.hypot(W, D) < diag and h0 <= H <= h1
        bounds = r.gt_trimesh().bounds
        # the mesh spans the room (walls, door reveals and windows reach a little outside it)
        assert (bounds[0] <= 0.01).all() and (bounds[1] >= np.array(r.size) - 0.01).all()
        assert (bounds[1] - bounds[0] <= np.array(r.size) + 0.5).all()
    if size == "large":  # bigger floors: the diagonal and the furniture grow with the area
        std = [make_room(s, 16) for s in SEEDS]
        assert min(math.hypot(*r.size[:2]) for r in rooms) > 7.0
        assert np.mean([len(r.obstacles) for r in rooms]) > np.mean([len(r.obstacles) for r in std])


def test_a_camera_walks_through_a_large_room_inside_its_walls():
    room = make_room(3, 16, "large")
    poses = make_trajectory(room, 120, np.random.default_rng(3))
    W, D, H = room.size
    xy = poses[:, :2, 3]
    assert (xy > 0.3).all() and (xy[:, 0] < W - 0.3).all() and (xy[:, 1] < D - 0.3).all()
    assert free_space(room, 0.0).clearance_at(xy).min() > 0.25
    step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert step.max() < 0.04


def test_room_size_is_in_the_stamp_only_when_not_standard_and_bad_sizes_are_refused(tmp_path, capsys):
    assert "rooms" not in SynthConfig(0, 4).stamp()
    assert SynthConfig(0, 4, rooms="large").stamp()["rooms"] == "large"
    with pytest.raises(UserError, match="room size 'huge'"):
        SynthConfig(0, 4, rooms="huge").validate()
    with pytest.raises(UserError, match="room size 'huge'"):
        make_room(0, 16, "huge")
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "x"), "--rooms", "huge"])
    assert "invalid choice: 'huge'" in capsys.readouterr().err
