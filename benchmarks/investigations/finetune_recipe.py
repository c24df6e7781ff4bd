"""Fine-tuning on a clip as a user would (its frames only, no truth), then scored with its truth.

    .venv/bin/python benchmarks/investigations/finetune_recipe.py --clips data/phantom/slow/seed-2300 \
        [--variants paper recipe] [--steps 300] [--batch-size 4] [--runs runs/ft] [--json out/ft.json]

For each clip (a phantom sequence folder) and each variant, ``colde-train --init models/colde-phantom
--data CLIP/rgb --camera CLIP/camera.json`` (an image folder: the training sees no depth, no pose),
then ``evaluate_depth`` of the result on the clip's frames (every ``--every``-th) beside the starting
model's, both fp32 ONNX on the same runtime (the start exported from the weights read back from the
shipped ONNX files, so that precision is not what differs). Variants:

- ``paper``: the paper's three stages (the README's fine-tuning command before the recipe);
- ``recipe``: ``--finetune`` (``colde_core/train/finetune.py``);
- ``recipe-free``: the recipe without its anchor (``anchor`` 0 in its second stage); ``recipe-aW``: the
  anchor at weight W instead (``recipe-a4``);
- ``recipe-still``: the recipe without the motion-chosen pairs (``min_motion`` 0, gap 3).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
START = "models/colde-phantom"


def variant_args(name: str) -> list[str]:
    from colde_core.train.finetune import finetune_stages

    if name == "paper":
        return []
    if name == "recipe":
        return ["--finetune"]
    if name == "recipe-free" or name.startswith("recipe-a"):
        weight = 0.0 if name == "recipe-free" else float(name.removeprefix("recipe-a"))
        stages = [dataclasses.replace(s, anchor=weight if s.anchor else 0.0) for s in finetune_stages()]
        return ["--finetune", "--set", "stages=" + json.dumps([dataclasses.asdict(s) for s in stages])]
    if name == "recipe-still":
        return ["--finetune", "--set", "min_motion=0", "--set", "frame_gap=3"]
    raise SystemExit(f"finetune_recipe: unknown variant {name!r}")


def start_export(clip: Path, out: Path) -> Path:
    """The starting model as fp32 ONNX, through the same exporter as every fine-tuned one."""
    from colde_core.train.config import load_config
    from colde_core.train.export import export_model
    from colde_core.train.trainer import Trainer, run_metadata

    folder = out / "model"
    if (folder / "model.json").is_file():
        return folder
    cfg = load_config(None, {"height": 128, "width": 160})
    trainer = Trainer(cfg, [str(clip / "rgb")], out, init=START, camera=clip / "camera.json")
    return export_model(trainer.depth_net, trainer.pose_net, folder, 128, 160, run_metadata(trainer), weights=True)


def score(model: Path, clip: Path, every: int) -> dict:
    from colde_core.evaluate import evaluate_depth
    from colde_core.inference import ModelFolder

    overall = evaluate_depth(ModelFolder(model), [str(clip)], every=every, progress=False)["overall"]
    return {k: overall[k] for k in ("abs_rel", "dbe_acc", "dbe_comp") if k in overall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--clips", nargs="+", required=True)
    p.add_argument("--variants", nargs="+", default=["paper", "recipe"])
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--every", type=int, default=3)
    p.add_argument("--runs", default="runs/ft")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    rows = []
    for clip in map(Path, args.clips):
        base = Path(args.runs) / f"{clip.parent.name}-{clip.name}"
        start = score(start_export(clip, base / "start"), clip, args.every)
        rows.append({"clip": str(clip), "variant": "start", **start})
        print(json.dumps(rows[-1]), flush=True)
        for name in args.variants:
            out = base / name
            cmd = [str(BIN / "colde-train"), "--init", START, "--data", str(clip / "rgb")]
            cmd += ["--camera", str(clip / "camera.json"), "--out", str(out), "--max-steps", str(args.steps)]
            cmd += ["--batch-size", str(args.batch_size), *variant_args(name)]
            if (out / "checkpoints" / "last.pt").is_file():
                cmd.append("--resume")
            t0 = time.perf_counter()
            run = subprocess.run(cmd, capture_output=True, text=True)
            minutes = (time.perf_counter() - t0) / 60
            (out / "log.txt").write_text(run.stdout + run.stderr) if out.is_dir() else None
            row = {"clip": str(clip), "variant": name, "rc": run.returncode, "minutes": round(minutes, 1)}
            if run.returncode == 0:
                row.update(score(out / "model", clip, args.every))
            else:
                row["error"] = run.stderr.strip().splitlines()[-1] if run.stderr.strip() else ""
            rows.append(row)
            print(json.dumps(row), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
