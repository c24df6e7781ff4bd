"""Supervised pre-training from the phantom's exact truth: depth, normals and relative pose.

The paper starts its encoder from ImageNet weights, which we cannot fetch; the phantom's
ground truth is the stronger teacher on a CPU (docs/training.md). A stage with
``supervised: true`` trains every module on these terms; the paper's self-supervised stages
then refine the result on any video, with or without truth.

Depth is taught in network units of ``unit_mm`` (1 unit = 1 cm by default), so depth and
PoseNet's translation share one scale from the start.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass
class Truth:
    """Ground truth of a batch: target depth (B, 1, H, W) mm (0 = unknown), target normals
    (B, 3, H, W) (0 = unknown), and T_s_t (B, S, 4, 4) mapping target points into each source, mm."""

    depth_mm: torch.Tensor
    normals: torch.Tensor
    T_s_t: torch.Tensor

    def to(self, device) -> Truth:
        return Truth(*(t.to(device, non_blocking=True) for t in (self.depth_mm, self.normals, self.T_s_t)))


@dataclass
class SupervisedWeights:
    depth: float = 1.0
    """Scale-invariant log depth (Eigen et al.), lambda 0.85: the mean log error still counts 15%."""
    gradient: float = 0.5
    """Gradient matching of the log-depth error over four scales (MiDaS)."""
    normal: float = 1.0
    """1 - cos of the angle to the true normal."""
    pose: float = 1.0
    """L1 on the rotation matrix and on the translation (in units) of T_s_t."""
    unit_mm: float = 10.0
    """Millimetres per network depth unit."""
    edge: float = 0.0
    """The scale-invariant log-depth error again, on the truth's depth edges alone (``edge_loss``)."""


def scale_invariant_log(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, lam: float = 0.85) -> torch.Tensor:
    """sqrt(mean g^2 - lam mean(g)^2) per image, averaged; g = log pred - log gt on valid pixels."""
    g = torch.where(valid, torch.log(pred.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6)), torch.zeros_like(pred))
    n = valid.flatten(1).sum(1).clamp_min(1)
    mean = g.flatten(1).sum(1) / n
    mean_sq = (g * g).flatten(1).sum(1) / n
    return torch.sqrt((mean_sq - lam * mean * mean).clamp_min(1e-8)).mean()


def gradient_matching(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, scales: int = 4) -> torch.Tensor:
    """Mean absolute gradient of the log-depth error where both neighbours are valid, over scales."""
    r = torch.where(valid, torch.log(pred.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6)), torch.zeros_like(pred))
    m = valid.float()
    total = pred.new_zeros(())
    for k in range(scales):
        if k:
            r, m = r[..., ::2, ::2], m[..., ::2, ::2]
        mx = m[..., :, 1:] * m[..., :, :-1]
        my = m[..., 1:, :] * m[..., :-1, :]
        gx = (r[..., :, 1:] - r[..., :, :-1]).abs() * mx
        gy = (r[..., 1:, :] - r[..., :-1, :]).abs() * my
        total = total + (gx.sum() + gy.sum()) / (mx.sum() + my.sum()).clamp_min(1)
    return total / scales


def truth_edges(gt: torch.Tensor, valid: torch.Tensor, threshold: float = 0.1, grow: int = 1) -> torch.Tensor:
    """Pixels within ``grow`` of a depth edge of the truth: depth changing by more than
    ``threshold`` (relative) across the pixel, the edges ``colde_core.metrics.depth_edges`` scores."""
    pad = F.pad(gt, (1, 1, 1, 1), mode="replicate")
    dx = (pad[..., 1:-1, 2:] - pad[..., 1:-1, :-2]).abs()
    dy = (pad[..., 2:, 1:-1] - pad[..., :-2, 1:-1]).abs()
    edges = (torch.maximum(dx, dy) > threshold * gt.clamp_min(1e-6)) & valid
    if grow:
        edges = F.max_pool2d(edges.float(), 2 * grow + 1, stride=1, padding=grow) > 0
    return edges & valid


def edge_loss(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean |g - mean g| on the truth's depth edges, g = log pred - log gt and its mean over the
    whole image (scale-invariant): the steps at the folds' edges weigh as much as the rest."""
    g = torch.where(valid, torch.log(pred.clamp_min(1e-6)) - torch.log(gt.clamp_min(1e-6)), torch.zeros_like(pred))
    mean = g.flatten(1).sum(1) / valid.flatten(1).sum(1).clamp_min(1)
    edges = truth_edges(gt, valid).float()
    err = (g - mean.view(-1, 1, 1, 1)).abs() * edges
    return err.sum() / edges.sum().clamp_min(1)


def normal_angle(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean 1 - cos between unit normals where the truth has one."""
    valid = gt.norm(dim=1, keepdim=True) > 0.5
    cos = (pred * gt).sum(1, keepdim=True)
    return ((1.0 - cos) * valid).sum() / valid.sum().clamp_min(1)


def pose_error(pred: torch.Tensor, gt: torch.Tensor, unit_mm: float) -> torch.Tensor:
    """L1 on rotation entries plus L1 on translation in units (x 10: a frame moves ~0.1 unit)."""
    rot = (pred[:, :3, :3] - gt[:, :3, :3]).abs().mean()
    trans = (pred[:, :3, 3] - gt[:, :3, 3] / unit_mm).abs().mean()
    return 10.0 * rot + 10.0 * trans


def supervised_loss(
    depth_net, pose_net, target, sources, truth: Truth, w: SupervisedWeights, bf16: bool = False
) -> tuple[torch.Tensor, dict[str, float]]:
    """The pre-training loss on every decoder scale (upsampled to the input), and its terms."""
    B, S, _, H, W = sources.shape
    with torch.autocast(target.device.type, dtype=torch.bfloat16, enabled=bf16):
        depths, normals, _ = depth_net(target, with_normals=w.normal > 0)
        # PoseNet on one pair per sample (a 6-channel ResNet18 per pair is most of a step's cost),
        # the source drawn from t - gap and t + gap: taught on (t, t - gap) alone, v5's PoseNet saw
        # a withdrawal always step back and answered that step for a pair fed forward in time
        # (translation against the truth's, median cosine -0.81; docs/model-card.md)
        pick = torch.randint(0, S, (B,), device=target.device) if w.pose > 0 else None
        rows = torch.arange(B, device=target.device)
        T_s_t = pose_net(target, sources[rows, pick]) if w.pose > 0 else None
    gt = truth.depth_mm / w.unit_mm
    valid = truth.depth_mm > 0
    terms = {"si_depth": 0.0, "grad": 0.0, "normal": 0.0, "pose": 0.0}
    total = target.new_zeros(())
    for s, d in depths.items():
        d = d if d.shape[-2:] == (H, W) else F.interpolate(d, size=(H, W), mode="bilinear", align_corners=False)
        si = scale_invariant_log(d, gt, valid)
        gm = gradient_matching(d, gt, valid) if w.gradient > 0 else si.new_zeros(())
        loss_s = w.depth * si + w.gradient * gm
        if w.edge > 0:
            ed = edge_loss(d, gt, valid)
            loss_s = loss_s + w.edge * ed
            terms["edge"] = terms.get("edge", 0.0) + float(ed.detach()) / len(depths)
        if normals is not None:
            n = normals[s]
            n = (
                n
                if n.shape[-2:] == (H, W)
                else F.normalize(F.interpolate(n, size=(H, W), mode="bilinear", align_corners=False), dim=1, eps=1e-6)
            )
            na = normal_angle(n, truth.normals)
            loss_s = loss_s + w.normal * na
            terms["normal"] += float(na.detach()) / len(depths)
        total = total + loss_s / len(depths)
        terms["si_depth"] += float(si.detach()) / len(depths)
        terms["grad"] += float(gm.detach()) / len(depths)
    if T_s_t is not None:
        pe = pose_error(T_s_t.float(), truth.T_s_t[rows, pick], w.unit_mm)
        total = total + w.pose * pe
        terms["pose"] = float(pe.detach())
    terms["loss"] = float(total.detach())
    return total, terms


def colour_jitter(images: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """The same random brightness, contrast, saturation, per-channel gain and gamma for every
    frame of a sample: (B, N, 3, H, W) in [0, 1]."""
    B = images.shape[0]
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand((B, *shape), generator=generator)
    shape = (B, 1, 1, 1, 1)
    x = images * u(0.7, 1.3).view(shape)
    x = x * u(0.85, 1.15, 3).view(B, 1, 3, 1, 1)
    grey = x.mean(2, keepdim=True)
    x = grey + (x - grey) * u(0.6, 1.4).view(shape)
    mean = x.mean((2, 3, 4), keepdim=True)
    x = mean + (x - mean) * u(0.75, 1.25).view(shape)
    x = x.clamp(0.0, 1.0) ** u(0.75, 1.35).view(shape)
    return x.clamp(0.0, 1.0)
