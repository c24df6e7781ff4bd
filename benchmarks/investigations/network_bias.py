"""What the shipped networks get systematically wrong, against the phantom's ground truth.

    .venv/bin/python benchmarks/investigations/network_bias.py [SEQ ...] [--model DIR] [--every 3] [--kept]

For each sequence:
- PoseNet: the mean and spread of its rotation error per frame pair (axis-angle of
  R_pred R_true^T, camera axes x right, y down, z forward: z is the roll about the view);
- depth: the network's depth over the truth, per frame median-scaled, by the truth's depth
  relative to the frame's median (a flat 1.0 row means no compression);
- with --kept: the frame tracker's kept depth scale along the sequence (the integrated depth's
  median over the truth's, against the first frame's), as colde-reconstruct runs it;
- with --chain P ...: the same chain of depth ratios with the *true* motion instead of the
  tracker's, the network's depth raised to each power P about the model's depth_median first
  (1: as predicted): how far the depth alone makes the scale creep;
- with --kept --before: the tracker also as it was before the depth power (power 1, no anchor);
  --plot PNG draws every kept-scale curve, a panel per sequence (docs/scale-drift.png).
Figures quoted in docs/reconstruction.md and docs/model-card.md.
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from colde_core.geometry import backproject, invert_pose
from colde_core.inference import ModelFolder
from colde_core.readers import open_sequence
from fusion.config import ReconConfig
from fusion.reconstruction import Reconstruction
from fusion.tracking import depth_gain

BINS = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("sequences", nargs="*", default=["data/phantom/val/seed-2000", "data/phantom/val/seed-2001"])
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--every", type=int, default=3, help="every n-th frame pair / frame")
    p.add_argument("--kept", action="store_true", help="also run the frame tracker and print its kept scale")
    p.add_argument(
        "--chain",
        type=float,
        nargs="+",
        metavar="P",
        help="also chain depth ratios along the true motion, depth raised to each power P",
    )
    p.add_argument(
        "--before",
        action="store_true",
        help="with --kept: also the tracker as it was before the depth power (depth_power 1, scale_anchor 0)",
    )
    p.add_argument("--plot", metavar="PNG", help="draw every kept-scale curve, a panel per sequence")
    args = p.parse_args()
    model = ModelFolder(args.model)
    panels = []
    for path in args.sequences:
        curves: dict[str, np.ndarray] = {}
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
        print(
            "  PoseNet rotation error, deg per pair (x, y, z=roll): mean "
            f"{np.round(e.mean(0), 3).tolist()}, std {np.round(e.std(0), 3).tolist()}"
        )
        row = "  ".join(
            f"{BINS[k]}-{BINS[k + 1]}: {np.median(np.concatenate(ratios[k])):.3f}" for k in range(len(BINS) - 1)
        )
        print(f"  depth / truth (median-scaled) by depth / median depth:  {row}")
        runs = [("frame tracker, now (the defaults)", ReconConfig())] if args.kept else []
        if args.kept and args.before:
            before = ReconConfig(depth_power=1.0)
            before.tracker.scale_anchor = 0.0
            runs.append(("frame tracker, before (depth as predicted, no anchor)", before))
        for label, cfg in runs:
            kept = curves[label] = tracker_kept_scale(seq, model, cfg)
            print(
                f"  {label}: kept scale / first frame's: min {kept.min():.3f}, "
                f"max {kept.max():.3f}; every 30th frame: {' '.join(f'{k:.3f}' for k in kept[::30])}"
            )
        for power in args.chain or []:
            kept = curves[f"true motion, depth ^ {power}"] = true_motion_chain(seq, model, power)
            print(
                f"  depth ratios chained along the true motion, depth ^ {power}: "
                f"kept scale min {kept.min():.3f}, max {kept.max():.3f}, last "
                f"{kept[-1]:.3f}"
            )
        panels.append(plot_panel(f"{path}: kept depth scale / first frame's", curves))
    if args.plot and panels:
        cv2.imwrite(args.plot, np.vstack(panels))
        print(f"wrote {args.plot}")


def tracker_kept_scale(seq, model: ModelFolder, cfg: ReconConfig) -> np.ndarray:
    """The frame tracker's kept scale per frame: the integrated depth's median over the truth's,
    against the first frame's, as colde-reconstruct runs it with ``cfg``."""
    kept = []
    with Reconstruction(seq.intrinsics, cfg, model=model, background=False) as recon:
        for i in range(len(seq)):
            f = seq[i]
            res = recon.step(f)
            ok = (f.depth_mm > 0) & (f.depth_mm < 50) & (res.depth > 0)
            kept.append(np.median(res.depth[ok] / f.depth_mm[ok]))
    return np.array(kept) / kept[0]


COLOURS = [(40, 40, 220), (150, 150, 150), (200, 120, 30), (60, 170, 60), (160, 60, 160)]  # BGR


def plot_panel(
    title: str, curves: dict[str, np.ndarray], w: int = 760, h: int = 300, lo: float = 0.7, hi: float = 1.7
) -> np.ndarray:
    """One white panel (h, w, 3) BGR: each curve against the frame index, y from lo to hi, 1.0 marked."""
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 50, w - 10, 28, h - 25
    n = max((len(c) for c in curves.values()), default=2)
    y_of = lambda v: int(round(bottom - (np.clip(v, lo, hi) - lo) / (hi - lo) * (bottom - top)))
    x_of = lambda i: int(round(left + i / max(1, n - 1) * (right - left)))
    for v in np.arange(lo, hi + 1e-9, 0.1):
        cv2.line(img, (left, y_of(v)), (right, y_of(v)), (120, 120, 120) if abs(v - 1) < 1e-6 else (232, 232, 232), 1)
        cv2.putText(img, f"{v:.1f}", (8, y_of(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    for i in range(0, n, 50):
        cv2.putText(img, str(i), (x_of(i) - 8, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (80, 80, 80), 1, cv2.LINE_AA)
    cv2.putText(img, title + " (x: frame)", (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (label, c) in enumerate(curves.items()):
        pts = np.array([[x_of(i), y_of(v)] for i, v in enumerate(c)], np.int32)
        colour = COLOURS[k % len(COLOURS)]
        cv2.polylines(img, [pts], False, colour, 2, cv2.LINE_AA)
        cv2.putText(img, label, (left + 8, top + 16 + 16 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
    return img


def true_motion_chain(seq, model: ModelFolder, power: float, n: int = 4) -> np.ndarray:
    """The frame tracker's depth-gain chain (``fusion.tracking.depth_gain`` of the previous frame's
    scaled points against this frame's depth, every n-th pixel) along the true motion, its
    translation put in the network's units by the first frame's depth: the kept scale (scaled
    depth over truth, against the first frame's) per frame."""
    m = float(model.meta.get("depth_median") or 1.0)
    K = seq.intrinsics.K.copy()
    K[:2] /= n
    kept, prev, mm_per_unit = [], None, None
    for i in range(len(seq)):
        f = seq[i]
        d = (m * (model.predict(f.rgb)[0] / m) ** power)[::n, ::n].astype(np.float32)
        truth = f.depth_mm[::n, ::n]
        ok = (truth > 0) & (truth < 50)
        gain = 1.0
        if prev is None:
            mm_per_unit = float(np.median(truth[ok]) / np.median(d[ok]))
        else:
            d_prev, T_prev = prev
            T = invert_pose(f.T_world_cam) @ T_prev
            T[:3, 3] /= mm_per_unit
            gain = depth_gain(backproject(d_prev, K)[d_prev > 0], T, d, K)
        kept.append(np.median(d[ok] * gain / truth[ok]))
        prev = (d * np.float32(gain), f.T_world_cam)
    return np.array(kept) / kept[0]


if __name__ == "__main__":
    main()
