"""How far one frame moves an offline map: a clip turned back, mapped with one frame of it left out.

    .venv/bin/python benchmarks/investigations/one_frame_out.py [--clip data/phantom/test/seed-3001]
        [--back-mm 30] [--drop K ...] [--set KEY=VALUE ...] [--out out/one-frame-out]

The clip is replayed as ``benchmarks/investigations/revisit.py`` does (forward, back ``--back-mm``
of path, forward again). Each ``--drop K`` leaves out the K-th frame of that replay (-1: none),
writes the result as a phantom sequence, maps it with ``colde-reconstruct`` and prints the map's
accuracy, completeness and trajectory error. The spread across them is how far apart two honest
maps of the same clip can be, before any live service is involved.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the user benchmarks it builds on
from live_map import offline, scores
from revisit import leave_out, turn_back_order, write_reordered

from colde_core import tum
from fusion.evaluate import evaluate_reconstruction


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clip", default="data/phantom/test/seed-3001")
    p.add_argument("--back-mm", type=float, default=30.0)
    p.add_argument("--drop", type=int, nargs="+", default=[-1, 30, 101, 161, 201, 261])
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    p.add_argument("--out", default="out/one-frame-out")
    args = p.parse_args()
    src, out = Path(args.clip), Path(args.out)
    _, poses = tum.read(src / "poses.txt")
    order, _, _ = turn_back_order(np.array([T[:3, 3] for T in poses]), args.back_mm)
    print("| frame left out | accuracy mm | completeness | ATE % |")
    print("|---|---|---|---|")
    for k in args.drop:
        if not -1 <= k < len(order):
            raise SystemExit(f"--drop {k}: the replay has frames 0-{len(order) - 1} (-1: none left out)")
        clip = out / "clips" / f"{src.name}-drop{k}"
        write_reordered(src, clip, leave_out(order, k))
        o = out / "maps" / clip.name
        offline(clip, o, None, args.set)
        sc = scores(evaluate_reconstruction(o, clip))
        name = "none" if k < 0 else str(k)
        print(
            f"| {name} | {sc['accuracy_mm']:.3f} | {100 * sc['completeness']:.1f}% | {sc['ate_pct']:.2f} |", flush=True
        )


if __name__ == "__main__":
    main()
