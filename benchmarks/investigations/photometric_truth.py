"""Is the phantom's truth the photometric objective's optimum, and which network keeps a model from it?

    .venv/bin/python benchmarks/investigations/photometric_truth.py CHECKPOINT [--data SEQ ...] [--batches 12]

The self-supervised loss's photometric term (Eq. 2 with its masks, ``colde_core.train.objective``)
on the same training triplets (96 x 128, frame gap 3, seed 0) with: the phantom's true depth and
pose; the checkpoint's depth and pose; its depth with the true pose; the true depth with its pose.
Figures in docs/ablation.md (equal wall-clock).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from colde_core.train.config import load_config
from colde_core.train.data import TripletDataset, collate
from colde_core.train.objective import colde_loss
from colde_core.train.trainer import Trainer


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("checkpoint", help="a colde-train checkpoint (OUT/checkpoints/last.pt)")
    p.add_argument("--data", nargs="+", default=["data/phantom/train/seed-1000", "data/phantom/train/seed-1001"])
    p.add_argument("--batches", type=int, default=12)
    args = p.parse_args()
    cfg = load_config(None, {"height": 96, "width": 128})
    data = TripletDataset(args.data, 96, 128, gap=3)
    data.truth = True
    trainer = Trainer(cfg, args.data, "/tmp/colde-photometric-truth", init=args.checkpoint)
    trainer.depth_net.eval()
    trainer.pose_net.eval()
    picks = torch.randperm(len(data), generator=torch.Generator().manual_seed(0))[: 4 * args.batches].tolist()
    rows: dict[str, list[float]] = {}
    for k in range(0, len(picks), 4):
        batch = collate([data[i] for i in picks[k : k + 4]])
        S = batch.sources.shape[1]
        depth = batch.truth.depth_mm / 10.0  # the network's units
        depth = torch.where(depth > 0, depth, depth[depth > 0].median())
        T = batch.truth.T_s_t.clone()
        T[..., :3, 3] /= 10.0

        def true_depth(images, with_normals=False):
            return {0: torch.cat([depth, depth.repeat_interleave(S, 0)], 0)}, None, [torch.zeros(len(images), 64, 2, 2)]

        def true_pose(target, source):
            return T.reshape(-1, 4, 4)

        arms = {
            "true depth, true pose": (true_depth, true_pose),
            "its depth, its pose": (trainer.depth_net, trainer.pose_net),
            "its depth, true pose": (trainer.depth_net, true_pose),
            "true depth, its pose": (true_depth, trainer.pose_net),
        }
        with torch.no_grad():
            for name, (d, q) in arms.items():
                rows.setdefault(name, []).append(colde_loss(d, q, batch, cfg.loss, (0, 0, 0, 0, 0), 0)[1]["photo"])
    print(f"photometric term, {len(picks)} triplets of {', '.join(args.data)}; checkpoint {args.checkpoint}")
    for name, v in rows.items():
        print(f"  {name}: {np.mean(v):.4f}")


if __name__ == "__main__":
    main()
