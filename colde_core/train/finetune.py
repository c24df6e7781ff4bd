"""Fine-tuning a trained model on a new video without losing it (``colde-train --finetune``).

The paper's stages from an ``--init`` model lose it on a new video: PoseNet starts wrong for that
video, its error bends the depth, and the self-supervised terms are met as well by a flat depth.
The recipe:

1. ``ft-1-pose``: PoseNet alone, on the photometric error only; the depth is kept as it is, so
   PoseNet learns this video's motion against a depth that is still right.
2. ``ft-2-depth``: the depth and PoseNet together at a tenth of the paper's learning rate, with
   the depth anchored to the starting model's own prediction (``anchor_loss``: a scale-invariant
   log-depth distance to a frozen copy of it). The photometric terms may move the depth where
   the video says so; they cannot drift it into a blob.

Frame pairs are chosen by their measured motion (``TrainConfig.min_motion``, ``TripletDataset``):
a near-static pair carries no parallax and teaches PoseNet and the depth nothing but a flat depth.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch

from colde_core.train.config import StageConfig

FINETUNE_SETTINGS = {"frame_gap": 1, "min_motion": 0.06, "max_gap": 8}
"""What ``--finetune`` sets besides the stages (``--set`` still overrides them)."""


def finetune_stages(lr: float = 1e-5) -> list[StageConfig]:
    """The recipe's two stages, in epochs of the clip (``--max-steps`` shares them out 1:2)."""
    return [
        StageConfig("ft-1-pose", 1, 10 * lr, (0.0, 0.0, 0.0, 0.0, 0.0), ("pose",)),
        StageConfig("ft-2-depth", 2, lr, (0.1, 0.1, 0.0, 0.0, 0.01), ("encoder", "depth_decoder", "pose"), anchor=4.0),
    ]


def anchor_loss(depth: torch.Tensor, start: torch.Tensor, view: torch.Tensor | None = None) -> torch.Tensor:
    """Scale-invariant distance of ``depth`` (B, 1, H, W) from the starting model's ``start`` on
    the same frames: the variance over each frame of g = log depth - log start (Eigen's
    scale-invariant error with lambda 1), averaged; 0 for any depth that is the start times a
    constant. ``view``: (B, 1, H, W) 1 inside the camera's field of view."""
    g = torch.log(depth.clamp_min(1e-6)) - torch.log(start.clamp_min(1e-6))
    w = view if view is not None else torch.ones_like(g)
    n = w.flatten(1).sum(1).clamp_min(1)
    mean = (g * w).flatten(1).sum(1) / n
    var = ((g - mean.view(-1, 1, 1, 1)) ** 2 * w).flatten(1).sum(1) / n
    return var.mean()


def starting_model(depth_net: torch.nn.Module, stages: list[StageConfig], init, resumed: bool, load) -> torch.nn.Module:
    """A frozen copy of the model the run started from, for the stages with an ``anchor``; None
    when no stage has one. A fresh run copies ``depth_net`` (``--init``'s weights); a resumed run
    reads ``init`` again with ``load(path, net)``, since its ``depth_net`` has moved on."""
    if not any(s.anchor > 0 for s in stages):
        return None
    if init is None:
        names = ", ".join(s.name for s in stages if s.anchor > 0)
        raise ValueError(
            f"stage {names} anchors the depth to the model the run started from: give it with --init"
            + (" (the same as the run's first)" if resumed else "")
        )
    start = copy.deepcopy(depth_net)
    if resumed:
        load(Path(init), start)
    start.eval()
    for p in start.parameters():
        p.requires_grad_(False)
    return start


@torch.no_grad()
def start_depth(start: torch.nn.Module | None, images: torch.Tensor, bf16: bool = False) -> dict | None:
    """The starting model's depth of ``images`` (B, 3, H, W) at each decoder scale, or None."""
    if start is None:
        return None
    with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=bf16):
        depths, _, _ = start(images, with_normals=False)
    return {s: d.float() for s, d in depths.items()}
