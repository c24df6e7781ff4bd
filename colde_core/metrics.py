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


DBE_MAX_PX = 10.0
"""The depth-boundary errors' neighbourhood (iBims-1): distances are counted within 10 pixels."""


EDGE_STEP = 0.10
"""A depth edge: the depth changes by more than this share across a pixel (``depth_edges``)."""


def depth_edges(depth: np.ndarray, valid: np.ndarray | None = None, step: float = EDGE_STEP) -> np.ndarray:
    """(H, W) bool occlusion edges of a depth map: pixels across which (the central difference over
    their two neighbours, along either axis) the depth changes by more than ``step`` (10%), both
    neighbours valid. A fold's crest in front of the wall behind it is such an edge; the smooth wall
    is not (a neighbour's depth differs by about 1% there). Over two pixels, so that a step the
    network predicts at its lower resolution and that is upsampled into a 2-pixel ramp still counts.

    The iBims-1 benchmark finds a prediction's edges by Canny on the depth normalised to [0, 1];
    on a colon, whose depth range is many times a fold's step, that finds no fold edge even on the
    truth, so this rule stands in for both its annotated edges and its detector."""
    d = np.asarray(depth, np.float64)
    valid = (np.isfinite(d) & (d > 0)) if valid is None else valid
    log = np.log(np.where(valid, d, 1.0))
    edges = np.zeros(d.shape, bool)
    jump = np.log1p(step)
    for axis in (0, 1):
        ahead, behind = np.roll(log, -1, axis), np.roll(log, 1, axis)
        ok = valid & np.roll(valid, -1, axis) & np.roll(valid, 1, axis)
        index = [slice(None), slice(None)]
        for end in (0, -1):  # no wrap-around at the image's border
            index[axis] = end
            ok[tuple(index)] = False
        edges |= ok & (np.abs(ahead - behind) > jump)
    return edges


def depth_boundary_errors(pred: np.ndarray, gt: np.ndarray, max_px: float = DBE_MAX_PX) -> dict[str, float]:
    """The iBims-1 depth-boundary errors of one frame, in pixels (lower is better), over the pixels
    with true depth, on the edges of ``depth_edges``: ``dbe_acc``, the mean distance of the predicted
    depth edges near a true edge (within ``max_px``) to the nearest true edge; ``dbe_comp``, the mean
    distance of the true edges to the nearest predicted edge, at most ``max_px``. Both are
    ``max_px`` where no edge is found, NaN where the truth has none. Scale does not matter (the
    edges are relative steps)."""
    import cv2

    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ in shape")
    valid = np.isfinite(gt) & (gt > 0)
    true_edges = depth_edges(gt, valid)
    pred_edges = depth_edges(pred, valid & np.isfinite(pred) & (pred > 0))
    if not true_edges.any():
        return {"dbe_acc": float("nan"), "dbe_comp": float("nan")}
    to_true = cv2.distanceTransform((~true_edges).astype(np.uint8), cv2.DIST_L2, 5)
    to_pred = cv2.distanceTransform((~pred_edges).astype(np.uint8), cv2.DIST_L2, 5)
    near = pred_edges & (to_true < max_px)
    acc = float(to_true[near].mean()) if near.any() else max_px
    comp = float(np.minimum(to_pred[true_edges], max_px).mean()) if pred_edges.any() else max_px
    return {"dbe_acc": acc, "dbe_comp": comp}
