"""Seeded smooth random functions used by the phantom (all deterministic for a seed)."""

from __future__ import annotations

import numpy as np


def smooth_1d(
    rng: np.random.Generator, x: np.ndarray, wavelengths: tuple[float, float], n_terms: int = 4
) -> np.ndarray:
    """A smooth function of ``x`` in [-1, 1]: a sum of sinusoids with wavelengths in the given range."""
    lo, hi = wavelengths
    out = np.zeros_like(x, dtype=np.float64)
    total = 0.0
    for _ in range(n_terms):
        wl = rng.uniform(lo, hi)
        amp = rng.uniform(0.5, 1.0)
        out += amp * np.sin(2 * np.pi * x / wl + rng.uniform(0, 2 * np.pi))
        total += amp
    return out / total


def periodic_noise_2d(rng: np.random.Generator, shape: tuple[int, int], scale_px: float) -> np.ndarray:
    """Band-limited noise (H, W), periodic in both axes, zero mean and unit std; features ~scale_px."""
    h, w = shape
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f0 = 1.0 / max(scale_px, 1.0)
    spectrum = np.fft.rfft2(white) * np.exp(-0.5 * (f / f0) ** 2)
    out = np.fft.irfft2(spectrum, s=shape)
    out -= out.mean()
    std = out.std()
    return out / std if std > 0 else out
