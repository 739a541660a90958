"""DVMVS keyframe rules checked against small cases worked out by hand from the docs.

Rules (DeepVideoMVS, as the official SimpleRecon code): keyframe when the combined pose distance
to the last keyframe is >= 0.1; buffer of 30 holding the new keyframe too (sources from the 29
before it); sources = lowest penalty
R² + w (t - 0.15)², w = 5 if t < 0.15 else 1; lost tracking clears the buffer.
"""

import math

import numpy as np
import pytest

from simplerecon.core.geometry import rotation_matrix
from simplerecon.data.keyframes import (
    KeyframeBuffer,
    KeyframeSelector,
    gather_distinct_frames,
    penalty,
    select_sources,
)


def at_x(x):
    T = np.eye(4)
    T[0, 3] = x
    return T


def rot_y(deg):
    T = np.eye(4)
    T[:3, :3] = rotation_matrix([0, 1, 0], math.radians(deg))
    return T


def test_penalty_hand_values():
    # t = 0.05 < 0.15: 5 * 0.1^2 = 0.05; t = 0.30: 1 * 0.15^2 = 0.0225; R = 0.1, t = 0.15: 0.01
    np.testing.assert_allclose(penalty([0, 0, 0.1], [0.05, 0.30, 0.15]), [0.05, 0.0225, 0.01])
    # t = 0.12: 5 * 0.03^2 = 0.0045; t = 0.24: 0.09^2 = 0.0081
    np.testing.assert_allclose(penalty(0.0, [0.12, 0.24]), [0.0045, 0.0081])


def test_keyframes_along_a_line():
    # Frames every 0.04 m: distance to the last keyframe 0.04, 0.08, 0.12 -> every 3rd frame.
    sel = KeyframeSelector(num_sources=7)
    kfs = [i for i in range(13) if sel.push(i, at_x(0.04 * i)).is_keyframe]
    assert kfs == [0, 3, 6, 9, 12]
    assert sel.keyframe_ids == [0, 3, 6, 9, 12]


def test_first_keyframe_has_no_sources_and_non_keyframes_none():
    sel = KeyframeSelector()
    assert sel.push("a", at_x(0.0)) == (True, [])
    is_kf, src = sel.push("b", at_x(0.05))
    assert (is_kf, src) == (False, [])


def test_sources_chosen_by_penalty_ordered_by_distance():
    # Keyframe 12 (x = 0.48) sees buffered keyframes 0, 3, 6, 9 at t = 0.48, 0.36, 0.24, 0.12:
    # penalties 0.1089, 0.0441, 0.0081, 0.0045 -> two best are 9 then 6 (distances 0.12, 0.24).
    sel = KeyframeSelector(num_sources=2)
    out = {i: sel.push(i, at_x(0.04 * i)) for i in range(13)}
    assert out[12] == (True, [9, 6])
    assert out[3] == (True, [0])
    # with 7 sources all four buffered keyframes, ascending distance
    sel = KeyframeSelector(num_sources=7)
    out = {i: sel.push(i, at_x(0.04 * i)) for i in range(13)}
    assert out[12].source_ids == [9, 6, 3, 0]


def test_penalty_prefers_longer_baseline_over_closer_frame():
    # Buffer: keyframes at x = 0 and x = 0.25. Frame at x = 0.30 is 0.05 from the last keyframe
    # (not a keyframe). Candidates: t = 0.30 (penalty 0.0225) and t = 0.05 (penalty 0.05):
    # the farther frame wins although it is not the closest.
    sel = KeyframeSelector(num_sources=1, sources_for_all=True)
    sel.push("k0", at_x(0.0))
    assert sel.push("k1", at_x(0.25)) == (True, ["k0"])
    assert sel.push("f", at_x(0.30)) == (False, ["k0"])
    assert select_sources(at_x(0.30), np.stack([at_x(0.0), at_x(0.25)]), 2) == [1, 0]  # by distance


def test_rotation_only_keyframes():
    # R(theta) = sqrt(4/3 (1 - cos theta)): 4 deg -> 0.0570 < 0.1, 8 deg -> 0.1139 >= 0.1.
    sel = KeyframeSelector()
    kfs = [i for i in range(7) if sel.push(i, rot_y(4 * i)).is_keyframe]
    assert kfs == [0, 2, 4, 6]


def test_buffer_keeps_only_the_last_n_keyframes():
    sel = KeyframeSelector(buffer_size=3, num_sources=7)
    outs = [sel.push(i, at_x(0.2 * i)) for i in range(6)]
    assert all(o.is_keyframe for o in outs)
    assert sel.keyframe_ids == [3, 4, 5]
    # the official deque(maxlen=3) holds the new keyframe too: sources from the 2 before it
    assert sorted(outs[5].source_ids) == [3, 4]  # frames 0, 1 and 2 were evicted
    assert sorted(outs[2].source_ids) == [0, 1]


def circle_pose(i):
    """Keyframe i of 31 on a circle of radius 1 m (orientation fixed): consecutive keyframes are
    0.204 m apart and keyframe 30 comes back to 0.15 m (the optimal baseline) of keyframe 0."""
    step = (2 * math.pi - 2 * math.asin(0.075)) / 30
    T = np.eye(4)
    T[0, 3], T[2, 3] = math.cos(i * step), math.sin(i * step)
    return T


def test_sources_come_from_the_29_keyframes_before_the_new_one():
    # Official KeyframeBuffer: deque(maxlen=30), the new keyframe appended before its sources are
    # chosen from buffer[:-1]. For keyframe 30, keyframe 0 (penalty 0, t = 0.15) has been evicted:
    # the best left is keyframe 29 (t = 0.204); choosing from 30 keyframes would pick 0.
    sel = KeyframeSelector(num_sources=1)
    outs = [sel.push(i, circle_pose(i)) for i in range(31)]
    assert all(o.is_keyframe for o in outs)
    assert outs[30].source_ids == [29]
    assert outs[29].source_ids == [28]  # buffer not full yet: keyframe 0 is still a candidate
    assert sel.keyframe_ids == list(range(1, 31))
    sel = KeyframeSelector(num_sources=7)
    outs = [sel.push(i, circle_pose(i)) for i in range(31)]
    assert outs[30].source_ids == [29, 1, 28, 2, 27, 3, 26]  # ascending distance, no 0


@pytest.mark.parametrize("n_lost,reset", [(29, False), (30, True)])
def test_lost_tracking_resets_after_30_invalid_frames(n_lost, reset):
    sel = KeyframeSelector()
    sel.push(0, at_x(0.0))
    for k in range(n_lost):
        assert sel.push(1 + k, None if k % 2 else np.full((4, 4), -np.inf)) == (False, [])
    # 0.01 m from the old keyframe: a keyframe only if the buffer was cleared
    is_kf, src = sel.push(100, at_x(0.01))
    assert is_kf == reset and src == []
    assert sel.resets == int(reset)
    assert sel.keyframe_ids == ([100] if reset else [0])


@pytest.mark.parametrize("gap,reset", [(30, False), (31, True)])
def test_lost_tracking_from_frame_gaps(gap, reset):
    # gap 31 = 30 capture frames without a pose between two valid frames
    sel = KeyframeSelector()
    sel.push(0, at_x(0.0))
    assert sel.push(gap, at_x(0.01), gap=gap).is_keyframe == reset


def test_invalid_gap_argument_and_alias():
    assert KeyframeBuffer is KeyframeSelector
    with pytest.raises(ValueError, match="gap"):
        KeyframeSelector().push(0, np.eye(4), gap=0)


def test_offline_buffer_accepts_frames_far_from_all():
    # Line with 0.04 m spacing, reference 10, walking back 9..0: accept 7 (0.12 from 10), skip 6, 5
    # (< 0.1 from 7), accept 4, skip 3, 2, accept 1, skip 0 (0.04 from 1).
    poses = np.stack([at_x(0.04 * i) for i in range(11)])
    assert gather_distinct_frames(poses, 10, range(9, -1, -1), limit=30) == [7, 4, 1]
    assert gather_distinct_frames(poses, 10, range(9, -1, -1), limit=2) == [7, 4]
    assert gather_distinct_frames(poses, 10, [], limit=2) == []
