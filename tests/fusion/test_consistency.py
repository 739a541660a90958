"""Multi-view consistency filter before TSDF fusion: GT depth passes, a wrong patch is removed, the
filter off changes nothing, offline neighbours before and after a keyframe, live ones before it only."""

from __future__ import annotations

import numpy as np
import pytest

from simplerecon.cli import build_parser
from simplerecon.cli import reconstruct as reconstruct_cli
from simplerecon.core.errors import UserError
from simplerecon.fusion import FusionConfig, TSDFFuser
from simplerecon.fusion.consistency import ConsistencyFilter, DepthView, NeighbourSchedule, neighbour_lists
from simplerecon.pipeline.engine import ReconstructionEngine

K_VIEWS = 4
PATCH = (slice(30, 60), slice(40, 80))  # 30 x 40 pixels of a 128 x 96 frame


@pytest.fixture(scope="module")
def views(sweep_scene):
    return [DepthView(d, K, T) for d, K, T in sweep_scene[1]]


def _neighbours(views, k=K_VIEWS):
    nbl = neighbour_lists([v.world_T_cam for v in views], k)
    return [[views[j] for j in nb] for nb in nbl]


def _valid(d):
    return np.isfinite(d) & (d > 0)


def test_gt_depth_passes_almost_entirely(views):
    filt = ConsistencyFilter(K_VIEWS, 0.05, 1)
    kept = valid = 0
    for v, nb in zip(views, _neighbours(views)):
        assert len(nb) == K_VIEWS
        m = filt.keep_mask(v, nb)
        assert not (m & ~_valid(v.depth)).any()  # only valid pixels are ever kept
        kept, valid = kept + int(m.sum()), valid + int(_valid(v.depth).sum())
    assert kept / valid > 0.99, kept / valid
    # two confirming views of four: still almost all
    filt2 = ConsistencyFilter(K_VIEWS, 0.05, 2)
    kept2 = sum(int(filt2.keep_mask(v, nb).sum()) for v, nb in zip(views, _neighbours(views)))
    assert kept2 / valid > 0.99, kept2 / valid


@pytest.mark.parametrize("scale", [1.3, 0.7])
def test_a_wrong_patch_is_removed_and_the_rest_kept(views, scale):
    i = 3
    d = views[i].depth.copy()
    patch = np.zeros(d.shape, bool)
    patch[PATCH] = True
    patch &= _valid(d)
    rest = _valid(d) & ~patch
    d[patch] *= scale  # a wrong plane, 30 % too far / too near
    bad = DepthView(d, views[i].K, views[i].world_T_cam)
    out, kept = ConsistencyFilter(K_VIEWS, 0.05, 1).apply(bad, _neighbours(views)[i])
    assert patch.sum() > 1000
    assert np.isnan(out[patch]).mean() > 0.9
    assert np.isfinite(out[rest]).mean() > 0.99
    np.testing.assert_array_equal(out[rest & np.isfinite(out)], d[rest & np.isfinite(out)])  # kept as is
    assert kept == pytest.approx(np.isfinite(out).sum() / _valid(d).sum())


def _dump(fuser: TSDFFuser):
    dump = fuser.volume.dump()
    order = np.lexsort(dump.block_coords.T)
    return dump.block_coords[order], dump.tsdf[order], dump.weight[order]


def test_filter_off_fuses_bit_identically(sweep_scene):
    frames = sweep_scene[1]
    ref = TSDFFuser()
    for d, K, T in frames:
        ref.integrate(d, K, T)
    engine = ReconstructionEngine(None, FusionConfig(consistency_views=0))  # fuse only: no model needed
    assert not engine.consistency.enabled
    for i, (d, K, T) in enumerate(frames):
        kf = engine.fuse(i, d, K, T)
        assert kf.depth is d and kf.kept is None
    for a, b in zip(_dump(ref), _dump(engine.fuser)):
        np.testing.assert_array_equal(a, b)
    assert "consistency" not in engine.latency.times_ms
    d, K, T = frames[0]
    assert ConsistencyFilter(0).apply(DepthView(d, K, T), [DepthView(d, K, T)]) == (d, 1.0)


def test_offline_schedule_uses_neighbours_before_and_after_and_keeps_plan_order(views):
    ids = [f"f{i}" for i in range(len(views))]
    poses = [v.world_T_cam for v in views]
    sched = NeighbourSchedule(ids, poses, 2)
    assert sched.neighbours[3] == [2, 4] or sched.neighbours[3] == [4, 2]  # a sweep: both sides
    released, held = [], []
    for i, (fid, v) in enumerate(zip(ids, views)):
        out = sched.add(fid, None if i == 5 else v, payload=i)  # keyframe 5: no depth
        released += [(r[0], len(r[2]), r[3]) for r in out]
        held.append(sched.held)
    released += [(r[0], len(r[2]), r[3]) for r in sched.flush()]
    assert [r[0] for r in released] == [f for f in ids if f != "f5"]  # plan order, f5 left out
    assert [r[2] for r in released] == [i for i in range(len(ids)) if i != 5]
    assert [n for _, n, _ in released] == [len(set(nb) - {5}) for i, nb in enumerate(sched.neighbours) if i != 5]
    assert max(held) <= 4  # a depth is dropped once no pending keyframe needs it
    assert sched.held == 0
    with pytest.raises(ValueError, match="out of plan order"):
        NeighbourSchedule(ids, poses, 2).add("f1", views[1])
    past = NeighbourSchedule(ids, poses, 2, past_only=True)
    assert past.neighbours[0] == [] and all(j < i for i, nb in enumerate(past.neighbours) for j in nb)


def test_live_engine_filters_against_earlier_keyframes_only(views):
    cfg = FusionConfig(consistency_views=K_VIEWS, consistency_tol=0.05)
    engine = ReconstructionEngine(None, cfg)
    kept = []
    for i, v in enumerate(views):
        d = v.depth.copy()
        if i in (0, 4):
            d[PATCH] *= 1.3
        kept.append(engine.fuse(i, d, v.K, v.world_T_cam).kept)
    assert kept[0] == 1.0  # nothing earlier to compare with: all kept
    patch_share = np.isfinite(views[4].depth[PATCH]).sum() / _valid(views[4].depth).sum()
    assert kept[4] < 1 - 0.9 * patch_share  # the patch of keyframe 4 is found by keyframes 0-3
    assert kept[1] < 1 - 0.5 * patch_share  # keyframe 0's bad patch disagrees with keyframe 1
    assert len(engine.latency.get("consistency")) == len(views)


def test_settings_are_checked_and_the_cli_flags_default_to_the_config():
    for bad in (
        {"consistency_views": -1},
        {"consistency_views": 2, "consistency_min_views": 3},
        {"consistency_tol": 0.0},
        {"consistency_min_views": 0},
    ):
        with pytest.raises(UserError, match="consistency"):
            FusionConfig(**bad).validate()
    parser = build_parser()
    d = reconstruct_cli.config_from_args(parser.parse_args(["reconstruct", "s", "--out", "o"])).fusion
    assert (d.consistency_views, d.consistency_tol, d.consistency_min_views) == (
        FusionConfig.consistency_views,
        FusionConfig.consistency_tol,
        FusionConfig.consistency_min_views,
    )
    args = ["reconstruct", "s", "--out", "o", "--consistency-views", "6", "--consistency-tol", "0.1"]
    args += ["--consistency-min-views", "2"]
    f = reconstruct_cli.config_from_args(parser.parse_args(args)).fusion
    assert f == FusionConfig().replace(consistency_views=6, consistency_tol=0.1, consistency_min_views=2)
