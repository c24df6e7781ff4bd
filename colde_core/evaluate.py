"""Depth evaluation of a model folder on sequences with ground truth (paper Table 1)."""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from colde_core.inference import ModelFolder
from colde_core.metrics import METRICS, depth_boundary_errors, depth_metrics, mean_metrics
from colde_core.readers import DatasetError, open_sequence


def normal_errors_deg(pred: np.ndarray, gt: np.ndarray, depth_mm: np.ndarray, max_depth: float) -> np.ndarray:
    """Angles (degrees) between predicted and true unit normals where the truth is known.

    Sign-agnostic (0-90 degrees): the self-supervised normal losses (Eq. 5-7, with |N . V|)
    fix a normal's line, not which way along it it points."""
    ok = (depth_mm > 0) & (depth_mm <= max_depth) & (np.linalg.norm(gt, axis=-1) > 0.5)
    cos = np.clip(np.abs(np.sum(pred[ok] * gt[ok], axis=-1)), 0.0, 1.0)
    return np.degrees(np.arccos(cos))


def evaluate_depth(
    model: ModelFolder, paths: list[str], max_depth: float = 100.0, every: int = 1, progress: bool = True
) -> dict:
    """Per-sequence and overall metrics (per-frame median scaling) and inference speed."""
    per_sequence, all_rows, times, all_angles = {}, [], [], []
    for path in paths:
        seq = open_sequence(path)
        if not seq.has_depth:
            raise DatasetError(f"{path}: has no ground-truth depth to evaluate against")
        rows, angles = [], []
        for i in tqdm(range(0, len(seq), every), desc=f"eval {seq.name}", unit="frame", disable=not progress):
            frame = seq[i]
            t0 = time.perf_counter()
            pred, normals = model.predict(frame.rgb)
            times.append(time.perf_counter() - t0)
            if frame.normals is not None:
                angles.append(normal_errors_deg(normals, frame.normals, frame.depth_mm, max_depth))
            try:
                row = depth_metrics(pred, frame.depth_mm, max_depth=max_depth)
            except ValueError:
                continue  # a frame without any ground truth in range
            rows.append({**row, **depth_boundary_errors(pred, frame.depth_mm)})
        if not rows:
            raise DatasetError(f"{path}: no frame has ground-truth depth within {max_depth} mm")
        per_sequence[seq.name] = {**mean_metrics(rows), **boundary_means(rows), "frames": len(rows)}
        if angles:
            a = np.concatenate(angles)
            per_sequence[seq.name]["normal_median_deg"] = float(np.median(a))
            all_angles.append(a)
        all_rows.extend(rows)
    ms = 1000 * np.array(times[1:] if len(times) > 1 else times)
    return {
        "model": str(model.path),
        "input": [model.height, model.width],
        "providers": model.providers,
        "max_depth": max_depth,
        "median_scaling": "per frame",
        "sequences": per_sequence,
        "overall": {
            **mean_metrics(all_rows),
            **boundary_means(all_rows),
            "frames": len(all_rows),
            **({"normal_median_deg": float(np.median(np.concatenate(all_angles)))} if all_angles else {}),
        },
        "speed_ms": {"mean": float(ms.mean()), "p50": float(np.median(ms)), "p95": float(np.percentile(ms, 95))},
    }


GATE_ABS_REL = 0.005
GATE_NORMAL_DEG = 1.0
"""A precision (int8, bf16) is offered by default only within these of fp32 (overall metrics)."""


def precision_gate(fp32: dict, other: dict) -> dict:
    """Compare ``evaluate_depth(...)["overall"]`` of a precision against fp32's: the differences
    and whether they are within ``GATE_ABS_REL`` and ``GATE_NORMAL_DEG``."""
    d_abs = other["abs_rel"] - fp32["abs_rel"]
    d_n = other.get("normal_median_deg", 0.0) - fp32.get("normal_median_deg", 0.0)
    return {
        "diff_abs_rel": d_abs,
        "diff_normal_deg": d_n,
        "pass": abs(d_abs) <= GATE_ABS_REL and abs(d_n) <= GATE_NORMAL_DEG,
    }


def boundary_means(rows: list[dict]) -> dict[str, float]:
    """The depth-boundary errors averaged over the frames that have a true depth edge."""
    out = {}
    for key in ("dbe_acc", "dbe_comp"):
        values = [r[key] for r in rows if key in r and np.isfinite(r[key])]
        out[key] = float(np.mean(values)) if values else float("nan")
    return out


def format_table(result: dict) -> str:
    head = f"{'sequence':<24}" + "".join(f"{m:>10}" for m in METRICS) + f"{'normal°':>9}{'DBE acc':>9}{'comp':>7}"
    head += f"{'frames':>8}"
    lines = [head, "-" * len(head)]
    for name, row in [*result["sequences"].items(), ("overall", result["overall"])]:
        normal = f"{row['normal_median_deg']:>9.2f}" if "normal_median_deg" in row else f"{'-':>9}"
        dbe = f"{row.get('dbe_acc', float('nan')):>9.2f}{row.get('dbe_comp', float('nan')):>7.2f}"
        lines.append(
            f"{name:<24}" + "".join(f"{row[m]:>10.4f}" for m in METRICS) + normal + dbe + f"{row['frames']:>8d}"
        )
    s = result["speed_ms"]
    lines.append(
        f"depth+normal net on {', '.join(result['providers'])}, input {result['input'][0]} x {result['input'][1]}, "
        f"resize included: mean {s['mean']:.1f} ms, p50 {s['p50']:.1f} ms, p95 {s['p95']:.1f} ms per frame"
    )
    return "\n".join(lines)
