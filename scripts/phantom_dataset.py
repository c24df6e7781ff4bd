"""Regenerate the fixed phantom dataset the shipped model is trained and tested on.

    .venv/bin/python scripts/phantom_dataset.py data/phantom        # all splits
    .venv/bin/python scripts/phantom_dataset.py data/phantom --split test

Splits are by sequence (by colon): the test colons are never seen in training. Every clip is
deterministic for its seed, so this rewrites the same pixels on any machine. Folders already
complete (``phantom.json`` present) are kept, so an interrupted run can simply be re-run.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from colde_core.phantom.simulate import PhantomConfig, simulate

# The path-traced clips: one frame size, 16 samples a pixel (about 1 s a frame on two cores).
PT = {"camera.width": 224, "camera.height": 176, "pathtrace.spp": 16}

RECIPE = {
    "version": 2,
    "camera": {"width": 288, "height": 224, "hfov_deg": 110.0, "fps": 20.0},
    "splits": {
        "train": {"seeds": list(range(1000, 1008)), "frames": 300},
        "val": {"seeds": [2000, 2001], "frames": 150},
        # tuning the reconstruction's settings: the two validation colons proved a weak guide
        "tune": {"seeds": [2002, 2003, 2004, 2005], "frames": 200},
        "test": {"seeds": [3000, 3001, 3002], "frames": 200},
        # randomised rendering and geometry (style.py) for training; the orange family is held out
        "train-random": {"seeds": list(range(4000, 4032)), "frames": 100, "style": "random", "hold_out": "orange"},
        # leave-one-style-out: the held-out orange look, on colons of their own
        "style-val": {"seeds": [2100, 2101], "frames": 100, "style": "orange"},
        "style-test": {"seeds": [3100, 3101, 3102], "frames": 150, "style": "orange"},
        # the hard split: colons of the harder geometry (deep, thin, leaning, incomplete folds, tight
        # bends, diverticula, turns back), classic look; never used to choose any setting
        "hard": {"seeds": [5000, 5001, 5002, 5003], "frames": 200, "geometry": "hard"},
        "hard-tune": {"seeds": list(range(5100, 5112)), "frames": 200, "geometry": "hard"},
        # a fold shape nothing was fitted to (skewed and flat-topped folds on the hard geometry):
        # a check that the hole finder carries over, run once; never used to choose any setting
        "shapes": {
            "seeds": [6000, 6001, 6002, 6003, 6004, 6005],
            "frames": 200,
            "geometry": "hard",
            "overrides": {"colon.fold_profile": "mixed"},
        },
        # fine-tuning as a user would on a video without truth (docs/training.md, "Fine-tuning on
        # your own video"): a slow withdrawal at 30 fps that pauses, with flicker and motion blur;
        # trained on without its truth and scored with it. 2300 chooses the recipe's settings, 2301 reports
        "slow": {
            "seeds": [2300, 2301],
            "frames": 300,
            "style": "random",
            "hold_out": "orange",
            "overrides": {
                "camera.fps": 30.0,
                "path.speed_mm_s": 3.0,
                "path.speed_variation": 1.4,
                "appearance.flicker": 0.08,
                "appearance.motion_blur": 2,
            },
        },
        # the second image engine (path traced by Mitsuba 3, colde_core/phantom/pathtrace.py) on
        # randomised styles, the orange family held out: train on one engine, test on the other
        "train-mitsuba": {
            "seeds": list(range(4100, 4108)),
            "frames": 60,
            "style": "random",
            "hold_out": "orange",
            "engine": "mitsuba",
            "overrides": PT,
        },
        "val-mitsuba": {
            "seeds": [2200, 2201],
            "frames": 60,
            "style": "random",
            "hold_out": "orange",
            "engine": "mitsuba",
            "overrides": PT,
        },
        "test-mitsuba": {
            "seeds": [3200, 3201, 3202],
            "frames": 80,
            "style": "random",
            "hold_out": "orange",
            "engine": "mitsuba",
            "overrides": PT,
        },
    },
}


def sequences(root: Path, split: str) -> list[Path]:
    return [root / split / f"seed-{s}" for s in RECIPE["splits"][split]["seeds"]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", help="output folder (e.g. data/phantom)")
    p.add_argument(
        "--split", choices=sorted(RECIPE["splits"]), action="append", help="only these splits (default: all)"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar per clip")
    args = p.parse_args(argv)
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    (root / "recipe.json").write_text(json.dumps(RECIPE, indent=2) + "\n")
    cam = RECIPE["camera"]
    for split in args.split or list(RECIPE["splits"]):
        spec = RECIPE["splits"][split]
        for seed, out in zip(spec["seeds"], sequences(root, split)):
            if (out / "phantom.json").exists():
                continue
            if out.exists():
                shutil.rmtree(out)  # an interrupted clip: render it again
            cfg = PhantomConfig(
                seed=seed,
                frames=spec["frames"],
                width=cam["width"],
                height=cam["height"],
                hfov_deg=cam["hfov_deg"],
                fps=cam["fps"],
                style=spec.get("style", "classic"),
                hold_out=spec.get("hold_out"),
                geometry=spec.get("geometry", "style"),
                overrides=dict(spec.get("overrides", {})),
                engine=spec.get("engine", "raycast"),
            )
            summary = simulate(cfg, out, progress=not args.quiet)
            print(
                f"{split} {out}: {summary['frames']} frames, {100 * summary['surveyed_fraction']:.1f}% "
                "of the wall surveyed"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
