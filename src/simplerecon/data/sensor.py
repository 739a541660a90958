"""Real-camera effects for training frames: exposure, white balance, sensor noise, motion blur, JPEG,
and the holes of real depth sensors in the GT depth.

The shipped model learns from synthetic renders, which are noise-free, sharp, perfectly exposed and
losslessly stored; phone and tablet frames are none of these. :func:`apply_sensor_effects` runs a
frame through a simple camera model, in the order light goes through a camera:

1. sRGB -> linear light (the IEC 61966-2-1 sRGB curve), values in [0, 1] of full scale;
2. exposure gain (stops, ``2 ** stops``): auto-exposure differs from frame to frame;
3. motion blur of the scene (a line kernel): the camera moves while the shutter is open;
4. Poisson-Gaussian sensor noise: variance ``shot * x + read ** 2`` at linear signal ``x``;
5. white-balance gains on red and blue (green fixed): the ISP's colour estimate is a little off,
   and its gains act on the noisy sensor signal;
6. clip to full scale, linear -> sRGB, 8-bit quantisation;
7. JPEG re-compression (what phones store and videos carry), last.

:func:`apply_depth_holes` makes GT depth look measured: elliptical blobs of missing depth (dark,
shiny or distant surfaces) and pixels dropped at depth discontinuities (occlusion shadows, flying
pixels), as ToF / structured-light sensors give them.

Every random value comes from the torch RNG (a given ``torch.Generator`` or the global one), so
the training loader's per-item seeding (``torch.manual_seed`` in ``TupleDataset.__getitem__``)
makes the effects deterministic and resumable. Per-pixel fields come from a child
``torch.Generator`` seeded by one value drawn from that RNG (torch's normal sampler is ~3x
faster than numpy's here), so each call consumes a fixed, small part of the parent stream.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
import torch
from PIL import Image

from simplerecon.core.errors import UserError

__all__ = [
    "SensorEffects",
    "SensorDraw",
    "DEFAULT_SENSOR_EFFECTS",
    "draw_sensor_effects",
    "render_sensor_draw",
    "apply_sensor_effects",
    "apply_depth_holes",
    "motion_blur_kernel",
    "motion_blur",
    "srgb_to_linear",
    "linear_to_srgb_uint8",
    "jpeg_roundtrip",
]

_RANGES = ("shot_noise", "read_noise", "blur_length_px", "jpeg_quality", "hole_blobs", "hole_axis_frac")
_PROBS = ("exposure_prob", "white_balance_prob", "noise_prob", "blur_prob", "jpeg_prob")


@dataclass(frozen=True)
class SensorEffects:
    """Probabilities and ranges of the simulated camera effects: the one source of their defaults.

    ``*_prob``: probability that the effect is applied to a frame the chain runs on. Ranges are
    (low, high) pairs drawn uniformly per frame (log-uniformly for the noise levels).

    Attributes:
        exposure_prob: exposure gain. exposure_std_stops: normal std of the gain in stops (log2):
            0.35 covers the frame-to-frame auto-exposure swings of phone video (about +-1/3 stop)
            and indoor brightness changes; exposure_max_stops: the gain is clipped to +-this
            (1 stop: beyond it real captures are re-metered anyway).
        white_balance_prob: colour cast. white_balance_log_std: std of ln(gain) of red and of
            blue (green fixed at 1): 0.06 = +-6 %, a few hundred kelvin of AWB error.
        noise_prob: sensor noise. shot_noise: (low, high) variance per unit linear signal;
            read_noise: (low, high) std (linear, full scale 1). The defaults give 1.5 to 5 DN
            (8-bit sRGB) std at mid grey, as phone frames at ISO 100 to 800 show, and up to ~7 DN
            in the blacks.
        blur_prob: motion blur (0.3: most handheld frames are sharp). blur_length_px: (low,
            high) kernel length in pixels at ``blur_reference_width`` (1 to 7 px at 256 wide:
            2 to 14 px at 512, the blur of a slow pan at 1/30 s); scaled with the frame width.
        jpeg_prob: JPEG re-compression (0.5). jpeg_quality: (low, high) quality, integers
            (40: heavily compressed video frames; 95: a camera's best stills).
        hole_blobs: (low, high) number of elliptical depth holes; hole_axis_frac: (low, high)
            semi-axes as a fraction of the shorter image side; hole_edge_jump: relative depth
            step between neighbouring pixels counted as a discontinuity (0.1: 20 cm at 2 m);
            hole_edge_drop: (low, high) probability that a discontinuity pixel is dropped;
            hole_cap: most of a frame's pixels newly made holes (0.15, so GT stays dense).
    """

    exposure_prob: float = 1.0
    exposure_std_stops: float = 0.35
    exposure_max_stops: float = 1.0
    white_balance_prob: float = 1.0
    white_balance_log_std: float = 0.06
    noise_prob: float = 1.0
    shot_noise: tuple[float, float] = (1.4e-4, 1.5e-3)
    read_noise: tuple[float, float] = (5e-4, 2e-3)
    blur_prob: float = 0.3
    blur_length_px: tuple[float, float] = (1.0, 7.0)
    blur_reference_width: int = 256
    jpeg_prob: float = 0.5
    jpeg_quality: tuple[int, int] = (40, 95)
    hole_blobs: tuple[int, int] = (1, 4)
    hole_axis_frac: tuple[float, float] = (0.03, 0.2)
    hole_edge_jump: float = 0.1
    hole_edge_drop: tuple[float, float] = (0.5, 1.0)
    hole_cap: float = 0.15

    def __post_init__(self) -> None:
        for k in _PROBS:
            if not 0.0 <= getattr(self, k) <= 1.0:
                raise UserError(f"SensorEffects.{k} must be in [0, 1], got {getattr(self, k)}")
        for k in _RANGES:
            lo, hi = getattr(self, k)
            if not 0 <= lo <= hi:
                raise UserError(f"SensorEffects.{k} must be (low, high) with 0 <= low <= high, got {(lo, hi)}")
        if not 1 <= self.jpeg_quality[0] <= self.jpeg_quality[1] <= 100:
            raise UserError(f"SensorEffects.jpeg_quality must lie in [1, 100], got {self.jpeg_quality}")
        if not 0.0 <= self.hole_edge_drop[0] <= self.hole_edge_drop[1] <= 1.0:
            raise UserError(f"SensorEffects.hole_edge_drop must be probabilities, got {self.hole_edge_drop}")
        if not 0.0 < self.hole_cap <= 1.0:
            raise UserError(f"SensorEffects.hole_cap must be in (0, 1], got {self.hole_cap}")
        if self.exposure_std_stops < 0 or self.exposure_max_stops < 0 or self.white_balance_log_std < 0:
            raise UserError("SensorEffects exposure_std_stops, exposure_max_stops, white_balance_log_std must be >= 0")
        if self.hole_edge_jump <= 0 or self.blur_reference_width <= 0:
            raise UserError("SensorEffects.hole_edge_jump and blur_reference_width must be positive")


#: the default effects (a module constant: one instance shared as the default argument)
DEFAULT_SENSOR_EFFECTS = SensorEffects()


@dataclass(frozen=True)
class SensorDraw:
    """The random choices of one frame (:func:`draw_sensor_effects`); neutral values mean "off".

    Attributes:
        exposure_stops: gain ``2 ** exposure_stops`` in linear light (0: none).
        wb_gains: (red, green, blue) linear gains, green 1.
        shot_noise: variance per unit linear signal; read_noise: std (linear); both 0: no noise.
        noise_seed: seed of the child generator of the noise field.
        blur_length_px: motion-blur length in pixels of this frame (0: none); blur_angle_rad: its direction.
        jpeg_quality: JPEG quality (0: no re-compression).
    """

    exposure_stops: float = 0.0
    wb_gains: tuple[float, float, float] = (1.0, 1.0, 1.0)
    shot_noise: float = 0.0
    read_noise: float = 0.0
    noise_seed: int = 0
    blur_length_px: float = 0.0
    blur_angle_rad: float = 0.0
    jpeg_quality: int = 0


def _span(u: float, lo: float, hi: float, log: bool = False) -> float:
    """``u`` in [0, 1) mapped onto [lo, hi]; log-uniformly when asked and lo > 0 (scale parameters)."""
    if log and lo > 0:
        return lo * (hi / lo) ** u
    return lo + u * (hi - lo)


def draw_sensor_effects(
    generator: torch.Generator | None = None, effects: SensorEffects = DEFAULT_SENSOR_EFFECTS, width: int = 256
) -> SensorDraw:
    """Draw one frame's effects from the torch RNG (``generator``, or the global one when None).

    Always consumes the same amount of the stream (10 uniforms, 3 normals, 1 integer), whatever
    ``effects`` enables, so one setting never shifts another's draws. ``width``: the frame's width
    in pixels (the blur length scales with it).
    """
    e = effects
    u = torch.rand(10, generator=generator, dtype=torch.float64).tolist()
    z = torch.randn(3, generator=generator, dtype=torch.float64).tolist()
    seed = int(torch.randint(0, 2**62, (), generator=generator).item())
    stops = 0.0
    if u[0] < e.exposure_prob:
        stops = float(np.clip(z[0] * e.exposure_std_stops, -e.exposure_max_stops, e.exposure_max_stops))
    gains = (1.0, 1.0, 1.0)
    if u[1] < e.white_balance_prob:  # clipped at 3 std: no absurd casts from the normal's tails
        r, b = (math.exp(float(np.clip(v, -3, 3)) * e.white_balance_log_std) for v in z[1:])
        gains = (r, 1.0, b)
    shot = read = 0.0
    if u[2] < e.noise_prob:
        shot = _span(u[3], *e.shot_noise, log=True)
        read = _span(u[4], *e.read_noise, log=True)
    length = angle = 0.0
    if u[5] < e.blur_prob:
        length = _span(u[6], *e.blur_length_px) * width / e.blur_reference_width
        angle = u[7] * math.pi  # a line kernel is symmetric: [0, pi) covers every direction
    quality = 0
    if u[8] < e.jpeg_prob:
        lo, hi = e.jpeg_quality
        quality = min(hi, int(lo + u[9] * (hi - lo + 1)))
    return SensorDraw(stops, gains, shot, read, seed, length, angle, quality)


def _srgb_encode(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB curve, linear [0, 1] -> encoded [0, 1] (float64)."""
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(np.maximum(x, 0.0031308), 1 / 2.4) - 0.055)


# uint8 -> linear, and linear -> uint8 indexed by sqrt(linear) at 16 bits: the square root spends
# the table's resolution on the darks, where the curve is steep, so uint8 -> linear -> uint8 is exact.
_V = np.arange(256) / 255.0
_TO_LINEAR = np.where(_V <= 0.04045, _V / 12.92, ((_V + 0.055) / 1.055) ** 2.4).astype(np.float32)
_LUT_N = 65535
_FROM_LINEAR = np.round(_srgb_encode((np.arange(_LUT_N + 1) / _LUT_N) ** 2) * 255).astype(np.uint8)


def srgb_to_linear(rgb_uint8: np.ndarray) -> np.ndarray:
    """8-bit sRGB -> float32 linear light, full scale 1 (same shape)."""
    return np.take(_TO_LINEAR, rgb_uint8)  # (take: ~2x faster than fancy indexing here)


def linear_to_srgb_uint8(x: np.ndarray) -> np.ndarray:
    """Linear light (full scale 1; clipped to [0, 1], as a saturated sensor is) -> 8-bit sRGB."""
    s = np.sqrt(np.clip(x, 0.0, 1.0, dtype=np.float32))
    s *= _LUT_N
    s += 0.5
    return np.take(_FROM_LINEAR, s.astype(np.uint16))


def motion_blur_kernel(length_px: float, angle_rad: float) -> np.ndarray:
    """Normalised float32 line kernel of ``length_px`` pixels at ``angle_rad`` (0: horizontal), odd
    square, centred (so the blur does not shift the image); ``[[1]]`` for a length <= 0."""
    if length_px <= 0:
        return np.ones((1, 1), np.float32)
    r = int(math.ceil(length_px / 2)) + 1
    t = np.linspace(-length_px / 2, length_px / 2, max(2, int(math.ceil(length_px * 4)) + 1))
    px, py = r + t * math.cos(angle_rad), r + t * math.sin(angle_rad)
    x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float64)
    for dy, dx, wgt in ((0, 0, (1 - fx) * (1 - fy)), (0, 1, fx * (1 - fy)), (1, 0, (1 - fx) * fy), (1, 1, fx * fy)):
        np.add.at(k, (y0 + dy, x0 + dx), wgt)  # bilinear splat: sub-pixel lengths and any angle
    k[k < 1e-3 * k.max()] = 0  # negligible taps cost time in motion_blur
    return (k / k.sum()).astype(np.float32)


def motion_blur(img_hwc: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """``img_hwc`` (float32 [H, W, C]) blurred by :func:`motion_blur_kernel`, borders replicated; a new
    array (an exact copy for a length <= 0)."""
    k = motion_blur_kernel(length_px, angle_rad)
    if k.shape == (1, 1):
        return img_hwc.copy()
    h, w = img_hwc.shape[:2]
    r = k.shape[0] // 2
    p = np.pad(img_hwc, ((r, r), (r, r), (0, 0)), mode="edge")
    out = np.zeros_like(img_hwc)
    tmp = np.empty_like(img_hwc)
    for dy, dx in zip(*np.nonzero(k)):  # a sum of shifted copies: fast for the few taps of a line
        np.multiply(p[dy : dy + h, dx : dx + w], k[dy, dx], out=tmp)
        out += tmp
    return out


def jpeg_roundtrip(rgb_uint8: np.ndarray, quality: int) -> np.ndarray:
    """``rgb_uint8`` [H, W, 3] encoded as JPEG at ``quality`` (1..100, 4:2:0 chroma as cameras store it)
    and decoded again."""
    buf = io.BytesIO()
    Image.fromarray(rgb_uint8).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    with Image.open(buf) as im:
        return np.array(im.convert("RGB"))


def _add_noise(x: np.ndarray, shot: float, read: float, seed: int) -> None:
    """Add Poisson-Gaussian noise (Gaussian approximation, std ``sqrt(shot * x + read**2)``) in place."""
    g = torch.Generator().manual_seed(seed)
    n = torch.randn(x.shape, generator=g, dtype=torch.float32).numpy()
    std = np.maximum(x, 0.0)
    std *= shot
    std += read * read
    np.sqrt(std, out=std)
    std *= n
    x += std


def render_sensor_draw(rgb_hw3_uint8: np.ndarray, draw: SensorDraw) -> np.ndarray:
    """Apply the effects of ``draw`` to an 8-bit sRGB frame [H, W, 3]; returns a new uint8 array of the
    same shape (the input is never modified)."""
    rgb = np.asarray(rgb_hw3_uint8)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise UserError(f"sensor effects need a uint8 [H, W, 3] image, got {rgb.dtype} {rgb.shape}")
    x = srgb_to_linear(rgb)
    if draw.exposure_stops:
        x *= np.float32(2.0**draw.exposure_stops)
    if draw.blur_length_px > 0:  # the scene moves during the exposure: blur before the sensor's noise
        x = motion_blur(x, draw.blur_length_px, draw.blur_angle_rad)
    if draw.shot_noise > 0 or draw.read_noise > 0:
        _add_noise(x, draw.shot_noise, draw.read_noise, draw.noise_seed)
    if draw.wb_gains != (1.0, 1.0, 1.0):
        x *= np.asarray(draw.wb_gains, np.float32)
    out = linear_to_srgb_uint8(x)
    if draw.jpeg_quality > 0:
        out = jpeg_roundtrip(out, draw.jpeg_quality)
    return out


def apply_sensor_effects(
    rgb_hw3_uint8: np.ndarray, generator: torch.Generator | None, effects: SensorEffects = DEFAULT_SENSOR_EFFECTS
) -> np.ndarray:
    """``rgb_hw3_uint8`` (8-bit sRGB [H, W, 3]) as a real camera might have recorded it: new uint8 array,
    same shape. Draws from ``generator`` (None: the global torch RNG); see the module docstring."""
    draw = draw_sensor_effects(generator, effects, width=int(np.shape(rgb_hw3_uint8)[1]))
    return render_sensor_draw(rgb_hw3_uint8, draw)


def _discontinuities(depth: np.ndarray, jump: float) -> np.ndarray:
    """Pixels on either side of a relative depth step > ``jump`` to a 4-neighbour (NaN: none)."""
    m = np.zeros(depth.shape, bool)
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            a = depth[1:] if axis == 0 else depth[:, 1:]
            b = depth[:-1] if axis == 0 else depth[:, :-1]
            e = np.abs(a - b) > jump * np.minimum(a, b)
            if axis == 0:
                m[1:] |= e
                m[:-1] |= e
            else:
                m[:, 1:] |= e
                m[:, :-1] |= e
    return m


def _ellipse(shape: tuple[int, int], u: list[float], axis_frac: tuple[float, float]) -> np.ndarray:
    """Mask of a rotated ellipse from 5 uniforms: centre (x, y), two semi-axes, angle."""
    h, w = shape
    cx, cy = u[0] * w, u[1] * h
    side = min(h, w)
    ax, ay = (max(0.5, _span(v, *axis_frac) * side) for v in u[2:4])
    c, s = math.cos(u[4] * math.pi), math.sin(u[4] * math.pi)
    y, x = np.ogrid[:h, :w]
    dx, dy = x + 0.5 - cx, y + 0.5 - cy
    return ((dx * c + dy * s) / ax) ** 2 + ((dy * c - dx * s) / ay) ** 2 <= 1.0


def apply_depth_holes(
    depth_hw_float32: np.ndarray, generator: torch.Generator | None, effects: SensorEffects = DEFAULT_SENSOR_EFFECTS
) -> np.ndarray:
    """Copy of ``depth_hw_float32`` (metres [H, W], NaN / <= 0 invalid) with real-sensor holes set to NaN.

    Discontinuity pixels are dropped first (each with a per-frame probability from
    ``effects.hole_edge_drop``), then 1 to N elliptical blobs are added one by one while the new
    holes stay within ``effects.hole_cap`` of the frame's pixels (edge drops beyond it are thinned
    at random). Valid values that are kept are never changed. Draws one integer from the torch RNG
    (``generator``, None: global); the rest from a child generator seeded by it.
    """
    depth = np.asarray(depth_hw_float32, dtype=np.float32)
    if depth.ndim != 2:
        raise UserError(f"depth holes need a depth map [H, W], got shape {depth.shape}")
    g = torch.Generator().manual_seed(int(torch.randint(0, 2**62, (), generator=generator).item()))
    e = effects
    h, w = depth.shape
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth) & (depth > 0)
    budget = int(e.hole_cap * h * w)
    drop = _span(torch.rand((), generator=g, dtype=torch.float64).item(), *e.hole_edge_drop)
    holes = _discontinuities(depth, e.hole_edge_jump) & valid
    holes &= torch.rand((h, w), generator=g).numpy() < drop
    if holes.sum() > budget:  # keep a random subset of the edge drops
        idx = np.flatnonzero(holes)
        keep = idx[torch.randperm(idx.size, generator=g).numpy()[:budget]]
        holes = np.zeros(h * w, bool)
        holes[keep] = True
        holes = holes.reshape(h, w)
    n_blobs = int(torch.randint(e.hole_blobs[0], e.hole_blobs[1] + 1, (), generator=g).item())
    for _ in range(n_blobs):
        u = torch.rand(5, generator=g, dtype=torch.float64).tolist()
        more = holes | (_ellipse((h, w), u, e.hole_axis_frac) & valid)
        if more.sum() <= budget:  # a blob that would pass the cap is skipped, not cut
            holes = more
    out = depth.copy()
    out[holes] = np.nan
    return out
