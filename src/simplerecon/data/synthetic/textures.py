"""Procedural, tileable material textures for the synthetic rooms.

Every texture is a square uint8 RGB image of ``size`` × ``size`` pixels that tiles seamlessly
(noise is made periodic by filtering white noise in the Fourier domain). Materials carry the
physical size of one repeat (``tile_m``, metres) so a texture has the same scale on every
object. Natural photographs shipped inside scikit-image (``skimage.data``) are used for
paintings, posters, book covers and the view through windows.

Everything is a pure function of a NumPy ``Generator``: the same seed gives the same pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import skimage.data as skd
from numpy.typing import ArrayLike
from PIL import Image

__all__ = [
    "gloss_table",
    "Material",
    "MaterialLibrary",
    "periodic_noise",
    "make_library",
    "NATURAL_IMAGES",
    "VALIDATION_ONLY_IMAGES",
    "is_validation_only",
]

#: skimage.data images kept out of training data: the Middlebury 2014 Motorcycle stereo pair is the
#: real-photograph validation pair (``simplerecon.evaluation.real_pair``), so no synthetic room may show it.
VALIDATION_ONLY_IMAGES = ("motorcycle_left", "motorcycle_right", "stereo_motorcycle")

# skimage.data images bundled with the package (no download needed); none of VALIDATION_ONLY_IMAGES.
NATURAL_IMAGES = (
    "camera",
    "page",
    "astronaut",
    "chelsea",
    "coffee",
    "rocket",
    "hubble_deep_field",
    "coins",  # (in the slot of the validation-only motorcycle_left: scenes draw the same random numbers)
    "retina",
    "immunohistochemistry",
    "colorwheel",
    "logo",
)
_GRAY_NATURAL = ("brick", "grass", "gravel")


def is_validation_only(name: str) -> bool:
    """Whether a skimage.data image name or a material name (``image_<name>``) is a validation-only image."""
    base = name[len("image_") :] if name.startswith("image_") else name
    return base in VALIDATION_ONLY_IMAGES


@dataclass(frozen=True)
class Material:
    """A texture layer plus how it maps onto surfaces.

    Attributes:
        name: material name ("wood_0", "tiles", "image_chelsea", ...).
        layer: index into :attr:`MaterialLibrary.images`.
        tile_m: metres per texture repeat; ``None`` means the texture is stretched once over a face
            (images: paintings, posters, window views).
        mean_rgb: mean colour in [0, 1] (for the ground-truth mesh vertex colours).
    """

    name: str
    layer: int
    tile_m: float | None
    mean_rgb: tuple[float, float, float]


@dataclass
class MaterialLibrary:
    """All textures of one scene: ``images`` uint8 [L, S, S, 3] and materials by name."""

    images: np.ndarray
    materials: dict[str, Material]

    def __getitem__(self, name: str) -> Material:
        return self.materials[name]

    def names(self, prefix: str) -> list[str]:
        """Sorted material names starting with ``prefix``."""
        return sorted(n for n in self.materials if n.startswith(prefix))


def periodic_noise(
    rng: np.random.Generator, size: int, beta: float = 2.0, aniso: tuple[float, float] = (1.0, 1.0), fmin: float = 1.0
) -> np.ndarray:
    """Tileable 1/f^beta noise [size, size] float32, normalised to zero mean and unit std.

    ``aniso`` stretches the spectrum (e.g. (1, 8) gives streaks along x, as wood grain).
    """
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None] * size * aniso[1]
    fx = np.fft.rfftfreq(size)[None, :] * size * aniso[0]
    f = np.sqrt(fx**2 + fy**2)
    amp = 1.0 / np.maximum(f, fmin) ** (beta / 2.0)
    amp[0, 0] = 0.0
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(size, size))
    out = (out - out.mean()) / (out.std() + 1e-12)
    return out.astype(np.float32)


def _muted(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.9, sat: float = 0.45) -> np.ndarray:
    """A random colour with limited saturation (interiors are mostly muted)."""
    c = rng.uniform(lo, hi, 3)
    g = c.mean()
    return np.asarray(g + rng.uniform(0.2, 1.0) * sat * (c - g) / max(np.abs(c - g).max(), 1e-6) * 0.5, np.float32)


def _to_uint8(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _colourise(v: np.ndarray, c0, c1) -> np.ndarray:
    """Blend two colours by v in [0, 1] -> [S, S, 3]."""
    v = np.clip(v, 0.0, 1.0)[..., None]
    return np.asarray(c0, np.float32) * (1 - v) + np.asarray(c1, np.float32) * v


def wood(rng: np.random.Generator, size: int) -> np.ndarray:
    """Wood grain: distorted growth rings streaked along x, plus planks."""
    y = np.arange(size, dtype=np.float32)[:, None] / size
    warp = periodic_noise(rng, size, beta=3.0, aniso=(0.25, 1.0))
    rings = np.sin(2 * np.pi * (rng.integers(6, 14) * y + 0.08 * warp))
    grain = periodic_noise(rng, size, beta=1.2, aniso=(0.08, 1.0))
    v = 0.5 + 0.22 * rings + 0.12 * grain
    planks = int(rng.integers(3, 7))
    plank_id = np.floor(y * planks).astype(int)[:, 0]
    shade = rng.uniform(-0.12, 0.12, planks)[plank_id][:, None]
    seam = (np.abs((y * planks) % 1.0 - 0.0) < 0.012) | (np.abs((y * planks) % 1.0 - 1.0) < 0.012)
    base = np.array([0.62, 0.41, 0.23], np.float32) * rng.uniform(0.55, 1.3) + rng.uniform(-0.04, 0.04, 3).astype(
        np.float32
    )
    rgb = _colourise(v + shade, base * 0.55, np.minimum(base * 1.3, 1.0))
    rgb[np.broadcast_to(seam, (size, size))] *= 0.45
    return _to_uint8(rgb)


def tiles(rng: np.random.Generator, size: int) -> np.ndarray:
    """Square ceramic tiles with grout lines and per-tile colour variation."""
    n = int(rng.choice([2, 4, 8]))
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size * n
    tid = np.floor(yy).astype(int) * n + np.floor(xx).astype(int)
    grout = (np.minimum(xx % 1.0, 1 - xx % 1.0) < 0.025) | (np.minimum(yy % 1.0, 1 - yy % 1.0) < 0.025)
    base = _muted(rng, 0.3, 0.95)
    alt = _muted(rng, 0.15, 0.9) if rng.random() < 0.4 else base
    checker = ((np.floor(xx) + np.floor(yy)) % 2)[..., None]
    col = base * (1 - checker) + alt * checker
    var = rng.uniform(0.9, 1.1, n * n).astype(np.float32)[tid][..., None]
    speck = 0.04 * periodic_noise(rng, size, beta=0.6)[..., None]
    rgb = col * var + speck
    rgb[grout] = np.array(rng.uniform(0.3, 0.8), np.float32)
    return _to_uint8(rgb)


def plaster(
    rng: np.random.Generator, size: int, colour: ArrayLike | None = None, strength: float = 0.025
) -> np.ndarray:
    """Painted plaster: nearly uniform (a low-texture surface) with faint mottling of relative
    strength ``strength``; ``colour``: linear RGB in [0, 1] (default random)."""
    colour = np.array(colour if colour is not None else rng.uniform(0.6, 0.95, 3), np.float32)
    v = strength * periodic_noise(rng, size, beta=2.2) + 0.5 * strength * periodic_noise(rng, size, beta=0.5)
    return _to_uint8(colour * (1.0 + v[..., None]))


def fabric(rng: np.random.Generator, size: int) -> np.ndarray:
    """Woven fabric: fine thread pattern, optional stripes/checks, soft mottling."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    threads = int(rng.choice([64, 96, 128]))
    weave = 0.5 + 0.25 * np.sin(2 * np.pi * threads * xx) * np.sin(2 * np.pi * threads * yy)
    base = _muted(rng, 0.1, 0.85, 0.6)
    col = np.broadcast_to(base, (size, size, 3)).copy()
    kind = rng.integers(3)
    if kind == 1:  # stripes
        k = int(rng.integers(3, 9))
        col[(np.floor(xx * k * 2) % 2).astype(bool)] = _muted(rng, 0.1, 0.9, 0.6)
    elif kind == 2:  # checks
        k = int(rng.integers(2, 7))
        m = ((np.floor(xx * k * 2) + np.floor(yy * k * 2)) % 2).astype(bool)
        col[m] *= 0.6
    mott = 0.1 * periodic_noise(rng, size, beta=2.0)
    rgb = col * (0.75 + 0.35 * weave[..., None] + mott[..., None])
    return _to_uint8(rgb)


def carpet(rng: np.random.Generator, size: int) -> np.ndarray:
    """Carpet: high-frequency fibre noise over a base colour."""
    base = _muted(rng, 0.15, 0.7)
    v = 0.18 * periodic_noise(rng, size, beta=0.3) + 0.08 * periodic_noise(rng, size, beta=2.5)
    return _to_uint8(base * (1.0 + v[..., None]))


def cardboard(rng: np.random.Generator, size: int) -> np.ndarray:
    """Brown cardboard with fibres and a printed band."""
    base = np.array([0.62, 0.46, 0.3], np.float32) * rng.uniform(0.8, 1.15)
    v = 0.06 * periodic_noise(rng, size, beta=1.0, aniso=(1.0, 0.3))
    rgb = base * (1.0 + v[..., None])
    y0 = int(rng.integers(0, size // 2))
    rgb[y0 : y0 + size // 10] *= 0.55
    return _to_uint8(rgb)


def leaves(rng: np.random.Generator, size: int) -> np.ndarray:
    """Foliage: green blotches with dark gaps."""
    v = periodic_noise(rng, size, beta=1.6)
    rgb = _colourise(0.5 + 0.35 * v, (0.05, 0.15, 0.03), (0.35, 0.65, 0.2))
    return _to_uint8(rgb)


def speckle(rng: np.random.Generator, size: int) -> np.ndarray:
    """Speckled stone / laminate (kitchen tops, table tops)."""
    base = _muted(rng, 0.2, 0.9, 0.3)
    v = 0.15 * periodic_noise(rng, size, beta=0.2) + 0.1 * periodic_noise(rng, size, beta=2.0)
    return _to_uint8(base * (1.0 + v[..., None]))


def metal(rng: np.random.Generator, size: int) -> np.ndarray:
    """Brushed metal: fine streaks."""
    base = rng.uniform(0.45, 0.8)
    v = 0.07 * periodic_noise(rng, size, beta=1.0, aniso=(0.05, 1.0))
    return _to_uint8(np.full((size, size, 3), base, np.float32) * (1.0 + v[..., None]))


def book_spines(rng: np.random.Generator, size: int) -> np.ndarray:
    """Vertical bands of colour with title blocks (books seen spine-on)."""
    out = np.zeros((size, size, 3), np.float32)
    x = 0
    while x < size:
        w = int(rng.integers(size // 24, size // 8))
        c = np.array(rng.uniform(0.08, 0.9, 3), np.float32)
        out[:, x : x + w] = c
        t0 = int(rng.integers(size // 6, size // 2))
        out[t0 : t0 + size // 8, x + w // 4 : x + 3 * w // 4] = 1.0 - c
        out[:, x : x + 1] *= 0.4
        x += w
    return _to_uint8(out * (1.0 + 0.04 * periodic_noise(rng, size)[..., None]))


def _square(img: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop to square, resize to size × size, convert to RGB uint8."""
    if img.ndim == 2:
        img = np.stack([img] * 3, -1)
    img = img[..., :3]
    if img.dtype != np.uint8:
        img = (np.clip(img.astype(np.float64) / max(float(img.max()), 1e-9), 0, 1) * 255).astype(np.uint8)
    h, w = img.shape[:2]
    s = min(h, w)
    img = img[(h - s) // 2 : (h - s) // 2 + s, (w - s) // 2 : (w - s) // 2 + s]
    return np.asarray(Image.fromarray(img).resize((size, size), Image.Resampling.BILINEAR))


def natural_image(name: str, size: int) -> np.ndarray | None:
    """A skimage.data image as square uint8 RGB, or None if it is not available offline."""
    try:
        img = getattr(skd, name)()
    except Exception:  # not bundled in this skimage version / needs a download
        return None
    return _square(np.asarray(img), size)


_NATURAL_CACHE: dict[tuple[str, int], np.ndarray | None] = {}


def _natural_cached(name: str, size: int) -> np.ndarray | None:
    key = (name, size)
    if key not in _NATURAL_CACHE:
        _NATURAL_CACHE[key] = natural_image(name, size)
    return _NATURAL_CACHE[key]


def make_library(rng: np.random.Generator, size: int = 256) -> MaterialLibrary:
    """Generate the textures of one scene.

    Materials (names): ``wood_0..2``, ``tiles_0..1``, ``plaster_wall``, ``plaster_accent``,
    ``plaster_ceiling``, ``fabric_0..3``, ``carpet``, ``cardboard``, ``leaves``, ``speckle``,
    ``metal``, ``books``, ``white`` (untextured), ``brick``/``grass``/... (tinted photos of
    natural textures) and ``image_<name>`` (natural photos, stretched once per face).
    """
    imgs: list[np.ndarray] = []
    mats: dict[str, Material] = {}

    def add(name: str, img: np.ndarray, tile_m: float | None) -> None:
        mats[name] = Material(name, len(imgs), tile_m, tuple(float(c) for c in img.reshape(-1, 3).mean(0) / 255.0))
        imgs.append(img)

    for i in range(3):
        add(f"wood_{i}", wood(rng, size), float(rng.uniform(0.6, 1.2)))
    for i in range(2):
        add(f"tiles_{i}", tiles(rng, size), float(rng.uniform(0.6, 1.2)))
    wall_col = (
        _muted(rng, 0.62, 0.95, 0.25) if rng.random() < 0.6 else np.array([0.88, 0.87, 0.84]) * rng.uniform(0.9, 1.05)
    )
    add("plaster_wall", plaster(rng, size, wall_col), 1.5)
    add("plaster_accent", plaster(rng, size, _muted(rng, 0.25, 0.85, 0.6), strength=0.05), 1.5)
    add("plaster_ceiling", plaster(rng, size, np.full(3, rng.uniform(0.85, 0.97)), strength=0.015), 2.0)
    for i in range(4):
        add(f"fabric_{i}", fabric(rng, size), float(rng.uniform(0.3, 0.6)))
    add("carpet", carpet(rng, size), 0.8)
    add("cardboard", cardboard(rng, size), 0.6)
    add("leaves", leaves(rng, size), 0.3)
    add("speckle", speckle(rng, size), 0.5)
    add("metal", metal(rng, size), 0.3)
    add("books", book_spines(rng, size), 0.4)
    add("white", np.full((size, size, 3), 235, np.uint8), 1.0)
    for name in _GRAY_NATURAL:
        img = _natural_cached(name, size)
        if img is not None:
            tint = rng.uniform(0.55, 1.0, 3) if name in ("brick", "gravel", "grass") else np.ones(3)
            add(name, _to_uint8(img.astype(np.float32) / 255.0 * tint), float(rng.uniform(0.8, 1.6)))
    for name in NATURAL_IMAGES:
        img = None if is_validation_only(name) else _natural_cached(name, size)
        if img is not None:
            add(f"image_{name}", img, None)
    return MaterialLibrary(np.stack(imgs), mats)


# Specular reflectance ranges (k_s, Blinn-Phong exponent) per material family for glossy scenes:
# varnished wood, glazed tiles, brushed metal, laminate, glass over photos and screens, eggshell paint.
_GLOSS_FAMILIES: dict[str, tuple[tuple[float, float], tuple[float, float]]] = {
    "wood": ((0.03, 0.25), (20.0, 150.0)),
    "tiles": ((0.1, 0.5), (60.0, 400.0)),
    "metal": ((0.3, 0.8), (20.0, 120.0)),
    "speckle": ((0.05, 0.35), (30.0, 200.0)),
    "image": ((0.05, 0.4), (100.0, 600.0)),
    "white": ((0.05, 0.3), (30.0, 200.0)),
    "plaster": ((0.0, 0.06), (5.0, 30.0)),
}


def gloss_table(library: MaterialLibrary, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per texture layer specular strength ``k_s`` [L] and Blinn-Phong exponent [L] (float32) for a
    glossy scene, drawn per material from :data:`_GLOSS_FAMILIES` (fabrics, carpet, cardboard,
    leaves, books and rough naturals stay matte, ``k_s = 0``). Each material is glossy with
    probability 0.7, so a scene mixes glossy and matte versions of a family."""
    L = library.images.shape[0]
    ks, n = np.zeros(L, np.float32), np.ones(L, np.float32)
    for name in sorted(library.materials):
        family = name.split("_")[0]
        if family not in _GLOSS_FAMILIES or rng.uniform() > 0.7:
            continue
        (k0, k1), (e0, e1) = _GLOSS_FAMILIES[family]
        layer = library.materials[name].layer
        ks[layer] = rng.uniform(k0, k1)
        n[layer] = np.exp(rng.uniform(np.log(e0), np.log(e1)))
    return ks, n
