"""``colde-eval depth --model DIR SEQ [SEQ ...]``: the paper's depth metrics, as a table and JSON."""

from __future__ import annotations

import argparse
import json
import sys

from colde_core.readers import DatasetError


def build_parser() -> argparse.ArgumentParser:
    """``colde-eval depth`` alone (``fusion/cli.py`` builds the whole command with ``recon``)."""
    p = argparse.ArgumentParser(prog="colde-eval", description="Evaluate ColDE models against ground truth.")
    add_depth_parser(p.add_subparsers(dest="what", required=True))
    return p


def add_depth_parser(sub) -> None:
    d = sub.add_parser("depth", help="depth metrics of a model folder on sequences with ground-truth depth")
    d.add_argument("sequences", nargs="+", help="colde-seq, C3VD or SimCol3D sequences with depth")
    d.add_argument("--model", required=True, help="model folder (depth_normal.onnx, model.json)")
    d.add_argument("--max-depth", type=float, default=100.0, help="depth cap in mm (default %(default)s)")
    d.add_argument("--every", type=int, default=1, help="evaluate every k-th frame (default %(default)s)")
    d.add_argument("--json", help="also write the results here")
    d.add_argument("--threads", type=int, help="ONNX Runtime intra-op threads")
    d.add_argument(
        "--provider",
        action="append",
        help="runtime, in order: an ONNX Runtime execution provider (CUDAExecutionProvider, "
        "CPUExecutionProvider, ...) or OpenVINO (default: the first of "
        "TensorRT, CUDA, OpenVINO, CPU installed here)",
    )


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from colde_core.evaluate import evaluate_depth, format_table
    from colde_core.inference import ModelFolder

    try:
        if args.every < 1:
            raise ValueError(f"--every must be at least 1, got {args.every}")
        model = ModelFolder(args.model, providers=args.provider, threads=args.threads)
        result = evaluate_depth(model, args.sequences, args.max_depth, args.every)
    except (ValueError, DatasetError, FileNotFoundError) as e:
        print(f"colde-eval: error: {e}", file=sys.stderr)
        return 2
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
