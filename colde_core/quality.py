"""Frames that carry no geometry, said to be so: a cheap check before the network runs.

    verdict = check_frame(rgb, mask, cfg)       # rgb (H, W, 3) uint8, mask (H, W) bool or None
    verdict.ok, verdict.reason, verdict.measures

What it looks at, inside the field of view, on a frame shrunk to about 160 pixels across:

- too dark (under-exposed, the light off or pointing into the lumen's void): mean brightness;
- blown out (a specular flood, the auto-gain swinging up): share of saturated pixels;
- red-out (the tip against the wall): nearly every pixel saturated red with no texture;
- blur (motion, out of focus, water on the lens): how much of the image's edge energy is fine
  detail, the Laplacian's mean magnitude over the gradient's;
- covered (bubbles, an instrument, water jet): the usable share of the field of view, less the
  washed-white (water, bubbles: bright, colourless, flat) and red-out pixels.

Frames that fail are kept out of tracking and fusion and answered ``skipped`` with the reason;
tracking picks up again from the next good frame. In a frame that passes, the washed-white and
red-out pixels are left out of tracking and fusion (``Verdict.unusable``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class QualityConfig:
    enabled: bool = True
    min_brightness: float = 0.06
    """Mean brightness (0..1) inside the view below this: too dark."""
    max_saturated: float = 0.45
    """Share of the view's pixels at full scale (any channel >= 250) above this: blown out."""
    max_red: float = 0.85
    """Share of the view's pixels that are saturated red without texture above this: red-out."""
    min_sharpness: float = 0.0
    """Laplacian over gradient magnitude below this: blurred (0: not checked; the phantom's
    threshold is measured in docs/reconstruction.md before it is turned on)."""
    min_usable: float = 0.25
    """Share of the view neither too dark, blown out, red nor washed white below this: covered."""
    max_washed: float = 0.05
    """Share of the view washed white and flat (water, bubbles) above this: under water, skipped (1: not checked;
    below it the washed pixels alone are left out, ``mask_pixels``). History: 2026-12-21-settings-history.md."""
    mask_pixels: bool = True
    """In a frame that passes, leave out the pixels that show no wall: washed white (water,
    bubbles) and red-out; highlights stay (the network reads depth through them)."""


@dataclass
class Verdict:
    ok: bool
    reason: str = ""
    measures: dict[str, float] = field(default_factory=dict)
    unusable: np.ndarray | None = None
    """(H, W) bool of the pixels to leave out of a frame that passes (``mask_pixels``), or None."""


def measure(rgb: np.ndarray, mask: np.ndarray | None = None) -> dict[str, float]:
    """The check's numbers for one frame (see the module's text)."""
    return _measure(rgb, mask)[0]


def _measure(rgb: np.ndarray, mask: np.ndarray | None) -> tuple[dict[str, float], np.ndarray | None]:
    h, w = rgb.shape[:2]
    f = max(1, int(round(w / 160)))
    small = np.ascontiguousarray(rgb[::f, ::f]).astype(np.float32) / 255
    view = np.ones(small.shape[:2], bool) if mask is None else np.ascontiguousarray(mask[::f, ::f]).astype(bool)
    if view.sum() < 16:
        return {"brightness": 0.0, "saturated": 0.0, "red": 0.0, "washed": 0.0, "sharpness": 0.0, "usable": 0.0}, None
    # per channel, not reductions over the last axis of 3 (numpy's were most of the check's time)
    r, g, b = cv2.split(small)
    grey = (r + g + b) / np.float32(3)  # small.mean(axis=2), bit for bit
    high, low = np.maximum(np.maximum(r, g), b), np.minimum(np.minimum(r, g), b)
    saturated = high >= 250 / 255
    dark = grey < 0.04
    lap = np.abs(cv2.Laplacian(grey, cv2.CV_32F, ksize=3))
    smooth = lap < 0.01
    red = (r > 0.5) & (g < 0.35 * r) & (b < 0.35 * r) & smooth
    washed = (grey > 0.75) & (high - low < 0.12) & smooth  # water, bubbles: white, flat
    gx, gy = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3), cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    inner = cv2.erode(view.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)  # not the view's edge
    grad = np.hypot(gx, gy)[inner]
    sharp = float(lap[inner].mean() / max(grad.mean(), 1e-6)) if inner.any() else 0.0
    out = {
        "brightness": float(grey[view].mean()),
        "saturated": float(saturated[view].mean()),
        "red": float(red[view].mean()),
        "washed": float(washed[view].mean()),
        "sharpness": sharp,
        "usable": float((~(dark | saturated | red | washed))[view].mean()),
    }
    bad = (red | washed) & view
    if bad.any():  # grown by a small pixel, back at the frame's size
        bad = cv2.dilate(bad.astype(np.uint8), np.ones((3, 3), np.uint8))
        bad = cv2.resize(bad, (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    return out, (bad if bad.any() else None)


def check_frame(rgb: np.ndarray, mask: np.ndarray | None, cfg: QualityConfig) -> Verdict:
    """Whether the frame can be used for tracking and fusion, and if not, why."""
    if not cfg.enabled:
        return Verdict(True)
    m, bad = _measure(rgb, mask)
    if m["brightness"] < cfg.min_brightness:
        return Verdict(False, f"too dark (mean brightness {m['brightness']:.3f} < {cfg.min_brightness})", m)
    if m["red"] > cfg.max_red:
        return Verdict(
            False,
            f"red-out: the tip is against the wall ({100 * m['red']:.0f}% of the view saturated red, no texture)",
            m,
        )
    if m["saturated"] > cfg.max_saturated:
        return Verdict(
            False, f"blown out ({100 * m['saturated']:.0f}% of the view saturated > {100 * cfg.max_saturated:.0f}%)", m
        )
    if m["usable"] < cfg.min_usable:
        return Verdict(False, f"covered: {100 * m['usable']:.0f}% of the view usable < {100 * cfg.min_usable:.0f}%", m)
    if m["washed"] > cfg.max_washed:
        return Verdict(
            False, f"under water: {100 * m['washed']:.0f}% of the view washed white > {100 * cfg.max_washed:.0f}%", m
        )
    if cfg.min_sharpness > 0 and m["sharpness"] < cfg.min_sharpness:
        return Verdict(False, f"blurred (sharpness {m['sharpness']:.3f} < {cfg.min_sharpness})", m)
    return Verdict(True, "", m, bad if cfg.mask_pixels else None)
