"""Camera motion of the synthetic generator: the default walk and the per-scene ``varied`` paths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from simplerecon.core.errors import UserError
from simplerecon.core.geometry import relative_pose
from simplerecon.data.synthetic import SynthConfig, generate_scan
from simplerecon.data.synthetic.room import make_room
from simplerecon.data.synthetic.trajectory import (
    CameraPath,
    _camera_centres,
    _look_targets,
    camera_path,
    free_space,
    make_trajectory,
)


def _stats(room, poses):
    rel = relative_pose(poses[:-1], poses[1:])
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    ang = np.degrees(np.arccos(np.clip((np.trace(rel[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    pitch = np.degrees(np.arcsin(poses[:, 2, 2]))  # camera z axis (forward) against world up
    clear = free_space(room, 0.0).clearance_at(poses[:, :2, 3])
    return step, ang, pitch, clear


def test_walk_is_the_default_path_and_varied_draws_per_scene():
    assert camera_path("walk", 5) == CameraPath()
    paths = [camera_path("varied", s) for s in range(30)]
    assert paths[3] == camera_path("varied", 3)  # a function of the seed
    heights = np.array([p.height_m for p in paths])
    assert heights[:, 0].min() < 0.8 and heights[:, 1].max() > 1.6  # spans crouching to eye height
    assert all(0.2 <= p.clearance <= 0.35 and 0.1 <= p.near_share <= 0.4 for p in paths)
    with pytest.raises(ValueError, match="camera path"):
        camera_path("orbit", 0)


@pytest.mark.parametrize("seed", [0, 3, 8])
def test_varied_paths_reach_closer_lower_and_steeper_within_the_motion_limits(seed):
    room = make_room(seed)
    path = camera_path("varied", seed)
    walk = make_trajectory(room, 240, np.random.default_rng(seed))
    varied = make_trajectory(room, 240, np.random.default_rng(seed), path)
    step, ang, pitch, clear = _stats(room, varied)
    # still a smooth hand-held sequence the keyframe and tuple logic can use
    assert step.max() < path.step_range[1] + 0.01 and np.median(step) >= 0.004
    assert ang.max() < 4.0 and np.abs(pitch).max() <= path.max_pitch_deg + 1.0
    assert clear.min() > 0.8 * path.clearance - 0.01  # never inside an object
    z = varied[:, 2, 3]
    assert z.min() > path.height_m[0] - 0.25 and z.max() < room.size[2] - 0.3
    # the walk keeps its own limits
    w_step, _, w_pitch, w_clear = _stats(room, walk)
    assert np.abs(w_pitch).max() <= 61 and w_clear.min() > 0.25


def test_close_ups_look_at_surfaces_within_the_near_distance():
    room = make_room(4)
    far = CameraPath(target_m=(0.3, 6.0))
    near = CameraPath(target_m=(0.3, 6.0), near_share=1.0, near_m=1.2)
    dist = {}
    for name, path in (("far", far), ("near", near)):
        rng = np.random.default_rng(0)
        fs = free_space(room, path.clearance)
        pos = _camera_centres(room, fs, rng, 300, path)
        targets, keys = _look_targets(room, rng, pos, path)
        dist[name] = np.linalg.norm(targets - pos[np.minimum(keys.astype(int), len(pos) - 1)], axis=1)
    assert np.median(dist["near"]) < 1.2 and np.median(dist["far"]) > 1.2
    # a close-up is skipped only when no surface within 1.2 m lies in the allowed turn
    assert (dist["near"] < 1.2).mean() > 0.6 > 0.2 > (dist["far"] < 1.2).mean()


def test_varied_paths_are_stamped_and_bad_names_are_user_errors(tmp_path):
    assert "paths" not in SynthConfig(1, 2).stamp()
    assert SynthConfig(1, 2, paths="varied").stamp()["paths"] == "varied"
    with pytest.raises(UserError, match="camera paths"):
        SynthConfig(1, 2, paths="orbit").validate()
    scan = generate_scan(tmp_path, 2, 3, 64, 48, paths="varied", backend="raycast")
    walk = generate_scan(tmp_path / "walk", 2, 3, 64, 48, backend="raycast")
    assert json.loads((scan / ".synth_config.json").read_text()).get("paths") == "varied"
    assert "paths" not in json.loads((walk / ".synth_config.json").read_text())
    p_var = np.loadtxt(scan / "sensor_data" / "frame-000000.pose.txt")
    p_walk = np.loadtxt(walk / "sensor_data" / "frame-000000.pose.txt")
    assert not np.allclose(p_var, p_walk)
