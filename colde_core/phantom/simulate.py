"""Write a phantom clip: one ``colde-seq`` folder with every ground-truth file."""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from colde_core.meshio import write_mesh
from colde_core.phantom.camera_path import PathConfig, build_path, travel_mm
from colde_core.phantom.colon import ColonConfig, build_colon
from colde_core.phantom.pathtrace import PathTraceConfig, PathTracedRenderer
from colde_core.phantom.render import AppearanceConfig, Renderer, artefacts, border_circle
from colde_core.phantom.style import Style, draw_geometry, resolve_style
from colde_core.phantom.texture import TextureConfig, build_texture
from colde_core.seqio import SequenceWriter
from colde_core.types import Distortion, Frame, Intrinsics

ENGINES = ("raycast", "mitsuba")
"""The image engines: the direct-light ray cast, and the path tracer (``pathtrace.py``)."""


@dataclass
class PhantomConfig:
    """One phantom clip; every part is deterministic for ``seed``."""

    seed: int = 0
    frames: int = 200
    width: int = 288
    height: int = 224
    hfov_deg: float = 110.0
    """Horizontal field of view of the pinhole camera (colonoscopes: about 100 to 120)."""
    fps: float = 20.0
    survey_max_depth_mm: float = 50.0
    """Wall seen closer than this counts as surveyed (recorded in camera.json)."""
    colon: ColonConfig = field(default_factory=ColonConfig)
    texture: TextureConfig = field(default_factory=TextureConfig)
    path: PathConfig = field(default_factory=PathConfig)
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)
    style: str = "classic"
    """A named style of ``style.py`` or ``random`` (drawn from the seed); applied by :meth:`styled`."""
    hold_out: str | None = None
    """With ``random``: a mucosa family never drawn (leave-one-style-out)."""
    geometry: str = "style"
    """The colon's shape and the withdrawal: as the style gives (``style``), or drawn from the
    seed, ``random`` (the training range) or ``hard`` (its harder half); ``style.GEOMETRIES``."""
    overrides: dict = field(default_factory=dict)
    """``{"part.key": value}`` applied after the style (``colde-sim --set``)."""
    engine: str = "raycast"
    """How the image is made: ``raycast`` (direct light, Open3D) or ``mitsuba`` (path traced by
    Mitsuba 3, ``pathtrace.py``); the geometry and its truth are the same either way."""
    pathtrace: PathTraceConfig = field(default_factory=PathTraceConfig)

    def styled(self) -> tuple[PhantomConfig, Style]:
        """This config with its style's overrides applied (a new config), and the style."""
        style = resolve_style(self.style, self.seed, self.hold_out)
        colon, path = draw_geometry(self.geometry, self.seed)
        if colon or path:
            style = replace(style, colon={**style.colon, **colon}, path={**style.path, **path})
        cfg = PhantomConfig(
            **{
                k: getattr(self, k)
                for k in (
                    "seed",
                    "frames",
                    "width",
                    "height",
                    "hfov_deg",
                    "fps",
                    "survey_max_depth_mm",
                    "style",
                    "hold_out",
                    "geometry",
                    "overrides",
                    "engine",
                )
            }
        )
        for key, value in style.camera.items():
            setattr(cfg, key, value)
        sets: dict[str, dict] = {}
        for key, value in self.overrides.items():
            part, _, leaf = key.partition(".")
            sets.setdefault(part, {})[leaf] = tuple(value) if isinstance(value, list) else value
        unknown = set(sets) - {"colon", "texture", "path", "appearance", "camera", "pathtrace"}
        if unknown:
            raise ValueError(
                f"unknown part(s) {sorted(unknown)} in overrides; choose from "
                "appearance, camera, colon, path, pathtrace, texture"
            )
        for key, value in sets.get("camera", {}).items():
            if key not in ("width", "height", "hfov_deg", "fps", "survey_max_depth_mm"):
                raise ValueError(
                    f"camera.{key}: unknown; choose from width, height, hfov_deg, fps, survey_max_depth_mm"
                )
            setattr(cfg, key, value)
        for part in ("colon", "texture", "path", "appearance"):
            fields = dict(vars(getattr(self, part)))
            fields.update(getattr(style, part))
            bad = set(sets.get(part, {})) - set(fields)
            if bad:
                raise ValueError(f"{part}: unknown key(s) {sorted(bad)}; known: {sorted(fields)}")
            fields.update(sets.get(part, {}))
            setattr(cfg, part, type(getattr(self, part))(**fields))
        fields = dict(vars(self.pathtrace))
        bad = set(sets.get("pathtrace", {})) - set(fields)
        if bad:
            raise ValueError(f"pathtrace: unknown key(s) {sorted(bad)}; known: {sorted(fields)}")
        fields.update(sets.get("pathtrace", {}))
        cfg.pathtrace = PathTraceConfig(**fields)
        if cfg.engine == "mitsuba" and cfg.appearance.distortion is not None:
            # Mitsuba's sensor is a pinhole: a style's lens distortion is dropped, and camera.json says so
            cfg.appearance = replace(cfg.appearance, distortion=None)
        return cfg, style

    def validate(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"unknown engine {self.engine!r}; choose from {', '.join(ENGINES)}")
        if self.frames < 1:
            raise ValueError(f"frames must be at least 1, got {self.frames}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"image size must be at least 16 x 16, got {self.width} x {self.height}")
        if not 30.0 <= self.hfov_deg <= 160.0:
            raise ValueError(f"hfov_deg must be within 30 and 160, got {self.hfov_deg}")
        if self.fps <= 0:
            raise ValueError(f"fps must be positive, got {self.fps}")
        if self.appearance.motion_blur < 1:
            raise ValueError(f"motion_blur must be at least 1 sub-frame, got {self.appearance.motion_blur}")


@dataclass
class Phantom:
    """The built scene: colon, camera path and renderer for a config."""

    config: PhantomConfig
    intrinsics: Intrinsics
    renderer: Renderer
    path: object

    def frame_time(self, index: int) -> float:
        return index / self.config.fps

    def render_frame(self, index: int) -> tuple[Frame, np.ndarray]:
        """The frame with its ground truth, and the hit face ids (H, W) (-1 = missed)."""
        cfg = self.config
        t = self.frame_time(index) + cfg.appearance.exposure_time_s
        T_world_cam = self.path.pose(t)
        hits = self.renderer.cast(T_world_cam)
        radiance = self.renderer.shade(hits)
        k = cfg.appearance.motion_blur
        if k > 1:  # integrate over the shutter time, ending at the frame's time
            for j in range(1, k):
                sub = self.renderer.cast(self.path.pose(t - cfg.appearance.exposure_time_s * j / (k - 1)))
                radiance = radiance + self.renderer.shade(sub)
            radiance = radiance / k
        rgb = self.renderer.expose(radiance)
        depth, normals, faces = hits.depth_mm, hits.normals_cam, hits.face_ids
        covered = artefacts(rgb, index, cfg.appearance, self.renderer.rng)
        if self.renderer.inside is not None:  # the scope's border is optical: black whatever the lens sees
            rgb[~self.renderer.inside] = 0
        if covered is not None:  # what the artefact hides was not seen
            depth, normals, faces = (
                np.where(covered, 0, depth),
                np.where(covered[..., None], 0, normals),
                np.where(covered, -1, faces),
            )
        frame = Frame(index, rgb, depth, normals, T_world_cam, timestamp_s=self.frame_time(index))
        return frame, faces


def build_phantom(cfg: PhantomConfig) -> Phantom:
    """The scene for an already styled config (see :meth:`PhantomConfig.styled`)."""
    cfg.validate()
    duration = cfg.frames / cfg.fps + cfg.appearance.exposure_time_s
    needed = travel_mm(cfg.path, duration) + cfg.path.ahead_mm + cfg.path.behind_mm
    colon = build_colon(cfg.colon, cfg.seed, min_length_mm=needed)
    texture = build_texture(cfg.texture, colon.length_mm, colon.mean_radius_mm, cfg.seed)
    intrinsics = Intrinsics.from_fov(cfg.width, cfg.height, cfg.hfov_deg)
    if cfg.appearance.distortion is not None:
        model, coeffs = cfg.appearance.distortion
        intrinsics = Intrinsics(intrinsics.width, intrinsics.height, intrinsics.K, Distortion(model, tuple(coeffs)))
    if cfg.engine == "mitsuba":
        renderer: Renderer = PathTracedRenderer(colon, texture, intrinsics, cfg.appearance, cfg.seed, cfg.pathtrace)
    else:
        renderer = Renderer(colon, texture, intrinsics, cfg.appearance, cfg.seed)
    path = build_path(cfg.path, colon, duration, cfg.seed)
    return Phantom(cfg, intrinsics, renderer, path)


def simulate(cfg: PhantomConfig, out: str | Path, progress: bool = True) -> dict:
    """Render the clip into ``out`` and return a summary (also written as ``phantom.json``)."""
    out = Path(out)
    if (out / "camera.json").exists() or (out.exists() and any(out.iterdir())):
        raise FileExistsError(f"{out} is not empty: choose a new folder for the sequence")
    t0 = time.perf_counter()
    cfg, style = cfg.styled()
    phantom = build_phantom(cfg)
    t_build = time.perf_counter() - t0
    colon = phantom.renderer.colon
    surveyed = np.zeros(len(colon.triangles), dtype=bool)
    t1 = time.perf_counter()
    extra = {"survey_max_depth_mm": cfg.survey_max_depth_mm}
    if cfg.appearance.border is not None:
        extra["mask"] = {"circle": list(border_circle(cfg.width, cfg.height, cfg.appearance.border))}
    with SequenceWriter(out, phantom.intrinsics, cfg.fps, **extra) as writer:
        for i in tqdm(range(cfg.frames), desc=f"colde-sim {out.name}", unit="frame", disable=not progress):
            frame, faces = phantom.render_frame(i)
            seen = faces[(faces >= 0) & (frame.depth_mm < cfg.survey_max_depth_mm)]
            surveyed[seen] = True
            writer.write(frame)
    t_frames = time.perf_counter() - t1
    write_mesh(out / "mesh.ply", colon.vertices, colon.triangles, normals=colon.vertex_normals)
    np.save(out / "surveyed.npy", surveyed)
    summary = {
        "seed": cfg.seed,
        "frames": cfg.frames,
        "colon_length_mm": colon.length_mm,
        "mean_diameter_mm": 2 * colon.mean_radius_mm,
        "triangles": int(len(colon.triangles)),
        "surveyed_fraction": float(surveyed.mean()),
        "style": style.to_json(),
        "build_s": t_build,
        "render_fps": cfg.frames / t_frames,
        "config": asdict(cfg),
    }
    with open(out / "phantom.json", "w") as f:
        json.dump(summary, f, indent=2)
    return summary
