"""Reconstruction accuracy on the phantom test colons (scripts/phantom_dataset.py), pooled.

    .venv/bin/python benchmarks/recon_phantom.py --depth-source gt --pose-source gt
    .venv/bin/python benchmarks/recon_phantom.py --model models/colde-phantom [--tracker keyframe]
    .venv/bin/python benchmarks/recon_phantom.py --root data/phantom/val --root data/phantom/tune ...   # tuning: 6
    colons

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser()
    p.add_argument("--root", action="append", help="folder of seed-* sequences; repeatable (default data/phantom/test)")
    p.add_argument("--out", default="out/bench-recon")
    p.add_argument("--model")
    p.add_argument("--depth-source", default="model")
    p.add_argument("--pose-source", default="track")
    p.add_argument("--tracker")
    p.add_argument("--set", action="append", default=[])
    return p


def run_one(seq: Path, args) -> tuple[str, dict, dict]:
    """colde-reconstruct then colde-eval recon on one sequence: (name, evaluation, summary)."""
    out = Path(args.out) / f"{args.depth_source}-{args.pose_source}-{args.tracker or 'default'}" / seq.name
    cmd = [str(BIN / "colde-reconstruct"), str(seq), "--out", str(out), "--depth-source", args.depth_source]
    cmd += ["--pose-source", args.pose_source, "--quiet"]
    if args.model:
        cmd += ["--model", args.model]
    if args.tracker:
        cmd += ["--tracker", args.tracker]
    for s in args.set:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True)
    subprocess.run(
        [str(BIN / "colde-eval"), "recon", str(out), str(seq), "--json", str(out / "eval.json")],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    return seq.name, json.loads((out / "eval.json").read_text()), json.loads((out / "summary.json").read_text())


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    seqs = [s for root in args.root or ["data/phantom/test"] for s in sorted(Path(root).glob("seed-*"))]
    if not seqs:
        raise SystemExit(f"no seed-* sequences under {args.root or ['data/phantom/test']}: render them first")
    rows = [run_one(seq, args) for seq in seqs]
    print_table(rows, args)


def print_table(rows: list[tuple[str, dict, dict]], args) -> None:
    """One Markdown row per sequence and a pooled row."""
    print(
        f"depth {args.depth_source}, pose {args.pose_source}, tracker {args.tracker or 'default'}, model {args.model}"
        + (f", set {' '.join(args.set)}" if args.set else "")
    )
    print(
        "| sequence | tracked | ATE % of path | accuracy median mm | "
        "completeness | holes >= 20 mm^2: recall | precision | holes "
        ">= 1 cm^2: recall | precision | coverage reported / true | fps "
        "|"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    tot = {k: [0, 0, 0, 0] for k in ("holes", "holes_1cm2")}  # recalled, true, correct, reported

    def holes(h, t):
        if "recalled" not in h:  # the path was too short to have a judged segment
            return "- | -"
        t[0] += h["recalled"]
        t[1] += h["true_holes"]
        t[2] += h["correct"]
        t[3] += h["reported_in_range"]
        return (
            f"{h['recall']:.2f} ({h['recalled']}/{h['true_holes']}) | {h['precision']:.2f} "
            f"({h['correct']}/{h['reported_in_range']})"
        )

    def coverage(c):
        if c["error_points"] is None:
            return "path too short to judge" if c["true"] is None else f"not judged (true {100 * c['true']:.1f}%)"
        return f"{100 * c['reported']:.1f}% / {100 * c['true']:.1f}% ({c['error_points']:+.1f})"

    for name, e, s in rows:
        print(
            f"| {name} | {e['frames_tracked']}/{e['frames_total']} | "
            f"{100 * e['trajectory']['ate_fraction_of_path']:.2f} "
            f"| {e['surface']['accuracy_median_mm']:.3f} | {100 * e['surface']['completeness']:.1f}% "
            "| "
            f"{holes(e['holes'], tot['holes'])} | {holes(e['holes_1cm2'], tot['holes_1cm2'])} "
            f"| {coverage(e['coverage'])} | {s['fps']:.1f} |"
        )
    n = len(rows)
    mean = lambda f: sum(f(r) for r in rows) / n
    judged = [abs(r[1]["coverage"]["error_points"]) for r in rows if r[1]["coverage"]["error_points"] is not None]
    error = f"mean abs error {sum(judged) / len(judged):.1f} points" if judged else "no colon judged"
    if judged and len(judged) < n:
        error += f" ({len(judged)} of {n} colons judged)"
    pooled = lambda t: f"{t[0] / max(1, t[1]):.2f} ({t[0]}/{t[1]}) | {t[2] / max(1, t[3]):.2f} ({t[2]}/{t[3]})"
    print(
        f"| **all {n}** | {sum(r[1]['frames_tracked'] for r in rows)}/{sum(r[1]['frames_total'] for r in rows)} "
        f"| {100 * mean(lambda r: r[1]['trajectory']['ate_fraction_of_path']):.2f} "
        "| "
        f"{mean(lambda r: r[1]['surface']['accuracy_median_mm']):.3f} "
        f"| {100 * mean(lambda r: r[1]['surface']['completeness']):.1f}% "
        "| "
        f"{pooled(tot['holes'])} | {pooled(tot['holes_1cm2'])} | {error} | {mean(lambda r: r[2]['fps']):.1f} |"
    )


if __name__ == "__main__":
    main()
