"""How good a map the network's depth allows at best: the true poses, and each frame's depth put
in mm by its own median ratio to the truth (an oracle scale, frame by frame), then fused and
scored as colde-reconstruct and colde-eval recon do.

    .venv/bin/python benchmarks/depth_ceiling.py --root data/phantom/val --root data/phantom/tune [--set KEY=VALUE ...]

What is left is the network's depth *shape*: no tracker and no scale chain can do better than
this. Figures quoted in docs/reconstruction.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import fusion.run
from colde_core import overrides
from colde_core.inference import ModelFolder
from colde_core.readers import open_sequence
from fusion.config import config_from_dict
from fusion.evaluate import evaluate_reconstruction


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--root", action="append", help="folder of seed-* sequences; repeatable (default data/phantom/test)")
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--out", default="out/depth-ceiling")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = p.parse_args()
    model = ModelFolder(args.model)
    rows = []
    for path in [s for root in args.root or ["data/phantom/test"] for s in sorted(Path(root).glob("seed-*"))]:
        # the oracle: each frame's network depth put in mm by its own truth (gt_scale "frame")
        cfg = config_from_dict(
            {
                **overrides.nested(overrides.parse(args.set)),
                "depth_source": "model",
                "pose_source": "gt",
                "gt_scale": "frame",
            }
        )
        out = Path(args.out) / path.name
        fusion.run.reconstruct_sequence(open_sequence(path), out, cfg, model=model, progress=False)
        e = evaluate_reconstruction(out, path)["surface"]
        rows.append((e["accuracy_median_mm"], e["completeness"]))
        print(f"{path.name}: accuracy {e['accuracy_median_mm']:.3f} mm, completeness {100 * e['completeness']:.1f}%")
    acc, comp = np.mean(rows, axis=0)
    print(f"all {len(rows)} (means): accuracy {acc:.3f} mm, completeness {100 * comp:.1f}%")


if __name__ == "__main__":
    main()
