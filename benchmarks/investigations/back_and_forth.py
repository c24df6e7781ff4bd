"""Withdrawals that go back over wall already seen, offline: the map, and what it costs over time.

    .venv/bin/python benchmarks/investigations/back_and_forth.py [--seeds tune/seed-2002 tune/seed-2003 ...]
        [--set KEY=VALUE ...] [--drop K ...] [--out out/back-and-forth]
    .venv/bin/python benchmarks/investigations/back_and_forth.py --long tune/seed-2002 [--passes 6] [--set ...]

Each phantom clip is replayed two ways, each written as its own phantom sequence (the same colon,
mesh and surveyed wall; frames symlinked, ``benchmarks/investigations/revisit.py``):

- ``back``: forward to 3/4 of the clip, back to 0.45, forward to the end;
- ``soak``: forward to 0.8, then back to 0.2 and forward to 0.8 twice more, then to the end.

``--drop K``: each replay also with its K-th frame left out, a one-frame change that shows how far
the map moves with it. ``colde-reconstruct`` (the shipped model, the offline frame tracker) maps
each, and the table gives the map's accuracy, completeness, 1 cm^2 holes, the trajectory error,
the layering (the map's wall near the true wall over the true wall near the map,
``revisit.layering``) and the frames the tracker placed against an anchor of the map
(``tracker.revisit``).

``--long``: one clip played back and forth ``--passes`` times over 0.2-0.8 of it, in process; every
120 frames the voxel blocks of the map, the tracker's anchors and revisits, and the process's
resident memory.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: the user benchmarks it builds on
from live_map import offline, scores
from revisit import layering, leave_out, write_reordered

from colde_core import tum
from fusion.evaluate import evaluate_reconstruction

DATA = Path(__file__).resolve().parents[2] / "data" / "phantom"
TUNE = ["tune/seed-2002", "tune/seed-2003", "tune/seed-2004"]


def order(n: int, kind: str, passes: int = 3) -> list[int]:
    """Frame order of a ``back`` or ``soak`` replay of an n-frame clip (``passes`` times forward)."""
    if kind == "back":
        a, b = int(0.75 * n), int(0.45 * n)
        return list(range(0, a + 1)) + list(range(a - 1, b - 1, -1)) + list(range(b + 1, n))
    a, c = int(0.8 * n), int(0.2 * n)
    o = list(range(0, a + 1))
    for _ in range(passes - 1):
        o += list(range(a - 1, c - 1, -1)) + list(range(c + 1, a + 1))
    return o + list(range(a + 1, n))


def replay(seq: str, kind: str, out: Path, passes: int = 3, drop: int | None = None) -> Path:
    """The replay written as a phantom sequence; ``drop``: with that frame of the replay left out."""
    src = DATA / seq
    n = len(tum.read(src / "poses.txt")[0])
    clip = (
        out / "clips" / f"{src.name}-{kind}{passes if kind == 'soak' else ''}{'' if drop is None else f'-drop{drop}'}"
    )
    if not clip.exists():
        write_reordered(src, clip, leave_out(order(n, kind, passes), drop))
    return clip


def table(args) -> None:
    out = Path(args.out)
    print(
        "| clip | frames | accuracy mm | completeness | ATE % | 1 cm^2 "
        "recall / precision | layering | placed by the map |"
    )
    print("|---|---|---|---|---|---|---|---|")
    acc = []
    for seq in args.seeds:
        for kind, drop in [(k, d) for k in args.kind or ("back", "soak") for d in [None, *args.drop]]:
            clip = replay(seq, kind, out, drop=drop)
            o = out / "maps" / clip.name
            offline(clip, o, args.model, args.set)
            sc = scores(evaluate_reconstruction(o, clip))
            s = json.loads((o / "summary.json").read_text())
            h = sc["holes_1cm2"]
            placed = s.get("placed_by_map", {})
            acc.append(sc["accuracy_mm"])
            print(
                f"| {clip.name} | {s['frames']} | {sc['accuracy_mm']:.3f} | {100 * sc['completeness']:.1f}% "
                f"| {sc['ate_pct']:.2f} | "
                f"{h[0]:.2f} ({h[2]}/{h[3]}) / {h[1]:.2f} ({h[4]}/{h[5]}) | {layering(o, clip):.2f} | "
                f"{placed.get('revisit', 0)} revisit, {placed.get('relocalised', 0)} relocalised |",
                flush=True,
            )
    print(
        f"mean accuracy over the {len(acc)} clips: {np.mean(acc):.3f} mm, worst {np.max(acc):.3f}"
        + (f" (set {' '.join(args.set)})" if args.set else "")
    )


def long_run(args) -> None:
    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence
    from fusion.cli import default_model_path, set_overrides
    from fusion.config import config_from_dict
    from fusion.reconstruction import Reconstruction

    clip = replay(args.long, "soak", Path(args.out), args.passes)
    seq = open_sequence(clip)
    cfg = config_from_dict(set_overrides(args.set))
    model = ModelFolder(args.model or default_model_path())
    print(f"{clip}: {len(seq)} frames, {args.passes} passes" + (f", set {' '.join(args.set)}" if args.set else ""))
    print("| frame | voxel blocks | anchors | revisits | RSS MiB | ms per frame |")
    print("|---|---|---|---|---|---|")
    t = time.perf_counter()
    with Reconstruction(seq.intrinsics, cfg, model=model, background=False) as recon:
        for i in range(len(seq)):
            recon.step(seq[i])
            if i % 120 == 0 or i == len(seq) - 1:
                tr = recon.tracker
                rss = int(Path("/proc/self/status").read_text().split("VmRSS:")[1].split()[0]) // 1024
                ms = 1000 * (time.perf_counter() - t) / (120 if i else 1)
                t = time.perf_counter()
                print(
                    f"| {i} | {sum(v.blocks for v in recon.volumes)} | {len(getattr(tr, 'anchors', []))} "
                    f"| {getattr(tr, 'revisits', 0)} | {rss} | {ms:.0f} |",
                    flush=True,
                )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--seeds",
        nargs="+",
        default=TUNE,
        help="phantom sequences under data/phantom (default: tuning colons 2002-2004)",
    )
    p.add_argument("--long", help="one sequence under data/phantom: played back and forth in process")
    p.add_argument("--passes", type=int, default=6)
    p.add_argument("--model")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    p.add_argument("--out", default="out/back-and-forth")
    p.add_argument("--kind", choices=["back", "soak"], action="append", help="only these replays (default: both)")
    p.add_argument(
        "--drop",
        type=int,
        action="append",
        default=[],
        help="each replay also with this frame of it left out (repeatable): how much one frame moves the map",
    )
    args = p.parse_args()
    long_run(args) if args.long else table(args)


if __name__ == "__main__":
    sys.exit(main())
