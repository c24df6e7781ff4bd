"""The offline map on phantom clips with each artefact of real video, against the clean clip.

    .venv/bin/python benchmarks/investigations/artefacts.py [--seed 2002] [--model models/colde-phantom]
        [--frames 200] [--set KEY=VALUE] [--only CLIP] [--render KEY=VALUE --out DIR]

Renders the same colon and withdrawal clean and with one artefact each (colde-sim --set ...):
the round border with a burnt-in overlay, wall contact (red-out), motion blur, water and bubbles,
flicker of the light, a 140-degree lens with strong barrel distortion, a 160-degree fisheye; reconstructs each with
colde-reconstruct (no camera.json mask is passed for the border clip: the field of view is in
its camera.json as the phantom writes it) and scores it with colde-eval recon. The border and
overlay clip goes in as an ordinary MP4 with no camera.json, as a user's first recording would:
the field of view and the overlay are found from the video, the camera is the readers' guess.
Prints one row each, and the ratio of accuracy and hole recall to the clean clip's.
``--render`` renders every clip with one more colde-sim setting (``camera.width=576
camera.height=448``: twice the pixels a side, as a high-definition scope gives the network more
than it takes); give it its own ``--out``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

BIN = Path(sys.executable).parent
VARIANTS = {
    "clean": [],
    "border + overlay, MP4": ["appearance.border=0.95", "appearance.overlay=true"],
    "wall contact": ["appearance.contact_every=25", "appearance.contact_frames=3"],
    "motion blur": ["appearance.motion_blur=8", "appearance.exposure_time_s=0.06"],
    "water": ["appearance.water_every=30", "appearance.water_frames=3"],
    "flicker": ["appearance.flicker=0.35"],
    "140 deg, barrel": ["camera.hfov_deg=140", 'appearance.distortion=["opencv", [-0.3, 0.08, 0.0, 0.0, 0.0]]'],
    # an equidistant fisheye spanning 160 degrees across the frame: f = 143.5 px / 80 degrees
    # in radians, the pinhole focal length of a 108.8-degree camera
    "160 deg, fisheye": ["camera.hfov_deg=108.81", 'appearance.distortion=["fisheye", [0.0, 0.0, 0.0, 0.0]]'],
}


def write_mp4(seq: Path, path: Path) -> None:
    """The clip's frames as an MP4 (OpenCV's mp4v), nothing else."""
    import cv2

    files = sorted((seq / "rgb").glob("*.png"))
    first = cv2.imread(str(files[0]))
    fps = json.loads((seq / "camera.json").read_text()).get("fps", 20.0)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (first.shape[1], first.shape[0]))
    for f in files:
        writer.write(cv2.imread(str(f)))
    writer.release()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=2002, help="the colon (default: tuning colon 2002)")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--model", default="models/colde-phantom")
    p.add_argument("--out", default="out/artefacts")
    p.add_argument("--set", action="append", default=[], help="a colde-reconstruct setting, KEY=VALUE (repeatable)")
    p.add_argument(
        "--render",
        action="append",
        default=[],
        help="a colde-sim setting for every clip, KEY=VALUE (repeatable; its own --out)",
    )
    p.add_argument("--recon", default="recon", help="the folder under --out for the maps (default %(default)s)")
    p.add_argument(
        "--only", action="append", choices=list(VARIANTS), help="these clips (and the clean one) only (repeatable)"
    )
    return p


def main() -> None:
    args = build_parser().parse_args()
    out = Path(args.out)
    rows = {}
    for name, sets in VARIANTS.items():
        if args.only and name != "clean" and name not in args.only:
            continue
        tag = name.replace(" ", "").replace("+", "-").replace(",", "")
        seq, rec = out / "clips" / tag, out / args.recon / tag
        meta = seq / "phantom.json"
        wanted = {"seed": args.seed, "frames": args.frames, "render": args.render}
        if meta.exists():
            m = json.loads(meta.read_text())
            marker = seq / "artefacts.json"  # the --render it was made with (none before it existed)
            had = {
                "seed": m.get("seed"),
                "frames": m.get("frames"),
                "render": json.loads(marker.read_text())["render"] if marker.exists() else [],
            }
            if had != wanted:
                raise SystemExit(f"{seq}: rendered as {had}, not {wanted}; give another --out")
        else:
            cmd = [str(BIN / "colde-sim"), str(seq), "--seed", str(args.seed), "--frames", str(args.frames), "--quiet"]
            subprocess.run(
                cmd + [a for s in [*args.render, *sets] for a in ("--set", s)], check=True, stdout=subprocess.DEVNULL
            )
            (seq / "artefacts.json").write_text(json.dumps({"render": args.render}))
        source = seq
        if name.endswith("MP4"):
            source = out / "clips" / f"{tag}.mp4"
            if not source.exists():
                write_mp4(seq, source)
        settings = [a for s in args.set for a in ("--set", s)]
        subprocess.run(
            [
                str(BIN / "colde-reconstruct"),
                str(source),
                "--out",
                str(rec),
                "--model",
                args.model,
                "--quiet",
                *settings,
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        subprocess.run(
            [str(BIN / "colde-eval"), "recon", str(rec), str(seq), "--json", str(rec / "eval.json")],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        rows[name] = (json.loads((rec / "eval.json").read_text()), json.loads((rec / "summary.json").read_text()))
    clean = rows["clean"][0]
    print(
        f"colon {args.seed}, {args.frames} frames, model {args.model}"
        + (f", set {' '.join(args.set)}" if args.set else "")
        + (f", rendered with {' '.join(args.render)}" if args.render else "")
    )
    print(
        "| clip | tracked | skipped | accuracy mm | completeness | recall "
        ">= 20 mm^2 | recall >= 1 cm^2 | accuracy / clean | recall 1 "
        "cm^2 / clean |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, (e, s) in rows.items():
        h, h1 = e["holes"], e["holes_1cm2"]
        acc = e["surface"]["accuracy_median_mm"]
        ratio = acc / clean["surface"]["accuracy_median_mm"]
        rr = h1["recall"] / clean["holes_1cm2"]["recall"] if clean["holes_1cm2"]["recall"] else float("nan")
        skipped = sum(v["frames"] for v in s.get("skipped", {}).values())
        print(
            f"| {name} | {s['counts']['tracked']}/{s['frames']} | {skipped} "
            f"| {acc:.3f} | {100 * e['surface']['completeness']:.1f}% | "
            f"{h['recall']:.2f} ({h['recalled']}/{h['true_holes']}) | {h1['recall']:.2f} "
            f"({h1['recalled']}/{h1['true_holes']}) | {ratio:.2f} | {rr:.2f} "
            "|"
        )


if __name__ == "__main__":
    main()
