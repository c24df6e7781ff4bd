"""Ray-cast rendering of the phantom: exact depth, normals and hit triangles, and an image
lit like a colonoscope's: a point light at the camera with inverse-square falloff, wet
specular highlights, vignetting, auto-exposure and sensor noise."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import open3d as o3d

from colde_core.geometry import camera_rays
from colde_core.phantom.colon import Colon
from colde_core.phantom.texture import Texture
from colde_core.types import Intrinsics


@dataclass
class AppearanceConfig:
    """Light, optics and sensor."""

    specular_strength: float = 2.5
    """Peak specular reflectance relative to diffuse, on the wettest mucosa."""
    shininess: float = 220.0
    """Blinn-Phong exponent of the wet highlights (higher = smaller, sharper)."""
    vignetting: float = 0.45
    """Brightness lost at the image corners."""
    exposure_target: float = 0.38
    """Linear brightness the auto-exposure steers the 70th percentile pixel toward."""
    exposure_lag: float = 0.35
    """Fraction of the exposure error corrected per frame (1 = instant)."""
    flicker: float = 0.0
    """Standard deviation of a per-frame light-source gain the auto-exposure cannot follow."""
    motion_blur: int = 1
    """Sub-frames averaged over the exposure time (1 = no motion blur)."""
    exposure_time_s: float = 0.02
    """Shutter time over which motion blur integrates."""
    read_noise: float = 0.006
    """Sensor read-noise standard deviation (linear units)."""
    shot_noise: float = 0.012
    """Photon-noise scale: standard deviation is shot_noise * sqrt(signal)."""
    gamma: float = 2.2
    """Display gamma of the output video."""


@dataclass
class Hits:
    """What the camera's rays hit; arrays are (H, W), missed rays have depth 0 and face -1."""

    depth_mm: np.ndarray
    normals_cam: np.ndarray
    face_ids: np.ndarray
    distance_mm: np.ndarray
    s_mm: np.ndarray
    theta: np.ndarray


class Renderer:
    """Renders one phantom colon for one camera."""

    def __init__(self, colon: Colon, texture: Texture, intrinsics: Intrinsics, cfg: AppearanceConfig, seed: int) -> None:
        self.colon, self.texture, self.intrinsics, self.cfg = colon, texture, intrinsics, cfg
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(colon.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(colon.triangles)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        w, h = intrinsics.width, intrinsics.height
        self.rays_cam = camera_rays(intrinsics.K, w, h).reshape(-1, 3)
        self.ray_length = np.linalg.norm(self.rays_cam, axis=1).reshape(h, w).astype(np.float32)
        self.view = (-self.rays_cam.reshape(h, w, 3) / self.ray_length[..., None]).astype(np.float32)
        self._rays = np.zeros((h * w, 6), dtype=np.float32)
        u = (np.arange(w) - intrinsics.cx) / (w / 2)
        v = (np.arange(h) - intrinsics.cy) / (w / 2)
        rr = (u[None, :] ** 2 + v[:, None] ** 2) / (1 + (h / w) ** 2)
        self.vignette = (1.0 - cfg.vignetting * rr).astype(np.float32)
        self.rng = np.random.default_rng([seed, 5])
        self.gain: float | None = None

    def cast(self, T_world_cam: np.ndarray) -> Hits:
        """Exact geometry seen from a pose."""
        h, w = self.intrinsics.height, self.intrinsics.width
        R, t = T_world_cam[:3, :3], T_world_cam[:3, 3]
        self._rays[:, :3] = t
        self._rays[:, 3:] = self.rays_cam @ R.T
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(self._rays))
        t_hit = ans["t_hit"].numpy().reshape(h, w)
        hit = np.isfinite(t_hit)
        face = np.where(hit, ans["primitive_ids"].numpy().reshape(h, w).astype(np.int64), 0)
        uv = ans["primitive_uvs"].numpy().reshape(h, w, 2)
        # Work on every pixel (misses use face 0) rather than gather and scatter the hits.
        normals = (self.colon.interpolate_normals(face.ravel(), uv.reshape(-1, 2)) @ R.astype(np.float32)).reshape(h, w, 3)
        normals[~hit] = 0.0  # world -> camera is R^T n; as rows, n @ R
        s, theta = self.colon.face_parameters(face, uv)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)  # rays have z = 1: t is z-depth
        return Hits(depth, normals, np.where(hit, face, -1), depth * self.ray_length, s, theta)

    def shade(self, hits: Hits) -> np.ndarray:
        """Linear radiance (H, W, 3) before exposure, from the light at the camera."""
        cfg = self.cfg
        x, y = self.texture.lookup_maps(hits.s_mm, hits.theta)
        albedo = cv2.remap(self.texture.albedo, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        wet = cv2.remap(self.texture.wetness, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        cos = np.einsum("hwc,hwc->hw", hits.normals_cam, self.view)
        np.clip(cos, 0.0, 1.0, out=cos)
        falloff = np.float32(100.0) / np.maximum(hits.distance_mm, np.float32(1.0)) ** 2
        falloff[hits.face_ids < 0] = 0.0
        # Light and eye coincide, so the half vector is the view direction.
        spec = np.float32(cfg.specular_strength) * wet * cos**cfg.shininess
        return (albedo * cos[..., None] + spec[..., None]) * (falloff * self.vignette)[..., None]

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """Auto-exposure, flicker, sensor noise, gamma: (H, W, 3) uint8 RGB."""
        cfg = self.cfg
        luma = radiance.mean(axis=-1)
        level = float(np.partition(luma.ravel(), int(0.7 * luma.size))[int(0.7 * luma.size)]) + 1e-6
        wanted = cfg.exposure_target / level
        self.gain = wanted if self.gain is None else self.gain * (wanted / self.gain) ** cfg.exposure_lag
        gain = self.gain * max(0.2, 1.0 + cfg.flicker * self.rng.standard_normal())
        signal = np.clip(radiance * np.float32(gain), 0.0, 1.0)
        noise = self.rng.standard_normal(signal.shape, dtype=np.float32)
        signal = signal + noise * np.sqrt(cfg.read_noise**2 + cfg.shot_noise**2 * signal)
        out = np.clip(signal, 0.0, 1.0) ** (1.0 / cfg.gamma)
        return (out * 255.0 + 0.5).astype(np.uint8)
