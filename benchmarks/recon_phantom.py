"""Reconstruction accuracy on the phantom test colons (scripts/phantom_dataset.py), pooled.

    .venv/bin/python benchmarks/recon_phantom.py --depth-source gt --pose-source gt
    .venv/bin/python benchmarks/recon_phantom.py --model models/colde-phantom [--tracker keyframe]
    .venv/bin/python benchmarks/recon_phantom.py --root data/phantom/val --root data/phantom/tune ...   # tuning: 6 colons

Runs colde-reconstruct and colde-eval recon on every test sequence and prints one row per
sequence and a pooled row (means; hole recall and precision pooled over all holes), as a
Markdown table ready for docs/.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--root", action="append", help="folder of seed-* sequences; repeatable (default data/phantom/test)")
    p.add_argument("--out", default="out/bench-recon")
    p.add_argument("--model")
    p.add_argument("--depth-source", default="model")
    p.add_argument("--pose-source", default="track")
    p.add_argument("--tracker")
    p.add_argument("--set", action="append", default=[])
    args = p.parse_args()
    rows = []
    for seq in [s for root in args.root or ["data/phantom/test"] for s in sorted(Path(root).glob("seed-*"))]:
        out = Path(args.out) / f"{args.depth_source}-{args.pose_source}-{args.tracker or 'default'}" / seq.name
        cmd = [str(BIN / "colde-reconstruct"), str(seq), "--out", str(out), "--depth-source", args.depth_source, "--pose-source", args.pose_source, "--quiet"]
        if args.model:
            cmd += ["--model", args.model]
        if args.tracker:
            cmd += ["--tracker", args.tracker]
        for s in args.set:
            cmd += ["--set", s]
        subprocess.run(cmd, check=True)
        subprocess.run([str(BIN / "colde-eval"), "recon", str(out), str(seq), "--json", str(out / "eval.json")], check=True, stdout=subprocess.DEVNULL)
        e = json.loads((out / "eval.json").read_text())
        s = json.loads((out / "summary.json").read_text())
        h = e["holes"]
        correct = sum(d["correct"] for d in h.get("reported_detail", []))
        recalled = sum(t["recalled"] for t in h.get("true", []) if t["area_mm2"] >= h.get("min_hole_area_mm2", 0))
        rows.append((seq.name, e, s, correct, recalled))
    print(f"depth {args.depth_source}, pose {args.pose_source}, tracker {args.tracker or 'default'}, model {args.model}")
    print("| sequence | tracked | ATE % of path | accuracy median mm | completeness | hole recall | hole precision | fps |")
    print("|---|---|---|---|---|---|---|---|")
    tot = {"true": 0, "recalled": 0, "reported": 0, "correct": 0}
    for name, e, s, correct, recalled in rows:
        h = e["holes"]
        tot["true"] += h.get("true_holes", 0)
        tot["recalled"] += recalled
        tot["reported"] += h.get("reported_in_range", 0)
        tot["correct"] += correct
        print(f"| {name} | {e['frames_tracked']}/{e['frames_total']} | {100 * e['trajectory']['ate_fraction_of_path']:.2f} | {e['surface']['accuracy_median_mm']:.3f} | {100 * e['surface']['completeness']:.1f}% | {h.get('recall', float('nan')):.2f} ({recalled}/{h.get('true_holes', 0)}) | {h.get('precision', float('nan')):.2f} ({correct}/{h.get('reported_in_range', 0)}) | {s['fps']:.1f} |")
    n = len(rows)
    mean = lambda f: sum(f(r) for r in rows) / n
    print(
        f"| **all {n}** | {sum(r[1]['frames_tracked'] for r in rows)}/{sum(r[1]['frames_total'] for r in rows)} | {100 * mean(lambda r: r[1]['trajectory']['ate_fraction_of_path']):.2f} | "
        f"{mean(lambda r: r[1]['surface']['accuracy_median_mm']):.3f} | {100 * mean(lambda r: r[1]['surface']['completeness']):.1f}% | "
        f"{tot['recalled'] / max(1, tot['true']):.2f} ({tot['recalled']}/{tot['true']}) | {tot['correct'] / max(1, tot['reported']):.2f} ({tot['correct']}/{tot['reported']}) | {mean(lambda r: r[2]['fps']):.1f} |"
    )


if __name__ == "__main__":
    main()
