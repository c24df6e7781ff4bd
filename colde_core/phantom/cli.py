"""``colde-sim OUT --seed S --frames N [...]``: write one phantom sequence folder."""

from __future__ import annotations

import argparse
import sys

from colde_core import overrides
from colde_core.phantom.preview import write_preview
from colde_core.phantom.simulate import ENGINES, PhantomConfig, simulate
from colde_core.phantom.style import FAMILIES, GEOMETRIES, STYLES


def build_parser() -> argparse.ArgumentParser:
    d = PhantomConfig()
    p = argparse.ArgumentParser(
        prog="colde-sim", description="Render a synthetic colonoscopy clip with ground truth (colde-seq folder)."
    )
    p.add_argument("out", help="folder to create (must be new or empty)")
    p.add_argument("--seed", type=int, default=d.seed, help="colon, path and noise seed (default %(default)s)")
    p.add_argument("--frames", type=int, default=d.frames, help="frames to render (default %(default)s)")
    p.add_argument("--width", type=int, default=d.width, help="image width (default %(default)s)")
    p.add_argument("--height", type=int, default=d.height, help="image height (default %(default)s)")
    p.add_argument(
        "--fov", type=float, default=d.hfov_deg, help="horizontal field of view, degrees (default %(default)s)"
    )
    p.add_argument("--fps", type=float, default=d.fps, help="frame rate (default %(default)s)")
    p.add_argument(
        "--speed", type=float, default=d.path.speed_mm_s, help="mean withdrawal speed, mm/s (default %(default)s)"
    )
    p.add_argument(
        "--motion-blur",
        type=int,
        default=d.appearance.motion_blur,
        help="sub-frames averaged per frame; 1 = off (default %(default)s)",
    )
    p.add_argument(
        "--flicker",
        type=float,
        default=d.appearance.flicker,
        help="per-frame light gain jitter, std (default %(default)s)",
    )
    p.add_argument(
        "--survey-max-depth",
        type=float,
        default=d.survey_max_depth_mm,
        help="wall closer than this counts as surveyed, mm (default %(default)s)",
    )
    p.add_argument(
        "--style",
        choices=STYLES,
        default=d.style,
        help="how the clip looks and its colon's shape: a named style, or "
        "random (drawn from the seed; the training data's default); default "
        "%(default)s",
    )
    p.add_argument(
        "--geometry",
        choices=GEOMETRIES,
        default=d.geometry,
        help="the colon's shape: as the style gives, or drawn from the seed "
        "(random: the training range; hard: deep, leaning, close folds, "
        "tight bends); default %(default)s",
    )
    p.add_argument(
        "--engine",
        choices=ENGINES,
        default=d.engine,
        help="how the image is made: raycast (direct light) or mitsuba (path "
        "traced with bounced light, a wet film and subsurface scattering; "
        "needs scripts/install.sh render); the truth is the same geometry "
        "either way (default %(default)s)",
    )
    p.add_argument(
        "--hold-out",
        choices=sorted(FAMILIES),
        help="with --style random: never draw this mucosa family (leave-one-style-out)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="PART.KEY=VALUE",
        help="override any knob after the style, e.g. appearance.gamma=2.0, "
        "colon.fold_lean=0.6, texture.mucus=0.2 (JSON values; see colde_core/phantom/*.py)",
    )
    p.add_argument(
        "--preview", action="store_true", help="also write preview.png: frames, depth and normals side by side"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cfg = PhantomConfig(
        seed=args.seed,
        frames=args.frames,
        width=args.width,
        height=args.height,
        hfov_deg=args.fov,
        fps=args.fps,
        survey_max_depth_mm=args.survey_max_depth,
        style=args.style,
        hold_out=args.hold_out,
        geometry=args.geometry,
        engine=args.engine,
    )
    cfg.path.speed_mm_s = args.speed
    cfg.appearance.motion_blur = args.motion_blur
    cfg.appearance.flicker = args.flicker
    try:
        if args.hold_out and args.style != "random":
            raise ValueError("--hold-out only applies to --style random")
        cfg.overrides = overrides.parse(args.set)
        summary = simulate(cfg, args.out, progress=not args.quiet)
    except (ValueError, FileExistsError, RuntimeError) as e:
        print(f"colde-sim: error: {e}", file=sys.stderr)
        return 2
    print(
        f"wrote {args.out}: {summary['frames']} frames at {summary['render_fps']:.1f} fps, "
        f"colon {summary['colon_length_mm']:.0f} mm long, {summary['mean_diameter_mm']:.0f} mm wide, "
        f"{100 * summary['surveyed_fraction']:.1f}% of its wall surveyed"
    )
    if args.preview:
        path = write_preview(args.out)
        print(f"preview: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
