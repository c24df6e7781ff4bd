"""``colde-train --data SEQ [SEQ ...] --out DIR``: parse, build, run, export."""

from __future__ import annotations

import argparse
import dataclasses
import os
import shlex
import sys

from colde_core import overrides
from colde_core.readers import DatasetError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="colde-train",
        description="Train the ColDE depth, normal and pose networks (the paper's "
        "three stages) and export the ONNX model folder.",
    )
    p.add_argument(
        "--data", nargs="+", required=True, help="sequence folders (colde-seq, C3VD, SimCol3D), videos or image folders"
    )
    p.add_argument("--out", required=True, help="output folder: checkpoints/, train_log.jsonl, model/")
    p.add_argument("--config", help="JSON config file (see colde_core/train/config.py)")
    p.add_argument("--height", type=int, help="network input height (multiple of 32)")
    p.add_argument("--width", type=int, help="network input width (multiple of 32)")
    p.add_argument("--max-steps", type=int, help="cap on total steps, shared among the stages")
    p.add_argument("--batch-size", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--device", help="auto, cpu, cuda, cuda:N")
    p.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        help="bf16: the networks under bfloat16 autocast (faster on CPUs with AMX and recent GPUs); default fp32",
    )
    p.add_argument("--encoder-weights", help="local torchvision resnet18 state dict (e.g. ImageNet) for both encoders")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override any config key, e.g. loss.specular_mask=false (JSON values)",
    )
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/last.pt")
    p.add_argument(
        "--init",
        metavar="CKPT|MODEL",
        help="start the schedule from another run's weights, not its position: "
        "a checkpoint (OUT/checkpoints/last.pt) or a model folder (its "
        "weights.pt, or read back from its ONNX files, as for the shipped "
        "models/colde-phantom), e.g. to fine-tune on your own video; "
        "a model folder also sets the input size unless given; with --resume, "
        "a checkpoint in OUT wins",
    )
    p.add_argument(
        "--finetune",
        action="store_true",
        help="with --init: the fine-tuning recipe (colde_core/train/finetune.py) instead of the paper's three "
        "stages: PoseNet alone first, then the depth anchored to the starting model's, frame pairs chosen by "
        "their motion (docs/training.md)",
    )
    p.add_argument(
        "--camera",
        help="camera.json for the videos and image folders in --data (their "
        "lens, and the field of view the losses keep to)",
    )
    p.add_argument(
        "--export-only",
        action="store_true",
        help="export OUT/checkpoints/last.pt as it is (no training), e.g. to look at a run midway",
    )
    p.add_argument("--export-to", help="model folder to write (default OUT/model)")
    return p


def _init_size(init: str | None) -> tuple[int | None, int | None]:
    """The input size of an ``--init`` model folder (its model.json), or (None, None)."""
    import json

    meta = os.path.join(init, "model.json") if init and os.path.isdir(init) else None
    if not meta or not os.path.isfile(meta):
        return None, None
    try:
        size = json.loads(open(meta).read()).get("input", {})
        return int(size["height"]), int(size["width"])
    except (ValueError, KeyError, TypeError, AttributeError):
        return None, None


def _overrides(args) -> dict:
    height, width = args.height, args.width
    if (
        height is None
        and width is None
        and not args.config
        and not any(s.split("=")[0] in ("height", "width") for s in args.set)
    ):
        height, width = _init_size(args.init)  # a model folder fine-tuned at the size it was trained at
    out = {
        "height": height,
        "width": width,
        "max_steps": args.max_steps,
        "batch_size": args.batch_size,
        "seed": args.seed,
        "device": args.device,
        "precision": args.precision,
        "model.encoder_weights": args.encoder_weights,
    }
    if args.finetune:
        from colde_core.train.finetune import FINETUNE_SETTINGS, finetune_stages

        out.update(FINETUNE_SETTINGS)
        out["stages"] = [dataclasses.asdict(s) for s in finetune_stages()]
    out.update(overrides.parse(args.set))
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)

    from colde_core.train.config import load_config
    from colde_core.train.export import ParityError, export_model, record_typical_depth
    from colde_core.train.guard import CollapseError
    from colde_core.train.trainer import TYPICAL_FRAMES, Trainer, depth_report, run_metadata

    command = "colde-train " + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:]))
    if args.finetune and not args.init:
        print("colde-train: error: --finetune adapts a trained model: give it with --init", file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, _overrides(args))
        if cfg.model.encoder_weights and not os.path.isfile(cfg.model.encoder_weights):
            raise ValueError(f"--encoder-weights {cfg.model.encoder_weights}: no such file")
        trainer = Trainer(
            cfg,
            args.data,
            args.out,
            command=command,
            resume=args.resume or args.export_only,
            init=args.init,
            camera=args.camera,
        )
    except (ValueError, DatasetError, FileNotFoundError) as e:
        print(f"colde-train: error: {e}", file=sys.stderr)
        return 2
    if trainer.rank == 0:
        print(
            f"{len(trainer.dataset)} training samples; steps per stage {trainer.stage_steps}; "
            f"device {trainer.device}; world size {trainer.world}"
        )
    if args.export_only:
        if not trainer.ckpt_path.is_file():
            print(f"colde-train: error: --export-only: no checkpoint at {trainer.ckpt_path}", file=sys.stderr)
            return 2
    else:
        try:
            finished = trainer.run()
        except CollapseError as e:
            print(f"colde-train: error: {e}", file=sys.stderr)
            if depth_report(trainer.guards):
                print(depth_report(trainer.guards), file=sys.stderr)
            return 3
        if not finished:
            return 130
        if args.init and trainer.rank == 0 and depth_report(trainer.guards):
            print(depth_report(trainer.guards))
    if trainer.rank == 0:
        try:
            model = export_model(
                trainer.depth_net,
                trainer.pose_net,
                args.export_to or trainer.out / "model",
                cfg.height,
                cfg.width,
                run_metadata(trainer),
                weights=True,
            )
        except ParityError as e:
            print(f"colde-train: error: {e} (the checkpoint is kept: {trainer.ckpt_path})", file=sys.stderr)
            return 1
        typical = record_typical_depth(model, trainer.sample_frames())
        print(f"depth_median {typical:.4f} (the model's median depth on {TYPICAL_FRAMES} training frames)")
        print(f"model folder: {model}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
