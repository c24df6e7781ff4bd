"""Entry points on top of the reconstruction stack: ``colde-reconstruct`` and ``colde-eval``.

Parse, build, run: the work lives in ``fusion.run``, ``fusion.evaluate`` and
``colde_core.evaluate``.
"""

from __future__ import annotations

import argparse
import json
import sys

from colde_core import overrides
from colde_core.readers import DatasetError
from fusion.config import TRACKERS

DEFAULT_MODEL = "models/colde-phantom"


def set_overrides(items: list[str]) -> dict:
    """``--set a.b=VALUE`` items as the nested dict config_from_dict takes."""
    return overrides.nested(overrides.parse(items))


def default_model_path() -> str:
    """The shipped model: next to the package in a checkout, or ``COLDE_MODEL``."""
    import os
    from pathlib import Path

    env = os.environ.get("COLDE_MODEL")
    if env:
        return env
    return str(Path(__file__).resolve().parents[1] / DEFAULT_MODEL)


def reconstruct_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colde-reconstruct",
        description="Reconstruct a colon mesh and its unsurveyed regions (holes) from a sequence folder or video.",
    )
    p.add_argument("input", help="colde-seq / C3VD / SimCol3D folder, image folder or video file")
    p.add_argument(
        "--out", required=True, help="output folder: mesh.ply, holes.json, trajectory.txt, picture.png, summary.json"
    )
    p.add_argument("--model", help=f"model folder (default: the shipped {DEFAULT_MODEL})")
    p.add_argument("--camera", help="camera.json for a video or image folder")
    p.add_argument(
        "--depth-source", choices=("model", "gt"), default="model", help="network depth or the sequence's ground truth"
    )
    p.add_argument(
        "--pose-source",
        choices=("track", "gt"),
        default="track",
        help="PoseNet + frame-to-model tracking, or ground-truth poses",
    )
    p.add_argument(
        "--tracker",
        choices=TRACKERS,
        help="pose refinement: auto (default: keyframe on ground-truth depth, frame on network depth), "
        + ", ".join(TRACKERS[1:]),
    )
    p.add_argument(
        "--depth-window",
        type=int,
        help="RNNSLAM-style windowed depth averaging over N frames (paper's comparison: 7); default off",
    )
    p.add_argument("--threads", type=int, help="ONNX Runtime intra-op threads")
    p.add_argument(
        "--provider",
        action="append",
        help="runtime, in order: an ONNX Runtime execution provider (CUDAExecutionProvider, "
        "CPUExecutionProvider, ...) or OpenVINO (default: the first of "
        "TensorRT, CUDA, OpenVINO, CPU installed here)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any fusion/config.py key, e.g. volume.voxel_rel=0.02",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def reconstruct_main(argv: list[str] | None = None) -> int:
    args = reconstruct_parser().parse_args(argv)
    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence
    from fusion.config import config_from_dict
    from fusion.holes import coverage_text
    from fusion.run import reconstruct_sequence

    try:
        values = set_overrides(args.set)
        values.update({"depth_source": args.depth_source, "pose_source": args.pose_source})
        if args.depth_window:
            values["depth_window"] = args.depth_window
        if args.tracker:
            values.setdefault("tracker", {})["method"] = args.tracker
        cfg = config_from_dict(values)
        seq = open_sequence(args.input, camera=args.camera)
        model = None
        if args.depth_source == "model" or args.pose_source == "track" and args.model is not None:
            model = ModelFolder(
                args.model or default_model_path(), providers=args.provider, threads=args.threads, normals=False
            )
        summary = reconstruct_sequence(seq, args.out, cfg, model=model, progress=not args.quiet)
    except (ValueError, DatasetError, FileNotFoundError) as e:
        print(f"colde-reconstruct: error: {e}", file=sys.stderr)
        return 2
    c = summary["counts"]
    for why, s in summary.get("skipped", {}).items():
        print(
            f"skipped {s['frames']} frames: {why} (frames {', '.join(map(str, s['first']))}"
            f"{', ...' if s['frames'] > len(s['first']) else ''})"
        )
    print(
        f"{args.out}: {summary['frames']} frames ({c['tracked']} tracked, "
        f"{c['lost']} lost, {c['rejected']} rejected, {c.get('skipped', 0)} "
        f"skipped) at {summary['fps']:.1f} fps; "
        f"coverage {coverage_text(summary['coverage'], 1)}, {summary['holes']} holes; picture {args.out}/picture.png"
    )
    return 0


def eval_main(argv: list[str] | None = None) -> int:
    from colde_core.eval_cli import add_depth_parser
    from colde_core.eval_cli import main as depth_main

    parser = argparse.ArgumentParser(
        prog="colde-eval", description="Evaluate ColDE models and reconstructions against ground truth."
    )
    sub = parser.add_subparsers(dest="what", required=True)
    add_depth_parser(sub)
    r = sub.add_parser("recon", help="score a colde-reconstruct output folder against a phantom sequence")
    r.add_argument("output", help="colde-reconstruct --out folder")
    r.add_argument("sequence", help="the phantom sequence it was made from (poses.txt, mesh.ply, surveyed.npy)")
    r.add_argument("--tolerance", type=float, default=2.0, help="completeness distance, mm (default %(default)s)")
    r.add_argument(
        "--min-hole-area",
        type=float,
        default=20.0,
        help="smallest true hole that counts for recall, mm^2 (default %(default)s)",
    )
    r.add_argument(
        "--match-mm",
        type=float,
        default=5.0,
        help="a reported hole's point this close to unsurveyed true wall lands on it, mm (default %(default)s)",
    )
    r.add_argument("--json", help="also write the results here")
    args = parser.parse_args(argv)
    if args.what == "depth":
        return depth_main(argv)
    from fusion.evaluate import evaluate_reconstruction

    try:
        result = evaluate_reconstruction(
            args.output, args.sequence, args.tolerance, args.min_hole_area, match_mm=args.match_mm
        )
    except (ValueError, DatasetError, FileNotFoundError) as e:
        print(f"colde-eval: error: {e}", file=sys.stderr)
        return 2
    t, s, h = result["trajectory"], result["surface"], result["holes"]
    print(
        f"trajectory: ATE {t['ate_rmse_mm']:.2f} mm = {100 * t['ate_fraction_of_path']:.2f}% "
        f"of the {t['path_length_mm']:.0f} mm path (Sim(3) scale {result['sim3_scale']:.4g}); "
        f"{result['frames_tracked']}/{result['frames_total']} frames tracked"
    )
    print(
        f"surface: accuracy median {s['accuracy_median_mm']:.3f} mm (p90 "
        f"{s['accuracy_p90_mm']:.3f}); completeness {100 * s['completeness']:.1f}% "
        f"within {s['tolerance_mm']} mm"
    )
    for h in (result["holes"], result["holes_1cm2"]):
        if "note" in h:
            print(f"holes: {h['note']}")
            break
        print(
            f"holes >= {h['min_hole_area_mm2']:g} mm^2: recall {h['recall']:.2f} "
            f"({h['recalled']} of {h['true_holes']} true), precision {h['precision']:.2f} "
            f"({h['correct']} of {h['reported_in_range']} reported), within "
            f"{h['match_mm']:g} mm"
        )
    u = result["units"]
    if u["reported_mm_per_unit"] is not None:
        print(
            f"sizes: {u['reported_mm_per_unit']:.4g} mm per map unit ({u['source']}); "
            f"true {u['true_mm_per_unit']:.4g}: error {100 * u['error']:+.1f}%"
        )
    c = result["coverage"]
    if c.get("note"):
        print(f"coverage: {c['note']} (true {100 * c['true']:.1f}%)")
    elif c["reported"] is not None and c["true"] is not None:
        print(
            f"coverage of the travelled wall: reported {100 * c['reported']:.1f}%, "
            f"true {100 * c['true']:.1f}% (error {c['error_points']:+.1f} "
            "points)"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(reconstruct_main())
