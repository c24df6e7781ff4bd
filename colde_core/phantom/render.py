"""Ray-cast rendering of the phantom: exact depth, normals and hit triangles, and an image
lit like a colonoscope's: one to three lights beside the lens (spot cones, distance falloff),
wet specular highlights, vignetting, auto-exposure, white balance, sensor noise, a tone curve,
JPEG compression, lens distortion and the scope's round black border (``style.py`` varies them)."""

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
    lights: tuple[tuple[float, float, float, float], ...] = ((0.0, 0.0, 0.0, 1.0),)
    """Light sources as (x, y, z, intensity) in the camera frame, mm (the lens is at the origin)."""
    spot_exponent: float = 0.0
    """Spot cone: intensity times cos(angle off the view axis) ** this (0 = uniform)."""
    falloff_exponent: float = 2.0
    """Intensity falls as distance ** -this (2 = inverse square)."""
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Per-channel gains on the linear signal (a colour cast)."""
    tone_contrast: float = 0.0
    """Blend toward an S-shaped tone curve after gamma (0 = none, 1 = smoothstep)."""
    jpeg_quality: int | None = None
    """Encode and decode each frame as JPEG at this quality (None = lossless)."""
    distortion: tuple[str, tuple[float, ...]] | None = None
    """Lens distortion the image is rendered through, (OpenCV model, coefficients); recorded in camera.json."""
    border: float | None = None
    """The scope's round field of view: radius as a share of half the image width (None = none).
    Pixels outside are black, and have no depth or normal."""
    overlay: bool = False
    """A burnt-in label (a clock and a patient line) in the top left, the same in every frame; no
    depth under it."""
    contact_every: int = 0
    """Every n-th frame (0 = never) starts ``contact_frames`` frames of red-out, the tip against
    the wall: a saturated red, textureless picture, no depth."""
    contact_frames: int = 3
    water_every: int = 0
    """Every n-th frame (0 = never) starts ``water_frames`` frames of water and bubbles over most of
    the view; no depth under them."""
    water_frames: int = 3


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

    def __init__(
        self, colon: Colon, texture: Texture, intrinsics: Intrinsics, cfg: AppearanceConfig, seed: int
    ) -> None:
        self.colon, self.texture, self.intrinsics, self.cfg = colon, texture, intrinsics, cfg
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(colon.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(colon.triangles)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        w, h = intrinsics.width, intrinsics.height
        self.rays_cam = _rays(intrinsics).reshape(-1, 3)
        self.ray_length = np.linalg.norm(self.rays_cam, axis=1).reshape(h, w).astype(np.float32)
        self.view = (-self.rays_cam.reshape(h, w, 3) / self.ray_length[..., None]).astype(np.float32)
        self._rays = np.zeros((h * w, 6), dtype=np.float32)
        u = (np.arange(w) - intrinsics.cx) / (w / 2)
        v = (np.arange(h) - intrinsics.cy) / (w / 2)
        rr = (u[None, :] ** 2 + v[:, None] ** 2) / (1 + (h / w) ** 2)
        self.vignette = (1.0 - cfg.vignetting * rr).astype(np.float32)
        self.inside = fov_mask(w, h, cfg.border)
        self.lights = np.array([light[:3] for light in cfg.lights], dtype=np.float32)
        self.light_gain = np.array([light[3] for light in cfg.lights], dtype=np.float32)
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
        if self.inside is not None:
            hit &= self.inside
        face = np.where(hit, ans["primitive_ids"].numpy().reshape(h, w).astype(np.int64), 0)
        uv = ans["primitive_uvs"].numpy().reshape(h, w, 2)
        # Work on every pixel (misses use face 0) rather than gather and scatter the hits.
        normals = (self.colon.interpolate_normals(face.ravel(), uv.reshape(-1, 2)) @ R.astype(np.float32)).reshape(
            h, w, 3
        )
        normals[~hit] = 0.0  # world -> camera is R^T n; as rows, n @ R
        s, theta = self.colon.face_parameters(face, uv)
        depth = np.where(hit, t_hit, 0.0).astype(np.float32)  # rays have z = 1: t is z-depth
        return Hits(depth, normals, np.where(hit, face, -1), depth * self.ray_length, s, theta)

    def shade(self, hits: Hits) -> np.ndarray:
        """Linear radiance (H, W, 3) before exposure: diffuse and Blinn-Phong from each light."""
        cfg = self.cfg
        x, y = self.texture.lookup_maps(hits.s_mm, hits.theta)
        albedo = cv2.remap(self.texture.albedo, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        wet = cv2.remap(self.texture.wetness, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        n = hits.normals_cam
        h, w = hits.depth_mm.shape
        points = self.rays_cam.reshape(h, w, 3) * hits.depth_mm[..., None]
        diffuse = np.zeros((h, w), np.float32)
        specular = np.zeros((h, w), np.float32)
        for light, gain in zip(self.lights, self.light_gain):
            if not light.any():  # at the lens: the light direction is the view direction
                to_light, dist = self.view, hits.distance_mm
            else:
                vec = light - points
                dist = np.linalg.norm(vec, axis=-1)
                to_light = vec / np.maximum(dist, 1e-6)[..., None]
            cos = np.clip(np.einsum("hwc,hwc->hw", n, to_light), 0.0, 1.0)
            # falloff 100 / d^2 at exponent 2, as the single light at the lens always had
            intensity = np.float32(gain) * (np.float32(10.0) / np.maximum(dist, np.float32(1.0))) ** np.float32(
                cfg.falloff_exponent
            )
            if cfg.spot_exponent > 0:
                intensity = intensity * np.clip(-to_light[..., 2], 0.0, 1.0) ** np.float32(cfg.spot_exponent)
            half = to_light + self.view
            half /= np.maximum(np.linalg.norm(half, axis=-1, keepdims=True), 1e-6)
            spec = np.clip(np.einsum("hwc,hwc->hw", n, half), 0.0, 1.0) ** cfg.shininess
            diffuse += intensity * cos
            specular += intensity * spec
        specular *= np.float32(cfg.specular_strength) * wet
        radiance = (albedo * diffuse[..., None] + specular[..., None]) * self.vignette[..., None]
        radiance[hits.face_ids < 0] = 0.0
        return radiance

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """Auto-exposure, flicker, sensor noise, gamma: (H, W, 3) uint8 RGB."""
        cfg = self.cfg
        luma = radiance.mean(axis=-1)
        level = float(np.partition(luma.ravel(), int(0.7 * luma.size))[int(0.7 * luma.size)]) + 1e-6
        wanted = cfg.exposure_target / level
        self.gain = wanted if self.gain is None else self.gain * (wanted / self.gain) ** cfg.exposure_lag
        gain = self.gain * max(0.2, 1.0 + cfg.flicker * self.rng.standard_normal())
        signal = radiance * np.float32(gain)
        if cfg.white_balance != (1.0, 1.0, 1.0):
            signal = signal * np.asarray(cfg.white_balance, dtype=np.float32)
        signal = np.clip(signal, 0.0, 1.0)
        noise = self.rng.standard_normal(signal.shape, dtype=np.float32)
        signal = signal + noise * np.sqrt(cfg.read_noise**2 + cfg.shot_noise**2 * signal)
        out = np.clip(signal, 0.0, 1.0) ** (1.0 / cfg.gamma)
        if cfg.tone_contrast > 0:
            out = out + np.float32(cfg.tone_contrast) * (out * out * (3.0 - 2.0 * out) - out)
        rgb = (out * 255.0 + 0.5).astype(np.uint8)
        if cfg.jpeg_quality is not None:
            ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(cfg.jpeg_quality)])
            rgb = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
        if self.inside is not None:
            rgb[~self.inside] = 0
        return rgb


def artefacts(rgb: np.ndarray, index: int, cfg: AppearanceConfig, rng: np.random.Generator) -> np.ndarray | None:
    """Apply the frame's artefacts to ``rgb`` in place; the (H, W) bool of pixels that no longer
    show the wall (their depth and faces are dropped by the caller), or None."""
    h, w = rgb.shape[:2]
    covered = np.zeros((h, w), bool)
    if cfg.contact_every and index >= cfg.contact_every and index % cfg.contact_every < cfg.contact_frames:
        red = np.zeros_like(rgb)
        red[..., 0] = 205 + rng.integers(-4, 5, (h, w))
        red[..., 1] = 28
        red[..., 2] = 24
        rgb[...] = cv2.GaussianBlur(red, (0, 0), 6)
        covered[:] = True
    elif cfg.water_every and index >= cfg.water_every and index % cfg.water_every < cfg.water_frames:
        layer = rgb.astype(np.float32)
        for _ in range(int(0.02 * w * h / 40)):  # bubbles: bright rims, milky insides
            cx, cy, r = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.03, 0.09) * w
            cv2.circle(layer, (int(cx), int(cy)), int(r), (235, 225, 225), -1, cv2.LINE_AA)
            cv2.circle(covered.view(np.uint8), (int(cx), int(cy)), int(r), 1, -1)
        rgb[...] = np.clip(cv2.GaussianBlur(layer, (0, 0), 1.5), 0, 255).astype(np.uint8)
    if cfg.overlay:
        box = np.zeros((h, w), np.uint8)
        for k, text in enumerate(("12:04:33", "ID 0042  F 3.2")):
            y = int(0.09 * h) + k * int(0.08 * h)
            cv2.putText(
                rgb, text, (int(0.04 * w), y), cv2.FONT_HERSHEY_SIMPLEX, 0.0016 * w, (245, 245, 245), 1, cv2.LINE_AA
            )
            cv2.putText(box, text, (int(0.04 * w), y), cv2.FONT_HERSHEY_SIMPLEX, 0.0016 * w, 1, 1, cv2.LINE_AA)
        covered |= cv2.dilate(box, np.ones((3, 3), np.uint8)).astype(bool)
    return covered if covered.any() else None


def fov_mask(width: int, height: int, border: float | None) -> np.ndarray | None:
    """(H, W) bool, True inside the scope's round field of view; None without a border."""
    if border is None:
        return None
    cx, cy, r = border_circle(width, height, border)
    v, u = np.mgrid[0:height, 0:width]
    return (u - cx) ** 2 + (v - cy) ** 2 <= r**2


def border_circle(width: int, height: int, border: float) -> tuple[float, float, float]:
    """(cx, cy, r) in pixels of the round field of view, as camera.json's mask records it."""
    return (width - 1) / 2.0, (height - 1) / 2.0, border * width / 2.0


def _rays(intrinsics: Intrinsics) -> np.ndarray:
    """Ray directions (H, W, 3) with z = 1 through each pixel, through the lens distortion if any."""
    w, h = intrinsics.width, intrinsics.height
    if intrinsics.distortion is None:
        return camera_rays(intrinsics.K, w, h)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([u.ravel(), v.ravel()], axis=-1)[:, None, :]
    coeffs = np.asarray(intrinsics.distortion.coeffs, dtype=np.float64)
    if intrinsics.distortion.model == "fisheye":
        xy = cv2.fisheye.undistortPoints(pts, intrinsics.K, coeffs)
    else:
        xy = cv2.undistortPoints(
            pts, intrinsics.K, coeffs, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-9)
        )
    xy = xy.reshape(h, w, 2)
    return np.concatenate([xy, np.ones((h, w, 1))], axis=-1)
