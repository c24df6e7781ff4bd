"""The scope's field of view, found from the video: the black border stays black in every
frame, and burnt-in overlays (text, a clock, a scope graphic) stay the same while the wall moves.

    fov = detect_fov(frames)        # RGB frames spread over the clip (a few dozen)
    fov.mask                        # (H, W) bool, True = image; None when the whole frame is image
    fov.circle                      # (cx, cy, r) of the round view (clipped by the frame or not), or None

Used where camera.json gives no ``mask`` (``colde-reconstruct`` and ``colde-stream`` on a plain
video, ``colde-calibrate --guess``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

BLACK = 20
"""Brightest a border pixel gets in nine frames of ten (0-255)."""
STATIC_STD = 1.5
"""An overlay pixel's brightness varies less than this (std over the frames) while the wall moves."""
MIN_FRAMES = 8


@dataclass
class FieldOfView:
    mask: np.ndarray | None
    circle: tuple[float, float, float] | None
    overlay_fraction: float
    """Share of the frame taken by static overlays inside the view."""

    def to_json(self) -> dict | None:
        """camera.json's ``mask``: the circle when the view is round and has no overlay, else None
        (a PNG mask is written by the caller when it needs one)."""
        return (
            {"circle": [float(c) for c in self.circle]}
            if self.circle is not None and self.overlay_fraction == 0
            else None
        )


def fit_circle(points: np.ndarray) -> tuple[float, float, float] | None:
    """Least-squares circle (Kasa) through boundary points (n, 2)."""
    if len(points) < 10:
        return None
    x, y = points[:, 0].astype(np.float64), points[:, 1].astype(np.float64)
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    b = x * x + y * y
    (a0, a1, a2), *_ = np.linalg.lstsq(A, b, rcond=None)
    cx, cy = a0 / 2, a1 / 2
    r2 = a2 + cx * cx + cy * cy
    return (float(cx), float(cy), float(np.sqrt(r2))) if r2 > 0 else None


def detect_fov(frames: list[np.ndarray]) -> FieldOfView:
    """The field of view of RGB uint8 frames (H, W, 3) of one clip."""
    if not frames:
        raise ValueError("detect_fov needs at least one frame")
    h, w = frames[0].shape[:2]
    grey8 = np.stack([f.max(axis=2) for f in frames])
    k = int(0.9 * (len(frames) - 1))  # the 90th percentile over frames: a compressed video's border rings now and then
    lit = np.partition(grey8, k, axis=0)[k] > BLACK
    grey = grey8.astype(np.float32)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(lit.astype(np.uint8), connectivity=8)
    if n <= 1:
        return FieldOfView(None, None, 0.0)
    view = labels == 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    view = cv2.morphologyEx(view.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8)).astype(bool)
    overlay = np.zeros_like(view)
    if len(frames) >= MIN_FRAMES:
        overlay = view & (grey.std(axis=0) < STATIC_STD) & (grey.mean(axis=0) > 2 * BLACK)
        overlay = cv2.dilate(overlay.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & view
    border = ~view
    if border.mean() < 0.01 and not overlay.any():
        return FieldOfView(None, None, 0.0)
    contours, _ = cv2.findContours(view.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    edge = np.concatenate([c.reshape(-1, 2) for c in contours]) if contours else np.zeros((0, 2), np.int64)
    on_frame = (edge[:, 0] <= 1) | (edge[:, 0] >= w - 2) | (edge[:, 1] <= 1) | (edge[:, 1] >= h - 2)
    circle = fit_circle(edge[~on_frame]) if border.mean() >= 0.01 else None
    for _ in range(2):  # refit on the points near the circle: an overlay touching the edge bends the first fit
        if circle is None:
            break
        near = np.abs(np.hypot(edge[~on_frame, 0] - circle[0], edge[~on_frame, 1] - circle[1]) - circle[2]) < 2.0
        circle = fit_circle(edge[~on_frame][near]) or circle
    if circle is not None:  # round only if the view's own edge lies on the circle
        cx, cy, r = circle
        off = np.abs(np.hypot(edge[~on_frame, 0] - cx, edge[~on_frame, 1] - cy) - r)
        if np.median(off) > 0.02 * r:
            circle = None
    mask = view & ~overlay
    if circle is not None:  # nothing outside the circle (an overlay's edge can touch the view)
        v, u = np.mgrid[0:h, 0:w]
        mask &= (u - circle[0]) ** 2 + (v - circle[1]) ** 2 <= (
            circle[2] - 1.5
        ) ** 2  # a pixel and a half of slack for the fit
    return FieldOfView(mask, circle, float(overlay.mean()))


def field_of_view(seq, frames: int = 40) -> tuple[np.ndarray | None, str, tuple[float, float, float] | None]:
    """The sequence's field-of-view mask, where it came from, and its circle when round: its
    camera.json's, or (a video or image folder whose camera gives none) found from ``frames``
    frames spread over the clip."""
    if seq.mask is not None:
        return seq.mask, "camera.json", None
    if not hasattr(seq, "intrinsics_guessed"):  # a dataset folder: its camera is the whole truth
        return None, "whole frame", None
    picks = np.unique(np.linspace(0, len(seq) - 1, min(frames, len(seq))).round().astype(int))
    fov = detect_fov([seq[int(i)].rgb for i in picks])
    if fov.mask is None:
        return None, "whole frame (no border found)", None
    circle = "" if fov.circle is None else " circle ({:.0f}, {:.0f}) r {:.0f} px".format(*fov.circle)
    overlays = f", overlays {100 * fov.overlay_fraction:.1f}%" if fov.overlay_fraction else ""
    return fov.mask, f"found from the video:{circle}, {100 * fov.mask.mean():.0f}% of the frame{overlays}", fov.circle


def mask_json(mask: np.ndarray, circle: tuple[float, float, float] | None = None) -> dict:
    """camera.json's / a session body's ``mask`` for a found field of view: the circle when the
    mask is just that disc, else the mask as a base64 PNG."""
    import base64

    if circle is not None:
        h, w = mask.shape
        v, u = np.mgrid[0:h, 0:w]
        disc = (u - circle[0]) ** 2 + (v - circle[1]) ** 2 <= (circle[2] - 1.5) ** 2
        if np.array_equal(disc, mask):
            return {"circle": [float(c) for c in circle]}
    ok, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    return {"png": base64.b64encode(png.tobytes()).decode()}


def fill_outside(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``rgb`` with the pixels outside the field of view filled from the view's own colours
    (inpainted at a quarter of the size), so a network trained on full frames does not read the
    black corners as geometry. The pixels inside are untouched."""
    h, w = mask.shape
    f = 4
    small = cv2.resize(rgb, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    hole = cv2.resize((~mask).astype(np.uint8), (small.shape[1], small.shape[0]), interpolation=cv2.INTER_NEAREST)
    hole = cv2.dilate(hole, np.ones((3, 3), np.uint8))  # the rim's dark, blended pixels too
    filled = cv2.inpaint(small, hole, 3, cv2.INPAINT_TELEA)
    up = cv2.resize(filled, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.where(mask[..., None], rgb, up)
