"""The paper's Table 3 on our phantom: the same budget for every variant, scored on the test colons.

    .venv/bin/python benchmarks/investigations/ablation.py [--steps 1200] [--height 128 --width 160]
        [--device cpu|cuda] [--precision bf16] [--only NAME ...]

Each variant trains with `colde-train` (the full three-stage schedule, `--max-steps` shared the
same way) on the training split of scripts/phantom_dataset.py into runs/ablation/<name>/,
resumable, then `colde-eval depth` scores its model on the test split. The table goes to
docs/ablation.md with this command line. Variants:

  photometric        Eq. 2 (+ edge-aware smoothness, as in monodepth2), no feature, depth or normal terms
  +feature           + Eq. 3 feature similarity on conv1 features
  +depth             + Eq. 4 depth consistency
  full               + Eq. 5-7 normal consistency and depth-normal orthogonality (ColDE)
  full-specular      full, without the specular mask
  full-valid         full, without the valid mask
  photometric-spec   photometric, without the specular mask (the paper's Table 2)
  photometric-spec-valid  photometric, without the specular and the valid masks (Table 2)

The paper's Table 2 with two seeds:

    .venv/bin/python benchmarks/investigations/ablation.py --only photometric photometric-spec
        photometric-spec-valid --seed S --runs
    runs/table2-sS --doc out/table2-sS.md
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
OFF_ALL = ["loss.use_feature=false", "loss.use_depth=false", "loss.use_normal=false", "loss.use_orthogonality=false"]
VARIANTS = {
    "photometric": OFF_ALL,
    "+feature": ["loss.use_depth=false", "loss.use_normal=false", "loss.use_orthogonality=false"],
    "+depth": ["loss.use_normal=false", "loss.use_orthogonality=false"],
    "full": [],
    "full-specular": ["loss.specular_mask=false"],
    "full-valid": ["loss.valid_mask=false"],
    "photometric-spec": OFF_ALL + ["loss.specular_mask=false"],
    "photometric-spec-valid": OFF_ALL + ["loss.specular_mask=false", "loss.valid_mask=false"],
}
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "normal_median_deg")


def train_and_score(run: Path, sets: list[str], train: list[str], test: list[str], args) -> dict:
    """Train one variant (resuming a run left unfinished) unless its model exists, then score it on
    the test colons; its overall depth metrics."""
    if not (run / "model" / "depth_normal.onnx").is_file():
        cmd = [
            str(BIN / "colde-train"),
            "--data",
            *train,
            "--out",
            str(run),
            "--height",
            str(args.height),
            "--width",
            str(args.width),
            "--batch-size",
            str(args.batch_size),
            "--max-steps",
            str(args.steps),
            "--seed",
            str(args.seed),
            "--device",
            args.device,
            "--precision",
            args.precision,
            "--set",
            "frame_gap=3",
            "--set",
            "checkpoint_every=100",
        ]
        for s in sets:
            cmd += ["--set", s]
        if (run / "checkpoints" / "last.pt").is_file():
            cmd.append("--resume")
        print("$ " + " ".join(shlex.quote(c) for c in cmd), flush=True)
        subprocess.run(cmd, check=True)
    out = run / "eval.json"
    subprocess.run(
        [
            str(BIN / "colde-eval"),
            "depth",
            "--model",
            str(run / "model"),
            *test,
            "--every",
            str(args.every),
            "--json",
            str(out),
        ],
        check=True,
    )
    return json.loads(out.read_text())["overall"]


def table_lines(results: dict, args) -> list[str]:
    """The Markdown page: the command, the setting, the table, and full against photometric only."""
    lines = [
        "# Ablation on the phantom (the paper's Table 3)",
        "",
        "```",
        f"$ .venv/bin/python benchmarks/investigations/ablation.py {shlex.join(sys.argv[1:])}",
        "```",
        "",
        f"Every variant: the three-stage schedule capped at {args.steps} "
        f"steps in all, batch {args.batch_size}, input {args.height} x "
        f"{args.width},",
        f"the 8 training colons, seed {args.seed}; scored on the 3 test colons (every "
        f"{args.every}nd frame) with per-frame median scaling, depth capped at 100 mm.",
        "",
        "| variant | Abs Rel | Sq Rel | RMSE | RMSE log | d < 1.25 | d < 1.25^2 | d < 1.25^3 | normals, median deg |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, m in results.items():
        lines.append(f"| {name} | " + " | ".join(f"{m[k]:.4f}" if k in m else "-" for k in METRICS) + " |")
    lines += [
        "",
        "Stage 2 trains the normal decoder alone, so a variant without normal terms skips it (nothing",
        "would get a gradient; `colde-train` says so): every variant gives the encoder and depth decoder",
        "the same steps of stages 1 and 3.",
    ]
    if "full" in results and "photometric" in results:
        f, ph = results["full"], results["photometric"]
        better = [k for k, lower in (("abs_rel", True), ("a1", False)) if (f[k] < ph[k]) == lower]
        lines += [
            "",
            f"Full ColDE against photometric only: Abs Rel {f['abs_rel']:.4f} vs {ph['abs_rel']:.4f}, "
            f"d < 1.25 {f['a1']:.4f} vs {ph['a1']:.4f}: full is better on "
            + (" and ".join({"abs_rel": "Abs Rel", "a1": "d < 1.25"}[k] for k in better) if better else "neither")
            + ".",
        ]
    return lines


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=1200)
    p.add_argument("--height", type=int, default=128)
    p.add_argument("--width", type=int, default=160)
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--seed", type=int, default=0, help="colde-train --seed: one seed for every variant")
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        default="fp32",
        help="colde-train --precision (bf16: faster on CPUs with AMX and recent GPUs)",
    )
    p.add_argument("--device", default="auto")
    p.add_argument("--data", default="data/phantom")
    p.add_argument("--runs", default="runs/ablation")
    p.add_argument("--only", nargs="*")
    p.add_argument(
        "--doc",
        default="docs/ablation.md",
        help="where the table goes (its hand-written '## What this shows' section is kept)",
    )
    p.add_argument("--every", type=int, default=2, help="evaluate every k-th test frame")
    return p


def main() -> None:
    args = build_parser().parse_args()
    subprocess.run(
        [sys.executable, "scripts/phantom_dataset.py", args.data, "--split", "train", "--split", "test"], check=True
    )
    train = sorted(str(x) for x in (Path(args.data) / "train").glob("seed-*"))
    test = sorted(str(x) for x in (Path(args.data) / "test").glob("seed-*"))
    results = {}
    for name, sets in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        results[name] = train_and_score(Path(args.runs) / name, sets, train, test, args)
    lines = table_lines(results, args)
    doc = Path(args.doc)
    marker = "\n## What this shows"  # the hand-written reading of the table is kept across re-runs
    text = doc.read_text() if doc.is_file() else ""
    kept = text[text.index(marker) :] if marker in text else ""
    doc.write_text("\n".join(lines) + "\n" + kept)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
