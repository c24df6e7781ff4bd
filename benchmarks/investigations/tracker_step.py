"""One step of the frame tracker, measured against the phantom's truth, for a model's depth.

    .venv/bin/python benchmarks/investigations/tracker_step.py data/phantom/val/seed-2001
        [--model models/colde-phantom] [--every 3] [--aligner odometry]

For every n-th frame t: frame t - 1 at its true pose and true scale is the keyframe, frame t's
depth at the clip's median scale is aligned to it by the frame tracker's ICP (no scale anchor, no
retry; ``--aligner``: ICP or RGB-D odometry), starting from PoseNet's guess and from the identity
(no motion). Prints the median cosine of the guess's translation to the truth's, the median error
of the guess and of the alignment's result, in mm and degrees, against the true motion; and the depth gain
the tracker would read with the *true* motion (its mean log error per frame: a bias the chain of
gains turns into drift), so the depth's part and the pose's part of the tracking error are apart.
"""

from __future__ import annotations

import argparse

import numpy as np

from colde_core.geometry import backproject, invert_pose
from colde_core.inference import ModelFolder
from colde_core.readers import open_sequence
from fusion.config import TrackerConfig, VolumeConfig
from fusion.tracking import depth_gain, make_tracker, rotation_deg
from fusion.volume import TSDFVolume


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("sequence", help="a phantom sequence (true depth and poses)")
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--every", type=int, default=3)
    p.add_argument("--aligner", default="icp", choices=("icp", "odometry"))
    args = p.parse_args()
    seq, model = open_sequence(args.sequence), ModelFolder(args.model)
    preds, scales = [], []
    for i in range(len(seq)):
        f = seq[i]
        d, _ = model.predict(f.rgb, normals=False)
        ok = (f.depth_mm > 0) & (f.depth_mm < 100)
        preds.append(d)
        scales.append(float(np.median(f.depth_mm[ok] / d[ok])))  # this frame's true mm per unit
    S = float(np.median(scales))
    volume = TSDFVolume(VolumeConfig(max_blocks=200), 20.0)  # only its depth range is read
    cfg = TrackerConfig(method="frame", scale_anchor=0.0, retry_from_keyframe=False, aligner=args.aligner)
    errors: dict[str, list[tuple[float, float]]] = {
        "guess": [],
        "aligned from the guess": [],
        "identity": [],
        "aligned from the identity": [],
    }
    bias, steps, cosines = [], [], []
    for t in range(1, len(seq), args.every):
        a, b = seq[t - 1], seq[t]
        truth = invert_pose(a.T_world_cam) @ b.T_world_cam  # camera t in camera t - 1, mm
        steps.append(float(np.linalg.norm(truth[:3, 3])))
        key, here = preds[t - 1] * scales[t - 1], preds[t] * S
        guess = invert_pose(model.predict_pose(a.rgb, b.rgb))
        guess[:3, 3] *= S
        cosines.append(
            float(guess[:3, 3] @ truth[:3, 3] / max(np.linalg.norm(guess[:3, 3]) * np.linalg.norm(truth[:3, 3]), 1e-12))
        )
        for name, init in (("guess", guess), ("identity", np.eye(4))):
            tracker = make_tracker(cfg, seq.intrinsics, 20.0)
            tracker.accept(key, a.rgb, np.eye(4), tracker.track(key, a.rgb, np.eye(4), volume), volume)
            result = tracker.track(here, b.rgb, init, volume)
            for label, T in ((name, init), (f"aligned from the {name}", result.T_world_cam)):
                errors[label].append(
                    (float(np.linalg.norm(T[:3, 3] - truth[:3, 3])), rotation_deg(T[:3, :3].T @ truth[:3, :3]))
                )
        # the gain read with the true motion, from depth at the true scales (1 for a perfect shape)
        n = tracker.stride
        Ks = seq.intrinsics.K.copy()
        Ks[:2] /= n
        small_key = key[::n, ::n]
        points = backproject(small_key, Ks).reshape(-1, 3)[small_key.ravel() > 0]
        bias.append(
            np.log(depth_gain(points.astype(np.float32), invert_pose(truth), preds[t][::n, ::n] * scales[t], Ks))
        )
    print(
        f"{args.sequence}, model {args.model}, aligner {args.aligner}: "
        f"{len(steps)} steps, true step median {np.median(steps):.3f} "
        "mm, "
        f"PoseNet's translation against the truth's: median cosine {np.median(cosines):+.2f}"
    )
    for label, e in errors.items():
        e = np.array(e)
        print(f"  {label:22s} error median {np.median(e[:, 0]):.3f} mm, {np.median(e[:, 1]):.2f} deg")
    b = np.array(bias)
    print(
        f"  depth gain with the true motion: mean log error {b.mean():+.4f} "
        f"per frame (sd {b.std():.4f}), x{np.exp(b.mean() * len(seq)):.3f} "
        "over the clip"
    )


if __name__ == "__main__":
    main()
