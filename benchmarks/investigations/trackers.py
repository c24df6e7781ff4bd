"""Tracker comparison on ground-truth depth: camera-centre error against the truth.

    .venv/bin/python benchmarks/investigations/trackers.py [--seq data/phantom/test/seed-3000] [--frames 60]
        [keyframe model_icp model_odometry]

No PoseNet (the guess is "no motion"), so the figures isolate the refinement.
"""

from __future__ import annotations

import argparse

import numpy as np

from colde_core.geometry import invert_pose
from colde_core.readers import open_sequence
from fusion.config import ReconConfig
from fusion.reconstruction import Reconstruction


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("methods", nargs="*", default=["keyframe", "model_icp", "model_odometry"])
    p.add_argument("--seq", default="data/phantom/test/seed-3000")
    p.add_argument("--frames", type=int, default=60)
    args = p.parse_args()
    seq = open_sequence(args.seq)
    G0 = seq[0].T_world_cam
    truth = [invert_pose(G0) @ seq[i].T_world_cam for i in range(args.frames)]
    print(f"{args.seq}, {args.frames} frames, the camera moved {np.linalg.norm(truth[-1][:3, 3]):.1f} mm")
    print("method           err@20 mm  err@end mm  lost  track ms (median)")
    for method in args.methods:
        cfg = ReconConfig(depth_source="gt", pose_source="track")
        cfg.tracker.method = method
        cfg.holes.interval_s = 1e9
        errors, ms, lost = {}, [], 0
        with Reconstruction(seq.intrinsics, cfg, background=False) as recon:
            for i in range(args.frames):
                r = recon.step(seq[i])
                lost += r.status == "lost"
                ms.append(r.timings_ms.get("track", 0.0))
                if r.T_world_cam is not None:
                    errors[i] = float(np.linalg.norm(r.T_world_cam[:3, 3] - truth[i][:3, 3]))
        at = lambda k: errors.get(k, float("nan"))
        print(
            f"{method:<16} {at(min(20, args.frames - 1)):9.3f}  {at(args.frames - 1):10.3f} "
            f" {lost:4d}  {np.median(ms):8.1f}"
        )


if __name__ == "__main__":
    main()
