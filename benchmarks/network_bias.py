"""What the shipped networks get systematically wrong, against the phantom's ground truth.

    .venv/bin/python benchmarks/network_bias.py [SEQ ...] [--model DIR] [--every 3] [--kept]

For each sequence:
- PoseNet: the mean and spread of its rotation error per frame pair (axis-angle of
  R_pred R_true^T, camera axes x right, y down, z forward: z is the roll about the view);
- depth: the network's depth over the truth, per frame median-scaled, by the truth's depth
  relative to the frame's median (a flat 1.0 row means no compression);
- with --kept: the frame tracker's kept depth scale along the sequence (the integrated depth's
  median over the truth's, against the first frame's), as colde-reconstruct runs it;
- with --chain P ...: the same chain of depth ratios with the *true* motion instead of the
  tracker's, the network's depth raised to each power P about the model's depth_median first
  (1: as predicted): how far the depth alone makes the scale creep.
Figures quoted in docs/reconstruction.md and docs/model-card.md.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from colde_core.geometry import backproject, invert_pose, project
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
    p.add_argument("--chain", type=float, nargs="+", metavar="P", help="also chain depth ratios along the true motion, depth raised to each power P")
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
        for power in args.chain or []:
            kept = true_motion_chain(seq, model, power)
            print(f"  depth ratios chained along the true motion, depth ^ {power}: kept scale min {kept.min():.3f}, max {kept.max():.3f}, last {kept[-1]:.3f}")


def true_motion_chain(seq, model: ModelFolder, power: float, n: int = 4) -> np.ndarray:
    """The frame tracker's depth-gain chain (median ratio of the previous frame's scaled points,
    seen from this frame, to this frame's depth there; every n-th pixel, read bilinearly) along
    the true motion: the kept scale (scaled depth over truth, against the first frame's) per frame."""
    m = float(model.meta.get("depth_median") or 1.0)
    K = seq.intrinsics.K.copy()
    K[:2] /= n
    kept, prev = [], None
    for i in range(len(seq)):
        f = seq[i]
        d = (m * (model.predict(f.rgb)[0] / m) ** power)[::n, ::n].astype(np.float32)
        truth = f.depth_mm[::n, ::n]
        ok = (truth > 0) & (truth < 50)
        if prev is None:  # the true motion is in mm: the first frame's depth is put in mm
            gain = float(np.median(truth[ok]) / np.median(d[ok]))
        else:
            d_prev, T_prev = prev
            T = invert_pose(f.T_world_cam) @ T_prev
            uv, z = project(backproject(d_prev, K)[d_prev > 0] @ T[:3, :3].T + T[:3, 3], K)
            here = cv2.remap(d, uv[:, 0].astype(np.float32).reshape(-1, 1), uv[:, 1].astype(np.float32).reshape(-1, 1), cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel()
            ratio = z[(here > 0) & (z > 0)] / here[(here > 0) & (z > 0)]
            gain = float(np.median(ratio[np.abs(np.log(ratio / np.median(ratio))) < 0.3]))
        kept.append(np.median(d[ok] * gain / truth[ok]))
        prev = (d * np.float32(gain), f.T_world_cam)
    return np.array(kept) / kept[0]


if __name__ == "__main__":
    main()
