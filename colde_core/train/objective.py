"""One training step's loss: the paper's Eq. 1-9 assembled over sources and scales."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from colde_core.train import losses as L
from colde_core.train.config import LossConfig
from colde_core.train.finetune import anchor_loss
from colde_core.train.geometry import backproject, project, to_grid, warp
from colde_core.train.supervised import Truth


@dataclass
class Batch:
    """target (B, 3, H, W); sources (B, S, 3, H, W); K, K_inv (B, 3, 3); RGB in [0, 1]."""

    target: torch.Tensor
    sources: torch.Tensor
    K: torch.Tensor
    K_inv: torch.Tensor
    truth: Truth | None = None
    """Ground truth, for a supervised stage."""
    view: torch.Tensor | None = None
    """(B, 1, H, W) 1 inside the camera's field of view (its mask), or None: the whole frame.
    Target pixels outside it are in no loss, and a source pixel outside it is not a valid match."""

    def to(self, device) -> Batch:
        truth = self.truth.to(device) if self.truth is not None else None
        view = self.view.to(device, non_blocking=True) if self.view is not None else None
        return Batch(
            *(t.to(device, non_blocking=True) for t in (self.target, self.sources, self.K, self.K_inv)), truth, view
        )


TERMS = ("photo", "feat", "depth", "norm", "orth", "smooth")


def _up(x: torch.Tensor, size) -> torch.Tensor:
    return x if x.shape[-2:] == size else F.interpolate(x, size=size, mode="bilinear", align_corners=False)


def _masks(cfg: LossConfig, choose, identity, valid, idx, warped, spec_t, view) -> torch.Tensor:
    """The paper's auto, specular and valid masks for the chosen source ``idx`` (B, 1, H, W), combined,
    times the field of view: the same choice the loss made, so a source that falls outside the view
    is not the best one."""
    B, S, H, W = choose.shape
    auto = L.auto_mask(choose, identity) if cfg.auto_mask else None
    val = valid.view(B, S, H, W).gather(1, idx) if cfg.valid_mask else None
    spec = None
    if cfg.specular_mask:
        warped_pick = warped.view(B, S, 3, H, W).gather(1, idx.unsqueeze(2).expand(B, 1, 3, H, W))[:, 0]
        spec = spec_t * L.specular_mask(warped_pick, cfg.specular_value_min, cfg.specular_saturation_max)
    masks = [m for m in (auto, spec, val) if m is not None]
    mask = L.combined_mask(*masks) if masks else torch.ones_like(choose[:, :1])
    if view is not None:  # the field of view applies whichever masks are switched on
        mask = mask * view
    return mask


def _log(logged: dict, pick: dict, mask: torch.Tensor, whole: dict, scales: int) -> None:
    """Add one scale's terms to ``logged``: the per-pixel ones (``pick``) under the mask, the
    whole-image ones (``whole``, None when off) as they are; each a share of the scales' mean."""
    for k, v in pick.items():
        logged[k] += float(L.masked_mean(v.detach(), mask)) / scales
    for k, v in whole.items():
        logged[k] += float(v.detach()) / scales if v is not None else 0.0
    logged["mask"] += float(mask.mean()) / scales


def colde_loss(
    depth_net, pose_net, batch: Batch, cfg: LossConfig, lambdas, feature_channel: int, bf16: bool = False, anchor=None
) -> tuple[torch.Tensor, dict[str, float]]:
    """Total loss (Eq. 9) and each term's value (averaged over scales) for logging.

    ``anchor``: (weight, the starting model's depths of the targets, {scale: (B, 1, h, w)}): each
    scale's scale-invariant distance from the same scale of it (``finetune.anchor_loss``) is added
    at that weight.
    ``bf16``: the networks' forward passes under bfloat16 autocast (their outputs come back
    float32); the warping, projection and every loss term stay float32."""
    l1, l2, l3, l4, l5 = lambdas
    tgt, src = batch.target, batch.sources
    B, S, _, H, W = src.shape
    use_feat, use_depth = cfg.use_feature and l1 > 0, cfg.use_depth and l2 > 0
    use_norm, use_orth = cfg.use_normal and l3 > 0, cfg.use_orthogonality and l4 > 0
    images = torch.cat([tgt, src.reshape(B * S, 3, H, W)], 0)
    tgt_rep = tgt.repeat_interleave(S, 0)
    src_flat = src.reshape(B * S, 3, H, W)
    with torch.autocast(tgt.device.type, dtype=torch.bfloat16, enabled=bf16):
        depths, normals, features = depth_net(images, with_normals=use_norm or use_orth)
        T_s_t = pose_net(tgt_rep, src_flat)  # maps target-camera points into each source camera
    K_rep, K_inv_rep = batch.K.repeat_interleave(S, 0), batch.K_inv.repeat_interleave(S, 0)
    identity = L.photometric_loss(src_flat, tgt_rep, cfg.alpha).view(B, S, H, W)
    spec_t = L.specular_mask(tgt, cfg.specular_value_min, cfg.specular_saturation_max) if cfg.specular_mask else None
    if use_feat:
        f0 = features[0][:, feature_channel : feature_channel + 1].float()
        f0 = _up(f0, (H, W))
        feat_t, feat_s = f0[:B].repeat_interleave(S, 0), f0[B:]

    total = 0.0
    logged = dict.fromkeys(TERMS, 0.0)
    logged["mask"] = logged["anchor"] = 0.0
    for s in depths:
        D = _up(depths[s], (H, W))
        D_t, D_s = D[:B], D[B:]
        pix, z = project(backproject(D_t, batch.K_inv).repeat_interleave(S, 0), K_rep, T_s_t)
        grid = to_grid(pix, H, W)
        warped = warp(src_flat, grid)
        photo = L.photometric_loss(warped, tgt_rep, cfg.alpha)
        valid = L.valid_mask(pix, z, H, W)
        if batch.view is not None:  # a match in a source's black border is no match
            valid = valid * (warp(batch.view.repeat_interleave(S, 0), grid) > 0.5).float()
        terms = {"photo": photo}
        if use_feat:
            terms["feat"] = L.feature_similarity_loss(warp(feat_s, grid), feat_t, cfg.alpha)
        if use_depth:
            terms["depth"] = L.depth_consistency_loss(warp(D_s, grid), z)
        if normals is not None:  # upsampled and renormalised once, for Eq. 5 and Eq. 7
            N = _up(normals[s], (H, W))
            N = N / N.norm(dim=1, keepdim=True).clamp_min(1e-6)
        if use_norm:
            N_t, N_s = N[:B].repeat_interleave(S, 0), N[B:]
            terms["norm"] = L.normal_consistency_loss(warp(N_s, grid), N_t, T_s_t[:, :3, :3])
        # monodepth2's minimum over sources picks, per pixel, the source the other terms use too
        photo_bs = photo.view(B, S, H, W)
        choose = photo_bs + (1.0 - valid.view(B, S, H, W)) * 1e3 if cfg.valid_mask else photo_bs
        idx = L.argmin_sources(choose)
        pick = {k: v.view(B, S, H, W).gather(1, idx) for k, v in terms.items()}
        mask = _masks(cfg, choose, identity, valid, idx, warped, spec_t, batch.view)
        orth = None
        if use_orth:
            orth = L.orthogonality_loss(N, D, torch.cat([batch.K_inv, K_inv_rep], 0))
        smooth = None
        if cfg.use_smoothness and l5 > 0:
            scaled = _up(images, depths[s].shape[-2:])
            smooth = L.smoothness_loss(depths[s], scaled) / (2**s)
        loss_s = L.total_loss(
            pick["photo"], pick.get("feat"), pick.get("depth"), pick.get("norm"), orth, smooth, mask, lambdas
        )
        held = anchor_loss(D_t, _up(anchor[1][s], (H, W)), batch.view) if anchor is not None else None
        if held is not None:
            loss_s = loss_s + anchor[0] * held
        total = total + loss_s
        _log(logged, pick, mask, {"orth": orth, "smooth": smooth, "anchor": held}, len(depths))
    loss = total / len(depths)
    logged["loss"] = float(loss.detach())
    return loss, logged
