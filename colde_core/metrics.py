"""Depth accuracy as the paper's Table 1 (and monodepth2) measures it."""

from __future__ import annotations

import numpy as np

METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, max_depth: float = 100.0, min_depth: float = 1e-3, median_scaling: bool = True
) -> dict[str, float]:
    """The seven metrics for one frame over pixels with ground truth in (min_depth, max_depth].

    With ``median_scaling`` the prediction is first multiplied by median(gt) / median(pred),
    as self-supervised monocular depth (known only up to scale) is evaluated. The scaled
    prediction is clipped to [min_depth, max_depth]. ``a1..a3`` are delta < 1.25, 1.25^2, 1.25^3.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > min_depth) & (gt <= max_depth) & np.isfinite(pred) & (pred > 0)
    if not valid.any():
        raise ValueError("no pixel has both ground truth and a positive prediction")
    p, g = pred[valid].astype(np.float64), gt[valid].astype(np.float64)
    ratio = float(np.median(g) / np.median(p)) if median_scaling else 1.0
    p = np.clip(p * ratio, min_depth, max_depth)
    thresh = np.maximum(g / p, p / g)
    return {
        "abs_rel": float(np.mean(np.abs(g - p) / g)),
        "sq_rel": float(np.mean((g - p) ** 2 / g)),
        "rmse": float(np.sqrt(np.mean((g - p) ** 2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(g) - np.log(p)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
        "scale": ratio,
    }


def mean_metrics(rows: list[dict[str, float]]) -> dict[str, float]:
    """Per-frame metrics averaged over frames (monodepth2's convention)."""
    return {k: float(np.mean([r[k] for r in rows])) for k in (*METRICS, "scale")}
