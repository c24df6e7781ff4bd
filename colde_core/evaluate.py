"""Depth evaluation of a model folder on sequences with ground truth (paper Table 1)."""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from colde_core.inference import ModelFolder
from colde_core.metrics import METRICS, depth_metrics, mean_metrics
from colde_core.readers import DatasetError, open_sequence


def evaluate_depth(model: ModelFolder, paths: list[str], max_depth: float = 100.0, every: int = 1, progress: bool = True) -> dict:
    """Per-sequence and overall metrics (per-frame median scaling) and inference speed."""
    per_sequence, all_rows, times = {}, [], []
    for path in paths:
        seq = open_sequence(path)
        if not seq.has_depth:
            raise DatasetError(f"{path}: has no ground-truth depth to evaluate against")
        rows = []
        for i in tqdm(range(0, len(seq), every), desc=f"eval {seq.name}", unit="frame", disable=not progress):
            frame = seq[i]
            t0 = time.perf_counter()
            pred, _ = model.predict(frame.rgb)
            times.append(time.perf_counter() - t0)
            try:
                rows.append(depth_metrics(pred, frame.depth_mm, max_depth=max_depth))
            except ValueError:
                continue  # a frame without any ground truth in range
        if not rows:
            raise DatasetError(f"{path}: no frame has ground-truth depth within {max_depth} mm")
        per_sequence[seq.name] = {**mean_metrics(rows), "frames": len(rows)}
        all_rows.extend(rows)
    ms = 1000 * np.array(times[1:] if len(times) > 1 else times)
    return {
        "model": str(model.path),
        "input": [model.height, model.width],
        "providers": model.providers,
        "max_depth": max_depth,
        "median_scaling": "per frame",
        "sequences": per_sequence,
        "overall": {**mean_metrics(all_rows), "frames": len(all_rows)},
        "speed_ms": {"mean": float(ms.mean()), "p50": float(np.median(ms)), "p95": float(np.percentile(ms, 95))},
    }


def format_table(result: dict) -> str:
    head = f"{'sequence':<24}" + "".join(f"{m:>10}" for m in METRICS) + f"{'frames':>8}"
    lines = [head, "-" * len(head)]
    for name, row in [*result["sequences"].items(), ("overall", result["overall"])]:
        lines.append(f"{name:<24}" + "".join(f"{row[m]:>10.4f}" for m in METRICS) + f"{row['frames']:>8d}")
    s = result["speed_ms"]
    lines.append(f"depth+normal net via ONNX Runtime ({', '.join(result['providers'])}), input {result['input'][0]} x {result['input'][1]}, "
                 f"resize included: mean {s['mean']:.1f} ms, p50 {s['p50']:.1f} ms, p95 {s['p95']:.1f} ms per frame")
    return "\n".join(lines)
