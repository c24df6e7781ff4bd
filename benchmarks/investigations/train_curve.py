"""A short, honest training curve on phantom data, and seconds per step at two sizes.

    .venv/bin/python benchmarks/investigations/train_curve.py [--steps1 240 --steps2 80] [--height 128 --width 160]

Renders a phantom clip (seed 100, 288 x 224, 150 frames) unless it exists, times training
steps at 224 x 288 and at the smaller size, then runs stage 1 and stage 2 of the schedule at
the smaller size and prints each loss term's mean over the first and last 20 steps, and the
peak resident memory of the process.
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np
import torch

from colde_core.phantom import PhantomConfig, simulate
from colde_core.train.config import StageConfig, load_config, paper_stages
from colde_core.train.objective import colde_loss
from colde_core.train.trainer import Trainer


def seconds_per_step(seq: Path, height: int, width: int, batch: int, stage_index: int, steps: int = 4) -> float:
    cfg = load_config(overrides={"height": height, "width": width, "batch_size": batch})
    trainer = Trainer(cfg, [str(seq)], Path("/tmp/colde-bench-timing"))
    stage, dn, pn = trainer.enter_stage(stage_index)
    times = []
    for step, b in trainer.batches(stage_index, 0, steps + 1):
        t0 = time.perf_counter()
        loss, _ = colde_loss(dn, pn, b, cfg.loss, stage.lambdas, 0)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
        if step > 0:  # the first step warms up
            times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--steps1", type=int, default=240)
    p.add_argument("--steps2", type=int, default=80)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--work", default="out/bench-train")
    args = p.parse_args()
    work = Path(args.work)
    seq = work / "seq"
    if not (seq / "camera.json").exists():
        simulate(PhantomConfig(seed=100, frames=150), seq, progress=False)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device cpu, batch {args.batch}")
    for h, w in ((224, 288), (args.height, args.width)):
        s1 = seconds_per_step(seq, h, w, args.batch, 0)
        s3 = seconds_per_step(seq, h, w, args.batch, 2)
        print(f"{h} x {w}: {s1:.2f} s/step in stage 1, {s3:.2f} s/step in stage 3 (all losses, all modules)")

    stages = paper_stages()[:2]
    stages = [StageConfig(s.name, n, s.lr, s.lambdas, s.train) for s, n in zip(stages, (args.steps1, args.steps2))]
    cfg = load_config(
        overrides={
            "height": args.height,
            "width": args.width,
            "batch_size": args.batch,
            "max_steps": args.steps1 + args.steps2,
            "checkpoint_every": 100,
        }
    )
    cfg.stages = stages
    out = work / "run"
    log = out / "train_log.jsonl"
    if log.exists():
        log.unlink()
    trainer = Trainer(cfg, [str(seq)], out)
    trainer.stage_steps = [args.steps1, args.steps2]
    t0 = time.perf_counter()
    trainer.run()
    print(
        f"trained {args.steps1} + {args.steps2} steps in {time.perf_counter() - t0:.0f} "
        f"s at {args.height} x {args.width}"
    )
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    for name, keys in (
        ("1-depth-pose", ("loss", "photo", "feat", "depth", "smooth")),
        ("2-normal", ("loss", "norm", "orth")),
    ):
        r = [x for x in rows if x["stage"] == name]
        first, last = r[:20], r[-20:]
        print(
            f"stage {name}: "
            + "; ".join(
                f"{k} {np.mean([x[k] for x in first]):.4f} -> {np.mean([x[k] for x in last]):.4f}" for k in keys
            )
        )
    print(f"peak resident memory: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
