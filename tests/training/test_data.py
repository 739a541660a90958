"""TupleDataset: item layout, the geometric flip keeps geometry consistent, jitter, cache, errors."""

from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from simplerecon.core.errors import ScanError
from simplerecon.core.geometry import backproject_depth, reproject_depth, scale_intrinsics
from simplerecon.data.formats import load_scan
from simplerecon.data.formats.sevenscenes import (
    SEVENSCENES_COLOR_T_DEPTH,
    SEVENSCENES_K,
    SEVENSCENES_RAW_DEPTH_K,
    SEVENSCENES_SIZE,
)
from simplerecon.data.formats.writers import write_sevenscenes
from simplerecon.data.scan import Scan, register_depth, register_depth_grid
from simplerecon.data.tuples import FrameTuple, write_tuples
from simplerecon.training.config import DataConfig, TrainConfig
from simplerecon.training.data import FrameCache, ResumableSampler, TupleDataset, flip_K, flip_pose
from simplerecon.training.module import DepthDataModule, _usable_file_tuples, check_depth_targets

SIZE = (96, 64)


@pytest.fixture(scope="module")
def scan(room_root):
    return load_scan(room_root / "scene0000_00")


def _tuple(scan, ref=4, srcs=(2, 6)):
    ids = scan.frame_ids
    return FrameTuple(scan.name, ids[ref], tuple(ids[s] for s in srcs))


def _ds(scan, tuples, **kw):
    kw.setdefault("color_jitter", 0.0)
    return TupleDataset({scan.name: scan}, tuples, SIZE, num_views=3, **kw)


def test_item_layout(scan):
    item = _ds(scan, [_tuple(scan)], train=False)[0]
    assert item["images_v3hw"].shape == (3, 3, 64, 96)
    assert item["depth_v1hw"].shape == (3, 1, 32, 48)
    for k in ("K_v44", "K_s0_v44", "invK_s0_v44", "world_T_cam_v44"):
        assert item[k].shape == (3, 4, 4) and item[k].dtype == torch.float32
    assert torch.allclose(item["K_s0_v44"][:, :2], item["K_v44"][:, :2] * 0.5)
    assert torch.allclose(item["K_s0_v44"] @ item["invK_s0_v44"], torch.eye(4).expand(3, 4, 4), atol=1e-5)
    # ImageNet normalisation: the mean is roughly centred, not [0, 1] data
    assert -1.5 < item["images_v3hw"].mean().item() < 1.5 and item["images_v3hw"].min() < 0
    assert not item["flipped"]
    # sources ordered by ascending pose distance (frame 6 and 2 are equally far here, both present)
    d = item["depth_v1hw"]
    assert torch.isfinite(d).all() and (d > 0.5).all()


def _consistency(item, K_key="K_s0_v44", poses=None):
    """Fraction of in-view reference pixels whose depth, moved into source 1, matches its depth map."""
    depth = item["depth_v1hw"]
    K = item[K_key]
    poses = item["world_T_cam_v44"] if poses is None else poses
    invK = torch.linalg.inv(K[:1])
    pix, z = reproject_depth(depth[:1], invK, poses[:1], K[1:2], poses[1:2])
    H, W = depth.shape[-2:]
    grid = torch.stack([2 * pix[:, 0] / W - 1, 2 * pix[:, 1] / H - 1], -1)[:, None]
    sampled = F.grid_sample(depth[1:2], grid, mode="nearest", padding_mode="zeros", align_corners=False)[0, 0, 0]
    z = z[0, 0]
    inview = sampled > 0
    good = inview & ((z - sampled).abs() < 0.03 * sampled)
    return good.sum().item() / max(1, inview.sum().item()), inview.float().mean().item()


def test_geometric_flip_keeps_geometry_consistent(scan):
    t = [_tuple(scan, 4, (0, 8))]
    a = _ds(scan, t, train=True, flip_prob=0.0)[0]
    b = _ds(scan, t, train=True, flip_prob=1.0)[0]
    assert b["flipped"] and not a["flipped"]
    assert torch.equal(b["depth_v1hw"], a["depth_v1hw"].flip(-1))
    assert torch.allclose(b["images_v3hw"], a["images_v3hw"].flip(-1))
    assert torch.allclose(b["K_v44"][:, 0, 2], SIZE[0] - a["K_v44"][:, 0, 2])
    assert np.allclose(np.linalg.det(b["world_T_cam_v44"][:, :3, :3].double().numpy()), -1.0, atol=1e-5)
    # the flipped camera sees the very same world points, in mirrored pixel order
    pa = (a["world_T_cam_v44"][:1] @ backproject_depth(a["depth_v1hw"][:1], a["invK_s0_v44"][:1]))[0, :3].view(
        3, 32, 48
    )
    pb = (b["world_T_cam_v44"][:1] @ backproject_depth(b["depth_v1hw"][:1], b["invK_s0_v44"][:1]))[0, :3].view(
        3, 32, 48
    )
    assert torch.allclose(pb, pa.flip(-1), atol=1e-4)
    # depth warped into a source with the flipped poses and intrinsics agrees with that source's depth
    ca, va = _consistency(a)
    cb, vb = _consistency(b)
    assert va > 0.5 and vb > 0.5
    assert ca > 0.9 and cb > 0.9 and abs(ca - cb) < 0.03
    # control (the check can fail): flipped images and depths with the unflipped poses disagree
    assert _consistency(dict(b, world_T_cam_v44=a["world_T_cam_v44"]))[0] < 0.5


def test_flip_helpers_are_involutions():
    K = np.array([[100.0, 1.0, 30.0], [0.0, 90.0, 20.0], [0.0, 0.0, 1.0]])
    assert np.allclose(flip_K(flip_K(K, 64), 64), K)
    assert flip_K(K, 64)[0, 2] == 34.0 and flip_K(K, 64)[0, 1] == -1.0
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    assert np.allclose(flip_pose(flip_pose(T)), T)
    assert np.allclose(flip_pose(T)[:3, 0], [-1, 0, 0]) and np.allclose(flip_pose(T)[:3, 3], [1, 2, 3])


def test_color_jitter_is_drawn_per_frame(scan):
    ref = scan.frame_ids[3]
    t = [FrameTuple(scan.name, ref, (ref, ref))]  # the same image three times
    torch.manual_seed(0)
    plain = _ds(scan, t, train=True, flip_prob=0.0)[0]["images_v3hw"]
    jit = _ds(scan, t, train=True, flip_prob=0.0, color_jitter=0.2)[0]["images_v3hw"]
    assert torch.equal(plain[0], plain[1])
    assert (jit[0] - jit[1]).abs().mean() > 0.01 and (jit[1] - jit[2]).abs().mean() > 0.01
    assert (jit[0] - plain[0]).abs().mean() > 0.01
    val = _ds(scan, t, train=False, color_jitter=0.2, flip_prob=1.0)[0]
    assert torch.equal(val["images_v3hw"], plain) and not val["flipped"]  # no augmentation at validation


def test_disk_cache_roundtrip(scan, tmp_path):
    cache = FrameCache(tmp_path / "cache")
    f = scan.frames[0]
    c1 = cache.color(f, SIZE)
    d1 = cache.depth(f, (48, 32))
    files = sorted(p.name for p in (tmp_path / "cache").rglob("*.npy"))
    assert len(files) == 2
    c2 = FrameCache(tmp_path / "cache").color(f, SIZE)
    assert np.array_equal(c1, c2) and c1.shape == (64, 96, 3) and c1.dtype == np.uint8
    assert d1.shape == (32, 48) and np.allclose(d1, f.load_depth((48, 32))[0], equal_nan=True)


def test_memory_cache_keeps_to_its_byte_budget(scan):
    one = FrameCache().color(scan.frames[0], SIZE).nbytes  # 96 x 64 x 3
    cache = FrameCache(max_bytes=3 * one)
    for f in scan.frames[:5]:
        cache.color(f, SIZE)
    assert len(cache._mem) == 3 and cache._mem.nbytes == 3 * one  # the two oldest were evicted
    assert all(cache._key("c", f.color_path, SIZE) in cache._mem for f in scan.frames[2:5])


def test_bad_tuples_give_clear_errors(scan):
    with pytest.raises(ScanError, match="no \\(valid\\) frame 999"):
        _ds(scan, [FrameTuple(scan.name, "999", ("1",))])
    with pytest.raises(ScanError, match="not among the loaded scans"):
        _ds(scan, [FrameTuple("nope", "1", ("2",))])
    short = _ds(scan, [FrameTuple(scan.name, scan.frame_ids[4], (scan.frame_ids[5],))], train=False)[0]
    assert short["images_v3hw"].shape[0] == 3  # one source is repeated to fill the tuple
    assert torch.equal(short["images_v3hw"][1], short["images_v3hw"][2])


def test_resumable_sampler_shards_shuffles_and_starts_mid_epoch():
    full = list(ResumableSampler(10, seed=3))
    idx = [i for i, _ in full]
    assert sorted(idx) == list(range(10)) and idx != list(range(10))  # a permutation, shuffled
    assert len({s for _, s in full}) == 10  # one augmentation seed per position
    assert list(ResumableSampler(10, seed=3)) == full  # a function of the seed only
    s = ResumableSampler(10, seed=3)
    s.set_epoch(1)
    assert [i for i, _ in s] != idx  # another epoch, another order
    # two processes: disjoint halves of one permutation, padded to equal length (11 items -> 6 + 6)
    shards = [[i for i, _ in ResumableSampler(11, seed=3, num_replicas=2, rank=r)] for r in (0, 1)]
    assert [len(x) for x in shards] == [6, 6] and set(shards[0]) | set(shards[1]) == set(range(11))
    # start_at: the next pass over that epoch starts at a position, once, and keeps the seeds of those positions
    s = ResumableSampler(10, seed=3)
    s.start_at(0, 4)
    assert list(s) == full[4:]
    assert list(s) == full
    s.start_at(5, 4)  # another epoch than the current one: ignored
    assert list(s) == full
    assert [i for i, _ in ResumableSampler(4, shuffle=False)] == [0, 1, 2, 3]
    with pytest.raises(ValueError):
        ResumableSampler(4, num_replicas=2, rank=2)


def test_item_seed_fixes_flip_and_jitter(room_root):
    scan = load_scan(room_root / "scene0000_00")
    ids = scan.frame_ids
    ds = TupleDataset(
        {scan.name: scan},
        [(scan.name, ids[4], [ids[2], ids[6]])],
        (64, 64),
        3,
        train=True,
        color_jitter=0.3,
        flip_prob=0.5,
    )
    a, b = ds[(0, 123)], ds[(0, 123)]
    assert torch.equal(a["images_v3hw"], b["images_v3hw"]) and bool(a["flipped"]) == bool(b["flipped"])
    torch.manual_seed(0)
    draws = {(bool(ds[(0, s)]["flipped"]), float(ds[(0, s)]["images_v3hw"].mean())) for s in range(8)}
    assert len(draws) > 4  # different seeds give different augmentations
    state = torch.get_rng_state()
    ds[(0, 5)]
    assert torch.equal(torch.get_rng_state(), state)  # the global RNG is left untouched


def test_raw_7scenes_depth_is_registered_to_colour(tmp_path, room_render):
    """Raw Kinect depth (its own camera: focal 585, 2.6 cm and 0.5 degrees from the colour camera) read by
    the 7-Scenes reader becomes a target pixel for pixel with the colour image (focal 525): equal to the
    depth rendered through the colour camera."""

    look_at, render = room_render
    size = (160, 120)
    Kc = scale_intrinsics(SEVENSCENES_K, SEVENSCENES_SIZE, size)
    T = look_at(np.array([-1.6, 0.4, 0.2]), np.array([2.0, -0.3, -0.4]))
    color, _ = render(T, Kc, size)
    world_T_depth = T @ SEVENSCENES_COLOR_T_DEPTH
    _, depth_raw = render(world_T_depth, SEVENSCENES_RAW_DEPTH_K, SEVENSCENES_SIZE)  # the depth file, 640x480
    d = write_sevenscenes(tmp_path, "chess", "seq-01", [color], T[None], [depth_raw], projected=False)
    frame = load_scan(d)[0]
    assert frame.depth_K is not None and np.allclose(frame.world_T_depth_cam, world_T_depth)
    for out in ((80, 60), (640, 480)):  # coarser than the depth map, and finer (no pinholes)
        want = render(T, scale_intrinsics(Kc, size, out), out)[1]  # through the colour camera
        got = frame.load_depth(out, in_color=True)[0]
        if out == (80, 60):
            assert np.array_equal(got, FrameCache().depth(frame, out), equal_nan=True)  # the training target
        ok = np.isfinite(got)
        # the depth camera's narrower view (longer focal) covers about (525/585)² of the colour image
        assert ok.mean() == pytest.approx((525 / 585) ** 2, abs=0.03) and ok[out[1] // 2, out[0] // 2]
        rel = np.abs(got[ok] - want[ok]) / want[ok]
        assert np.median(rel) < 1e-3 and np.mean(rel > 0.02) < 0.01, (out, np.median(rel), np.mean(rel > 0.02))
        inner = ok.copy()
        inner[: out[1] // 6], inner[-out[1] // 6 :], inner[:, : out[0] // 6], inner[:, -out[0] // 6 :] = 0, 0, 0, 0
        assert ok[inner > 0].all() if inner.any() else True  # no holes inside the covered part
    # without the 2.6 cm offset and the focal change (the depth map as it is) the pairing is wrong
    unregistered = frame.load_depth((80, 60))[0]
    want = render(T, scale_intrinsics(Kc, size, (80, 60)), (80, 60))[1]
    assert np.mean(np.abs(unregistered - want) / want > 0.02) > 0.1
    same_centre = register_depth(depth_raw, SEVENSCENES_RAW_DEPTH_K, scale_intrinsics(Kc, size, (80, 60)), (80, 60))
    assert np.nanmedian(np.abs(same_centre - want) / want) > np.median(rel)  # the offset matters
    # the splat onto the depth camera's own grid gives back the same depth
    assert np.array_equal(
        register_depth_grid(depth_raw, SEVENSCENES_RAW_DEPTH_K, SEVENSCENES_RAW_DEPTH_K, SEVENSCENES_SIZE, None),
        depth_raw,
    )


def test_depth_targets_without_valid_pixels_are_refused(scan):
    """Depth in the wrong units (here: read with depth_scale 1, i.e. millimetres taken as metres) would
    train on loss 0; it is refused naming the file, the raw range and the scale."""

    check_depth_targets({scan.name: scan}, FrameCache(), (48, 32))  # usable depth passes
    bad = Scan(scan.name, scan.root, [replace(f, depth_scale=1.0) for f in scan.frames])
    with pytest.raises(
        ScanError, match=r"no valid ground-truth depth in 3 frames .* raw values \d+\.\.\d+, divided by depth_scale 1 "
    ) as e:
        check_depth_targets({bad.name: bad}, FrameCache(), (48, 32))
    assert str(bad.frames[0].depth_path) in str(e.value)


def test_tuple_file_lines_with_missing_frames_are_skipped_and_named(scan, tmp_path, caplog):
    ids = scan.frame_ids
    p = tmp_path / "tuples.txt"
    p.write_text(
        f"# comment\n{scan.name} {ids[4]} {ids[2]} {ids[6]}\n{scan.name} {ids[5]} 999 {ids[7]}\nother_scan 1 2 3\n"
    )
    with caplog.at_level("WARNING"):
        kept = _usable_file_tuples(p, {scan.name: scan})
    assert kept == [FrameTuple(scan.name, ids[4], (ids[2], ids[6]))]
    assert f"{p}:3: scan {scan.name} has no valid frame 999" in caplog.text and "skipped 1 of 3" in caplog.text
    assert "1 tuples name scans that are not loaded" in caplog.text
    p.write_text(f"{scan.name} 999 {ids[2]}\n")
    with pytest.raises(ScanError, match=f"{p}: no usable tuple; {p}:1: scan {scan.name} has no valid frame 999"):
        _usable_file_tuples(p, {scan.name: scan})


def test_long_tuples_are_cut_to_their_first_sources_then_sorted(scan):
    """As the official loader: truncate to num_views - 1 sources as listed, then order by pose distance."""
    ids = scan.frame_ids
    ds = _ds(scan, [FrameTuple(scan.name, ids[4], (ids[9], ids[3], ids[5], ids[6]))], train=False)
    got = [f.frame_id for f in ds.frames_of(0)]
    assert got == [ids[4], ids[3], ids[9]]  # 5 and 6 are nearer but not among the first two listed
    unsorted = _ds(scan, [FrameTuple(scan.name, ids[4], (ids[9], ids[3], ids[5]))], train=False, sort_sources=False)
    assert [f.frame_id for f in unsorted.frames_of(0)] == [ids[4], ids[9], ids[3]]


def test_a_tuple_file_loads_only_the_scans_it_names(room_root, tmp_path):
    """An unrelated broken scan under the data folder does not stop training on a tuple file."""

    root = tmp_path / "scans"
    root.mkdir()
    (root / "scene0000_00").symlink_to(room_root / "scene0000_00")
    broken = root / "scene0001_00" / "sensor_data"
    broken.mkdir(parents=True)
    (broken / "frame-000000.color.jpg").write_bytes(b"not an image")
    scan = load_scan(root / "scene0000_00")
    ids = scan.frame_ids
    tuples = write_tuples(tmp_path / "t.txt", [FrameTuple("scene0000_00", ids[4], (ids[2], ids[6]))])
    cfg = TrainConfig(data=DataConfig(train_root=str(root), train_tuples=str(tuples), num_views=3, num_workers=0))
    dm = DepthDataModule(cfg, SIZE)
    dm.setup("fit")
    assert len(dm.train_set) == 1 and list(dm.train_set.scans) == ["scene0000_00"]
    with pytest.raises(ScanError, match="scene0001_00"):  # without the tuple file every scan is read
        DepthDataModule(TrainConfig(data=DataConfig(train_root=str(root), num_views=3)), SIZE).setup("fit")


def test_few_views_keeps_a_random_subset_of_sources_and_repeats_it(scan):
    ids = scan.frame_ids
    tup = FrameTuple(scan.name, ids[5], (ids[2], ids[3], ids[7], ids[8]))
    ds = TupleDataset({scan.name: scan}, [tup], SIZE, num_views=5, train=True, color_jitter=0.0, flip_prob=0.0)
    ds.few_views_prob = 1.0
    distinct = []
    for seed in range(30):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            keep = ds._few_views(0)
        assert keep is not None and 1 <= len(keep) <= 3 and keep == sorted(set(keep))
        frames = ds.frames_of(0, keep)
        assert len(frames) == 5 and frames[0].frame_id == ids[5]
        src = {f.frame_id for f in frames[1:]}
        assert src == {tup[2][j] for j in keep}  # only the kept sources, repeated to fill 4 slots
        distinct.append(len(keep))
    assert set(distinct) == {1, 2, 3}
    item = ds[(0, 3)]
    poses = item["world_T_cam_v44"][1:]
    assert len({tuple(p.flatten().tolist()) for p in poses}) < 4  # repeated sources in the item itself
    off = TupleDataset({scan.name: scan}, [tup], SIZE, num_views=5, train=False)
    off.few_views_prob = 0.0
    assert off._few_views(0) is None
    with pytest.raises(Exception, match="few_views_prob"):
        TrainConfig(data=replace(DataConfig(), few_views_prob=1.5)).validate()
