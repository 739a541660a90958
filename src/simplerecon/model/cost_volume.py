"""Plane-sweep cost volumes of SimpleRecon (the official architecture).

Both volumes sweep ``num_planes`` fronto-parallel planes, log-spaced between ``min_depth`` and
``max_depth`` (metres, plane 0 nearest), through the reference camera on the matching grid
(image/4). For every plane, each reference pixel centre (u + 0.5, v + 0.5) is backprojected with
the reference ``invK``, moved into each source camera with ``src_cam_T_ref_cam`` and projected
with the source ``K``; source matching features are sampled there (bilinear, zero padding).

* :class:`DotProductVolume` – sum over sources of the masked feature dot product (``dot_product``).
* :class:`FeatureVolume` – the metadata volume: per pixel and plane a vector of warped features,
  reference features, masks, depths, dot products, ray angles, rays and pose distances goes
  through an MLP to one score (``hero``).

Each has a straightforward per-plane path (as the official code, used as the reference) and a
fast path (``fast=True``) that processes chunks of planes at once, reuses per-pixel geometry and,
for the MLP, splits the first linear layer so that channels constant over planes (reference
features, reference ray, pose metadata) and over pixels (plane depth) are multiplied once.
The full [B, M, C+..., D, H, W] tensor is never materialised. On CPU the dot-product fast path
goes through a fused C kernel (:func:`fused_dot_volume`: warp, bilinear sampling of channels-last
features, dot product, mask and sum over sources per pixel; no sampled features are stored), built
once with the system C compiler; without one it falls back to the chunked grid_sample path.

State-dict keys match the official ones: ``linear_ramp_1d11``, ``backprojector.pix_coords_13N``,
``projector.eps`` and (MLP) ``mlp.net.{0,2,4}.{weight,bias}``.
"""

from __future__ import annotations

import ctypes
import math
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F

from simplerecon.core import geometry
from simplerecon.core.errors import ConfigError, UserError
from simplerecon.core.native import load_kernel_file, run_parallel

__all__ = [
    "BackprojectBuffer",
    "ProjectBuffer",
    "DotProductVolume",
    "FeatureVolume",
    "matching_contrast",
    "mlp_input_width",
]


class BackprojectBuffer(nn.Module):
    """Holds the official ``pix_coords_13N`` buffer [1, 3, H*W] (pixel centres, see geometry.pixel_grid)."""

    def __init__(self, height: int, width: int):
        super().__init__()
        self.height, self.width = height, width
        self.register_buffer("pix_coords_13N", geometry.pixel_grid(height, width))

    def set_resolution(self, height: int, width: int) -> None:
        """Regenerate the pixel grid for a new resolution (buffers are recomputable)."""
        dev = self.pix_coords_13N.device
        self.height, self.width = height, width
        self.pix_coords_13N = geometry.pixel_grid(height, width, device=dev)

    def forward(self, depth_b1hw: torch.Tensor, invK_b44: torch.Tensor) -> torch.Tensor:
        """Homogeneous camera points [B, 4, H*W] of a depth map (metres)."""
        rays = invK_b44[:, :3, :3] @ self.pix_coords_13N
        pts = depth_b1hw.reshape(depth_b1hw.shape[0], 1, -1) * rays
        return torch.cat([pts, torch.ones_like(pts[:, :1])], 1)


class ProjectBuffer(nn.Module):
    """Holds the official ``eps`` buffer [1, 1, 1] (1e-8) and projects like ``geometry.project_points``."""

    def __init__(self, eps: float = 1e-8):
        super().__init__()
        self.register_buffer("eps", torch.full((1, 1, 1), eps))

    def forward(
        self, points_b4n: torch.Tensor, K_b44: torch.Tensor, cam_T_world_b44: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns pixel coords [B, 2, N] and depth z + eps [B, 1, N] (metres)."""
        return geometry.project_points(points_b4n, K_b44, cam_T_world_b44, eps=float(self.eps.flatten()[0]))


def matching_contrast(cost_bdhw: torch.Tensor) -> torch.Tensor:
    """The cost volume's own confidence: standard deviation of the cost over the depth planes [B, H, W].

    A pixel whose cost barely changes from plane to plane (texture-less surfaces, views the sources do
    not see) carries little matching evidence, so its depth comes from the image prior alone; on real
    captures those pixels hold most of the depth error (docs/experiments.md). Units are the cost's own
    (model-specific): compare contrasts of one model, e.g. against their median over a run. float32."""
    return cost_bdhw.float().std(dim=1)


def mlp_input_width(num_sources: int, matching_dim: int) -> int:
    """Width of the metadata vector: (M+1)·C visual + (M+1) depths + 3(M+1) rays + 3M (angle, mask, dot) + 3M pose."""
    M, C = num_sources, matching_dim
    return (M + 1) * C + (M + 1) + 3 * (M + 1) + 3 * M + 3 * M


class _PlaneSweep(nn.Module):
    """Shared plane-sweep geometry (official ``CostVolumeManager`` buffers)."""

    def __init__(self, height: int, width: int, num_planes: int = 64, min_depth: float = 0.25, max_depth: float = 5.0):
        super().__init__()
        if not (0 < min_depth < max_depth):
            raise ConfigError(f"need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
        self.num_planes = num_planes
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.register_buffer("linear_ramp_1d11", torch.linspace(0, 1, num_planes).view(1, num_planes, 1, 1))
        self.backprojector = BackprojectBuffer(height, width)
        self.projector = ProjectBuffer()
        self.chunk_planes = 2  # planes per fast-path chunk: small chunks keep the per-chunk tensors cache-resident

    @property
    def height(self) -> int:
        return self.backprojector.height

    @property
    def width(self) -> int:
        return self.backprojector.width

    def set_resolution(self, height: int, width: int) -> None:
        self.backprojector.set_resolution(height, width)

    def depth_planes(self) -> torch.Tensor:
        """Plane depths [D] (metres), log-spaced, nearest first."""
        ramp = self.linear_ramp_1d11.flatten().float()
        return torch.exp(math.log(self.min_depth) + math.log(self.max_depth / self.min_depth) * ramp)

    # ---------------------------------------------------------------- geometry helpers
    def _grid(self, pix_k2n: torch.Tensor) -> torch.Tensor:
        """Pixel coords [..., 2, N] -> grid_sample grid [..., N, 2] in [-1, 1] (align_corners=False)."""
        scale = torch.tensor([self.width, self.height], device=pix_k2n.device, dtype=pix_k2n.dtype)
        g = pix_k2n.transpose(-1, -2) / scale
        return (g - 0.5) * 2

    def _bounds_mask(self, pix_bm2n: torch.Tensor) -> torch.Tensor:
        u, v = pix_bm2n[..., 0, :], pix_bm2n[..., 1, :]
        return (u > 2) & (u < self.width - 2) & (v > 2) & (v < self.height - 2)

    def _overall_mask(self, pix_bm2n: torch.Tensor, z_bm1n: torch.Tensor) -> torch.Tensor:
        """Official mask at one plane: any source in front AND any source in the 2-px inset bounds -> [B, H, W]."""
        B = pix_bm2n.shape[0]
        front = (z_bm1n[:, :, 0] > 0).any(1)
        inside = self._bounds_mask(pix_bm2n).any(1)
        return (front & inside).view(B, self.height, self.width)

    def _check(self, ref_feats_bchw: torch.Tensor, src_feats_bmchw: torch.Tensor) -> None:
        H, W = ref_feats_bchw.shape[-2:]
        if (H, W) != (self.height, self.width):
            raise UserError(
                f"matching features are {W}x{H} but the cost volume was built for {self.width}x{self.height}; "
                "call model.set_image_size(...) or pass images at the model's image size"
            )
        if src_feats_bmchw.dim() != 5:
            raise UserError(f"source features must be [B, M, C, H, W], got {tuple(src_feats_bmchw.shape)}")

    def _plane_points(self, ref_invK_b44, src_K_bm44, src_T_ref_bm44):
        """Per-pixel rays and projection terms for the fast path.

        Returns rays_b3n (invK·pix), A_bm3n = (K·T)[:3,:3]·rays, t_bm31 = (K·T)[:3,3].
        A point on plane d projects to cam = d·A + t.
        """
        rays = ref_invK_b44[:, :3, :3] @ self.backprojector.pix_coords_13N  # [B,3,N]
        P = src_K_bm44 @ src_T_ref_bm44  # [B,M,4,4]
        A = P[:, :, :3, :3] @ rays[:, None]  # [B,M,3,N]
        t = P[:, :, :3, 3:]  # [B,M,3,1]
        return rays, A, t

    def _plane_slow(self, d, src_feats_bmchw, src_T_ref_bm44, src_K_bm44, ref_invK_b44):
        """Straightforward warp of one plane: returns X_b4n (ref-frame points), pix [B,M,2,N], z [B,M,1,N], warped [B,M,C,H,W]."""
        B, M, C, H, W = src_feats_bmchw.shape
        depth_b1hw = d.view(1, 1, 1, 1).expand(B, 1, H, W)
        X_b4n = self.backprojector(depth_b1hw, ref_invK_b44)
        X_k4n = X_b4n[:, None].expand(B, M, 4, H * W).reshape(B * M, 4, H * W)
        pix, z = self.projector(X_k4n, src_K_bm44.reshape(B * M, 4, 4), src_T_ref_bm44.reshape(B * M, 4, 4))
        grid = self._grid(pix).reshape(B * M, H, W, 2)
        warped = F.grid_sample(
            src_feats_bmchw.reshape(B * M, C, H, W).float(),
            grid,
            mode="bilinear",
            padding_mode="zeros",
            align_corners=False,
        )
        return X_b4n, pix.view(B, M, 2, H * W), z.view(B, M, 1, H * W), warped.view(B, M, C, H, W)

    def _project_chunk(self, A_m3n, t_m31, d_c):
        """Source depth z + eps and pixel coords u, v [M, Dc, N] of the points d·ray, d in ``d_c`` [Dc]
        (elementwise, so a plane's values do not depend on the chunk it is in)."""
        M, _, N = A_m3n.shape
        Dc = d_c.numel()
        eps = float(self.projector.eps.flatten()[0])
        dd = d_c.view(1, Dc, 1)
        cam = [A_m3n[:, i].view(M, 1, N) * dd + t_m31[:, i].view(M, 1, 1) for i in range(3)]
        z = cam[2]
        ze = z + eps
        safe = z.abs() > eps
        u = torch.where(safe, cam[0] / ze, cam[0])
        v = torch.where(safe, cam[1] / ze, cam[1])
        return ze, u, v

    def _sample_chunk(self, feats_mchw, A_m3n, t_m31, d_c, out_mcdn=None):
        """Fast warp of one batch element for a chunk of planes.

        feats [M, C, H, W], A [M, 3, N], t [M, 3, 1], d_c [Dc] -> warped [M, C, Dc, N] (written into
        ``out_mcdn`` when given), source depth z + eps [M, Dc, N], pixel coords u, v [M, Dc, N].
        """
        M, C, H, W = feats_mchw.shape
        Dc = d_c.numel()
        N = H * W
        ze, u, v = self._project_chunk(A_m3n, t_m31, d_c)
        grid = torch.stack([(u / W - 0.5) * 2, (v / H - 0.5) * 2], -1).view(M, Dc * H, W, 2)
        warped = F.grid_sample(feats_mchw.float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        warped = warped.view(M, C, Dc, N)
        if out_mcdn is not None:
            out_mcdn.copy_(warped)
            warped = out_mcdn
        return warped, ze, u, v

    def _overall_mask_b(self, u_mn, v_mn, ze_mn) -> torch.Tensor:
        """Official mask of one batch element at one plane -> [H, W] bool."""
        inside = ((u_mn > 2) & (u_mn < self.width - 2) & (v_mn > 2) & (v_mn < self.height - 2)).any(0)
        return ((ze_mn > 0).any(0) & inside).view(self.height, self.width)

    def _finish(self, cost_bdhw: torch.Tensor):
        with torch.no_grad():
            idx = cost_bdhw.argmax(1)
            argmax_depth = self.depth_planes().to(cost_bdhw.device)[idx]
        return argmax_depth


class DotProductVolume(_PlaneSweep):
    """Dot-product cost volume: C[b, d] = Σ_k mask_k · <f_ref, warp_d(f_k)> (sum, not mean).

    The fast path on CPU uses the fused C kernel (:func:`fused_dot_volume`; warp coordinates in float64)
    when it can be built, else chunks of planes through ``grid_sample``. ``use_kernel = False`` forces the latter.
    """

    use_kernel = True

    def forward(
        self,
        ref_feats_bchw: torch.Tensor,
        src_feats_bmchw: torch.Tensor,
        src_T_ref_bm44: torch.Tensor,
        ref_T_src_bm44: torch.Tensor,
        src_K_bm44: torch.Tensor,
        ref_invK_b44: torch.Tensor,
        return_mask: bool = False,
        fast: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Cost volume [B, D, H, W], argmax depth [B, H, W] (metres) and ``None`` (no mask).

        Poses: ``src_T_ref`` = src_cam_T_ref_cam, ``ref_T_src`` = ref_cam_T_src_cam (unused here);
        ``src_K`` / ``ref_invK`` at the matching-grid resolution.
        """
        del ref_T_src_bm44, return_mask
        self._check(ref_feats_bchw, src_feats_bmchw)
        B, M, C, H, W = src_feats_bmchw.shape
        planes = self.depth_planes().to(ref_feats_bchw.device)
        ref = ref_feats_bchw.float()
        if not fast:
            out = []
            for d in planes:
                _, _, z, warped = self._plane_slow(d, src_feats_bmchw, src_T_ref_bm44, src_K_bm44, ref_invK_b44)
                dot = (ref[:, None] * warped).sum(2)  # [B,M,H,W]
                out.append((dot * (z.view(B, M, H, W) > 0).float()).sum(1))
            cost = torch.stack(out, 1)
            return cost, self._finish(cost), None
        if (
            self.use_kernel
            and ref.device.type == "cpu"
            and not (
                torch.is_grad_enabled()
                and any(x.requires_grad for x in (ref, src_feats_bmchw, ref_invK_b44, src_K_bm44, src_T_ref_bm44))
            )
        ):
            rays = ref_invK_b44.double()[:, :3, :3] @ self.backprojector.pix_coords_13N.double()  # [B,3,N]
            P = src_K_bm44.double() @ src_T_ref_bm44.double()  # [B,M,4,4]
            A64 = P[:, :, :3, :3] @ rays[:, None]  # [B,M,3,N]
            eps = float(self.projector.eps.flatten()[0])
            costs = []
            for b in range(B):
                c = fused_dot_volume(ref[b].reshape(C, H * W), src_feats_bmchw[b], A64[b], P[b, :, :3, 3], planes, eps)
                if c is None:
                    break
                costs.append(c.view(self.num_planes, H, W))
            if len(costs) == B:
                cost = torch.stack(costs, 0)
                return cost, self._finish(cost), None
        _, A, t = self._plane_points(ref_invK_b44, src_K_bm44, src_T_ref_bm44)
        costs = []
        for b in range(B):
            ref_b = ref[b].reshape(1, C, 1, H * W)
            chunks = []
            for s in range(0, self.num_planes, self.chunk_planes):
                d_c = planes[s : s + self.chunk_planes]
                warped, ze, _, _ = self._sample_chunk(src_feats_bmchw[b], A[b], t[b], d_c)
                dot = warped[:, 0] * ref_b[:, 0]  # [M,Dc,N]: per-channel multiply-adds (fast on CPU)
                for c in range(1, C):
                    dot.addcmul_(warped[:, c], ref_b[:, c])
                chunks.append((dot * (ze > 0)).sum(0))
            costs.append(torch.cat(chunks, 0).view(self.num_planes, H, W))
        cost = torch.stack(costs, 0)
        return cost, self._finish(cost), None


class _MLP(nn.Module):
    """Official ``MLP``: Linear/LeakyReLU(0.01) stack, no final activation; keys ``net.{0,2,4}``."""

    def __init__(self, channels: list[int]):
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(len(channels) - 1):
            layers.append(nn.Linear(channels[i], channels[i + 1]))
            if i < len(channels) - 2:
                layers.append(nn.LeakyReLU(0.01))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class FeatureVolume(_PlaneSweep):
    """Metadata feature volume with an MLP (hero model), official channel layout.

    On CPU in float32 the fast path's per-plane MLP inputs are written by a fused C kernel
    (:class:`_FeatureVarKernel`, ``feature_volume.c``; projection in float64) when it can be built,
    else by tensor ops (:meth:`_chunk_inputs`). ``use_kernel = False`` forces the latter.
    """

    use_kernel = True
    kernel_columns = 1024  # pixels per chunk and thread of the C kernel path (var and GEMM buffers in cache)

    def __init__(
        self,
        height: int,
        width: int,
        num_planes: int = 64,
        min_depth: float = 0.25,
        max_depth: float = 5.0,
        num_sources: int = 7,
        matching_dim: int = 16,
        mlp_hidden: tuple[int, ...] = (128, 128),
    ):
        super().__init__(height, width, num_planes, min_depth, max_depth)
        self.num_sources, self.matching_dim = num_sources, matching_dim
        self.mlp = _MLP([mlp_input_width(num_sources, matching_dim), *mlp_hidden, 1])

    # ---------------------------------------------------------------- channel layout
    def _layout(self) -> dict[str, slice]:
        M, C = self.num_sources, self.matching_dim
        names = [
            ("warp", M * C),
            ("ref", C),
            ("mask", M),
            ("z", M),
            ("depth", 1),
            ("dot", M),
            ("angle", M),
            ("ref_ray", 3),
            ("src_ray", 3 * M),
            ("pose", 3 * M),
        ]
        out, s = {}, 0
        for n, w in names:
            out[n] = slice(s, s + w)
            s += w
        return out

    def _pose_meta(self, ref_T_src_bm44: torch.Tensor) -> torch.Tensor:
        """[B, 3M]: combined distance, rotation measure, translation measure of each source."""
        comb, R_m, t_m = geometry.pose_distance(ref_T_src_bm44)
        return torch.cat([comb, R_m, t_m], 1)

    def forward(
        self,
        ref_feats_bchw: torch.Tensor,
        src_feats_bmchw: torch.Tensor,
        src_T_ref_bm44: torch.Tensor,
        ref_T_src_bm44: torch.Tensor,
        src_K_bm44: torch.Tensor,
        ref_invK_b44: torch.Tensor,
        return_mask: bool = False,
        fast: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Cost volume [B, D, H, W] (higher = more likely), argmax depth [B, H, W] (m), mask [B, H, W] | None.

        ``src_T_ref_bm44`` = src_cam_T_ref_cam, ``ref_T_src_bm44`` = ref_cam_T_src_cam (source pose in the
        reference frame); ``src_K_bm44`` / ``ref_invK_b44`` at the matching-grid resolution.
        """
        self._check(ref_feats_bchw, src_feats_bmchw)
        B, M, C, H, W = src_feats_bmchw.shape
        if M != self.num_sources or C != self.matching_dim:
            raise UserError(
                f"this feature volume expects {self.num_sources} sources with {self.matching_dim}-dim features, "
                f"got {M} sources with {C}"
            )
        if (
            fast
            and torch.is_grad_enabled()
            and (any(p.requires_grad for p in self.mlp.parameters()) or src_feats_bmchw.requires_grad)
        ):
            fast = False  # the fast path writes into buffers (no autograd): train with the straightforward path
        if fast:
            return self._forward_fast(
                ref_feats_bchw, src_feats_bmchw, src_T_ref_bm44, ref_T_src_bm44, src_K_bm44, ref_invK_b44, return_mask
            )
        planes = self.depth_planes().to(ref_feats_bchw.device)
        ref = ref_feats_bchw.float()
        pose = self._pose_meta(ref_T_src_bm44)[:, :, None, None].expand(B, 3 * M, H, W)
        centres = ref_T_src_bm44[:, :, :3, 3]  # [B,M,3] source centres in ref frame
        costs, mask = [], None
        for i, d in enumerate(planes):
            X_b4n, pix, z, warped = self._plane_slow(d, src_feats_bmchw, src_T_ref_bm44, src_K_bm44, ref_invK_b44)
            m = (z > 0).float().view(B, M, H, W)
            dot = (ref[:, None] * warped).sum(2) * m
            X = X_b4n[:, :3]  # [B,3,N]
            ref_ray = geometry.normalize_vectors(X, dim=1)
            src_ray = geometry.normalize_vectors(X[:, None] - centres[..., None], dim=2)  # [B,M,3,N]
            angle = geometry.cosine_similarity(ref_ray[:, None], src_ray, dim=2, eps=1e-5)  # [B,M,N]
            feats = torch.cat(
                [
                    warped.reshape(B, M * C, H, W),
                    ref,
                    m,
                    z.view(B, M, H, W),
                    d.view(1, 1, 1, 1).expand(B, 1, H, W),
                    dot,
                    angle.view(B, M, H, W),
                    ref_ray.view(B, 3, H, W),
                    src_ray.reshape(B, 3 * M, H, W),
                    pose,
                ],
                1,
            )
            costs.append(self.mlp(feats.permute(0, 2, 3, 1)).squeeze(-1))
            if return_mask and i == len(planes) - 1:
                mask = self._overall_mask(pix, z)
        cost = torch.stack(costs, 1)
        return cost, self._finish(cost), mask

    def _split_weights(self):
        """First-layer weight split into (W_var [H1, MC + 4M + 3M + 1], W_const [H1, C + 3 + 3M], bias [H1]).

        Variable (per plane) channels in the fast layout: warped features, mask, z, dot, angle,
        source rays, plane depth; constant over planes: reference features, reference ray, pose.
        """
        L = self._layout()
        W1 = self.mlp.net[0].weight
        var = torch.cat(
            [
                W1[:, L["warp"]],
                W1[:, L["mask"]],
                W1[:, L["z"]],
                W1[:, L["dot"]],
                W1[:, L["angle"]],
                W1[:, L["src_ray"]],
                W1[:, L["depth"]],
            ],
            1,
        )
        const = torch.cat([W1[:, L["ref"]], W1[:, L["ref_ray"]], W1[:, L["pose"]]], 1)
        return var, const, self.mlp.net[0].bias

    def _forward_fast(
        self, ref_feats_bchw, src_feats_bmchw, src_T_ref_bm44, ref_T_src_bm44, src_K_bm44, ref_invK_b44, return_mask
    ):
        """Fast path of :meth:`forward` (no autograd): chunks of planes, first MLP layer split into the
        plane-constant part (once per pixel) and the per-plane part, GEMMs into reused buffers."""
        B, M, C, H, W = src_feats_bmchw.shape
        N = H * W
        dev = ref_feats_bchw.device
        planes = self.depth_planes().to(dev)
        ref = ref_feats_bchw.float().reshape(B, C, N)
        rays, A, t = self._plane_points(ref_invK_b44, src_K_bm44, src_T_ref_bm44)
        rnorm = geometry.vector_norm(rays, dim=1)  # [B,N]
        ref_ray = geometry.normalize_vectors(rays, dim=1)  # [B,3,N] (normalize(d·r) = normalize(r) for d > 0)
        centres = ref_T_src_bm44[:, :, :3, 3].float()  # [B,M,3] source centres in the ref frame
        rdotc = torch.einsum("bkx,bxn->bkn", centres, ref_ray)  # [B,M,N]
        W_var, W_const, b1 = self._split_weights()
        const_in = torch.cat([ref, ref_ray, self._pose_meta(ref_T_src_bm44)[:, :, None].expand(B, 3 * M, N)], 1)
        h_const = torch.matmul(W_const, const_in) + b1[None, :, None]  # [B,H1,N]
        # compute dtype: float32, or the autocast dtype (the GEMMs below use out= buffers, which
        # autocast does not cast, so cast explicitly)
        cdt = torch.get_autocast_dtype(dev.type) if torch.is_autocast_enabled(dev.type) else torch.float32
        mlp = _ChunkedMLP(self.mlp, W_var, dev, cdt)
        H1 = mlp.H1
        kern = self._var_kernel(dev, cdt, C, mlp.Fv)
        if kern is not None:  # the fused C kernel writes ``var`` (projection in float64)
            rays64 = ref_invK_b44.double()[:, :3, :3] @ self.backprojector.pix_coords_13N.double()
            P64 = (src_K_bm44.double() @ src_T_ref_bm44.double())[:, :, :3]  # [B,M,3,4]
        costs, masks = [], []
        for b in range(B):
            if kern is not None:
                kern.prepare(src_feats_bmchw[b], ref[b], P64[b], rays64[b], ref_T_src_bm44[b, :, :3, 3], planes)
                costs.append(self._kernel_costs(kern, h_const[b], mlp).view(self.num_planes, H, W))
            else:
                Dmax = min(self.chunk_planes, self.num_planes)
                hc_rep = h_const[b][:, None, :].expand(H1, Dmax, N).reshape(H1, Dmax * N).to(cdt)
                chunks = []
                for s in range(0, self.num_planes, self.chunk_planes):
                    d_c = planes[s : s + self.chunk_planes]
                    Dc = d_c.numel()
                    var = self._chunk_inputs(
                        src_feats_bmchw[b], ref[b], A[b], t[b], rays[b], rnorm[b], centres[b], rdotc[b], d_c, mlp
                    )
                    hc = hc_rep if Dc == Dmax else hc_rep.view(H1, Dmax, N)[:, :Dc].reshape(H1, Dc * N)
                    chunks.append(mlp(hc, var).view(Dc, N).float())
                costs.append(torch.cat(chunks, 0).view(self.num_planes, H, W))
            if return_mask:  # (float32 projection of the last plane, as the torch path's chunks)
                ze, u, v = self._project_chunk(A[b], t[b], planes[-1:])
                masks.append(self._overall_mask_b(u[:, 0], v[:, 0], ze[:, 0]))
        cost = torch.stack(costs, 0)
        mask = torch.stack(masks, 0) if return_mask else None
        return cost, self._finish(cost), mask

    def _var_kernel(self, dev: torch.device, cdt: torch.dtype, C: int, Fv: int) -> _FeatureVarKernel | None:
        """The fused C kernel of ``var`` when it applies (CPU, float32 compute, C % 8 == 0, built), else None."""
        if not self.use_kernel or dev.type != "cpu" or cdt != torch.float32 or C % 8 != 0:
            return None
        fn = _load_feature_kernel(C)
        return None if fn is None else _FeatureVarKernel(fn, Fv, float(self.projector.eps.flatten()[0]))

    def _kernel_costs(self, kern: _FeatureVarKernel, h_const_hn: torch.Tensor, mlp: _ChunkedMLP) -> torch.Tensor:
        """Cost [D, N] of one batch element with the C kernel (prepared): chunks of about
        ``kernel_columns`` pixels of one plane, so that ``var`` and the GEMM buffers stay in cache."""
        N = h_const_hn.shape[1]
        # per thread: the kernel and the GEMMs split each chunk over the threads, so wider chunks keep
        # each thread's share cache-sized and halve the synchronisations at 2 threads (measured)
        parts = max(1, round(N / (self.kernel_columns * max(1, torch.get_num_threads()))))
        cols = -(-N // (parts * _KERNEL_TILE)) * _KERNEL_TILE
        cost = torch.empty(self.num_planes, N)
        for d in range(self.num_planes):
            for n0 in range(0, N, cols):
                n1 = min(n0 + cols, N)
                var = kern.columns(d * N + n0, d * N + n1)
                cost[d, n0:n1] = mlp(h_const_hn[:, n0:n1], var)[0]
        return cost

    def _chunk_inputs(self, feats_mchw, ref_cn, A_m3n, t_m31, rays_3n, rnorm_n, centres_m3, rdotc_mn, d_c, mlp):
        """Per-plane MLP inputs of one batch element for a chunk of planes ``d_c`` [Dc] (metres).

        Returns ``var`` [Fv, Dc, N] in the fast layout (warped features, mask, z, dot, angle, source
        rays, plane depth; dtype ``mlp.dtype``).
        """
        M, C = feats_mchw.shape[:2]
        N = ref_cn.shape[1]
        Dc = d_c.numel()
        dev, cdt = ref_cn.device, mlp.dtype
        dd = d_c.view(1, Dc, 1)
        o_mask, o_z, o_dot, o_ang, o_ray = M * C, M * C + M, M * C + 2 * M, M * C + 3 * M, M * C + 4 * M
        var = torch.empty(mlp.Fv, Dc, N, device=dev, dtype=cdt)
        warped, ze, _, _ = self._sample_chunk(feats_mchw, A_m3n, t_m31, d_c)
        var[: M * C].view(M, C, Dc, N).copy_(warped)
        m = ze > 0
        var[o_mask:o_z].copy_(m)
        var[o_z:o_dot].copy_(ze)
        # dot product over channels as C fused multiply-adds on [M, Dc, N] slices (a strided
        # reduction over dim 1 of a broadcast product is ~5x slower on CPU)
        dot = var[o_dot:o_ang] if cdt == torch.float32 else torch.empty(M, Dc, N, device=dev)
        torch.mul(warped[:, 0], ref_cn[0], out=dot)
        for c in range(1, C):
            dot.addcmul_(warped[:, c], ref_cn[c])
        dot.mul_(m)
        if dot.dtype != cdt:
            var[o_dot:o_ang].copy_(dot)
        dx = rays_3n[0].view(1, 1, N) * dd - centres_m3[:, 0].view(M, 1, 1)
        dy = rays_3n[1].view(1, 1, N) * dd - centres_m3[:, 1].view(M, 1, 1)
        dz = rays_3n[2].view(1, 1, N) * dd - centres_m3[:, 2].view(M, 1, 1)
        invn = (dx * dx + dy * dy + dz * dz).sqrt_().clamp_(min=1e-12).reciprocal_()
        srays = var[o_ray : o_ray + 3 * M].view(M, 3, Dc, N)
        srays[:, 0].copy_(dx.mul_(invn))
        srays[:, 1].copy_(dy.mul_(invn))
        srays[:, 2].copy_(dz.mul_(invn))
        var[o_ang:o_ray].copy_((dd * rnorm_n.view(1, 1, N) - rdotc_mn.view(M, 1, N)).mul_(invn))
        var[-1].copy_(d_c.view(Dc, 1).expand(Dc, N))
        return var


class _ChunkedMLP:
    """The volume MLP on chunks of planes with GEMMs into reused buffers (fast path, no autograd).

    First layer: ``W_var`` (per-plane input channels) times the chunk's inputs, added to the
    precomputed plane-constant part; deeper layers: bias folded into the GEMM through a constant row
    of ones in each input buffer. ``dtype``: the compute dtype (float32 or the autocast dtype).
    """

    def __init__(self, mlp: _MLP, W_var: torch.Tensor, device: torch.device, dtype: torch.dtype):
        self.dtype, self.device = dtype, device
        self.H1, self.Fv = W_var.shape
        self.W_var = W_var.to(dtype)
        self.later: list[tuple[str, Any]] = []
        for layer in list(mlp.net)[1:]:
            if isinstance(layer, nn.Linear):
                self.later.append(("lin", torch.cat([layer.weight, layer.bias[:, None]], 1).to(dtype)))
            else:
                self.later.append(("act", layer.negative_slope))
        self._bufs: dict[int, list[torch.Tensor]] = {}

    def _buffers(self, cols: int) -> list[torch.Tensor]:
        """Input buffers [width + 1, cols] of the layers after the first (last row: ones), per chunk width."""
        if cols not in self._bufs:
            widths = [self.H1] + [w.shape[0] for kind, w in self.later if kind == "lin"][:-1]
            bl = []
            for wdt in widths:
                buf = torch.empty(wdt + 1, cols, device=self.device, dtype=self.dtype)
                buf[-1] = 1
                bl.append(buf)
            self._bufs[cols] = bl
        return self._bufs[cols]

    def __call__(self, hc: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
        """MLP output [1, cols] of the first-layer constant part ``hc`` [H1, cols] and inputs ``var`` [Fv, ...]."""
        cols = hc.shape[1]
        bl = self._buffers(cols)
        h = bl[0][: self.H1]
        torch.addmm(hc, self.W_var, var.view(self.Fv, cols), out=h)
        li = 0
        for kind, w in self.later:
            if kind == "act":
                F.leaky_relu_(h, w)
                continue
            li += 1
            src_buf = bl[li - 1]
            if li < len(bl):
                h = bl[li][: w.shape[0]]
                torch.mm(w, src_buf, out=h)
            else:
                h = torch.mm(w, src_buf)
        return h


# ---------------------------------------------------------------------------------------------
# Fused per-plane MLP inputs of the feature volume (CPU): projection, bilinear sampling of
# channels-last source features, mask, depth, dot product, ray angle, source rays and plane depth of
# every pixel, plane and source written straight into the ``var`` layout of
# FeatureVolume._chunk_inputs (``simplerecon/core/kernels/feature_volume.c``).

_KERNEL_TILE = 32  # pixels per tile of feature_volume.c: thread ranges start on tile boundaries


def _load_feature_kernel(channels: int):
    """ctypes function of ``feature_volume.c`` for ``channels`` channels, or None (no compiler, disabled)."""
    vp, i, lg, dbl = ctypes.c_void_p, ctypes.c_int, ctypes.c_long, ctypes.c_double
    return load_kernel_file(
        "feature_volume.c",
        "sr_feature_volume",
        [vp] * 6 + [i] * 3 + [lg, lg, lg, dbl, vp],
        defines={"NC": int(channels)},
    )


class _FeatureVarKernel:
    """MLP inputs ``var`` of one batch element with the fused C kernel, for any range of columns.

    Columns are those of the [D, N] volume (q = d·N + n); columns ``s·N .. (s + Dc)·N`` give exactly
    ``_chunk_inputs``' ``var`` [Fv, Dc, N]. :meth:`prepare` takes a batch element's inputs (features made
    channels-last once); :meth:`columns` fills a buffer reused per width (consumed by the MLP before the
    next call), its rows padded to an odd number of cache lines (rows 4 KiB apart would share cache
    sets), split over threads by column ranges (ctypes releases the GIL).
    """

    def __init__(self, fn, Fv: int, eps: float):
        self.fn, self.Fv, self.eps = fn, Fv, eps
        self._bufs: dict[int, torch.Tensor] = {}

    def prepare(self, feats_mchw, ref_cn, P_m34, rays_3n, centres_m3, planes_d) -> None:
        """Features [M, C, H, W] and reference features [C, N] (float32); float64 projection P = (K·T)[:3]
        [M, 3, 4] (a point d·ray projects to d·P[:, :3]·ray + P[:, 3]), rays [3, N], source centres in
        the reference frame [M, 3]; plane depths [D] (metres)."""
        self.M, C, self.H, self.W = feats_mchw.shape
        if self.Fv != self.M * C + 7 * self.M + 1:
            raise UserError(f"feature volume kernel: {self.Fv} input rows do not fit {self.M} sources of {C}")
        self.feats = feats_mchw.detach().float().permute(0, 2, 3, 1).contiguous()  # [M, H, W, C]
        self.ref = ref_cn.detach().float().t().contiguous()  # [N, C]
        geo = (P_m34, rays_3n, centres_m3, planes_d)
        self.geo = [x.detach().to("cpu", torch.float64).contiguous() for x in geo]

    def columns(self, q0: int, q1: int) -> torch.Tensor:
        """``var`` columns q0 .. q1 of the [D, N] volume: a [Fv, q1 - q0] view (row stride padded)."""
        cols = q1 - q0
        var = self._bufs.get(cols)
        if var is None:
            ld = -(-cols // 16) * 16
            ld += 16 if ld % 32 == 0 else 0  # an odd number of 64-byte lines
            var = self._bufs[cols] = torch.empty(self.Fv, ld)[:, :cols]
        nt = max(1, min(torch.get_num_threads(), cols // (8 * _KERNEL_TILE)))
        step = -(-cols // (nt * _KERNEL_TILE)) * _KERNEL_TILE
        ptrs = [self.feats.data_ptr(), self.ref.data_ptr(), *(x.data_ptr() for x in self.geo)]
        args = (*ptrs, self.M, self.H, self.W)
        fn, eps, ld, out = self.fn, self.eps, var.stride(0), var.data_ptr()
        jobs = [
            lambda lo=lo: fn(*args, q0 + lo, q0 + min(lo + step, cols), ld, eps, out + 4 * lo)
            for lo in range(0, cols, step)
        ]
        run_parallel(jobs)
        return var


# ---------------------------------------------------------------------------------------------
# Fused dot-product warp kernel (CPU): bilinear warp of channels-last source features, dot product
# with the reference features, source mask and sum over sources in one pass, so the sampled features
# are never materialised. Plain C (``simplerecon/core/kernels/dot_volume.c``) compiled once with the
# system C compiler and loaded with ctypes (:mod:`simplerecon.core.native`); without a compiler (or
# with SIMPLERECON_NO_CKERNEL=1) the torch implementation is used.


def _load_dot_kernel(channels: int):
    """ctypes function of the fused kernel for ``channels`` feature channels, or None (no compiler, disabled)."""
    vp, i, dbl = ctypes.c_void_p, ctypes.c_int, ctypes.c_double
    return load_kernel_file(
        "dot_volume.c",
        "sr_dot_volume",
        [vp, vp, vp, vp, vp, i, i, i, i, i, i, dbl, vp],
        defines={"NC": int(channels)},
        extra_flags=["-mprefer-vector-width=512"],
    )


def fused_dot_volume(
    ref_cn: torch.Tensor,
    src_feats_mchw: torch.Tensor,
    A_m3n: torch.Tensor,
    t_m3: torch.Tensor,
    planes_d: torch.Tensor,
    eps: float,
) -> torch.Tensor | None:
    """Dot-product cost volume [D, N] of one batch element with the fused C kernel, or None if unavailable.

    ``ref_cn`` [C, N] and ``src_feats_mchw`` [M, C, H, W] float32 features; ``A_m3n`` [M, 3, N] and ``t_m3``
    [M, 3] (float64) the projection of a point d·ray as d·A + t; ``planes_d`` [D] depths (metres).
    """
    M, C, H, W = src_feats_mchw.shape
    N = H * W
    D = planes_d.numel()
    tensors = (ref_cn, src_feats_mchw, A_m3n, t_m3, planes_d)
    if any(x.device.type != "cpu" for x in tensors):
        raise UserError("fused_dot_volume: all tensors must be on the CPU")
    if tuple(ref_cn.shape) != (C, N) or tuple(A_m3n.shape) != (M, 3, N) or tuple(t_m3.shape) != (M, 3):
        raise UserError(
            f"fused_dot_volume: shapes ref {tuple(ref_cn.shape)}, A {tuple(A_m3n.shape)}, t {tuple(t_m3.shape)} "
            f"do not match features {tuple(src_feats_mchw.shape)} (need [C, H*W], [M, 3, H*W], [M, 3])"
        )
    fn = _load_dot_kernel(C) if C % 16 == 0 else None
    if fn is None:
        return None
    feats = src_feats_mchw.detach().float().permute(0, 2, 3, 1).contiguous()  # [M, H, W, C]
    ref = ref_cn.detach().float().t().contiguous()  # [N, C]
    A = A_m3n.detach().double().permute(2, 0, 1).contiguous()  # [N, M, 3]
    t = t_m3.detach().double().contiguous()
    planes = planes_d.detach().double().contiguous()
    cost = torch.empty(D, N, dtype=torch.float32)
    nt = max(1, min(torch.get_num_threads(), D))
    keep = (feats, ref, A, t, planes, cost)  # the jobs hold raw pointers: keep the tensors alive with them
    args = [feats.data_ptr(), ref.data_ptr(), A.data_ptr(), t.data_ptr(), planes.data_ptr(), M, H, W, D]
    run_parallel([lambda i=i, keep=keep: fn(*args, i, nt, float(eps), keep[-1].data_ptr()) for i in range(nt)])
    return cost
