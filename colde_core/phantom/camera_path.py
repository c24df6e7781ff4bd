"""A colonoscope withdrawal: the tip is pulled back along the lumen while it looks ahead,
wobbles in the cross-section, rolls, and now and then deflects toward the wall."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from colde_core.geometry import axis_angle_to_matrix, make_pose
from colde_core.phantom.colon import Colon
from colde_core.phantom.noise import smooth_1d


@dataclass
class PathConfig:
    """How the camera moves."""

    speed_mm_s: float = 8.0
    """Mean withdrawal speed (real withdrawals average 3 to 10 mm/s)."""
    speed_variation: float = 0.6
    """Relative variation of the speed; above 1 the scope sometimes pauses or pushes in."""
    wobble: float = 0.3
    """Largest offset of the tip from the centreline, as a fraction of the local smallest radius."""
    look_deg: float = 40.0
    """Largest deflection of the view away from the lumen axis, toward the wall."""
    roll_deg_s: float = 12.0
    """Typical rate of roll of the scope about its axis."""
    ahead_mm: float = 110.0
    """Colon kept ahead of the first camera position (the view reaches that far)."""
    behind_mm: float = 40.0
    """Colon kept behind the last camera position."""
    reversals: int = 0
    """Times the scope is pushed back in over ``reversal_mm`` of wall already seen, then withdrawn again."""
    reversal_mm: float = 30.0


@dataclass
class CameraPath:
    """The camera's pose as a smooth function of time."""

    colon: Colon
    times: np.ndarray
    """Fine time grid (s) the path is tabulated on."""
    s_mm: np.ndarray
    """Arc length of the tip on the centreline at each time."""
    offset: np.ndarray
    """(T, 2) offset from the centreline in (N, B), as a fraction of the local smallest radius."""
    look: np.ndarray
    """(T, 2) deflection (angle rad, direction rad) of the view."""
    roll: np.ndarray
    """(T,) roll about the view axis, rad."""

    def pose(self, t: float) -> np.ndarray:
        """``T_world_cam`` at time ``t`` (s)."""
        s = float(np.interp(t, self.times, self.s_mm))
        ox, oy = (float(np.interp(t, self.times, self.offset[:, k])) for k in range(2))
        alpha, beta = (float(np.interp(t, self.times, self.look[:, k])) for k in range(2))
        roll = float(np.interp(t, self.times, self.roll))
        c = self.colon
        x = s / c.ring_spacing_mm
        i0 = int(np.clip(np.floor(x), 0, c.rings - 2))
        w = x - i0
        centre = (1 - w) * c.centreline[i0] + w * c.centreline[i0 + 1]
        F = (1 - w) * c.frames[i0] + w * c.frames[i0 + 1]
        T, N, B = (F[:, k] / np.linalg.norm(F[:, k]) for k in range(3))
        radius = float(c.min_radius(np.array(s)))
        position = centre + radius * (ox * N + oy * B)
        # Look ahead (toward the deep end, +T), deflected toward the wall by alpha.
        forward = np.cos(alpha) * T + np.sin(alpha) * (np.cos(beta) * N + np.sin(beta) * B)
        forward /= np.linalg.norm(forward)
        down = N - np.dot(N, forward) * forward
        down /= np.linalg.norm(down)
        down = axis_angle_to_matrix(forward * roll) @ down
        right = np.cross(down, forward)
        R_world_cam = np.stack([right, down, forward], axis=1)  # x right, y down, z forward
        return make_pose(R_world_cam, position)


def travel_mm(cfg: PathConfig, duration_s: float) -> float:
    """Upper bound of the arc length a withdrawal of this duration covers."""
    return cfg.speed_mm_s * (1.0 + cfg.speed_variation) * duration_s


def build_path(cfg: PathConfig, colon: Colon, duration_s: float, seed: int) -> CameraPath:
    rng = np.random.default_rng([seed, 4])
    dt = 0.01
    times = np.arange(0.0, duration_s + 2 * dt, dt)
    speed = cfg.speed_mm_s * (1.0 + cfg.speed_variation * smooth_1d(rng, times, (2.0, 12.0)))
    if cfg.reversals > 0:  # its own stream: a path without reversals is unchanged
        extra = np.random.default_rng([seed, 10])
        back_s = cfg.reversal_mm / cfg.speed_mm_s
        for k in range(cfg.reversals):
            start = duration_s * (k + extra.uniform(0.25, 0.6)) / cfg.reversals
            inside = (times >= start) & (times < start + back_s)
            speed[inside] = -cfg.speed_mm_s
    s0 = colon.length_mm - cfg.ahead_mm
    s = s0 - np.concatenate([[0.0], np.cumsum(speed[:-1] * dt)])
    s = np.clip(s, cfg.behind_mm, s0)
    # Wobble in the cross-section, bounded to a disc.
    ox = smooth_1d(rng, times, (1.5, 6.0))
    oy = smooth_1d(rng, times, (1.5, 6.0))
    r = np.hypot(ox, oy)
    scale = cfg.wobble / np.maximum(1.0, r)
    offset = np.stack([ox, oy], axis=1) * scale[:, None]
    # Deflection: mostly small, sometimes a deliberate look at the wall.
    a = 0.5 + 0.5 * smooth_1d(rng, times, (3.0, 10.0))
    alpha = np.radians(cfg.look_deg) * a**2
    beta = np.pi * smooth_1d(rng, times, (6.0, 20.0), n_terms=2) * 2.0
    look = np.stack([alpha, beta], axis=1)
    roll = np.radians(cfg.roll_deg_s) * 3.0 * smooth_1d(rng, times, (4.0, 15.0))
    return CameraPath(colon, times, s, offset, look, roll)
