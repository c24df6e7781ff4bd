"""Mucosa appearance in the wall's (s, theta) parameter space.

The texture is an image whose rows run along the colon and whose columns run round it
(periodic), with about isotropic pixels: mottled pink mucosa, branching blood vessels, and a
wetness map that modulates specular highlights.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from colde_core.phantom.noise import periodic_noise_2d


@dataclass
class TextureConfig:
    """What the mucosa looks like."""

    columns: int = 1024
    """Texture pixels around the colon."""
    base_rgb: tuple[float, float, float] = (0.80, 0.27, 0.20)
    """Mean linear albedo of the mucosa."""
    mottling: float = 0.10
    """Relative strength of the fine mottled colour variation."""
    vessel_count_per_100mm: float = 40.0
    """Blood vessels started per 100 mm of colon."""
    vessel_contrast: float = 0.45
    """How much darker the vessels are (0 = invisible, 1 = black)."""
    mottle_scale_mm: float = 0.6
    """Size of the fine mottling."""
    wet_scale_mm: float = 1.5
    """Size of the wet patches that carry the specular highlights."""
    mucus: float = 0.0
    """Share of the wall under pale, glistening mucus (0 = none)."""


@dataclass
class Texture:
    albedo: np.ndarray
    """(rows, columns, 3) float32 linear RGB albedo."""
    wetness: np.ndarray
    """(rows, columns) float32 in [0, 1]: how strongly each spot reflects specularly."""
    px_per_mm_s: float
    """Texture rows per mm of arc length."""

    def lookup_maps(self, s_mm: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """float32 remap coordinates (x = around, y = along) for parameter arrays."""
        cols = self.albedo.shape[1]
        x = (theta * (cols / (2 * np.pi))).astype(np.float32)
        y = (s_mm * self.px_per_mm_s).astype(np.float32)
        return x, y


def build_texture(cfg: TextureConfig, length_mm: float, mean_radius_mm: float, seed: int) -> Texture:
    rng = np.random.default_rng([seed, 3])
    px_per_mm = cfg.columns / (2 * np.pi * mean_radius_mm)
    rows = int(np.ceil(length_mm * px_per_mm)) + 2
    shape = (rows, cfg.columns)
    mm = px_per_mm
    # Mottling at two scales, and a slow change of hue along the colon.
    fine = periodic_noise_2d(rng, shape, cfg.mottle_scale_mm * mm)
    coarse = periodic_noise_2d(rng, shape, 4.0 * mm)
    hue = periodic_noise_2d(rng, shape, 30.0 * mm)
    base = np.array(cfg.base_rgb, dtype=np.float64)
    albedo = base[None, None, :] * (1.0 + cfg.mottling * (0.6 * fine + 0.4 * coarse))[..., None]
    albedo[..., 1] *= 1.0 + 0.08 * hue
    albedo[..., 2] *= 1.0 + 0.10 * hue
    # Vessels: darker red branching curves (drawn as a mask, then tinted).
    vessels = np.zeros(shape, dtype=np.uint8)
    n_vessels = int(cfg.vessel_count_per_100mm * length_mm / 100.0)
    for _ in range(n_vessels):
        _draw_vessel(rng, vessels, mm, depth=0)
    vessels = cv2.GaussianBlur(vessels.astype(np.float32) / 255.0, (0, 0), 0.6)
    tint = np.array([1.0 - 0.8 * cfg.vessel_contrast, 1.0 - cfg.vessel_contrast, 1.0 - 0.9 * cfg.vessel_contrast])
    albedo = albedo * (1.0 - vessels[..., None] * (1.0 - tint[None, None, :]))
    wet = periodic_noise_2d(rng, shape, cfg.wet_scale_mm * mm)
    wetness = np.clip(0.5 + 0.5 * wet, 0.0, 1.0) ** 4
    if cfg.mucus > 0:  # its own stream, drawn last: a texture without mucus is unchanged
        blobs = periodic_noise_2d(np.random.default_rng([seed, 8]), shape, 6.0 * mm)
        cover = np.clip((blobs - np.quantile(blobs, 1.0 - cfg.mucus)) * 3.0, 0.0, 1.0)[..., None]
        albedo = albedo * (1.0 - 0.6 * cover) + 0.6 * cover * np.array([0.85, 0.75, 0.55])
        wetness = np.maximum(wetness, cover[..., 0])
    return Texture(np.clip(albedo, 0.0, 1.0).astype(np.float32), wetness.astype(np.float32), px_per_mm)


def _draw_vessel(
    rng: np.random.Generator, canvas: np.ndarray, px_per_mm: float, depth: int, start=None, heading=None
) -> None:
    rows, cols = canvas.shape
    y, x = start if start is not None else (rng.uniform(0, rows), rng.uniform(0, cols))
    a = heading if heading is not None else rng.uniform(0, 2 * np.pi)
    length_mm = rng.uniform(8.0, 40.0) / (1 + depth)
    width = max(1, int(round(rng.uniform(0.15, 0.45) * px_per_mm / (1 + depth))))
    strength = rng.uniform(0.5, 1.0) / (1 + 0.5 * depth)
    step = 0.7 * px_per_mm
    pts = [(x, y)]
    for _ in range(int(length_mm / 0.7)):
        a += rng.normal(0.0, 0.35)
        x += step * np.cos(a)
        y += step * np.sin(a)
        pts.append((x, y))
        if depth < 2 and rng.random() < 0.04:
            _draw_vessel(rng, canvas, px_per_mm, depth + 1, (y, x), a + rng.choice([-1, 1]) * rng.uniform(0.4, 1.2))
    poly = np.array(pts)
    for shift in (-cols, 0, cols):  # periodic around the colon
        shifted = np.round((poly + [shift, 0]) * 4).astype(np.int32)
        cv2.polylines(canvas, [shifted], False, int(255 * strength), thickness=width, lineType=cv2.LINE_AA, shift=2)
