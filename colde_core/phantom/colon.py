"""Colon geometry: a generalized cylinder along a smoothly curving centreline.

The wall is a (s, theta) grid: ``s`` is arc length along the centreline (mm), ``theta`` the
angle around it. The radius carries slow changes, three lobes from the teniae coli,
semilunar haustral folds deep enough to hide the wall behind them, and a little
irregularity. Triangle normals point into the lumen.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from colde_core.phantom.noise import smooth_1d


@dataclass
class ColonConfig:
    """Shape of the phantom colon."""

    length_mm: float = 400.0
    """Centreline length; extended automatically when the camera path needs more."""
    diameter_mm: tuple[float, float] = (40.0, 60.0)
    """Range the seed draws the mean lumen diameter from."""
    radius_variation: float = 0.12
    """Relative amplitude of slow radius changes along the colon."""
    lobe_amplitude: float = 0.07
    """Relative depth of the three-lobed cross-section pulled in by the teniae."""
    fold_spacing_mm: tuple[float, float] = (16.0, 28.0)
    """Range of distances between consecutive haustral folds."""
    fold_height: tuple[float, float] = (0.28, 0.42)
    """Range of fold heights, as a fraction of the local radius."""
    fold_width_mm: float = 2.2
    """Gaussian half-width of a fold's profile along the colon."""
    irregularity: float = 0.025
    """Relative amplitude of small random bumps of the wall."""
    bend_radius_mm: float = 90.0
    """Smallest radius of curvature of the centreline, roughly."""
    fold_lean: float = 0.0
    """How far fold crests lean along the colon (each fold toward either end), as a share of
    the local radius times the fold's height; above about 0.3 the folds overhang a pocket."""
    fold_extent: tuple[float, float] = (1.0, 1.0)
    """Range of the share of the circumference each fold spans (1 = all the way round)."""
    ovality: float = 0.0
    """Relative amplitude of an oval cross-section (its long axis turns slowly)."""
    collapse: float = 0.0
    """Share of the radius lost on one flattened side (a partly collapsed lumen)."""
    fold_profile: str = "gaussian"
    """A fold's cross-section along the colon: ``gaussian`` (a rounded ridge), ``skewed`` (a steep side and a long
    gentle one, toward either end), ``plateau`` (flat-topped, steep-sided: a thick fold), or ``mixed`` (each fold one
    of those two). History: 2026-12-21-settings-history.md."""
    diverticula_per_100mm: float = 0.0
    """Side pockets (5-15 mm across) per 100 mm of colon."""
    ring_spacing_mm: float = 0.4
    """Mesh resolution along the colon."""
    segments_around: int = 192
    """Mesh resolution around the colon."""


@dataclass
class Colon:
    """The phantom's wall mesh and the parameterisation it was built from."""

    vertices: np.ndarray
    """(R * S, 3) float64 world positions, mm; vertex ``i * S + j`` is ring i, segment j."""
    triangles: np.ndarray
    """(2 * R * S, 3) int32; face ``2 * (i * S + j) + k`` lies in quad (i, j)."""
    vertex_normals: np.ndarray
    """(R * S, 3) unit normals pointing into the lumen."""
    centreline: np.ndarray
    """(R, 3) centreline points, one per ring."""
    frames: np.ndarray
    """(R, 3, 3) columns T, N, B: tangent and the rotation-minimising normal plane per ring."""
    ring_spacing_mm: float
    segments_around: int
    mean_radius_mm: float
    _corner_normals: np.ndarray | None = field(default=None, repr=False)

    @property
    def rings(self) -> int:
        return self.centreline.shape[0]

    @property
    def length_mm(self) -> float:
        return (self.rings - 1) * self.ring_spacing_mm

    def face_parameters(self, face_ids: np.ndarray, bary_uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s_mm, theta) of points given by face ids and barycentric (u, v), Embree's convention
        ``p = (1 - u - v) a + u b + v c``."""
        S = self.segments_around
        quad, k = np.divmod(face_ids, 2)
        i, j = np.divmod(quad, S)
        u, v = bary_uv[..., 0], bary_uv[..., 1]
        # face k=0 is (i,j),(i+1,j),(i,j+1); face k=1 is (i+1,j),(i+1,j+1),(i,j+1)
        ring = np.where(k == 0, i + u, i + 1 - v)
        seg = np.where(k == 0, j + v, j + u + v)
        return ring * self.ring_spacing_mm, seg * (2 * np.pi / S)

    def interpolate_normals(self, face_ids: np.ndarray, bary_uv: np.ndarray) -> np.ndarray:
        """Smooth unit normals (N, 3) float32 at points on faces (barycentric interpolation of vertex normals)."""
        if self._corner_normals is None:
            self._corner_normals = self.vertex_normals[self.triangles].astype(np.float32)  # (F, 3 corners, 3)
        corners = self._corner_normals[face_ids]
        u, v = bary_uv[..., 0:1], bary_uv[..., 1:2]
        n = corners[:, 0] + u * (corners[:, 1] - corners[:, 0]) + v * (corners[:, 2] - corners[:, 0])
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def min_radius(self, s_mm: np.ndarray) -> np.ndarray:
        """Smallest wall distance from the centreline at arc lengths ``s_mm`` (nearest ring)."""
        i = np.clip(np.round(np.asarray(s_mm) / self.ring_spacing_mm).astype(int), 0, self.rings - 1)
        S = self.segments_around
        ring_pts = self.vertices.reshape(self.rings, S, 3)[i]
        return np.linalg.norm(ring_pts - self.centreline[i][..., None, :], axis=-1).min(axis=-1)


def _centreline(rng: np.random.Generator, s: np.ndarray, bend_radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (R, 3) and parallel-transport frames (R, 3, 3) of a smooth random space curve."""
    ds = s[1] - s[0]
    # Curvature components in the normal plane: smooth, bounded by 1 / bend_radius.
    k1 = smooth_1d(rng, s, (120.0, 400.0)) / bend_radius_mm
    k2 = smooth_1d(rng, s, (120.0, 400.0)) / bend_radius_mm
    T = np.array([0.0, 0.0, 1.0])
    N = np.array([1.0, 0.0, 0.0])
    points = np.zeros((len(s), 3))
    frames = np.zeros((len(s), 3, 3))
    for i in range(len(s)):
        B = np.cross(T, N)
        frames[i] = np.stack([T, N, B], axis=1)
        if i + 1 < len(s):
            points[i + 1] = points[i] + T * ds
            # Rotate T toward N and B by the curvature (rotation-minimising frame: N, B only follow T).
            dT = (k1[i] * N + k2[i] * B) * ds
            T_new = T + dT
            T_new /= np.linalg.norm(T_new)
            N = N - np.dot(N, T_new) * T_new
            N /= np.linalg.norm(N)
            T = T_new
    return points, frames


def _radius(
    rng: np.random.Generator,
    cfg: ColonConfig,
    s: np.ndarray,
    theta: np.ndarray,
    mean_radius: float,
    extra: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Wall distance from the centreline (R, S), and each wall point's shift along it (R, S), mm.

    ``extra`` draws what the classic phantom did not have (partial and leaning folds, an oval
    or collapsed lumen, diverticula), so classic colons keep their shape for a seed."""
    S_, TH = np.meshgrid(s, theta, indexing="ij")
    base = mean_radius * (1.0 + cfg.radius_variation * smooth_1d(rng, s, (80.0, 250.0)))[:, None]
    # Three teniae: lobes between them; their angular position drifts slowly.
    tenia_phase = (0.6 * smooth_1d(rng, s, (150.0, 400.0)))[:, None]
    lobe_shape = np.cos(3.0 * (TH - tenia_phase))  # +1 between teniae (lobe centres), -1 on a tenia
    lobes = 1.0 + cfg.lobe_amplitude * lobe_shape
    # Haustral folds: semilunar ridges, tallest between the teniae, shallow where one runs.
    folds = np.zeros_like(S_)
    lean = np.zeros_like(S_)
    pos = rng.uniform(0.0, cfg.fold_spacing_mm[1])
    while pos < s[-1] + cfg.fold_spacing_mm[1]:
        height = rng.uniform(*cfg.fold_height)
        width = cfg.fold_width_mm * rng.uniform(0.8, 1.3)
        # Each fold undulates a little along the colon as it goes round.
        wobble = 2.0 * np.sin(TH + rng.uniform(0, 2 * np.pi))[0]
        profile = fold_section(S_ - pos - wobble[None, :], width, cfg.fold_profile, extra)
        around = np.clip(0.55 + 0.45 * lobe_shape, 0.0, 1.0) ** 0.7
        if cfg.fold_extent != (1.0, 1.0):  # an incomplete, asymmetric fold: a smooth arc of the circumference
            share, centre = extra.uniform(*cfg.fold_extent), extra.uniform(0, 2 * np.pi)
            off = np.abs(np.angle(np.exp(1j * (TH - centre)))) / np.pi  # 0 at the arc's centre, 1 opposite
            around = around * np.clip((share - off) / 0.15 + 0.5, 0.0, 1.0) if share < 1.0 else around
        fold = height * profile * around
        if cfg.fold_lean > 0:
            lean = np.where(fold > folds, cfg.fold_lean * extra.choice([-1.0, 1.0]) * fold * mean_radius, lean)
        folds = np.maximum(folds, fold)
        pos += rng.uniform(*cfg.fold_spacing_mm)
    # Small irregular bumps: a few random low-order modes in (s, theta).
    bumps = np.zeros_like(S_)
    for _ in range(8):
        m = rng.integers(1, 7)
        wl = rng.uniform(15.0, 60.0)
        bumps += np.sin(m * TH + rng.uniform(0, 2 * np.pi)) * np.sin(2 * np.pi * S_ / wl + rng.uniform(0, 2 * np.pi))
    bumps *= cfg.irregularity / 8.0 * 2.0
    r = base * lobes * (1.0 - folds) * (1.0 + bumps)
    if cfg.ovality > 0:
        phase = np.pi * smooth_1d(extra, s, (150.0, 400.0))[:, None]
        r = r * (1.0 + cfg.ovality * np.cos(2.0 * (TH - phase)))
    if cfg.collapse > 0:
        side = extra.uniform(0, 2 * np.pi) + 0.5 * smooth_1d(extra, s, (150.0, 400.0))[:, None]
        r = r * (1.0 - cfg.collapse * np.clip(np.cos(TH - side), 0.0, 1.0) ** 2)
    for _ in range(
        int(extra.poisson(cfg.diverticula_per_100mm * s[-1] / 100.0)) if cfg.diverticula_per_100mm > 0 else 0
    ):
        size = extra.uniform(5.0, 15.0)
        s0, th0 = extra.uniform(s[0], s[-1]), extra.uniform(0, 2 * np.pi)
        arc = np.angle(np.exp(1j * (TH - th0))) * mean_radius
        pocket = np.exp(-0.5 * (((S_ - s0) ** 2 + arc**2) / (size / 3.0) ** 2) ** 2)  # flat-bottomed, steep-sided
        r = r + 0.8 * size * pocket
    return r, lean


FOLD_PROFILES = ("gaussian", "skewed", "plateau", "mixed")


def fold_section(x: np.ndarray, width: float, kind: str, extra: np.random.Generator) -> np.ndarray:
    """A fold's height along the colon (1 at its crest) at offsets ``x`` (mm) from the crest."""
    if kind not in FOLD_PROFILES:
        raise ValueError(f"unknown fold_profile {kind!r}; choose from {', '.join(FOLD_PROFILES)}")
    if kind == "gaussian":  # draws nothing, so the classic colons keep their shape
        return np.exp(-0.5 * (x / width) ** 2)
    if kind == "mixed":
        kind = str(extra.choice(["skewed", "plateau"]))
    if kind == "skewed":
        steep = extra.choice([-1.0, 1.0])  # which side of the crest falls steeply
        w = np.where(x * steep > 0, 0.45 * width, 1.8 * width)
        return np.exp(-0.5 * (x / w) ** 2)
    return np.exp(-0.5 * (x / (1.4 * width)) ** 4)  # plateau


def build_colon(cfg: ColonConfig, seed: int, min_length_mm: float = 0.0) -> Colon:
    """The colon for a seed; each component draws from its own stream so shapes are stable."""
    length = max(cfg.length_mm, min_length_mm)
    rings = int(np.ceil(length / cfg.ring_spacing_mm)) + 1
    s = np.arange(rings) * cfg.ring_spacing_mm
    theta = np.arange(cfg.segments_around) * (2 * np.pi / cfg.segments_around)
    mean_radius = np.random.default_rng([seed, 0]).uniform(*cfg.diameter_mm) / 2.0
    centre, frames = _centreline(np.random.default_rng([seed, 1]), s, cfg.bend_radius_mm)
    r, lean = _radius(np.random.default_rng([seed, 2]), cfg, s, theta, mean_radius, np.random.default_rng([seed, 9]))
    T, N, B = frames[:, :, 0], frames[:, :, 1], frames[:, :, 2]
    radial = np.cos(theta)[None, :, None] * N[:, None, :] + np.sin(theta)[None, :, None] * B[:, None, :]
    vertices = (centre[:, None, :] + r[..., None] * radial + lean[..., None] * T[:, None, :]).reshape(-1, 3)
    triangles = _grid_triangles(rings, cfg.segments_around)
    normals = _vertex_normals(vertices, triangles)
    return Colon(vertices, triangles, normals, centre, frames, cfg.ring_spacing_mm, cfg.segments_around, mean_radius)


def _grid_triangles(rings: int, S: int) -> np.ndarray:
    i, j = np.meshgrid(np.arange(rings - 1), np.arange(S), indexing="ij")
    a = i * S + j
    b = (i + 1) * S + j
    c = i * S + (j + 1) % S
    d = (i + 1) * S + (j + 1) % S
    t0 = np.stack([a, b, c], axis=-1)
    t1 = np.stack([b, d, c], axis=-1)
    return np.stack([t0, t1], axis=2).reshape(-1, 3).astype(np.int32)


def face_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit normals (F, 3) by the right-hand rule over each triangle's vertex order."""
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    n = np.cross(v1 - v0, v2 - v0)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    v0, v1, v2 = (vertices[triangles[:, k]] for k in range(3))
    fn = np.cross(v1 - v0, v2 - v0)  # area-weighted
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, triangles[:, k], fn)
    return n / np.linalg.norm(n, axis=1, keepdims=True)
