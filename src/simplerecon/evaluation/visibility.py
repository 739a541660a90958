"""Visibility volumes: which parts of space the ground-truth cameras actually observed.

Mesh accuracy is only fair on predicted surface that the GT could have confirmed. A
:class:`VisibilityVolume` is a voxel grid of visibility values in [0, 1] with a world -> grid
transform; :meth:`VisibilityVolume.sample` trilinearly interpolates it at world points (grid
coordinate i is the centre of voxel i, i.e. ``align_corners=True``; outside the grid reads 0).

Sources:

* :meth:`VisibilityVolume.from_depth_maps` / :meth:`VisibilityVolume.from_scan` build one the
  DoubleTake way: 2 cm voxels over the GT bounds +/- 0.5 m; a voxel is visible if some camera
  sees it (inside the image, z > 0, valid depth at its pixel) no further than the observed
  depth + 0.3 m.
* :func:`crop_to_observed` cuts a complete GT mesh (e.g. a synthetic room) down to the surface the
  depth maps observed, which is what a ScanNet GT mesh is (it is fused from the scan itself), so
  completion / recall only count surface the capture saw.
* :meth:`VisibilityVolume.from_transformerfusion` reads TransformerFusion's
  ``occlusion_mask.npy`` + ``world2grid.txt`` (visibility = 1 - occlusion, grid axes x, y, z).
* :class:`GTCull` (``--cull-gt``) keeps the GT *points* that the scan's cameras saw (for completion
  and recall), from the GT
  mesh alone (no GT depth): the mesh is ray-cast into the cameras at a reduced resolution and a
  point is kept if some camera has it in the image, no further than ``max_depth`` (the fusion
  depth) and not hidden behind the rendered surface by more than a tolerance.

Poses are ``world_T_cam`` (camera -> world), OpenCV axes, metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from simplerecon.core.errors import ScanError, UserError
from simplerecon.core.geometry import invert_pose, scale_intrinsics
from simplerecon.core.io import atomic_path
from simplerecon.core.mesh import (  # noqa: F401  (crop_to_observed, observed_vertex_mask re-exported here)
    crop_to_observed,
    load_mesh,
    observed_vertex_mask,
    sample_surface,
)
from simplerecon.evaluation.raycast import MeshRaycaster
from simplerecon.fusion.config import FusionConfig

__all__ = [
    "VisibilityVolume",
    "GTCull",
    "apply_gt_cull",
    "camera_visible_mask",
    "view_cameras",
    "observed_vertex_mask",
    "crop_to_observed",
]

#: GT culling: a point is hidden when it is this far (m) behind the rendered GT surface ...
CULL_TOLERANCE = 0.05
#: ... in renders this wide (pixels; DoubleTake renders at 256 x 192) ...
CULL_WIDTH = 256
#: ... of at most this many of the scan's frames (evenly spaced: a scan's neighbouring frames see the same).
CULL_MAX_FRAMES = 200
#: Area-weighted GT surface samples on which the kept fraction of the GT surface is measured.
CULL_PROBE_POINTS = 50_000


@dataclass
class VisibilityVolume:
    """Voxel grid of visibility in [0, 1] (bool or float), indexed ``grid[i, j, k]`` along x, y, z.

    Attributes:
        grid: [X, Y, Z] visibility (True / 1 = seen by a GT camera).
        world_to_grid: 4x4 transform from world metres to continuous grid coordinates, where
            integer coordinates are voxel centres.
    """

    grid: np.ndarray
    world_to_grid: np.ndarray

    def __post_init__(self) -> None:
        self.grid = np.asarray(self.grid)
        if self.grid.ndim != 3:
            raise UserError(f"visibility grid must be 3-D, got shape {self.grid.shape}")
        self.world_to_grid = np.asarray(self.world_to_grid, dtype=np.float64)
        if self.world_to_grid.shape != (4, 4):
            raise UserError(f"world_to_grid must be 4x4, got {self.world_to_grid.shape}")

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_origin(cls, grid: np.ndarray, origin: Sequence[float], voxel_size: float) -> VisibilityVolume:
        """Axis-aligned volume: voxel (i, j, k) has its centre at ``origin + voxel_size * (i, j, k)`` (m)."""
        T = np.eye(4)
        T[:3, :3] /= float(voxel_size)
        T[:3, 3] = -np.asarray(origin, dtype=np.float64) / float(voxel_size)
        return cls(grid, T)

    @property
    def voxel_size(self) -> float:
        """Voxel edge length in metres (mean scale of ``world_to_grid``)."""
        return float(1.0 / np.cbrt(abs(np.linalg.det(self.world_to_grid[:3, :3]))))

    @property
    def origin(self) -> np.ndarray:
        """World position (m) of the centre of voxel (0, 0, 0)."""
        return (np.linalg.inv(self.world_to_grid) @ np.array([0.0, 0.0, 0.0, 1.0]))[:3]

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.grid.shape)  # type: ignore[return-value]

    @classmethod
    def from_depth_maps(
        cls,
        depths: Sequence[np.ndarray],
        Ks: Sequence[np.ndarray],
        world_T_cams: Sequence[np.ndarray],
        bounds: tuple[Sequence[float], Sequence[float]],
        voxel_size: float = 0.02,
        margin: float = 0.3,
        chunk: int = 1 << 20,
    ) -> VisibilityVolume:
        """Mark voxels seen by any camera in front of its observed surface, up to ``margin`` behind it.

        Args:
            depths: per camera z-depth [H, W] in metres (NaN / <= 0 invalid: such pixels see nothing).
            Ks: per camera 3x3 intrinsics (pixels, at the depth map's resolution, centres at +0.5).
            world_T_cams: per camera 4x4 camera -> world poses.
            bounds: (min_xyz, max_xyz) world box in metres that the grid covers.
            voxel_size: voxel edge (m); DoubleTake uses 0.02.
            margin: how far behind the observed depth (m) still counts as visible (DoubleTake 0.3).
            chunk: voxels processed at a time (memory ~ 40 bytes per voxel of a chunk).

        A voxel centre X is visible from a camera if z > 0, its pixel floor(K X / z) lies in the
        image, the depth d there is valid and z <= d + margin.
        """
        if not (len(depths) == len(Ks) == len(world_T_cams)):
            raise UserError("depths, Ks and world_T_cams must have the same length")
        lo = np.asarray(bounds[0], dtype=np.float64)
        hi = np.asarray(bounds[1], dtype=np.float64)
        dims = np.maximum(np.ceil((hi - lo) / voxel_size).astype(np.int64) + 1, 1)
        n_vox = int(np.prod(dims))
        vis = np.zeros(n_vox, dtype=bool)
        vol = cls.from_origin(vis.reshape(*dims), lo, voxel_size)
        if len(depths) == 0:
            return vol

        # Per camera: P = K @ cam_T_world (3x4), depth map with invalid as -inf (never passes z <= d + m).
        cams = []
        for depth, K, T in zip(depths, Ks, world_T_cams):
            d = np.asarray(depth, dtype=np.float32)
            d = np.where(np.isfinite(d) & (d > 0), d, -np.inf).astype(np.float32)
            P = np.asarray(K, dtype=np.float64)[:3, :3] @ invert_pose(np.asarray(T, dtype=np.float64))[:3]
            cams.append((torch.from_numpy(P.astype(np.float32)), torch.from_numpy(d.reshape(-1)), d.shape))

        lo_t = torch.tensor(lo, dtype=torch.float32)
        dims_t = torch.tensor(dims)
        for start in range(0, n_vox, chunk):
            idx = torch.arange(start, min(start + chunk, n_vox), dtype=torch.int64)
            k = idx % dims_t[2]
            j = (idx // dims_t[2]) % dims_t[1]
            i = idx // (dims_t[2] * dims_t[1])
            pts = torch.stack([i, j, k], 1).to(torch.float32) * voxel_size + lo_t  # [n, 3]
            for P, dflat, (H, W) in cams:
                if idx.numel() == 0:
                    break
                cam = pts @ P[:, :3].T + P[:, 3]
                z = cam[:, 2]
                front = z > 1e-6
                zs = torch.where(front, z, torch.ones_like(z))
                u = torch.floor(cam[:, 0] / zs)
                v = torch.floor(cam[:, 1] / zs)
                inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
                pix = (v.clamp(0, H - 1) * W + u.clamp(0, W - 1)).to(torch.int64)
                seen = inside & (z <= dflat[pix] + margin)
                if bool(seen.any()):
                    vis[idx[seen].numpy()] = True
                    keep = ~seen
                    idx, pts = idx[keep], pts[keep]
        return vol

    @classmethod
    def from_scan(
        cls,
        scan,
        gt_mesh=None,
        source: str = "depth",
        size: tuple[int, int] | None = (256, 192),
        voxel_size: float = 0.02,
        margin: float = 0.3,
        padding: float = 0.5,
        frame_stride: int = 1,
    ) -> VisibilityVolume:
        """DoubleTake-style visibility volume of a :class:`~simplerecon.data.scan.Scan`.

        Args:
            scan: the scan; its frames give cameras (``world_T_cam``) and GT depth.
            gt_mesh: GT mesh (path or ``trimesh.Trimesh``) whose bounds +/- ``padding`` (m) set the
                grid; defaults to ``scan.gt_mesh_path``; without one, the bounds of the
                back-projected GT depth are used.
            source: ``"depth"`` uses the scan's GT depth maps; ``"mesh"`` ray-casts ``gt_mesh``
                into every camera (what DoubleTake does with its renders).
            size: (width, height) at which depth is used; DoubleTake renders at 256x192. None keeps
                the native depth resolution.
            voxel_size, margin: see :meth:`from_depth_maps`.
            frame_stride: use every n-th frame (1 = all, the protocol).
        """
        if source not in ("depth", "mesh"):
            raise UserError(f"source must be 'depth' or 'mesh', got {source!r}")
        frames = list(scan.frames)[:: max(1, int(frame_stride))]
        if not frames:
            raise ScanError(f"{scan.root}: scan {scan.name} has no frames to build a visibility volume from")
        mesh = None
        if gt_mesh is None and scan.gt_mesh_path is not None and Path(scan.gt_mesh_path).is_file():
            gt_mesh = scan.gt_mesh_path
        if gt_mesh is not None:
            mesh = load_mesh(gt_mesh, what="GT mesh")
        if source == "mesh" and (mesh is None or len(mesh.faces) == 0):
            raise ScanError(f"{scan.root}: visibility from mesh renders needs a GT mesh with faces")

        depths, Ks, poses = [], [], []
        if source == "mesh":
            caster = MeshRaycaster(mesh)
            for f in frames:
                sz = tuple(size) if size is not None else tuple(f.depth_K_size or f.K_size)
                K = f.depth_K if f.depth_K is not None else f.K
                K = scale_intrinsics(K, f.depth_K_size or f.K_size, sz)
                depths.append(caster.render_depth(K, f.world_T_depth_cam, sz))
                Ks.append(K)
                poses.append(f.world_T_depth_cam)
        else:
            if not scan.has_depth:
                raise ScanError(f"{scan.root}: scan {scan.name} has no GT depth maps for a visibility volume")
            for f in frames:
                d, K = f.load_depth(size=size)
                depths.append(d)
                Ks.append(K)
                poses.append(f.world_T_depth_cam)  # the depth map's own camera

        if mesh is not None and len(mesh.vertices):
            lo, hi = mesh.bounds[0] - padding, mesh.bounds[1] + padding
        else:
            lo, hi = _depth_bounds(depths, Ks, poses)
            lo, hi = lo - padding, hi + padding
        return cls.from_depth_maps(depths, Ks, poses, (lo, hi), voxel_size=voxel_size, margin=margin)

    @classmethod
    def from_transformerfusion(cls, occlusion_mask_path, world2grid_path=None) -> VisibilityVolume:
        """Read TransformerFusion's ``occlusion_mask.npy`` (grid [x, y, z], 1 = occluded) and
        ``world2grid.txt`` (4x4 world -> grid); visibility = 1 - occlusion.

        ``world2grid_path`` defaults to ``world2grid.txt`` next to the mask.
        """
        mpath = Path(occlusion_mask_path)
        wpath = Path(world2grid_path) if world2grid_path is not None else mpath.with_name("world2grid.txt")
        try:
            occ = np.load(mpath)
        except FileNotFoundError:
            raise ScanError(f"{mpath}: occlusion mask not found") from None
        except Exception as e:
            raise ScanError(f"{mpath}: cannot read occlusion mask ({type(e).__name__}: {e})") from None
        try:
            T = np.loadtxt(wpath, dtype=np.float64).reshape(4, 4)
        except FileNotFoundError:
            raise ScanError(f"{wpath}: world2grid transform not found (needed with {mpath.name})") from None
        except Exception as e:
            raise ScanError(f"{wpath}: cannot read a 4x4 world2grid matrix ({type(e).__name__}: {e})") from None
        if occ.ndim != 3:
            raise ScanError(f"{mpath}: occlusion mask must be 3-D, got shape {occ.shape}")
        return cls(1.0 - occ.astype(np.float32), T)

    # ------------------------------------------------------------------ use
    def sample(self, points_n3: np.ndarray) -> np.ndarray:
        """Trilinear visibility at world points [N, 3] (m) -> float64 [N] in [0, 1].

        Grid coordinates come from ``world_to_grid``; integer coordinates are voxel centres
        (``align_corners=True``); corners outside the grid count as 0 (zero padding).
        """
        p = np.asarray(points_n3, dtype=np.float64).reshape(-1, 3)
        g = p @ self.world_to_grid[:3, :3].T + self.world_to_grid[:3, 3]
        base = np.floor(g)
        frac = g - base
        base = base.astype(np.int64)
        grid = self.grid.astype(np.float32, copy=False)
        dims = np.array(grid.shape)
        out = np.zeros(len(p), dtype=np.float64)
        for dx in (0, 1):
            wx = frac[:, 0] if dx else 1.0 - frac[:, 0]
            for dy in (0, 1):
                wy = frac[:, 1] if dy else 1.0 - frac[:, 1]
                for dz in (0, 1):
                    wz = frac[:, 2] if dz else 1.0 - frac[:, 2]
                    c = base + (dx, dy, dz)
                    ok = np.all((c >= 0) & (c < dims), axis=1)
                    if ok.any():
                        cc = c[ok]
                        out[ok] += (wx * wy * wz)[ok] * grid[cc[:, 0], cc[:, 1], cc[:, 2]]
        return out

    def save(self, path) -> Path:
        """Write ``grid`` and ``world_to_grid`` to an ``.npz`` atomically; returns the path."""
        path = Path(path)
        with atomic_path(path, suffix=".npz") as tmp:  # np.savez* appends .npz to other names
            np.savez_compressed(tmp, grid=self.grid, world_to_grid=self.world_to_grid)
        return path

    @classmethod
    def load(cls, path) -> VisibilityVolume:
        """Read a volume written by :meth:`save`, or a TransformerFusion ``occlusion_mask.npy``."""
        path = Path(path)
        if path.suffix == ".npy":
            return cls.from_transformerfusion(path)
        try:
            with np.load(path) as z:
                return cls(z["grid"], z["world_to_grid"])
        except FileNotFoundError:
            raise ScanError(f"{path}: visibility volume not found") from None
        except Exception as e:
            raise ScanError(f"{path}: not a visibility volume .npz ({type(e).__name__}: {e})") from None


def _depth_bounds(depths, Ks, poses) -> tuple[np.ndarray, np.ndarray]:
    """World bounding box (m) of all valid back-projected depth pixels and camera centres."""
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for d, K, T in zip(depths, Ks, poses):
        H, W = d.shape
        v, u = np.mgrid[0:H, 0:W]
        ok = np.isfinite(d) & (d > 0)
        T = np.asarray(T, dtype=np.float64)
        lo = np.minimum(lo, T[:3, 3])
        hi = np.maximum(hi, T[:3, 3])
        if not ok.any():
            continue
        z = d[ok].astype(np.float64)
        x = (u[ok] + 0.5 - K[0, 2]) / K[0, 0] * z
        y = (v[ok] + 0.5 - K[1, 2]) / K[1, 1] * z
        pw = np.stack([x, y, z], 1) @ T[:3, :3].T + T[:3, 3]
        lo = np.minimum(lo, pw.min(0))
        hi = np.maximum(hi, pw.max(0))
    return lo, hi


# ---------------------------------------------------------------------- GT culling (--cull-gt)
#: A camera for culling: (K_33 at ``size`` in pixels, world_T_cam 4x4 in metres, size = (width, height)).
Camera = tuple[np.ndarray, np.ndarray, tuple[int, int]]


def view_cameras(
    scan, frame_stride: int = 1, width: int = CULL_WIDTH, max_frames: int = CULL_MAX_FRAMES
) -> list[Camera]:
    """The scan's colour cameras (the ones the prediction was fused from), thinned, at a reduced resolution.

    Every ``frame_stride``-th frame, then at most ``max_frames`` of those evenly spaced; frames with
    a non-finite (lost-tracking) pose are dropped; intrinsics are scaled to ``width`` pixels wide
    (never up) with the frame's aspect ratio.
    """
    frames = [f for f in list(scan.frames)[:: max(1, int(frame_stride))] if np.isfinite(f.world_T_cam).all()]
    if len(frames) > max_frames:
        frames = [frames[i] for i in np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))]
    cams: list[Camera] = []
    for f in frames:
        w0, h0 = (int(x) for x in f.K_size)
        w = min(int(width), w0)
        size = (w, max(1, round(h0 * w / w0)))
        cams.append((np.asarray(f.K_at(size), dtype=np.float64)[:3, :3], np.asarray(f.world_T_cam, np.float64), size))
    return cams


def _max3x3(d: np.ndarray) -> np.ndarray:
    """Largest value of each pixel's 3x3 neighbourhood (edge pixels: of the neighbours inside)."""
    p = np.pad(d, 1, mode="edge")
    H, W = d.shape
    return np.max([p[i : i + H, j : j + W] for i in range(3) for j in range(3)], axis=0)


def camera_visible_mask(
    points_n3: np.ndarray, mesh, cameras: Sequence[Camera], max_depth: float, tol: float = CULL_TOLERANCE
) -> np.ndarray:
    """Which world points [N, 3] (m) some camera saw, judged from ``mesh`` alone: bool [N].

    ``mesh`` (a Trimesh, the occluder: the GT mesh itself) is ray-cast into each camera. A point
    at camera depth z is seen if z > 0, its pixel floor(K X / z) is in the image, z <= ``max_depth``
    (m) and z <= D + ``tol`` (m), with D the largest rendered depth of that pixel and its 8
    neighbours; a ray that misses the mesh hides nothing. The 3x3 maximum keeps a surface seen at
    a grazing angle, whose depth changes by more than ``tol`` across one low-resolution pixel,
    from hiding itself; it lets a point peek one pixel past an occluder's edge.
    """
    X = np.asarray(points_n3, dtype=np.float64).reshape(-1, 3)
    seen = np.zeros(len(X), dtype=bool)
    caster = MeshRaycaster(mesh)
    for K, T, (W, H) in cameras:
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        D = caster.render_depth(K, T, (W, H))
        D = _max3x3(np.where(np.isfinite(D), D, np.inf)).reshape(-1)
        cam_T_world = invert_pose(np.asarray(T, dtype=np.float64))
        cam = X[todo] @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        z = cam[:, 2]
        front = (z > 1e-6) & (z <= max_depth)
        zs = np.where(front, z, 1.0)
        u = np.floor((K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / zs + K[0, 2])
        v = np.floor(K[1, 1] * cam[:, 1] / zs + K[1, 2])
        inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        pix = (np.clip(v, 0, H - 1) * W + np.clip(u, 0, W - 1)).astype(np.int64)
        seen[todo[inside & (z <= D[pix] + tol)]] = True
    return seen


@dataclass(frozen=True)
class GTCull:
    """Cull the GT point set to what the scan's cameras saw (``--cull-gt``; off in the published protocols).

    Synthetic and Replica-style GT meshes are whole rooms; a capture sees part of one, and recall
    would count every unseen wall as missed. ScanNet GT meshes need no cull: they are fused from the
    scan itself.

    Attributes:
        cameras: :data:`Camera` tuples (:func:`view_cameras`).
        max_depth: a point farther than this (m) from a camera is not seen by it (the fusion depth).
        tol: how far (m) behind the rendered GT surface a point still counts as seen.
    """

    cameras: tuple[Camera, ...]
    max_depth: float = FusionConfig.max_depth
    tol: float = CULL_TOLERANCE

    @classmethod
    def from_scan(
        cls, scan, max_depth: float = FusionConfig.max_depth, frame_stride: int = 1, tol: float = CULL_TOLERANCE
    ) -> GTCull:
        """The cull for ``scan``'s cameras (:func:`view_cameras`; ``frame_stride`` thins them first).

        Needs only poses and intrinsics, no GT depth. ``max_depth``: the fusion depth (m).
        """
        if not (np.isfinite(max_depth) and max_depth > 0):
            raise UserError(f"cull max depth must be a positive number of metres, got {max_depth!r}")
        cams = view_cameras(scan, frame_stride)
        if not cams:
            raise ScanError(f"{scan.root}: scan {scan.name} has no camera with a valid pose to cull the GT mesh to")
        return cls(tuple(cams), float(max_depth), float(tol))

    def apply(self, gt_pts: np.ndarray, gt_mesh, seed: int = 0) -> tuple[np.ndarray, float, str]:
        """The kept GT points [K, 3], the fraction (0-1) of the GT surface kept, and what was done, in words.

        The fraction is measured on :data:`CULL_PROBE_POINTS` area-weighted samples of ``gt_mesh``
        (the GT points may be vertices, whose density varies); without faces, on the points.
        Raises ScanError if nothing is in view (the scan and the GT mesh are not in one frame).
        """
        pts = np.asarray(gt_pts, dtype=np.float64).reshape(-1, 3)
        v, f = np.asarray(gt_mesh.vertices, dtype=np.float64), np.asarray(gt_mesh.faces, dtype=np.int64)
        probe = sample_surface(v, f, CULL_PROBE_POINTS, seed=[int(seed), 2]) if len(f) else np.zeros((0, 3))
        seen = camera_visible_mask(np.concatenate([pts, probe]), gt_mesh, self.cameras, self.max_depth, self.tol)
        keep, probe_seen = seen[: len(pts)], seen[len(pts) :]
        if not keep.any():
            raise ScanError(
                f"no GT point is in view of the scan's {len(self.cameras)} cameras within {self.max_depth:g} m: "
                "are the scan's poses and the GT mesh in the same frame?"
            )
        frac = float(probe_seen.mean()) if len(probe_seen) else float(keep.mean())
        how = (
            f"culled to the cameras' view for comp/recall ({int(keep.sum()):,} of {len(pts):,} kept, "
            f"{frac:.0%} of the GT surface; {len(self.cameras)} cameras, depth <= {self.max_depth:g} m)"
        )
        return pts[keep], frac, how


def apply_gt_cull(
    gt_cull: GTCull | None, gt_pts: np.ndarray, gt_desc: str, gt_mesh, seed: int = 0
) -> tuple[np.ndarray, str, dict[str, Any]]:
    """What every mesh protocol does with ``gt_cull``: (the GT points ``comp`` / ``recall`` use, the GT
    description, result keys); ``acc`` / ``precision`` keep all of ``gt_pts``.

    The keys are ``gt_culled`` (bool) and ``gt_kept_fraction`` (fraction of the GT surface kept, 1.0
    without a cull).
    """
    if gt_cull is None:
        return gt_pts, gt_desc, {"gt_culled": False, "gt_kept_fraction": 1.0}
    pts, frac, how = gt_cull.apply(gt_pts, gt_mesh, seed)
    return pts, f"{gt_desc}, {how}", {"gt_culled": True, "gt_kept_fraction": frac}
