"""The second image engine: the phantom path traced by Mitsuba 3 (``colde-sim --engine mitsuba``).

The geometry and its truth are the ray-cast engine's: depth, normals and hit triangles come from
the same Open3D cast of the same mesh (:meth:`Renderer.cast`), so the two engines differ only in
how the image is made. Here it is path traced with light bounced between the walls:

- the scope's lights are spot emitters at the tip (their positions from ``AppearanceConfig.lights``,
  the cone from ``spot_exponent``), with the inverse-square falloff of a point source;
- the mucosa is Mitsuba's principled BSDF: the texture's albedo as base colour, a clear coat whose
  weight is the texture's wetness (the wet film), and its ``flatness`` term, the Hanrahan-Krueger
  approximation of subsurface scattering; light that scatters under the surface further blurs the
  red channel most (a screen-space diffusion profile, its width in mm, projected by the depth);
- ``bounces`` path segments, so the far lumen is lit by the near wall as well as by the tip.

Exposure, noise, the tone curve and JPEG are the shared :meth:`Renderer.expose`.
Mitsuba's LLVM variant needs LLVM 16 or newer (``libllvm19`` on Debian 12): ``scripts/install.sh
render`` installs it and this module finds it; without it the slower ``scalar_rgb`` variant runs.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import cv2
import numpy as np

from colde_core.phantom.colon import Colon
from colde_core.phantom.render import AppearanceConfig, Hits, Renderer
from colde_core.phantom.texture import Texture
from colde_core.types import Intrinsics


@dataclass
class PathTraceConfig:
    """How the second engine renders."""

    spp: int = 32
    """Samples per pixel."""
    bounces: int = 6
    """Longest light path, in segments (2 = direct light only)."""
    roughness: float = 0.55
    """Roughness of the mucosa under its wet film."""
    clearcoat_gloss: float = 0.92
    """Gloss of the wet film (1 = a mirror-like film)."""
    flatness: float = 0.6
    """Principled BSDF's subsurface approximation (0 = plain diffuse, 1 = fully flattened)."""
    scatter_mm: tuple[float, float, float] = (0.9, 0.35, 0.25)
    """Screen-space subsurface blur per channel (R, G, B): the diffusion width on the wall, mm."""
    spot_cutoff_deg: float = 80.0
    """The spot emitters' cone half-angle where no spot_exponent is set."""
    variant: str = "auto"
    """Mitsuba variant: ``auto`` (``llvm_ad_rgb`` where LLVM is found, else ``scalar_rgb``)."""


def _llvm_path() -> str | None:
    """A libLLVM new enough for Dr.Jit's LLVM backend (16+), or None."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    for pattern in (
        "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
        "/usr/lib/*/libLLVM-1[6-9].so",
        "/usr/lib/*/libLLVM-2[0-9].so",
        "/usr/lib/llvm-*/lib/libLLVM.so",
    ):
        found = sorted(p for p in glob.glob(pattern) if not any(f"-{v}" in p for v in ("14", "15")))
        if found:
            return found[-1]
    return None


def load_mitsuba(variant: str = "auto"):
    """``mitsuba`` with a variant set; a clear error where it is not installed."""
    if variant in ("auto", "llvm_ad_rgb"):
        path = _llvm_path()
        if path:
            os.environ.setdefault("DRJIT_LIBLLVM_PATH", path)
    try:
        import mitsuba as mi
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RuntimeError(
            "the mitsuba engine needs Mitsuba 3: scripts/install.sh render (or pip install 'colde[render]')"
        ) from e
    if variant == "auto":
        variant = (
            "llvm_ad_rgb" if os.environ.get("DRJIT_LIBLLVM_PATH") and "llvm_ad_rgb" in mi.variants() else "scalar_rgb"
        )
    if variant not in mi.variants():
        raise RuntimeError(f"Mitsuba variant {variant!r} is not available; choose from {', '.join(mi.variants())}")
    mi.set_variant(variant)
    return mi


# OpenCV's camera looks down +z with y down; Mitsuba's sensor looks down +z with y up and x left.
_CV_TO_MI = np.diag([-1.0, -1.0, 1.0, 1.0])


def uv_mesh(colon: Colon, texture: Texture) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, normals, uvs, triangles) of the colon with one extra column of vertices on the
    seam, so that the texture's coordinate round the colon runs from 0 to 1 without wrapping.
    A point's uv is (theta / 2 pi, s * px_per_mm / rows): the ray-cast engine's lookup."""
    R, S = colon.rings, colon.segments_around
    grid = colon.vertices.reshape(R, S, 3)
    normals = colon.vertex_normals.reshape(R, S, 3)
    vertices = np.concatenate([grid, grid[:, :1]], axis=1).reshape(-1, 3)
    vnormals = np.concatenate([normals, normals[:, :1]], axis=1).reshape(-1, 3)
    rows = texture.albedo.shape[0]
    u = np.arange(S + 1) / S
    v = (np.arange(R) * colon.ring_spacing_mm * texture.px_per_mm_s + 0.5) / rows
    uvs = np.stack(np.broadcast_arrays(u[None, :], v[:, None]), axis=-1).reshape(-1, 2)
    i, j = np.meshgrid(np.arange(R - 1), np.arange(S), indexing="ij")
    a, b = i * (S + 1) + j, (i + 1) * (S + 1) + j
    c, d = a + 1, b + 1
    triangles = np.stack([np.stack([a, b, c], -1), np.stack([b, d, c], -1)], axis=2).reshape(-1, 3)
    return vertices.astype(np.float32), vnormals.astype(np.float32), uvs.astype(np.float32), triangles.astype(np.uint32)


class PathTracedRenderer(Renderer):
    """The ray-cast engine's geometry and truth, with the image path traced by Mitsuba 3."""

    def __init__(
        self,
        colon: Colon,
        texture: Texture,
        intrinsics: Intrinsics,
        cfg: AppearanceConfig,
        seed: int,
        pt: PathTraceConfig | None = None,
    ) -> None:
        super().__init__(colon, texture, intrinsics, cfg, seed)
        if intrinsics.distortion is not None:
            raise ValueError(
                "the mitsuba engine renders a pinhole camera: drop the lens distortion "
                "(--set appearance.distortion=null)"
            )
        self.pt = pt or PathTraceConfig()
        self.mi = mi = load_mitsuba(self.pt.variant)
        self.seed = seed
        self._frame = 0
        self._pose: np.ndarray | None = None
        mesh = _mitsuba_mesh(mi, colon, texture, self.pt)
        scene = {"type": "scene", "integrator": {"type": "path", "max_depth": int(self.pt.bounces)}}
        scene["sensor"] = _sensor(intrinsics, self.pt.spp)
        scene["colon"] = mesh
        scene.update(_spot_lights(mi, cfg, self.pt.spot_cutoff_deg))
        K = intrinsics.K
        self._light_offsets = [
            np.array([[1, 0, 0, x], [0, 1, 0, y], [0, 0, 1, z], [0, 0, 0, 1]], float) for x, y, z, _ in cfg.lights
        ]
        self.mi_scene = mi.load_dict(scene)
        self.params = mi.traverse(self.mi_scene)
        self._sensor_key = next(k for k in self.params.keys() if k.startswith("sensor.") and k.endswith("to_world"))
        self._light_keys = [
            next(k for k in self.params.keys() if k.startswith(f"light{i}.") and k.endswith("to_world"))
            for i in range(len(cfg.lights))
        ]
        self.px_focal = float(K[0, 0])

    def cast(self, T_world_cam: np.ndarray) -> Hits:
        self._pose = np.asarray(T_world_cam, dtype=np.float64)
        return super().cast(T_world_cam)

    def shade(self, hits: Hits) -> np.ndarray:
        """Linear radiance (H, W, 3), path traced from the pose of the last :meth:`cast`."""
        mi = self.mi
        if self._pose is None:
            raise RuntimeError("shade() needs a cast() first: it renders from the cast's pose")
        T = self._pose
        self.params[self._sensor_key] = mi.ScalarTransform4f(T @ _CV_TO_MI)
        for key, offset in zip(self._light_keys, self._light_offsets):
            self.params[key] = mi.ScalarTransform4f(T @ offset)
        self.params.update()
        seed = (self.seed * 1_000_003 + self._frame) % (2**31)
        self._frame += 1
        image = np.array(mi.render(self.mi_scene, seed=seed), dtype=np.float32).reshape(hits.depth_mm.shape + (3,))
        image = np.nan_to_num(image, nan=0.0, posinf=0.0)
        image = self._subsurface(image, hits.depth_mm)
        radiance = image * self.vignette[..., None]
        radiance[hits.face_ids < 0] = 0.0
        return radiance

    def _subsurface(self, image: np.ndarray, depth_mm: np.ndarray) -> np.ndarray:
        """Blur each channel by its diffusion width on the wall, projected at each pixel's depth:
        three blurred copies per channel, blended by the wanted width in pixels."""
        valid = depth_mm > 0
        if not valid.any():
            return image
        depth = np.where(valid, depth_mm, np.median(depth_mm[valid])).astype(np.float32)
        out = image.copy()
        sigmas = np.array([0.5, 1.5, 4.0], np.float32)
        for c, width_mm in enumerate(self.pt.scatter_mm):
            if width_mm <= 0:
                continue
            want = np.clip(width_mm * self.px_focal / depth, 0.0, sigmas[-1])
            stack = [image[..., c]] + [cv2.GaussianBlur(image[..., c], (0, 0), float(s)) for s in sigmas]
            levels = np.concatenate([[0.0], sigmas])
            k = np.clip(np.searchsorted(levels, want) - 1, 0, len(levels) - 2)
            lo, hi = levels[k], levels[k + 1]
            a = ((want - lo) / np.maximum(hi - lo, 1e-6)).astype(np.float32)
            stack = np.stack(stack)
            rows, cols = np.indices(want.shape)
            out[..., c] = (1 - a) * stack[k, rows, cols] + a * stack[k + 1, rows, cols]
        return out


def _mitsuba_mesh(mi, colon: Colon, texture: Texture, pt: PathTraceConfig):
    """The colon as a Mitsuba mesh with uvs, wearing the mucosa's principled BSDF."""
    vertices, normals, uvs, triangles = uv_mesh(colon, texture)
    mesh = mi.Mesh("colon", len(vertices), len(triangles), has_vertex_normals=True, has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    # each buffer as the variant stores it (a JIT array on LLVM, a dynamic array on scalar)
    for key, data in (
        ("vertex_positions", vertices),
        ("vertex_normals", normals),
        ("vertex_texcoords", uvs),
        ("faces", triangles),
    ):
        params[key] = type(params[key])(data.ravel())
    params.update()

    def bitmap(values: np.ndarray) -> dict:
        data = mi.Bitmap(np.ascontiguousarray(values, dtype=np.float32))
        return {"type": "bitmap", "bitmap": data, "raw": True, "wrap_mode": "repeat", "filter_type": "bilinear"}

    bsdf = {
        "type": "principled",
        "base_color": bitmap(texture.albedo),
        "roughness": pt.roughness,
        "specular": 0.5,
        "clearcoat": bitmap(texture.wetness[..., None]),  # the wet film, where the mucosa is wet
        "clearcoat_gloss": pt.clearcoat_gloss,
        "flatness": pt.flatness,
    }
    mesh.set_bsdf(mi.load_dict(bsdf))
    return mesh


def _sensor(intrinsics: Intrinsics, spp: int) -> dict:
    """A pinhole sensor with the intrinsics' field of view and principal point."""
    K, w, h = intrinsics.K, intrinsics.width, intrinsics.height
    return {
        "type": "perspective",
        "fov": float(np.degrees(2 * np.arctan((w / 2.0) / K[0, 0]))),
        "fov_axis": "x",
        "near_clip": 0.5,
        "far_clip": 1000.0,
        # Mitsuba's film centre is the image centre; OpenCV's cx = (w - 1) / 2 is the same point.
        "principal_point_offset_x": -(K[0, 2] - (w - 1) / 2.0) / w,
        "principal_point_offset_y": -(K[1, 2] - (h - 1) / 2.0) / h,
        "film": {"type": "hdrfilm", "width": w, "height": h, "pixel_format": "rgb", "rfilter": {"type": "box"}},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _spot_lights(mi, cfg: AppearanceConfig, cutoff_deg: float) -> dict:
    """The style's lights as spot emitters in the camera frame (placed at each pose by ``shade``)."""
    if cfg.spot_exponent > 0:  # the angle where cos ** exponent falls to 5%
        cutoff_deg = min(89.0, float(np.degrees(np.arccos(0.05 ** (1.0 / cfg.spot_exponent)))))
    return {
        f"light{k}": {
            "type": "spot",
            "intensity": {"type": "rgb", "value": [100.0 * gain] * 3},
            "cutoff_angle": cutoff_deg,
            "beam_width": cutoff_deg * 0.6,
            "to_world": mi.ScalarTransform4f().translate([x, y, z]),
        }
        for k, (x, y, z, gain) in enumerate(cfg.lights)
    }
