"""Camera geometry shared by every part of simplerecon.

Conventions (the same as the official SimpleRecon code):

* Cameras use OpenCV axes: x right, y down, z forward.
* ``world_T_cam`` maps camera points to world points (``X_w = world_T_cam @ X_c``);
  ``cam_T_world`` is its inverse. Names read right to left.
* Pixel (u, v) (u = column, v = row, 0-based) has its centre at (u + 0.5, v + 0.5).
  With this pixel-corner origin, scaling an image by (sx, sy) scales fx, cx by sx and
  fy, cy by sy exactly.
* Depth is z-depth in metres.

Functions take PyTorch tensors with the shapes in their names (``K_b44`` is [B, 4, 4]);
leading batch dimensions written ``...`` may be any. ``scale_intrinsics`` and the pose
functions also accept NumPy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial.distance import cdist

ArrayT = TypeVar("ArrayT", np.ndarray, torch.Tensor)

__all__ = [
    "vector_norm",
    "normalize_vectors",
    "cosine_similarity",
    "make_K",
    "scale_intrinsics",
    "invert_pose",
    "relative_pose",
    "flip_K",
    "flip_pose",
    "transform_points",
    "pixel_grid",
    "backproject_depth",
    "project_points",
    "reproject_depth",
    "pose_distance",
    "pairwise_pose_measures",
    "rotation_measure",
    "translation_measure",
    "normals_from_depth",
    "gaussian_blur",
    "sobel_gradients",
]


def _copy(x: ArrayT) -> ArrayT:
    return x.clone() if isinstance(x, torch.Tensor) else np.array(x, dtype=np.float64, copy=True)


def vector_norm(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """Euclidean norm over ``dim`` as the square root of a sum of squares.

    Same values as ``torch.linalg.vector_norm`` up to float rounding, but over a short axis that is
    not the last (3-vectors stored [B, 3, N] or [B, M, 3, N]) the CPU reduction of torch is ~100x
    slower than this (it dominated a training step of the cost volume).
    """
    return x.square().sum(dim, keepdim=keepdim).sqrt()


def normalize_vectors(x: torch.Tensor, dim: int, eps: float = 1e-12) -> torch.Tensor:
    """``x / max(||x||, eps)`` over ``dim`` (``torch.nn.functional.normalize`` semantics, fast on CPU).

    The clamp is applied to the squared norm, so a zero vector gets a zero (not NaN) gradient.
    """
    return x / x.square().sum(dim, keepdim=True).clamp_min(eps * eps).sqrt()


def cosine_similarity(a: torch.Tensor, b: torch.Tensor, dim: int, eps: float = 1e-8) -> torch.Tensor:
    """Cosine of the angle between ``a`` and ``b`` along ``dim`` (broadcast), each normalised with
    ``max(||.||, eps)`` as ``torch.nn.functional.cosine_similarity`` does (fast on CPU)."""
    return (normalize_vectors(a, dim, eps) * normalize_vectors(b, dim, eps)).sum(dim)


def make_K(fx: float, fy: float, cx: float, cy: float, size4: bool = True) -> np.ndarray:
    """Pinhole intrinsics as a float64 array, [4, 4] (default) or [3, 3]. Units: pixels."""
    K = np.eye(4 if size4 else 3, dtype=np.float64)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = fx, fy, cx, cy
    return K


def scale_intrinsics(K: ArrayT, from_size: Sequence[float], to_size: Sequence[float]) -> ArrayT:
    """Rescale intrinsics from an image of ``from_size`` = (width, height) to ``to_size``.

    K is [..., 3, 3] or [..., 4, 4] (pixels). Rows 0 (fx, skew, cx) and 1 (fy, cy) are scaled
    by the width and height ratios; exact under the +0.5 pixel-centre convention.
    """
    sx = float(to_size[0]) / float(from_size[0])
    sy = float(to_size[1]) / float(from_size[1])
    out = _copy(K)
    out[..., 0, :] = out[..., 0, :] * sx
    out[..., 1, :] = out[..., 1, :] * sy
    return out


def invert_pose(T: ArrayT) -> ArrayT:
    """Inverse of rigid (or improper, e.g. mirrored) transforms [..., 4, 4]: (R, t) -> (R^T, -R^T t).

    Exact for orthonormal rotations and cheaper and stabler than a general inverse.
    """
    if isinstance(T, torch.Tensor):
        R = T[..., :3, :3]
        t = T[..., :3, 3:]
        Rt = R.transpose(-1, -2)
        out = torch.zeros_like(T)
        out[..., :3, :3] = Rt
        out[..., :3, 3:] = -Rt @ t
        out[..., 3, 3] = 1
        return out
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    Rt = np.swapaxes(R, -1, -2)
    out = np.zeros_like(T)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1
    return out


def flip_K(K: ArrayT, width: float) -> ArrayT:
    """Intrinsics [..., 3|4, 3|4] (pixels) of an image mirrored horizontally, ``width`` pixels wide.

    With the pixel-corner origin u' = width - u, so cx' = width - cx and skew' = -skew.
    """
    out = _copy(K)
    out[..., 0, 2] = width - out[..., 0, 2]
    out[..., 0, 1] = -out[..., 0, 1]
    return out


def flip_pose(world_T_cam: ArrayT) -> ArrayT:
    """Pose [..., 4, 4] (camera -> world) of the horizontally mirrored camera: ``T @ diag(-1, 1, 1, 1)``.

    The mirrored camera has x pointing left (an improper transform); with :func:`flip_K` and the image
    flipped, every world point projects to the mirrored pixel at the same depth.
    """
    out = _copy(world_T_cam)
    out[..., :, 0] = -out[..., :, 0]
    return out


def relative_pose(ref_world_T_cam: ArrayT, src_world_T_cam: ArrayT) -> ArrayT:
    """``ref_cam_T_src_cam`` = ref⁻¹ · src: the source camera's pose in the reference camera frame."""
    return invert_pose(ref_world_T_cam) @ src_world_T_cam


def transform_points(T_b44: torch.Tensor, points_bn3: torch.Tensor) -> torch.Tensor:
    """Apply transforms [..., 4, 4] to points [..., N, 3] (same leading dims, broadcast)."""
    R = T_b44[..., :3, :3]
    t = T_b44[..., :3, 3]
    return points_bn3 @ R.transpose(-1, -2) + t.unsqueeze(-2)


def pixel_grid(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Homogeneous pixel centres [1, 3, H*W]: rows u + 0.5, v + 0.5, 1, index v * W + u.

    This is the official ``pix_coords_13N`` buffer.
    """
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype),
        torch.arange(width, device=device, dtype=dtype),
        indexing="ij",
    )
    ones = torch.ones(height * width, device=device, dtype=dtype)
    return torch.stack([u.reshape(-1) + 0.5, v.reshape(-1) + 0.5, ones])[None]


def backproject_depth(depth_b1hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
    """Depth map (metres) to homogeneous camera-frame points [B, 4, H*W].

    Point = depth · invK[:3, :3] · (u + 0.5, v + 0.5, 1). NaN depth gives NaN points.
    """
    B, _, H, W = depth_b1hw.shape
    pix = pixel_grid(H, W, depth_b1hw.device, depth_b1hw.dtype)
    rays = invK_b44[:, :3, :3] @ pix  # [B, 3, N]
    pts = rays * depth_b1hw.reshape(B, 1, H * W)
    return torch.cat([pts, torch.ones_like(pts[:, :1])], 1)


def project_points(
    points_b4n: torch.Tensor, K_b44: torch.Tensor, cam_T_world_b44: torch.Tensor, eps: float = 1e-8
) -> tuple[torch.Tensor, torch.Tensor]:
    """Project homogeneous world points [B, 4, N] into a camera.

    Returns pixel coordinates [B, 2, N] (pixel-corner origin, so pixel (u, v) has centre
    (u + 0.5, v + 0.5)) and depth z + eps [B, 1, N] in metres. As in the official ``Project3D``,
    points with |z| <= eps keep their unnormalised x, y.
    """
    P = (K_b44 @ cam_T_world_b44)[:, :3, :]
    cam = P @ points_b4n
    z = cam[:, 2:3]
    xy = cam[:, :2]
    safe = z.abs() > eps
    pix = torch.where(safe, xy / (z + eps), xy)
    return pix, z + eps


def reproject_depth(
    depth_b1hw: torch.Tensor,
    invK_src_b44: torch.Tensor,
    src_world_T_cam_b44: torch.Tensor,
    K_dst_b44: torch.Tensor,
    dst_world_T_cam_b44: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Move every pixel of a source depth map into a destination camera.

    Returns destination pixel coordinates [B, 2, H*W] and destination depth [B, 1, H*W] (metres).
    """
    pts_cam = backproject_depth(depth_b1hw, invK_src_b44)
    pts_world = src_world_T_cam_b44 @ pts_cam
    return project_points(pts_world, K_dst_b44, invert_pose(dst_world_T_cam_b44))


def rotation_measure(rel_T: ArrayT) -> ArrayT:
    """DVMVS rotation measure of relative poses [..., 4, 4]: sqrt(2 (1 - min(3, tr R) / 3))."""
    if isinstance(rel_T, torch.Tensor):
        tr = rel_T[..., 0, 0] + rel_T[..., 1, 1] + rel_T[..., 2, 2]
        return torch.sqrt((2.0 * (1.0 - torch.clamp(tr, max=3.0) / 3.0)).clamp(min=0.0))
    tr = np.trace(np.asarray(rel_T)[..., :3, :3], axis1=-2, axis2=-1)
    return np.sqrt(np.maximum(2.0 * (1.0 - np.minimum(tr, 3.0) / 3.0), 0.0))


def translation_measure(rel_T: ArrayT) -> ArrayT:
    """DVMVS translation measure: Euclidean norm of the relative translation (metres)."""
    if isinstance(rel_T, torch.Tensor):
        return torch.linalg.norm(rel_T[..., :3, 3], dim=-1)
    return np.linalg.norm(np.asarray(rel_T)[..., :3, 3], axis=-1)


def pose_distance(rel_T: ArrayT) -> tuple[ArrayT, ArrayT, ArrayT]:
    """DVMVS pose distance of relative poses [..., 4, 4] (e.g. ``relative_pose(a, b)``).

    Returns (combined, rotation measure, translation measure), combined = sqrt(t² + R²).
    """
    R_m = rotation_measure(rel_T)
    t_m = translation_measure(rel_T)
    if isinstance(rel_T, torch.Tensor):
        return torch.sqrt(t_m**2 + R_m**2), R_m, t_m
    return np.sqrt(t_m**2 + R_m**2), R_m, t_m


def pairwise_pose_measures(
    a_world_T_cam_a44: np.ndarray, b_world_T_cam_b44: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """DVMVS pose distance between every pose of ``a`` [A, 4, 4] and every pose of ``b`` [B, 4, 4].

    Poses are rigid ``world_T_cam`` (camera-to-world). Returns (combined, rotation measure,
    translation measure), each float64 [A, B]; entry (i, j) equals
    ``pose_distance(relative_pose(a[i], b[j]))`` but is computed without forming the relative
    poses: ‖t_j − t_i‖ and trace(R_iᵀ R_j) = Σ R_i ∘ R_j, so it costs one [A, 9] × [9, B] product.
    """
    a = np.asarray(a_world_T_cam_a44, dtype=np.float64).reshape(-1, 4, 4)
    b = np.asarray(b_world_T_cam_b44, dtype=np.float64).reshape(-1, 4, 4)
    ta, tb = a[:, :3, 3], b[:, :3, 3]
    t_m = cdist(ta, tb)  # exact differences (no |a|² + |b|² − 2ab cancellation)
    tr = a[:, :3, :3].reshape(-1, 9) @ b[:, :3, :3].reshape(-1, 9).T
    R_m = np.sqrt(np.maximum(2.0 * (1.0 - np.minimum(tr, 3.0) / 3.0), 0.0))
    return np.sqrt(t_m**2 + R_m**2), R_m, t_m


def _gaussian_kernel1d(size: int, sigma: float, device, dtype) -> torch.Tensor:
    x = torch.arange(size, device=device, dtype=dtype) - (size - 1) / 2.0
    k = torch.exp(-(x**2) / (2.0 * sigma**2))
    return k / k.sum()


def gaussian_blur(x_bchw: torch.Tensor, size: int = 5, sigma: float = 2.0) -> torch.Tensor:
    """Separable Gaussian blur with reflect borders (as kornia ``gaussian_blur2d``)."""
    B, C, H, W = x_bchw.shape
    k = _gaussian_kernel1d(size, sigma, x_bchw.device, x_bchw.dtype)
    pad = size // 2
    x = F.pad(x_bchw.reshape(B * C, 1, H, W), (pad, pad, pad, pad), mode="reflect")
    x = F.conv2d(x, k.view(1, 1, 1, size))
    x = F.conv2d(x, k.view(1, 1, size, 1))
    return x.reshape(B, C, H, W)


def sobel_gradients(x_bchw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised Sobel gradients (kernel / 8, replicate border) as kornia ``spatial_gradient``.

    Returns (d/du, d/dv), each [B, C, H, W], per pixel step.
    """
    B, C, H, W = x_bchw.shape
    kx = (
        torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]], device=x_bchw.device, dtype=x_bchw.dtype)
        / 8.0
    )
    k = torch.stack([kx, kx.t()])[:, None]  # [2, 1, 3, 3]
    x = F.pad(x_bchw.reshape(B * C, 1, H, W), (1, 1, 1, 1), mode="replicate")
    g = F.conv2d(x, k).reshape(B, C, 2, H, W)
    return g[:, :, 0], g[:, :, 1]


def normals_from_depth(depth_b1hw: torch.Tensor, invK_b44: torch.Tensor, blur: bool = True) -> torch.Tensor:
    """Surface normals [B, 3, H, W] (unit, camera frame) of a depth map, as the official NormalGenerator.

    Depth is blurred (5×5 Gaussian, σ = 2, reflect) when ``blur``, backprojected with pixel
    centres at +0.5, and n = normalize(∂P/∂u × ∂P/∂v). For a fronto-parallel plane the normal
    is (0, 0, 1), pointing away from the camera. NaN depth propagates to NaN normals.
    """
    B, _, H, W = depth_b1hw.shape
    d = gaussian_blur(depth_b1hw) if blur else depth_b1hw
    pts = backproject_depth(d, invK_b44)[:, :3].reshape(B, 3, H, W)
    du, dv = sobel_gradients(pts)
    n = torch.cross(du, dv, dim=1)
    return normalize_vectors(n, dim=1)


def rotation_matrix(axis: Sequence[float], angle_rad: float) -> np.ndarray:
    """Rotation [3, 3] by ``angle_rad`` about ``axis`` (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * Kx + (1 - math.cos(angle_rad)) * Kx @ Kx


__all__.append("rotation_matrix")
