"""Real-sensor effects (simplerecon.data.sensor) measured on test images, and their use in TupleDataset.

Expected values come from the camera model of the module docstring: exposure and white balance are
gains in linear light (the IEC 61966-2-1 sRGB curve, written out here again), noise has variance
``shot * x + read**2`` at linear signal ``x``, blur is a normalised line kernel, JPEG is lossy.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from simplerecon.core.errors import ConfigError, UserError
from simplerecon.core.geometry import make_K
from simplerecon.data.formats import load_scan
from simplerecon.data.formats.writers import write_scannet
from simplerecon.data.sensor import (
    SensorDraw,
    SensorEffects,
    apply_depth_holes,
    apply_sensor_effects,
    draw_sensor_effects,
    jpeg_roundtrip,
    motion_blur,
    motion_blur_kernel,
    render_sensor_draw,
)
from simplerecon.data.tuples import FrameTuple, write_tuples
from simplerecon.training.config import DataConfig, TrainConfig
from simplerecon.training.data import TupleDataset
from simplerecon.training.module import DepthDataModule

#: every effect off; a test turns on the one it measures
NONE = SensorEffects(exposure_prob=0, white_balance_prob=0, noise_prob=0, blur_prob=0, jpeg_prob=0)
SIZE = (96, 64)


def _replace(**kw) -> SensorEffects:
    return dataclasses.replace(NONE, **kw)


def to_linear(rgb: np.ndarray) -> np.ndarray:
    v = np.asarray(rgb, np.float64) / 255.0
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def flat(dn: int, h: int = 64, w: int = 64) -> np.ndarray:
    return np.full((h, w, 3), dn, np.uint8)


def natural(h: int = 96, w: int = 128, seed: int = 0) -> np.ndarray:
    """Smooth shading, texture and a few hard edges: JPEG behaves on it as on photographs."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:h, :w] / max(h, w)
    img = np.zeros((h, w, 3))
    for c in range(3):
        for _ in range(6):
            f, p = rng.uniform(2, 10, 2), rng.uniform(0, 2 * np.pi)
            img[..., c] += rng.uniform(0.02, 0.08) * np.sin(2 * np.pi * (f[0] * x + f[1] * y) + p)
        img[..., c] += 0.3 + 0.3 * x * (c + 1) / 3
    img[(x > 0.3) & (x < 0.55) & (y > 0.2) & (y < 0.5)] += 0.25  # an object with sharp borders
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b) ** 2)
    return 10 * np.log10(255**2 / mse)


def laplacian_var(img: np.ndarray) -> float:
    g = img.astype(np.float64).mean(-1)
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def test_exposure_scales_linear_light_by_two_to_the_stops():
    eff = _replace(exposure_prob=1.0)
    img = flat(128)
    stops = []
    for seed in range(8):
        d = draw_sensor_effects(gen(seed), eff, width=64)
        out = render_sensor_draw(img, d)
        assert np.array_equal(out, apply_sensor_effects(img, gen(seed), eff))  # draw + render = apply
        ratio = to_linear(out).mean() / to_linear(img).mean()
        assert ratio == pytest.approx(2**d.exposure_stops, rel=0.015)
        stops.append(d.exposure_stops)
    assert len(set(stops)) == 8 and max(abs(s) for s in stops) <= 1.0
    many = [draw_sensor_effects(gen(s), eff).exposure_stops for s in range(400)]
    assert 0.30 < np.std(many) < 0.40  # the configured 0.35 stops (slightly less: clipped at +-1)


def test_white_balance_changes_red_and_blue_keeps_green():
    eff = _replace(white_balance_prob=1.0)
    img = natural()
    log_gains = []
    for seed in range(200):
        d = draw_sensor_effects(gen(seed), eff)
        assert d.wb_gains[1] == 1.0
        log_gains.append(np.log(d.wb_gains[::2]))
    assert 0.05 < np.std(log_gains) < 0.07  # log-normal, std 0.06
    changed = 0.0
    for seed in range(3):
        d = draw_sensor_effects(gen(seed), eff)
        out = render_sensor_draw(img, d)
        assert np.array_equal(out[..., 1], img[..., 1])  # green kept exactly
        mid = (img > 30).all(-1) & (img < 200).all(-1)  # away from 8-bit crush and clipping
        for c in (0, 2):
            gain = to_linear(out[..., c])[mid].mean() / to_linear(img[..., c])[mid].mean()
            assert gain == pytest.approx(d.wb_gains[c], abs=0.005)
            changed = max(changed, abs(gain - 1))
    assert changed > 0.02  # channel ratios do change


def _noise_dn_at(x_lin: float, shot: float, read: float) -> float:
    """Noise std in 8-bit sRGB DN at linear level ``x_lin``: linear std times the sRGB curve's slope."""
    slope = 1.055 / 2.4 * x_lin ** (1 / 2.4 - 1) * 255
    return slope * np.sqrt(shot * x_lin + read**2)


def test_noise_on_mid_grey_within_the_configured_range_and_mean_kept():
    eff = _replace(noise_prob=1.0)
    img = flat(128, 128, 128)
    x = to_linear(128)
    lo = _noise_dn_at(x, eff.shot_noise[0], eff.read_noise[0])
    hi = _noise_dn_at(x, eff.shot_noise[1], eff.read_noise[1])
    assert 1.3 < lo < 2.0 and 4.5 < hi < 5.5  # "a few DN at mid grey", as phone frames
    stds = []
    for seed in range(6):
        d = draw_sensor_effects(gen(seed), eff)
        out = render_sensor_draw(img, d).astype(np.float64)
        assert abs(out.mean() - 128) < 1.0
        std = np.sqrt(max(out.var() - 1 / 12, 0))  # less the 8-bit rounding
        assert 0.95 * lo < std < 1.05 * hi
        assert std == pytest.approx(_noise_dn_at(x, d.shot_noise, d.read_noise), rel=0.05)
        stds.append(std)
    assert max(stds) / min(stds) > 1.3  # drawn per frame


def test_shot_noise_grows_with_brightness():
    eff = _replace(noise_prob=1.0, shot_noise=(1e-3, 1e-3), read_noise=(0.0, 0.0))
    img = np.concatenate([flat(40, 64, 128), flat(220, 64, 128)])
    out = to_linear(apply_sensor_effects(img, gen(0), eff))
    dark, bright = out[:64].std(), out[64:].std()
    expected = np.sqrt(to_linear(220) / to_linear(40))  # Poisson: std ~ sqrt(signal), ~5.8
    assert bright / dark == pytest.approx(expected, rel=0.15)
    assert dark == pytest.approx(np.sqrt(1e-3 * to_linear(40)), rel=0.1)


def test_motion_blur_smooths_edges_along_its_direction():
    y, x = np.mgrid[:64, :64]
    checker = np.where((x // 8 + y // 8) % 2, 230, 25).astype(np.uint8)[..., None].repeat(3, -1)
    eff = _replace(blur_prob=1.0, blur_length_px=(5.0, 5.0))
    out = apply_sensor_effects(checker, gen(1), eff)
    assert laplacian_var(out) < 0.5 * laplacian_var(checker)
    for length, angle in ((3.0, 0.0), (7.0, 0.7), (2.5, 2.0)):
        k = motion_blur_kernel(length, angle)
        assert k.sum() == pytest.approx(1.0, abs=1e-5) and k.shape[0] % 2 == 1
        c = np.arange(k.shape[0]) - k.shape[0] // 2
        assert abs((k.sum(0) * c).sum()) < 1e-5 and abs((k.sum(1) * c).sum()) < 1e-5  # no shift
    # horizontal blur of horizontal stripes (constant along x) changes nothing; vertical blur does
    stripes = np.where((y // 4) % 2, 200, 40).astype(np.uint8)[..., None].repeat(3, -1)
    along = _replace(blur_prob=1.0, blur_length_px=(6.0, 6.0))
    d = draw_sensor_effects(gen(0), along, width=64)
    horiz = render_sensor_draw(stripes, SensorDraw(blur_length_px=d.blur_length_px, blur_angle_rad=0.0))
    vert = render_sensor_draw(stripes, SensorDraw(blur_length_px=d.blur_length_px, blur_angle_rad=np.pi / 2))
    assert np.array_equal(horiz, stripes) and not np.array_equal(vert, stripes)


def test_zero_length_blur_is_identity():
    img = natural()
    x = np.random.default_rng(0).random((20, 30, 3)).astype(np.float32)
    assert np.array_equal(motion_blur(x, 0.0, 1.0), x)
    assert motion_blur_kernel(0.0, 0.3).tolist() == [[1.0]]
    eff = _replace(blur_prob=1.0, blur_length_px=(0.0, 0.0))
    assert np.array_equal(apply_sensor_effects(img, gen(0), eff), img)
    assert np.array_equal(apply_sensor_effects(img, gen(0), NONE), img)  # sRGB -> linear -> sRGB exact


def test_jpeg_is_lossy_within_a_plausible_psnr():
    img = natural()
    eff = _replace(jpeg_prob=1.0)
    for seed in range(4):
        d = draw_sensor_effects(gen(seed), eff)
        assert eff.jpeg_quality[0] <= d.jpeg_quality <= eff.jpeg_quality[1]
        out = apply_sensor_effects(img, gen(seed), eff)
        assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)
        assert 25 < psnr(out, img) < 45
    assert psnr(jpeg_roundtrip(img, 40), img) < psnr(jpeg_roundtrip(img, 95), img) - 3


def test_same_seed_same_output_different_seed_different():
    img = natural()
    before = img.copy()
    eff = SensorEffects(blur_prob=1.0, jpeg_prob=1.0)  # every effect of the chain
    a = apply_sensor_effects(img, gen(3), eff)
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, apply_sensor_effects(img, gen(3), eff))
    assert not np.array_equal(a, apply_sensor_effects(img, gen(4), eff))
    torch.manual_seed(3)  # None: the global torch RNG, as TupleDataset seeds it per item
    assert np.array_equal(a, apply_sensor_effects(img, None, eff))
    assert np.array_equal(img, before)  # the input is never modified
    d = np.full((48, 64), 2.0, np.float32)
    assert np.array_equal(apply_depth_holes(d, gen(5)), apply_depth_holes(d, gen(5)), equal_nan=True)
    assert not np.array_equal(apply_depth_holes(d, gen(5)), apply_depth_holes(d, gen(6)), equal_nan=True)


def _box_depth(h: int = 96, w: int = 128) -> np.ndarray:
    d = np.full((h, w), 2.0, np.float32) + np.linspace(0, 0.3, w, dtype=np.float32)  # a slanted wall
    d[30:60, 40:90] = 1.2  # a box in front: discontinuities on its border
    d[:3, :5] = np.nan  # existing holes
    d[-1, -4:] = 0.0
    return d


def test_depth_holes_only_add_nans_within_the_cap():
    d = _box_depth()
    before = d.copy()
    border = np.zeros(d.shape, bool)
    border[29:61, 39:91] = True
    border[31:59, 41:89] = False  # the box's outline (both sides of the step)
    fracs = []
    for seed in range(10):
        out = apply_depth_holes(d, gen(seed))
        assert out.dtype == np.float32 and out.shape == d.shape
        assert np.isnan(out[np.isnan(d)]).all()  # old holes kept
        kept = ~np.isnan(out)
        assert np.array_equal(out[kept], d[kept])  # valid values untouched
        new = np.isnan(out) & ~np.isnan(d)
        assert not new[d == 0].any()  # only valid pixels become holes
        fracs.append(new.mean())
        assert new[border].mean() > 0.4  # most discontinuity pixels are dropped (p 0.5 to 1)
    assert all(0 < f <= 0.15 for f in fracs) and len(set(fracs)) == 10
    assert np.array_equal(d, before, equal_nan=True)  # a copy
    tight = SensorEffects(hole_cap=0.02)
    assert 0 < np.isnan(apply_depth_holes(d, gen(0), tight)).mean() - np.isnan(d).mean() <= 0.02


def test_sensor_effects_settings_are_checked():
    with pytest.raises(UserError, match="blur_prob"):
        SensorEffects(blur_prob=1.5)
    with pytest.raises(UserError, match="jpeg_quality"):
        SensorEffects(jpeg_quality=(50, 120))
    with pytest.raises(UserError, match="uint8"):
        apply_sensor_effects(np.zeros((4, 4, 3), np.float32), None)
    for k, v in (("sensor_effects", 1.5), ("depth_holes", -0.1), ("sensor_effects", float("nan"))):
        with pytest.raises(ConfigError, match=f"data.{k}"):
            TrainConfig(data=DataConfig(**{k: v})).validate()
    TrainConfig(data=DataConfig(sensor_effects=1.0, depth_holes=0.0)).validate()
    assert DataConfig().sensor_effects == 0.0 and DataConfig().depth_holes == 0.0  # off by default


@pytest.fixture(scope="module")
def scan_root(tmp_path_factory):
    """A tiny ScanNet-layout scan: a camera sliding past a textured wall with a box in front."""
    root = tmp_path_factory.mktemp("sensor_scan")
    w, h = SIZE
    wide = natural(h, w + 40, seed=1)
    colors, depths, poses = [], [], []
    for i in range(6):
        colors.append(np.ascontiguousarray(wide[:, 5 * i : 5 * i + w]))
        dep = np.full((h, w), 2.5, np.float32)
        dep[20:40, 30 - 3 * i : 60 - 3 * i] = 1.5
        depths.append(dep)
        T = np.eye(4)
        T[0, 3] = 0.05 * i
        poses.append(T)
    write_scannet(
        root, "scene0000_00", colors, np.stack(poses), make_K(0.9 * w, 0.9 * w, w / 2, h / 2, size4=False), depths
    )
    return root


def _same(a: dict, b: dict) -> bool:
    """Items equal bit for bit (NaN where the other has NaN)."""

    def eq(x, y):
        return torch.equal(x, y) or (x.is_floating_point() and torch.equal(x.nan_to_num(-1.0), y.nan_to_num(-1.0)))

    return a.keys() == b.keys() and all(eq(a[k], b[k]) for k in a)


def test_tuple_dataset_applies_the_effects_to_labelled_training_frames(scan_root):
    scan = load_scan(scan_root / "scene0000_00")
    ids = scan.frame_ids
    tup = [FrameTuple(scan.name, ids[2], (ids[0], ids[4]))]

    def ds(**kw):
        return TupleDataset({scan.name: scan}, tup, SIZE, num_views=3, train=True, **kw)

    key = (0, 11)
    default = ds()[key]
    assert _same(ds(sensor_effects=0.0, depth_holes=0.0)[key], default)  # off: today's items, bit for bit
    on = ds(sensor_effects=1.0)[key]
    assert not torch.equal(on["images_v3hw"], default["images_v3hw"])
    assert on["flipped"] == default["flipped"]  # drawn before the frames
    assert torch.equal(on["depth_v1hw"], default["depth_v1hw"])  # images only
    both = ds(sensor_effects=1.0, depth_holes=1.0)
    holed = both[key]
    assert _same(holed, both[key])  # same (index, seed): the same item
    valid = ~torch.isnan(holed["depth_v1hw"])
    assert torch.isnan(holed["depth_v1hw"]).sum() > torch.isnan(default["depth_v1hw"]).sum()
    assert torch.equal(holed["depth_v1hw"][valid], default["depth_v1hw"][valid])
    assert _same(ds()[key], default)  # the cached depth was not changed by the holes
    val = TupleDataset({scan.name: scan}, tup, SIZE, num_views=3, train=False, sensor_effects=1.0, depth_holes=1.0)
    assert val.sensor_effects == 0.0 and val.depth_holes == 0.0  # training only
    selfsup = ds(sensor_effects=1.0, labelled=False)
    assert selfsup.sensor_effects == 0.0  # the photometric loss needs the views to match


def test_data_module_passes_the_config_on(scan_root, tmp_path):
    scan = load_scan(scan_root / "scene0000_00")
    ids = scan.frame_ids
    tuples = write_tuples(tmp_path / "t.txt", [FrameTuple(scan.name, ids[2], (ids[0], ids[4]))])
    data = DataConfig(
        train_root=str(scan_root),
        train_tuples=str(tuples),
        num_views=3,
        num_workers=0,
        sensor_effects=0.7,
        depth_holes=0.4,
    )
    dm = DepthDataModule(TrainConfig(data=data), SIZE)
    dm.setup("fit")
    assert dm.train_set.sensor_effects == 0.7 and dm.train_set.depth_holes == 0.4
