"""Differentiable projective geometry for training (torch), the equations of paper Eq. 1.

Shapes: depth (B, 1, H, W); K and K_inv (B, 3, 3) or (3, 3); T (B, 4, 4); pixel centres at
integer coordinates (OpenCV's K), and ``grid_sample`` with ``align_corners=True`` so that
pixel u maps to normalised -1 + 2 u / (W - 1).
"""

from __future__ import annotations

import torch


def pose_from_axis_angle(axis_angle: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """(B, 3) axis-angle and (B, 3) translation -> (B, 4, 4) rigid transform (Rodrigues)."""
    theta = axis_angle.norm(dim=1, keepdim=True).clamp_min(1e-8)
    k = axis_angle / theta
    kx, ky, kz = k[:, 0], k[:, 1], k[:, 2]
    zero = torch.zeros_like(kx)
    Kx = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=1).view(-1, 3, 3)
    s, c = torch.sin(theta).view(-1, 1, 1), torch.cos(theta).view(-1, 1, 1)
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device).expand_as(Kx)
    R = eye + s * Kx + (1 - c) * (Kx @ Kx)
    T = torch.zeros(axis_angle.shape[0], 4, 4, dtype=axis_angle.dtype, device=axis_angle.device)
    T[:, :3, :3] = R
    T[:, :3, 3] = translation
    T[:, 3, 3] = 1.0
    return T


def homogeneous_pixels(height: int, width: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(3, H * W) homogeneous pixel coordinates (u, v, 1), torch (the numpy (u, v) grid is
    colde_core.geometry.pixel_grid)."""
    v, u = torch.meshgrid(
        torch.arange(height, device=device, dtype=dtype), torch.arange(width, device=device, dtype=dtype), indexing="ij"
    )
    return torch.stack([u.reshape(-1), v.reshape(-1), torch.ones_like(u).reshape(-1)], 0)


def backproject(depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Camera-frame points (B, 3, H, W) = D(p) K^-1 p."""
    b, _, h, w = depth.shape
    rays = K_inv.expand(b, 3, 3) @ homogeneous_pixels(h, w, depth.device, depth.dtype)
    return rays.view(b, 3, h, w) * depth


def project(points: torch.Tensor, K: torch.Tensor, T_s_t: torch.Tensor, eps: float = 1e-6):
    """Target-frame points (B, 3, H, W) into the source view: (pixels (B, H, W, 2), depth (B, 1, H, W))."""
    b, _, h, w = points.shape
    p = points.view(b, 3, -1)
    p_s = T_s_t[:, :3, :3] @ p + T_s_t[:, :3, 3:]
    z = p_s[:, 2:3]
    uv = (K.expand(b, 3, 3) @ p_s)[:, :2] / z.clamp_min(eps)
    return uv.view(b, 2, h, w).permute(0, 2, 3, 1), z.view(b, 1, h, w)


def to_grid(pixels: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (B, H, W, 2) -> grid_sample's normalised coordinates (align_corners=True)."""
    gx = pixels[..., 0] / (width - 1) * 2 - 1
    gy = pixels[..., 1] / (height - 1) * 2 - 1
    return torch.stack([gx, gy], dim=-1)


def warp(source: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Bilinear sampling of a source map (B, C, H, W) at grid (B, H, W, 2): Eq. 2's <.>."""
    return torch.nn.functional.grid_sample(source, grid, mode="bilinear", padding_mode="border", align_corners=True)
