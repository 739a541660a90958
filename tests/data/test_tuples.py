"""Tuple types, short-tuple filling, the training crawl, tuple files and `simplerecon tuples`.

Expected tuples are worked out by hand from the documented rules on cameras along a line.
"""

from pathlib import Path

import numpy as np
import pytest

from simplerecon.cli import main
from simplerecon.core.geometry import make_K
from simplerecon.data.formats.writers import write_scannet
from simplerecon.data.scan import Frame, Scan, ScanError
from simplerecon.data.tuples import (
    FrameTuple,
    default_tuples,
    dense_offline_tuples,
    dense_tuples,
    make_tuples,
    offline_tuples,
    read_tuples,
    train_tuples,
    write_tuples,
)


def line_scan(n, step, name="s", indices=None):
    frames = []
    for i in range(n):
        T = np.eye(4)
        T[0, 3] = step * i
        frames.append(Frame(str(i), Path(f"/x/{i}.jpg"), np.eye(3), (16, 12), T, index=indices[i] if indices else i))
    return Scan(name, Path("/x"), frames)


def as_dict(tuples):
    return {t.ref: t.sources for t in tuples}


def test_default_tuples_hand_case():
    # 0.04 m spacing: keyframes 0, 3, 6, 9, 12 (no tuple for the first)
    s = line_scan(13, 0.04)
    t = as_dict(default_tuples(s, num_sources=2, fill=False))
    assert t == {"3": ("0",), "6": ("3", "0"), "9": ("6", "3"), "12": ("9", "6")}
    assert all(isinstance(x, FrameTuple) and x.scan == "s" for x in default_tuples(s))


def test_default_tuples_choose_among_the_29_previous_keyframes():
    # 31 keyframes on a circle; keyframe 30 returns to 0.15 m (the optimal baseline) of keyframe 0,
    # which the official buffer (deque(maxlen=30), new keyframe appended first) has evicted.
    step = (2 * np.pi - 2 * np.arcsin(0.075)) / 30
    frames = []
    for i in range(31):
        T = np.eye(4)
        T[0, 3], T[2, 3] = np.cos(i * step), np.sin(i * step)
        frames.append(Frame(str(i), Path(f"/x/{i}.jpg"), np.eye(3), (16, 12), T, index=i))
    t = as_dict(default_tuples(Scan("c", Path("/x"), frames), num_sources=7, fill=False))
    assert len(t) == 30 and "0" not in t
    assert t["30"] == ("29", "1", "28", "2", "27", "3", "26")  # would start with "0" from 30 keyframes
    assert t["29"] == ("28", "0", "27", "1", "26", "2", "25")  # keyframe 0 still buffered for 29
    one = as_dict(default_tuples(Scan("c", Path("/x"), frames), num_sources=1, fill=False))
    assert one["30"] == ("29",) and one["29"] == ("28",)


def test_short_tuples_filled_from_previous_frames_with_fixed_seed():
    s = line_scan(13, 0.04)
    a = as_dict(default_tuples(s, num_sources=3, seed=42))
    # keyframe 3 has one buffered source (0); filled with the unused frames 1, 2 before it
    assert sorted(a["3"]) == ["0", "1", "2"] and a["3"] == ("2", "1", "0")  # ascending distance
    # keyframe 6 has sources 3, 0; one more from frames 1, 2, 4, 5
    assert {"3", "0"} <= set(a["6"]) and len(set(a["6"])) == 3 and set(a["6"]) <= {"0", "1", "2", "3", "4", "5"}
    assert a == as_dict(default_tuples(s, num_sources=3, seed=42))  # repeatable
    # not enough frames before the reference: repeats of the chosen sources
    d = as_dict(dense_tuples(line_scan(3, 0.2), num_sources=7))
    assert d["1"] == ("0",) * 7
    assert len(d["2"]) == 7
    assert set(d["2"]) == {"0", "1"} and d["2"][0] == "1"  # 1 is closer than 0


def test_fill_depends_on_seed():
    s = line_scan(40, 0.01)  # slow camera: few keyframes, many fills
    a = [t.sources for t in default_tuples(s, seed=1)]
    b = [t.sources for t in default_tuples(s, seed=2)]
    assert a != b and all(len(x) == 7 for x in a)


def test_dense_tuples_hand_case():
    # ref 10, walk back: buffer [7, 4, 1]; penalties 0.0045, 0.0081, 0.0441 -> (7, 4)
    s = line_scan(11, 0.04)
    t = as_dict(dense_tuples(s, num_sources=2, fill=False))
    assert t["10"] == ("7", "4")
    assert "0" not in t  # first frame: no candidate at all
    assert "1" not in t  # frame 0 is only 0.04 away: not in the buffer
    assert len(dense_tuples(s, num_sources=2)) == 10  # with filling every frame but the first


def test_offline_tuples_hand_case():
    # ref 6 in 13 frames (0.04 m): order 7,5,8,4,9,3,10,2,11,1,12,0 -> buffer [9, 3, 12, 0]
    s = line_scan(13, 0.04)
    t = as_dict(dense_offline_tuples(s, num_sources=4, fill=False))
    assert t["6"] == ("9", "3", "12", "0")
    assert t["0"] == ("3", "6", "9", "12")  # frame 0 uses future frames
    assert len(t) == 13
    off = as_dict(offline_tuples(s, num_sources=4, fill=False))
    assert sorted(off, key=int) == ["0", "3", "6", "9", "12"]  # online keyframes only
    assert off["6"] == t["6"]


def test_default_tuples_restart_after_lost_tracking():
    # frames 0..3 then a gap of 40 capture frames (lost tracking), then 4 more frames
    idx = [0, 3, 6, 9, 50, 53, 56, 59]
    s = line_scan(8, 0.12, indices=idx)
    t = as_dict(default_tuples(s, num_sources=7, fill=False))
    # frame "4" (capture 50) restarts the buffer: no tuple, and "5" only sees "4"
    assert "4" not in t and t["5"] == ("4",) and t["3"] == ("2", "1", "0")


def test_sources_sorted_by_pose_distance_everywhere():
    rng = np.random.default_rng(0)
    frames = []
    p = np.zeros(3)
    for i in range(60):
        p = p + rng.normal(0, 0.03, 3)
        T = np.eye(4)
        T[:3, 3] = p
        frames.append(Frame(str(i), Path("/x"), np.eye(3), (16, 12), T, index=i))
    s = Scan("rw", Path("/x"), frames)
    poses = {f.frame_id: f.world_T_cam[:3, 3] for f in frames}
    for kind in ("default", "dense", "offline", "dense_offline", "train"):
        tuples = make_tuples(s, kind)
        assert tuples, kind
        for t in tuples:
            assert len(t.sources) == 7 and t.ref not in t.sources
            d = [np.linalg.norm(poses[x] - poses[t.ref]) for x in t.sources]
            assert d == sorted(d), (kind, t)


def test_train_crawl_hand_case():
    # 16 frames 0.1 m apart. Pass (0, x1.0, forward), start 0: the next frame is 0.1 < 0.125
    # away, the one after 0.2 (valid) -> chain 0, 2, 4, ..., 14 (8 frames, end not reached).
    # Pass (1, x0.666, backward), valid distances [0.083, 0.216]: starts 1 and 4 reach frame 0
    # first; start 7 gives 7, 6, ..., 0 (frame 6 now used twice); start 13 gives 13, 12, ..., 7
    # and then skips 6 (used twice) for 5 (0.2 from 7).
    s = line_scan(16, 0.1)
    t = train_tuples(s)
    by_ref = {}
    for x in t:
        by_ref.setdefault(x.ref, []).append(x.sources)
    assert ("2", "4", "6", "8", "10", "12", "14") in by_ref["0"]
    assert ("6", "5", "4", "3", "2", "1", "0") in by_ref["7"]
    assert ("12", "11", "10", "9", "8", "7", "5") in by_ref["13"]
    assert all(len(x.sources) == 7 and len(set(x.sources)) == 7 for x in t)
    assert t == train_tuples(s)  # shuffle has a fixed seed
    assert [x.ref for x in t] != [x.ref for x in train_tuples(s, seed=7)]
    # a static camera gives no valid pair at all
    assert train_tuples(line_scan(20, 0.0)) == []


def test_make_tuples_unknown_type():
    with pytest.raises(ValueError, match="unknown tuple type 'sparse'"):
        make_tuples(line_scan(3, 0.1), "sparse")


def test_tuple_file_round_trip_and_errors(tmp_path):
    t = [
        FrameTuple("scene0707_00", "10", tuple(str(i) for i in range(7))),
        FrameTuple("chess/seq-01", "000005", ("000001",) * 7),
    ]
    p = write_tuples(tmp_path / "out" / "test_eight_view_deepvmvs.txt", t)
    assert p.read_text().splitlines()[0] == "scene0707_00 10 0 1 2 3 4 5 6"
    assert read_tuples(p) == t and read_tuples(p, num_sources=7) == t
    assert not [x for x in p.parent.iterdir() if x.name.startswith(".")]  # no temp files left
    bad = tmp_path / "bad.txt"
    bad.write_text("scene0707_00 10 1 2\n\nscene0707_00 11\n")
    with pytest.raises(ScanError, match=r"bad.txt:3: expected 'scan ref src1 \.\.\.'"):
        read_tuples(bad)
    with pytest.raises(ScanError, match=r"bad.txt:1: expected 7 sources, got 2"):
        read_tuples(bad, num_sources=7)
    with pytest.raises(ScanError, match="nope.txt: tuple file not found"):
        read_tuples(tmp_path / "nope.txt")
    with pytest.raises(ValueError, match="whitespace"):
        write_tuples(tmp_path / "x.txt", [FrameTuple("my scan", "0", ("1",))])


def test_tuples_cli(tmp_path, capsys):
    n = 10
    poses = np.stack([np.eye(4)] * n)
    poses[:, 0, 3] = 0.06 * np.arange(n)
    colors = [np.zeros((12, 16, 3), np.uint8)] * n
    depths = [np.ones((12, 16))] * n
    root = tmp_path / "scans"
    d = write_scannet(root, "scene0000_00", colors, poses, make_K(10, 10, 8, 6, False), depths)
    write_scannet(root, "scene0001_00", colors, poses, make_K(10, 10, 8, 6, False), depths)
    out = tmp_path / "t.txt"
    assert main(["tuples", str(d), "--type", "dense", "--out", str(out)]) == 0
    from simplerecon.data.formats import load_scan

    assert read_tuples(out) == dense_tuples(load_scan(d))
    assert main(["tuples", str(root), "--type", "default", "--out", str(out), "--num-sources", "2"]) == 0
    got = read_tuples(out, num_sources=2)
    assert {t.scan for t in got} == {"scene0000_00", "scene0001_00"}
    assert main(["tuples", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "missing: scan folder not found" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["tuples", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert f"{tmp_path / 'empty'}: the folder is empty" in capsys.readouterr().err
    (tmp_path / "empty" / "x.txt").write_text("x")
    assert main(["tuples", str(tmp_path / "empty"), "--out", str(out)]) == 2
    assert "unknown scan layout" in capsys.readouterr().err
