"""Static int8 (QDQ) quantization of a model folder, calibrated on real frames.

    .venv/bin/python -m exporters.quantize MODEL_DIR OUT_DIR SEQ [SEQ ...] [--frames 96]

Weights per channel int8, activations uint8, calibrated with ONNX Runtime's MinMax on frames
of the given sequences (consecutive pairs for PoseNet). Writes a complete model folder;
``model.json`` records the precision and the calibration data. Whether a quantized model is
good enough is for ``colde-eval depth`` to say (docs/performance.md has the gate).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np


class _Frames:
    """onnxruntime.quantization.CalibrationDataReader over preprocessed frames."""

    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = iter(feeds)

    def get_next(self):
        return next(self.feeds, None)


def _tensor(rgb: np.ndarray, h: int, w: int) -> np.ndarray:
    if rgb.shape[:2] != (h, w):
        rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
    return (rgb.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]


def quantize_model(model_dir: str | Path, out_dir: str | Path, sequences: list[str], frames: int = 96) -> Path:
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quantize_static,
    )
    from onnxruntime.quantization.shape_inference import quant_pre_process

    from colde_core.readers import open_sequence

    model_dir, out_dir = Path(model_dir), Path(out_dir)
    meta = json.loads((model_dir / "model.json").read_text())
    h, w = int(meta["input"]["height"]), int(meta["input"]["width"])
    seqs = [open_sequence(s) for s in sequences]
    per_seq = max(2, frames // len(seqs))
    images, pairs = [], []
    for seq in seqs:
        idx = np.linspace(0, len(seq) - 2, per_seq).astype(int)
        for i in idx:
            a, b = _tensor(seq[int(i)].rgb, h, w), _tensor(seq[int(i) + 1].rgb, h, w)
            images.append({"image": a})
            pairs.append({"image_a": a, "image_b": b})
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, feeds in (("depth_normal.onnx", images), ("pose.onnx", pairs)):
        if not (model_dir / name).is_file():
            continue
        pre = out_dir / (name + ".pre.onnx")
        quant_pre_process(str(model_dir / name), str(pre), skip_symbolic_shape=True)
        # PoseNet: only its convolutions. Its tail turns six numbers into a rigid motion
        # (axis-angle to a rotation matrix), which int8 would coarsen and OpenVINO cannot fuse.
        ops = ["Conv"] if name == "pose.onnx" else None
        quantize_static(
            str(pre),
            str(out_dir / name),
            _Frames(feeds),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            op_types_to_quantize=ops,
        )
        pre.unlink()
    meta["precision"] = (
        "int8 (static QDQ: per-channel int8 weights, uint8 activations, MinMax calibration; PoseNet convolutions only)"
    )
    meta["quantized_from"] = str(model_dir)
    meta["calibration"] = {"sequences": [str(s) for s in sequences], "frames": len(images)}
    (out_dir / "model.json").write_text(json.dumps(meta, indent=2))
    return out_dir


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="int8 QDQ quantization of a ColDE model folder")
    p.add_argument("model")
    p.add_argument("out")
    p.add_argument("sequences", nargs="+", help="calibration sequences (training data, not the test split)")
    p.add_argument("--frames", type=int, default=96)
    args = p.parse_args(argv)
    if Path(args.out).exists():
        shutil.rmtree(args.out)
    print(f"model folder: {quantize_model(args.model, args.out, args.sequences, args.frames)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
