"""Voxel-block bookkeeping shared by the TSDF backends and the mesher.

World space is cut into cubic voxels of ``voxel_size`` metres; voxel (i, j, k) (integers) has its
sample point at ``(i, j, k) * voxel_size`` (the same convention as Open3D's ``VoxelBlockGrid``).
Voxels are grouped into blocks of ``res``³ voxels: voxel index = block coord * res + local index.
Inside a block, values are stored as ``[res, res, res]`` arrays indexed ``[x, y, z]`` (x slowest).

A block coordinate (bx, by, bz) is packed into one int64 key (21 bits per axis, offset 2²⁰), so
sets of blocks are sorted int64 arrays (NumPy or PyTorch).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_BITS = 21
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
MAX_BLOCK_COORD = _OFFSET - 1  # |block coord| must stay below this

__all__ = ["encode_keys", "decode_keys", "BlockDump", "MAX_BLOCK_COORD"]


def encode_keys(coords_n3: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Pack integer block coordinates [N, 3] (int64 NumPy array or tensor) into int64 keys [N]."""
    c = coords_n3 + _OFFSET
    return (c[:, 0] << (2 * _BITS)) | (c[:, 1] << _BITS) | c[:, 2]


def decode_keys(keys_n: np.ndarray | torch.Tensor) -> np.ndarray | torch.Tensor:
    """Inverse of :func:`encode_keys`: int64 keys [N] -> block coordinates [N, 3] (same library)."""
    x = (keys_n >> (2 * _BITS)) & _MASK
    y = (keys_n >> _BITS) & _MASK
    z = keys_n & _MASK
    if isinstance(keys_n, torch.Tensor):
        return torch.stack([x, y, z], 1) - _OFFSET
    return np.stack([x, y, z], 1) - _OFFSET


@dataclass
class BlockDump:
    """Backend-neutral copy of a sparse TSDF (what ``save`` writes and ``load`` reads).

    Attributes:
        block_coords: int64 [N, 3] block coordinates.
        tsdf: float32 [N, res, res, res] ([x, y, z] inside a block), in [-1, 1]; -1 where unobserved.
        weight: float32 [N, res, res, res]; 0 = unobserved.
        color: float32 [N, res, res, res, 3] RGB in 0..255, or None when no colour was fused.
    """

    block_coords: np.ndarray
    tsdf: np.ndarray
    weight: np.ndarray
    color: np.ndarray | None
