"""Tracking across the gaps a short CPU makes: the live path with every k-th frame refined, the rest
light, on any machine alike.

    .venv/bin/python benchmarks/investigations/gaps.py --root data/phantom/val [--stride 1 2 3 4]
        [--set KEY=VALUE ...] [--out out/gaps]

Each clip goes through a deferred ``Reconstruction`` (the live service's) in one process: frame k
is prepared in full when ``k % stride == 0`` and light otherwise (PoseNet's motion alone,
``Prepared.light``), and the refiner finishes each full frame before the next frame comes. So the
refined frames come ``stride`` apart, as they do when the cores are short (a 2-core CPU with one core
busy refines about every second or third frame), but without the CPU's timing: the figures repeat.
Printed per stride: the map's ATE, accuracy and completeness pooled over the clips, against the
truth (``colde-eval recon``), and the refiner's counts.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/
from live_map import scores  # noqa: E402

from colde_core.inference import ModelFolder  # noqa: E402
from colde_core.readers import open_sequence  # noqa: E402
from fusion.cli import default_model_path, set_overrides  # noqa: E402
from fusion.config import config_from_dict, live_config  # noqa: E402
from fusion.evaluate import evaluate_reconstruction  # noqa: E402
from fusion.reconstruction import Reconstruction  # noqa: E402
from fusion.report import Timeline  # noqa: E402
from fusion.run import write_outputs  # noqa: E402


def run_clip(clip: Path, model, cfg, stride: int, out: Path) -> dict:
    seq = open_sequence(clip)
    with Reconstruction(seq.intrinsics, cfg, model=model) as recon:
        for k in range(len(seq)):
            p = recon.prepare(seq[k], light=k % stride != 0)
            recon.fuse(p)
            if not p.light:
                recon.refiner.drain()
        update = recon.finish()
        frames, poses = recon.trajectory()
        refined, light = recon.refiner.refined, sum(1 for k in range(len(seq)) if k % stride)
        counts = dict(recon.counts)
        out.mkdir(parents=True, exist_ok=True)
        write_outputs(out, seq.name, update, frames, poses, recon.camera.intrinsics, Timeline(), counts, None)
    return {**scores(evaluate_reconstruction(out, clip)), "refined": refined, "light": light}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", nargs="+", default=["data/phantom/val"])
    p.add_argument("--stride", type=int, nargs="+", default=[1, 2, 3, 4])
    p.add_argument("--model")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default="out/gaps")
    args = p.parse_args()
    model = ModelFolder(args.model or default_model_path(), normals=False)
    cfg = live_config(config_from_dict(set_overrides(args.set)))
    clips = sorted(c for root in args.root for c in Path(root).glob("seed-*"))
    print(f"{len(clips)} clips under {' '.join(args.root)}; settings {args.set or 'default'}")
    print("| refined every | ATE % | accuracy mm | completeness | per clip (accuracy / completeness) |")
    print("|---|---|---|---|---|")
    for stride in args.stride:
        rows = []
        for clip in clips:
            rows.append(run_clip(clip, model, cfg, stride, Path(args.out) / f"stride-{stride}" / clip.name))
        each = ", ".join(f"{r['accuracy_mm']:.2f} / {100 * r['completeness']:.0f}%" for r in rows)
        print(
            f"| {stride} | {np.mean([r['ate_pct'] for r in rows]):.2f} | "
            f"{np.mean([r['accuracy_mm'] for r in rows]):.3f} | "
            f"{100 * np.mean([r['completeness'] for r in rows]):.1f}% | {each} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
