"""Three ways to spend the same wall-clock minutes of training, scored the same way.

    .venv/bin/python benchmarks/investigations/budget_ablation.py [--minutes 6] [--runs runs/budget] [--doc
        out/budget-ablation.md]

Arms, each on the 8 classic training colons (scripts/phantom_dataset.py split ``train``) from
random weights, input 96 x 128, batch 4, bf16, seed 0, on this machine:

  self-supervised   the paper's three stages (``colde_core.train.config.paper_stages``), their
                    steps sized to the budget from ``--steps-per-s`` (what the full variant ran at
                    in docs/ablation.md), and stopped at the budget if they run over
  supervised        one supervised stage (the phantom's depth, normals and pose; lr 2e-4),
                    stopped at the budget (Ctrl-C's checkpoint, then ``--export-only``)
  supervised+paper  the supervised stage for half the budget, then the paper's three stages from
                    its weights (``--init``, lr 2e-5 / 2e-5 / 1e-5 as scripts/train_default_model.sh
                    runs them) for the other half

Each arm's own wall-clock minutes are printed beside its scores, so the budgets can be checked.
Scored with ``colde-eval depth`` on the test colons (every 2nd frame) and on the held-out style
split ``style-test`` (every 4th frame), per-frame median scaling.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

BIN = Path(sys.executable).parent
SUPERVISED = (
    '[{"name": "0-supervised", "epochs": 1000, "lr": 2e-4, "lambdas": [0, 0, 0, 0, 0], "train": ["encoder", '
    '"depth_decoder", "normal_decoder", "pose"], "supervised": true, "augment": true}]'
)
AFTER = (
    '[{"name": "1-depth-pose", "epochs": 0.25, "lr": 2e-5, "lambdas": [0.1, 0.1, 0, 0, 0.01], "train": ["encoder", '
    '"depth_decoder", "pose"]},'
    ' {"name": "2-normal", "epochs": 0.1, "lr": 2e-5, "lambdas": [0.1, 0.1, 0.1, 0.5, 0.01], "train": '
    '["normal_decoder"]},'
    ' {"name": "3-finetune", "epochs": 0.1, "lr": 1e-5, "lambdas": [0.1, 0.1, 0.005, 0.001, 0.01], "train": '
    '["encoder", "depth_decoder", "normal_decoder", "pose"]}]'
)
METRICS = ("abs_rel", "a1", "normal_median_deg")


def train(common: list[str], out: Path, extra: list[str], seconds: float) -> float:
    """colde-train into ``out``, stopped with SIGINT (a checkpoint) when it runs past ``seconds``;
    then exported. Returns the seconds it trained."""
    cmd = [str(BIN / "colde-train"), *common, "--out", str(out), *extra]
    print("$ " + " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=seconds)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        proc.wait()
    took = time.perf_counter() - t0
    if not (out / "model" / "depth_normal.onnx").is_file() or proc.returncode != 0:
        subprocess.run(
            [str(BIN / "colde-train"), *common, "--out", str(out), *extra, "--export-only"],
            check=True,
            stdout=subprocess.DEVNULL,
        )
    return took


def score(model: Path, seqs: list[str], every: int, out: Path) -> dict:
    subprocess.run(
        [str(BIN / "colde-eval"), "depth", "--model", str(model), *seqs, "--every", str(every), "--json", str(out)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return json.loads(out.read_text())["overall"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--minutes", type=float, default=6.0)
    p.add_argument(
        "--steps-per-s",
        type=float,
        default=1.19,
        help="the paper's stages' speed here, to size their steps to the budget",
    )
    p.add_argument("--data", default="data/phantom")
    p.add_argument("--runs", default="runs/budget")
    p.add_argument("--doc", default="out/budget-ablation.md")
    return p


def main() -> None:
    args = build_parser().parse_args()
    root = Path(args.data)
    splits = ["--split", "train", "--split", "test", "--split", "style-test"]
    subprocess.run([sys.executable, "scripts/phantom_dataset.py", args.data, *splits, "--quiet"], check=True)
    train_seqs = sorted(str(x) for x in (root / "train").glob("seed-*"))
    test = sorted(str(x) for x in (root / "test").glob("seed-*"))
    style = sorted(str(x) for x in (root / "style-test").glob("seed-*"))
    common = ["--data", *train_seqs, "--height", "96", "--width", "128", "--batch-size", "4", "--seed", "0"]
    common += ["--device", "cpu", "--precision", "bf16", "--set", "frame_gap=3", "--set", "checkpoint_every=25"]
    budget = 60 * args.minutes
    runs = Path(args.runs)
    steps = lambda seconds: str(max(3, round(seconds * args.steps_per_s)))
    took = {
        "self-supervised": train(common, runs / "self-supervised", ["--max-steps", steps(budget)], budget),
        "supervised": train(common, runs / "supervised", ["--set", f"stages={SUPERVISED}"], budget),
    }
    half = train(common, runs / "supervised-half", ["--set", f"stages={SUPERVISED}"], budget / 2)
    took["supervised+paper"] = half + train(
        common,
        runs / "supervised+paper",
        [
            "--init",
            str(runs / "supervised-half" / "checkpoints" / "last.pt"),
            "--set",
            f"stages={AFTER}",
            "--max-steps",
            steps(budget / 2),
        ],
        budget / 2,
    )
    lines = [
        f"Equal wall-clock training, {args.minutes:g} minutes an arm on "
        f"this 2-core CPU (`benchmarks/investigations/budget_ablation.py --minutes {args.minutes:g}`):",
        "",
        "| arm | minutes | test Abs Rel | test d < 1.25 | test normals "
        "deg | style-test Abs Rel | style-test d < 1.25 |",
        "|---|---|---|---|---|---|---|",
    ]
    for arm, seconds in took.items():
        model = runs / arm / "model"
        t = score(model, test, 2, runs / arm / "eval-test.json")
        s = score(model, style, 4, runs / arm / "eval-style.json")
        lines.append(
            f"| {arm} | {seconds / 60:.1f} | {t['abs_rel']:.4f} | {t['a1']:.4f} "
            f"| {t.get('normal_median_deg', float('nan')):.1f} | {s['abs_rel']:.4f} "
            f"| {s['a1']:.4f} |"
        )
    Path(args.doc).parent.mkdir(parents=True, exist_ok=True)
    Path(args.doc).write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
