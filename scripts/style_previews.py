"""The pictures of docs/phantom.md: each rendering style, and each geometry knob, as frames.

    .venv/bin/python scripts/style_previews.py [--out docs]

styles.png: one row per named style and three random draws (frame 10, 40, 70 and frame 40's
depth). geometry.png: one row per geometry knob at its strong end (frames through the colon,
classic look), beside the classic colon of the same seed. hard.png: three colons of the hard
geometry (``--geometry hard``; the hard-tune seeds and one more, not the hard split's).
shapes.png: the fold profiles along the colon (``ColonConfig.fold_profile``), then a colon of
the hard geometry with skewed and one with flat-topped folds (seeds outside every split).
engines.png: three colons at the same poses through the ray cast and the path tracer.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from colde_core.phantom.colon import fold_section
from colde_core.phantom.preview import colorize_depth
from colde_core.phantom.simulate import PhantomConfig, build_phantom
from colde_core.phantom.style import NAMED


def label(image: np.ndarray, text: str) -> np.ndarray:
    out = image.copy()
    cv2.putText(out, text, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(out, text, (5, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def row(cfg: PhantomConfig, name: str, frames=(10, 40, 70), size=(192, 150)) -> np.ndarray:
    styled, style = cfg.styled()
    phantom = build_phantom(styled)
    tiles = []
    for k, i in enumerate(frames):
        f, _ = phantom.render_frame(i)
        tiles.append(
            cv2.resize(
                label(f.rgb, f"{name}: frame {i}" if k == 0 else f"frame {i}"), size, interpolation=cv2.INTER_AREA
            )
        )
        if i == frames[1]:
            depth = cv2.resize(colorize_depth(f.depth_mm), size, interpolation=cv2.INTER_NEAREST)
    tiles.append(label(depth, "depth, frame %d" % frames[1]))
    return np.hstack(tiles)


def profiles(width_px: int, height_px: int = 150) -> np.ndarray:
    """The fold profiles as the wall's section along the colon: 20 mm of wall at 25 mm from the
    centreline, a fold 40% of that tall and 2 mm wide (``fold_width_mm``) in the middle."""
    kinds = [("gaussian", 0), ("skewed", 0), ("skewed", 1), ("plateau", 0)]
    x = np.linspace(-10.0, 10.0, 600)
    tiles = []
    for kind, seed in kinds:
        tile = np.full((height_px, width_px // len(kinds), 3), 235, np.uint8)
        r = 25.0 * (1.0 - 0.4 * fold_section(x, 2.0, kind, np.random.default_rng(seed)))
        u = ((x + 10.0) / 20.0 * (tile.shape[1] - 1)).astype(np.int32)
        v = (20 + (r - 10.0) / 15.0 * (height_px - 40)).astype(np.int32)  # wall drawn downward from r = 10 mm
        pts = np.stack([u, v], axis=1)
        cv2.fillPoly(tile, [np.vstack([pts, [[tile.shape[1] - 1, height_px - 1], [0, height_px - 1]]])], (170, 95, 110))
        cv2.polylines(tile, [pts], False, (90, 30, 40), 2, cv2.LINE_AA)
        tiles.append(label(tile, kind))
    return cv2.resize(np.hstack(tiles), (width_px, height_px), interpolation=cv2.INTER_AREA)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="docs")
    p.add_argument(
        "--only",
        choices=["styles", "geometry", "hard", "shapes", "engines"],
        action="append",
        help="only these pictures (default: all)",
    )
    args = p.parse_args()
    out = Path(args.out)
    only = set(args.only or ["styles", "geometry", "hard", "shapes", "engines"])
    if "engines" in only:  # the same colons and poses through both image engines
        rows = []
        for seed, style in ((3000, "classic"), (4003, "random"), (4007, "random")):
            for engine in ("raycast", "mitsuba"):
                sets = {"pathtrace.spp": 32, "appearance.distortion": None} if engine == "mitsuba" else {}
                cfg = PhantomConfig(seed=seed, frames=80, style=style, hold_out="orange", engine=engine, overrides=sets)
                rows.append(row(cfg, f"{engine} ({style}, seed {seed})"))
        cv2.imwrite(str(out / "engines.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        print(f"wrote {out / 'engines.png'}")
    if "shapes" in only:
        rows = [
            row(
                PhantomConfig(seed=s, frames=200, geometry="hard", overrides={"colon.fold_profile": k}),
                f"{k} folds (seed {s})",
                frames=(20, 90, 160),
            )
            for s, k in ((6100, "skewed"), (6101, "plateau"))
        ]
        rows.insert(0, profiles(rows[0].shape[1]))
        cv2.imwrite(str(out / "shapes.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        print(f"wrote {out / 'shapes.png'}")
    if "styles" in only:
        rows = [row(PhantomConfig(seed=3000, frames=80, style=name), name) for name in NAMED]
        rows += [
            row(PhantomConfig(seed=s, frames=80, style="random", hold_out="orange"), f"random (seed {s})")
            for s in (4001, 4005, 4010)
        ]
        cv2.imwrite(str(out / "styles.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        print(f"wrote {out / 'styles.png'}")
    if "geometry" in only:
        knobs = {
            "classic": {},
            "fold_lean 0.8 (overhang)": {"colon.fold_lean": 0.8, "colon.fold_height": [0.35, 0.42]},
            "fold_extent 0.4-0.7": {"colon.fold_extent": [0.4, 0.7]},
            "thin folds 1 mm, 15-20 mm apart": {"colon.fold_width_mm": 1.0, "colon.fold_spacing_mm": [15, 20]},
            "ovality 0.3 + collapse 0.3": {"colon.ovality": 0.3, "colon.collapse": 0.3},
            "diverticula 3 / 100 mm": {"colon.diverticula_per_100mm": 3.0},
            "bend radius 30 mm": {"colon.bend_radius_mm": 30.0},
            "lumen 25-30 mm": {"colon.diameter_mm": [25, 30]},
        }
        rows = [row(PhantomConfig(seed=3000, frames=80, overrides=o), name) for name, o in knobs.items()]
        cv2.imwrite(str(out / "geometry.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        print(f"wrote {out / 'geometry.png'}")
    if "hard" in only:
        rows = [
            row(PhantomConfig(seed=s, frames=200, geometry="hard"), f"hard (seed {s})", frames=(20, 90, 160))
            for s in (5100, 5101, 5102)
        ]
        cv2.imwrite(str(out / "hard.png"), cv2.cvtColor(np.vstack(rows), cv2.COLOR_RGB2BGR))
        print(f"wrote {out / 'hard.png'}")


if __name__ == "__main__":
    main()
