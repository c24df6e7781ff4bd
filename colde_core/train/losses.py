"""The paper's objectives and masks, one pure function each, named after its equations.

Per-pixel terms return (B, 1, H, W) maps; masks are float (B, 1, H, W) in {0, 1}.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from colde_core.train.geometry import backproject


def _box3(x: torch.Tensor) -> torch.Tensor:
    """Mean over 3x3 windows of a map padded by one pixel: (.., H + 2, W + 2) -> (.., H, W).
    The same values as ``avg_pool2d(x, 3, 1)``, as shifted sums (several times faster on CPU)."""
    rows = x[..., :-2, :] + x[..., 1:-1, :] + x[..., 2:, :]
    return (rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]) / 9.0


def ssim(x: torch.Tensor, y: torch.Tensor, c1: float = 0.01**2, c2: float = 0.03**2) -> torch.Tensor:
    """Per-pixel SSIM (B, C, H, W) over 3x3 windows with reflection padding (monodepth2's)."""
    x, y = F.pad(x, (1, 1, 1, 1), mode="reflect"), F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = _box3(x), _box3(y)
    sigma_x = _box3(x * x) - mu_x**2
    sigma_y = _box3(y * y) - mu_y**2
    sigma_xy = _box3(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + c1) * (2 * sigma_xy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sigma_x + sigma_y + c2)
    return (num / den).clamp(-1, 1)


def argmin_sources(x: torch.Tensor) -> torch.Tensor:
    """``x.argmin(1, keepdim=True)`` for (B, S, H, W) with few sources S, ties to the first;
    torch's reduction over a short dimension took 17 ms a call on CPU, this a fraction."""
    best, idx = x[:, :1], torch.zeros_like(x[:, :1], dtype=torch.long)
    for s in range(1, x.shape[1]):
        better = x[:, s : s + 1] < best
        best = torch.where(better, x[:, s : s + 1], best)
        idx = torch.where(better, torch.full_like(idx, s), idx)
    return idx


def photometric_loss(warped: torch.Tensor, target: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq. 2: (1 - alpha) |I_s<p> - I_t|_1 + alpha / 2 (1 - SSIM), averaged over colour channels."""
    l1 = (warped - target).abs().mean(1, keepdim=True)
    dssim = (1 - ssim(warped, target)).mean(1, keepdim=True)
    return (1 - alpha) * l1 + alpha / 2 * dssim


def feature_similarity_loss(warped_feature: torch.Tensor, target_feature: torch.Tensor, alpha: float) -> torch.Tensor:
    """Eq. 3: alpha / 2 (1 - SSIM(F_s<p>, F_t)) on one conv1 feature map (B, 1, H, W).

    The maps are scaled by the target map's per-image maximum (not back-propagated through),
    so SSIM's constants see values in about [0, 1] as they do for images.
    """
    scale = target_feature.detach().flatten(1).amax(1).clamp_min(1e-6).view(-1, 1, 1, 1)
    return alpha / 2 * (1 - ssim(warped_feature / scale, target_feature / scale))


def depth_consistency_loss(sampled_source_depth: torch.Tensor, projected_depth: torch.Tensor) -> torch.Tensor:
    """Eq. 4: |D_s<p_s> - D^t_s| / (D_s<p_s> + D^t_s)."""
    return (sampled_source_depth - projected_depth).abs() / (sampled_source_depth + projected_depth).clamp_min(1e-7)


def normal_consistency_loss(
    sampled_source_normals: torch.Tensor, target_normals: torch.Tensor, R_s_t: torch.Tensor
) -> torch.Tensor:
    """Eq. 5: |N_s<p_s> - R_{t->s} N_t|_1, the target's normals rotated into the source frame."""
    b, _, h, w = target_normals.shape
    rotated = (R_s_t @ target_normals.view(b, 3, -1)).view(b, 3, h, w)
    return (sampled_source_normals - rotated).abs().sum(1, keepdim=True)


def surface_vectors(depth: torch.Tensor, K_inv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 6: V = D(p_a) K^-1 p_a - D(p_b) K^-1 p_b for the two diagonal pairs around each
    interior pixel (top-left - bottom-right, top-right - bottom-left), each (B, 3, H-2, W-2)."""
    P = backproject(depth, K_inv)
    v1 = P[:, :, :-2, :-2] - P[:, :, 2:, 2:]
    v2 = P[:, :, :-2, 2:] - P[:, :, 2:, :-2]
    return v1, v2


def orthogonality_loss(normals: torch.Tensor, depth: torch.Tensor, K_inv: torch.Tensor) -> torch.Tensor:
    """Eq. 7: normals orthogonal to the depth-derived surface vectors, as a scalar.

    We take |N . V| / |V| (the cosine), so the term does not shrink by shrinking depth;
    the paper's sum of N . V is its unnormalised form.
    """
    n = normals[:, :, 1:-1, 1:-1]
    total = 0.0
    for v in surface_vectors(depth, K_inv):
        cos = (n * v).sum(1) / v.norm(dim=1).clamp_min(1e-7)
        total = total + cos.abs().mean()
    return total / 2


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """Edge-aware smoothness of mean-normalised disparity (Godard et al.), a scalar."""
    disp = 1.0 / depth
    disp = disp / disp.mean((2, 3), keepdim=True).clamp_min(1e-7)
    dx = (disp[:, :, :, :-1] - disp[:, :, :, 1:]).abs()
    dy = (disp[:, :, :-1, :] - disp[:, :, 1:, :]).abs()
    ix = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(1, keepdim=True)
    iy = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(1, keepdim=True)
    return (dx * torch.exp(-ix)).mean() + (dy * torch.exp(-iy)).mean()


def auto_mask(reprojection: torch.Tensor, identity: torch.Tensor) -> torch.Tensor:
    """monodepth2's auto-mask: keep pixels whose best warped loss beats the best unwarped one.

    reprojection, identity: (B, S, H, W) per source frame. A tiny fixed offset breaks ties
    toward masking (static frames are masked out)."""
    return (reprojection.min(1, keepdim=True).values < identity.min(1, keepdim=True).values - 1e-5).float()


def specular_mask(image: torch.Tensor, value_min: float, saturation_max: float) -> torch.Tensor:
    """Exclude specular highlights: bright (HSV value >= value_min) and unsaturated
    (saturation <= saturation_max) pixels get 0."""
    vmax = image.max(1, keepdim=True).values
    vmin = image.min(1, keepdim=True).values
    saturation = (vmax - vmin) / vmax.clamp_min(1e-6)
    return (~((vmax >= value_min) & (saturation <= saturation_max))).float()


def valid_mask(pixels: torch.Tensor, projected_depth: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """1 where a projection lands inside the source view (and in front of its camera)."""
    u, v = pixels[..., 0], pixels[..., 1]
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1) & (projected_depth[:, 0] > 1e-6)
    return inside.unsqueeze(1).float()


def combined_mask(*masks: torch.Tensor | None) -> torch.Tensor:
    """Eq. 8: M = M_auto * M_spec * M_valid (a switched-off mask is None)."""
    present = [m for m in masks if m is not None]
    out = present[0]
    for m in present[1:]:
        out = out * m
    return out


def masked_mean(value: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (value * mask).sum() / mask.sum().clamp_min(1.0)


def total_loss(photo, feat, depth, norm, orth, smooth, mask, lambdas) -> torch.Tensor:
    """Eq. 9: L = (L_photo + l1 L_feat + l2 L_depth + l3 L_norm) * M + l4 L_orth + l5 L_sm.

    Per-pixel terms are (B, 1, H, W) or None (switched off); ``lambdas`` is (l1, ..., l5)."""
    l1, l2, l3, l4, l5 = lambdas
    per_pixel = photo
    for weight, term in ((l1, feat), (l2, depth), (l3, norm)):
        if term is not None and weight:
            per_pixel = per_pixel + weight * term
    loss = masked_mean(per_pixel, mask)
    if orth is not None and l4:
        loss = loss + l4 * orth
    if smooth is not None and l5:
        loss = loss + l5 * smooth
    return loss
