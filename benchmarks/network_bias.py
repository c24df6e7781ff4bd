"""What the shipped networks get systematically wrong, against the phantom's ground truth.

    .venv/bin/python benchmarks/network_bias.py [SEQ ...] [--model DIR] [--every 3] [--kept]

For each sequence:
- PoseNet: the mean and spread of its rotation error per frame pair (axis-angle of
  R_pred R_true^T, camera axes x right, y down, z forward: z is the roll about the view);
- depth: the network's depth over the truth, per frame median-scaled, by the truth's depth
  relative to the frame's median (a flat 1.0 row means no compression);
- with --kept: the frame tracker's kept depth scale along the sequence (the integrated depth's
  median over the truth's, against the first frame's), as colde-reconstruct runs it.
Figures quoted in docs/reconstruction.md and docs/model-card.md.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from colde_core.geometry import invert_pose
from colde_core.inference import ModelFolder
from colde_core.readers import open_sequence
from fusion.config import ReconConfig
from fusion.reconstruction import Reconstruction

BINS = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("sequences", nargs="*", default=["data/phantom/val/seed-2000", "data/phantom/val/seed-2001"])
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--every", type=int, default=3, help="every n-th frame pair / frame")
    p.add_argument("--kept", action="store_true", help="also run the frame tracker and print its kept scale")
    args = p.parse_args()
    model = ModelFolder(args.model)
    for path in args.sequences:
        seq = open_sequence(path)
        errors, ratios = [], [[] for _ in BINS[:-1]]
        for i in range(1, len(seq), args.every):
            a, b = seq[i - 1], seq[i]
            T_true = invert_pose(b.T_world_cam) @ a.T_world_cam
            T_pred = model.predict_pose(a.rgb, b.rgb)
            errors.append(np.degrees(cv2.Rodrigues(T_pred[:3, :3] @ T_true[:3, :3].T)[0].ravel()))
            depth, _ = model.predict(b.rgb)
            ok = (b.depth_mm > 0) & (b.depth_mm < 100) & (depth > 0)
            gt, d = b.depth_mm[ok], depth[ok]
            r, rel = d * np.median(gt) / np.median(d) / gt, gt / np.median(gt)
            for k in range(len(BINS) - 1):
                ratios[k].append(r[(rel >= BINS[k]) & (rel < BINS[k + 1])])
        e = np.array(errors)
        print(f"{path}: {len(e)} frame pairs")
        print(f"  PoseNet rotation error, deg per pair (x, y, z=roll): mean {np.round(e.mean(0), 3).tolist()}, std {np.round(e.std(0), 3).tolist()}")
        row = "  ".join(f"{BINS[k]}-{BINS[k + 1]}: {np.median(np.concatenate(ratios[k])):.3f}" for k in range(len(BINS) - 1))
        print(f"  depth / truth (median-scaled) by depth / median depth:  {row}")
        if args.kept:
            kept = []
            with Reconstruction(seq.intrinsics, ReconConfig(), model=model, background=False) as recon:
                for i in range(len(seq)):
                    f = seq[i]
                    res = recon.step(f)
                    ok = (f.depth_mm > 0) & (f.depth_mm < 50) & (res.depth > 0)
                    kept.append(np.median(res.depth[ok] / f.depth_mm[ok]))
            kept = np.array(kept) / kept[0]
            print(f"  frame tracker's kept scale / first frame's: min {kept.min():.3f}, max {kept.max():.3f}; every 30th frame: {' '.join(f'{k:.3f}' for k in kept[::30])}")


if __name__ == "__main__":
    main()
