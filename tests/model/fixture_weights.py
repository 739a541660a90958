"""Rebuild the official random weights and inputs of tests/fixtures/official_hero_seed0.pt.

The fixture stores only the keys, shapes and per-tensor scales of the generated weights. Each
tensor's values are rebuilt here: a splitmix64 stream seeded with the FNV-1a 64 hash of the state
dict key XOR the seed gives uniform values in [-sqrt(3), sqrt(3)) (unit variance), times the
tensor's scale; pixel-grid buffers are the pixel centres (u + 0.5, v + 0.5, 1).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "official_hero_seed0.pt"
_U = np.uint64


def fnv1a64(key: str) -> int:
    h = 0xCBF29CE484222325
    for c in key.encode("utf-8"):
        h = ((h ^ c) * 0x100000001B3) & (2**64 - 1)
    return h


def base_values(key: str, n: int, seed: int) -> np.ndarray:
    with np.errstate(over="ignore"):
        z = _U(fnv1a64(key) ^ seed) + np.arange(1, n + 1, dtype=_U) * _U(0x9E3779B97F4A7C15)
        z = (z ^ (z >> _U(30))) * _U(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> _U(27))) * _U(0x94D049BB133111EB)
        z = z ^ (z >> _U(31))
    u = (z >> _U(11)).astype(np.float64) * 2.0**-53
    return ((2.0 * u - 1.0) * np.sqrt(3.0)).astype(np.float32)


def pix_coords(h: int, w: int) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(h * w, np.float32)])[None]


def official_state_dict(weights: dict) -> dict[str, torch.Tensor]:
    sd = dict(weights["explicit"])
    for k, shp, s in zip(weights["gen_keys"], weights["gen_shapes"], weights["gen_scales"].numpy()):
        sd[k] = torch.from_numpy((base_values(k, int(np.prod(shp)), weights["seed"]) * s).reshape(shp))
    for k, (h, w) in weights["pix_keys"].items():
        sd[k] = torch.from_numpy(pix_coords(h, w))
    return {k: sd[k] for k in weights["keys"]}


def normalised_images(images_u8: torch.Tensor) -> torch.Tensor:
    """uint8 [V, H, W, 3] -> ImageNet-normalised float32 [V, 3, H, W] (bit-exact with the official loader)."""
    x = images_u8.numpy().astype(np.float32) / np.float32(255)
    x = (x - np.float32([0.485, 0.456, 0.406])) / np.float32([0.229, 0.224, 0.225])
    return torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2)))


def load_fixture() -> dict:
    return torch.load(FIXTURE, weights_only=True)
