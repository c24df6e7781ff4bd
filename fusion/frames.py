"""A frame on its way into the map: the work that needs no map (undistort, the quality check, steady
exposure, depth and normals, PoseNet's motion), and the typed values a frame becomes.

``FramePreparer.prepare(frame)`` gives a ``Prepared`` that ``Reconstruction.fuse`` tracks and
integrates; it may run for frame i + 1 while frame i is fused.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from colde_core.camera import camera_fov_deg, horizontal_fov_deg, narrowed_K
from colde_core.fovmask import fill_outside
from colde_core.quality import check_frame
from colde_core.types import Frame, Intrinsics
from fusion.config import ReconConfig
from fusion.depthscale import DepthScale, DepthScaleError
from fusion.tracking import TrackResult


class FrameError(ValueError):
    """A frame that cannot be used (reported for that frame; the session goes on)."""


@dataclass
class FrameResult:
    index: int
    status: str
    """tracked, lost, rejected or skipped."""
    T_world_cam: np.ndarray | None
    """Camera-to-world pose (depth units), None unless tracked."""
    error: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    segment: int = 0
    """Map segment; a new one starts after tracking stayed lost too long."""
    track: TrackResult | None = None
    depth: np.ndarray | None = field(default=None, repr=False)
    """The depth used (camera size), for viewers."""


@dataclass
class Prepared:
    """A frame after ``Reconstruction.prepare``: ready for ``fuse``, or rejected (``error``)."""

    frame: Frame
    rgb: np.ndarray | None
    depth: np.ndarray | None
    T_cur_prev: np.ndarray | None
    """The motion from the previous usable frame: PoseNet's, or found when answered (``direct``), or None."""
    prev_rgb: np.ndarray | None = None
    """That previous usable frame (for the photometric check)."""
    error: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    skip: str = ""
    """Why the frame carries no geometry (the quality check), or empty."""
    light: bool = False
    """A motion without depth (``FramePreparer.prepare(light=True)``): answered, never refined."""
    direct: bool = False
    """No PoseNet: the motion is found when the frame is answered, from the last frame with depth
    (``ReconConfig.live_motion``, ``fusion.direct``)."""
    behind: bool = False
    """Prepared light to be answered before its depth, which may then be computed behind the answer
    (``ReconConfig.live_depth`` "behind", ``FramePreparer.complete``)."""
    unusable: np.ndarray | None = field(default=None, repr=False)
    """A light frame's pixels where no wall shows (``colde_core.quality``), for ``complete``."""


REJECTED = "rejected"
SKIPPED = "skipped"
"""A frame that decodes but carries no geometry (``colde_core.quality``): kept out, with its reason."""


def refused(p: Prepared, counts: dict[str, int], timings_ms: dict[str, float], segment: int) -> FrameResult | None:
    """The result of a prepared frame that carries nothing to map (rejected: ``p.error``; skipped:
    ``p.skip``), counted; None for a frame to track."""
    if not (p.error or p.skip):
        return None
    status = REJECTED if p.error else SKIPPED
    counts[status] += 1
    return FrameResult(p.frame.index, status, None, p.error or p.skip, timings_ms, segment)


class StageTimer:
    def __init__(self) -> None:
        self.ms: dict[str, float] = {}

    @contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + 1000 * (time.perf_counter() - t0)


class Camera:
    """The session's camera; frames with lens distortion are undistorted to a pinhole of the
    same K, or of ``max_fov_deg`` (horizontal) where the lens is wider (the centre of the view).

    ``mask``: the scope's field of view, (H, W) bool in the raw image (True = image), or None;
    depth outside it is never tracked or fused."""

    def __init__(
        self, intrinsics: Intrinsics, mask: np.ndarray | None = None, max_fov_deg: float | None = None
    ) -> None:
        self.raw = intrinsics
        K = narrowed_K(intrinsics, max_fov_deg)
        self.intrinsics = Intrinsics(intrinsics.width, intrinsics.height, K)
        self.fov_deg = horizontal_fov_deg(intrinsics.width, K)
        """The undistorted frame's horizontal field of view."""
        self.narrowed = not np.allclose(K, intrinsics.K)
        """True where the lens was wider than ``max_fov_deg`` and the rim of its view is left out."""
        self._maps = None
        d = intrinsics.distortion
        if d is not None or not np.allclose(K, intrinsics.K):
            size = (intrinsics.width, intrinsics.height)
            coeffs = np.array(d.coeffs, np.float64) if d is not None else np.zeros(5)
            if d is not None and d.model == "fisheye":
                self._maps = cv2.fisheye.initUndistortRectifyMap(intrinsics.K, coeffs, np.eye(3), K, size, cv2.CV_16SC2)
            else:
                self._maps = cv2.initUndistortRectifyMap(intrinsics.K, coeffs, np.eye(3), K, size, cv2.CV_16SC2)
        self.mask = None
        if mask is not None:
            if mask.shape != (intrinsics.height, intrinsics.width):
                raise ValueError(
                    f"mask is {mask.shape[1]}x{mask.shape[0]}, the camera {intrinsics.width}x{intrinsics.height}"
                )
            m = mask.astype(np.uint8)
            if (
                self._maps is not None
            ):  # into the undistorted image; what maps from outside the raw image is outside too
                m = cv2.remap(
                    m, self._maps[0], self._maps[1], cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0
                )
            self.mask = m.astype(bool)

    def inner(self, margin_px: int) -> np.ndarray | None:
        """The field of view less ``margin_px`` pixels along its edges, the overlays' too (None
        without a mask)."""
        if self.mask is None or margin_px <= 0:
            return self.mask
        # the frame's own edge is no border: beyond it counts as inside
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1,) * 2)
        return cv2.erode(self.mask.astype(np.uint8), kernel, borderType=cv2.BORDER_CONSTANT, borderValue=1).astype(bool)

    def prepare(self, rgb: np.ndarray) -> np.ndarray:
        if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
            raise FrameError(f"frame must be an (H, W, 3) uint8 RGB image, got {got}")
        h, w = rgb.shape[:2]
        if (w, h) != (self.raw.width, self.raw.height):
            raise FrameError(f"frame is {w}x{h}, the session's camera is {self.raw.width}x{self.raw.height}")
        if int(rgb.max()) < 8:
            raise FrameError("frame is blank (all pixels black): nothing to reconstruct")
        return self.undistort(rgb)

    def undistort(self, image: np.ndarray, nearest: bool = False) -> np.ndarray:
        """An image of the raw camera through the lens model to the session's pinhole
        (``nearest`` for depth and normals: no blending across edges)."""
        if self._maps is None:
            return image
        return cv2.remap(image, self._maps[0], self._maps[1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR)


def model_fov_deg(model) -> float | None:
    """The horizontal field of view of the camera a model was trained with (model.json), or None."""
    return camera_fov_deg(getattr(model, "meta", {}).get("camera") if model is not None else None)


class FramePreparer:
    """The per-frame work that needs no map, in frame order; it keeps the previous usable frame
    (PoseNet's pair) and the running brightness (``ReconConfig.steady_exposure``)."""

    def __init__(self, cfg: ReconConfig, camera: Camera, model, depth_scale: DepthScale) -> None:
        self.cfg, self.camera, self.model, self.depth_scale = cfg, camera, model, depth_scale
        self._last_rgb: np.ndarray | None = None  # the previous usable frame, for PoseNet
        self._exposure: float | None = None  # steady_exposure: the running log brightness

    def prepare(self, frame: Frame, light: bool = False, motion: bool = True, behind: bool = False) -> Prepared:
        """The per-frame work that needs no map: undistort, depth (and normals), PoseNet's
        relative motion. It may run for frame i + 1 while ``fuse`` runs for frame i. ``light``:
        no depth, the motion alone (the live service's frames while its map is behind). ``motion``
        False: no PoseNet, the motion is found when the frame is answered (``Prepared.direct``).
        ``behind``: light, answered first, its depth perhaps computed later (``complete``)."""
        light = light or behind
        timer = StageTimer()
        try:
            with timer("undistort"):
                rgb = self.camera.prepare(frame.rgb)
            with timer("quality"):
                verdict = check_frame(rgb, self.camera.mask, self.cfg.quality)
            if not verdict.ok:  # no network, no PoseNet pair: the next good frame pairs with the last good one
                return Prepared(frame, rgb, None, None, None, "", timer.ms, skip=verdict.reason)
            if self.cfg.steady_exposure:
                rgb = self._steady(rgb)
            depth = None
            if not light:
                with timer("depth"):
                    depth = self.wall_depth(frame, rgb, verdict.unusable, timer.ms)
            T_cur_prev = None  # without ``motion``, found when the frame is answered (LiveAnswers)
            if motion:
                with timer("pose"):
                    T_cur_prev = self.relative_motion(frame, rgb)
        except FrameError as e:
            return Prepared(frame, None, None, None, None, str(e), timer.ms)
        prev, self._last_rgb = self._last_rgb, rgb
        unusable = verdict.unusable if light else None
        return Prepared(
            frame,
            rgb,
            depth,
            T_cur_prev,
            prev,
            "",
            timer.ms,
            light=light,
            direct=not motion,
            behind=behind,
            unusable=unusable,
        )

    def complete(self, p: Prepared) -> Prepared:
        """A light frame with its depth now (``Prepared.behind``: on ``fusion.live.DepthBehind``'s
        thread, after the frame was answered); raises ``FrameError`` where the depth is unusable."""
        timings: dict[str, float] = {}
        depth = self.wall_depth(p.frame, p.rgb, p.unusable, timings)
        return replace(p, depth=depth, light=False, unusable=None, timings_ms={**p.timings_ms, **timings})

    @property
    def has_posenet(self) -> bool:
        return self.cfg.pose_source != "gt" and self.model is not None and self.model.pose_session is not None

    def _steady(self, rgb: np.ndarray) -> np.ndarray:
        """``ReconConfig.steady_exposure``: the frame scaled to the running brightness (its
        median inside the field of view)."""
        view = rgb if self.camera.mask is None else rgb[self.camera.mask]
        level = float(np.log(max(float(np.quantile(view, self.cfg.steady_quantile)), 1.0)))
        if self._exposure is None:
            self._exposure = level
        target = self._exposure
        self._exposure += self.cfg.steady_exposure * (level - self._exposure)
        gain = np.exp(target - level)
        if abs(gain - 1.0) < 0.01:
            return rgb
        return np.clip(rgb.astype(np.float32) * np.float32(gain), 0, 255).astype(np.uint8)

    def wall_depth(
        self, frame: Frame, rgb: np.ndarray, unusable: np.ndarray | None, timings: dict[str, float]
    ) -> np.ndarray:
        """The frame's depth, 0 where ``unusable`` (water, bubbles, red: no wall shows there)."""
        depth = self.depth(frame, rgb, timings)
        return depth if unusable is None else np.where(unusable, np.float32(0.0), depth)

    def depth(self, frame: Frame, rgb: np.ndarray, timings: dict[str, float] | None = None) -> np.ndarray:
        if self.cfg.depth_source == "gt":
            if frame.depth_mm is None:
                raise FrameError("depth_source gt, but the frame has no ground-truth depth")
            depth = np.asarray(frame.depth_mm, np.float32)
            depth = self.camera.undistort(depth, nearest=True)
        else:
            image = (
                rgb if self.camera.mask is None else fill_outside(rgb, self.camera.mask)
            )  # no black corners for the network
            depth, _ = self.model.predict(image, timings, normals=False)
            try:
                truth = None  # the true depth, undistorted as the image was (an oracle scale, pose_source gt)
                if self.cfg.pose_source == "gt" and frame.depth_mm is not None:
                    truth = self.camera.undistort(np.asarray(frame.depth_mm, np.float32), nearest=True)
                depth = self.depth_scale.network(depth, frame, truth)
            except DepthScaleError as e:
                raise FrameError(str(e)) from None
        if self.camera.mask is not None:
            depth = np.where(self.camera.mask, depth, np.float32(0.0))  # outside the field of view: never used
        if not np.isfinite(depth).all():
            raise FrameError("depth has NaN or infinite values")
        if not (depth > 0).any():
            raise FrameError("depth is empty (no positive value)")
        return depth

    def relative_motion(self, frame: Frame, rgb: np.ndarray) -> np.ndarray | None:
        """PoseNet's T_cur_prev against the previous usable frame (None: no PoseNet or no previous)."""
        if self.cfg.pose_source == "gt":
            if frame.T_world_cam is None:
                raise FrameError("pose_source gt, but the frame has no ground-truth pose")
            return None
        if self._last_rgb is None or self.model is None or self.model.pose_session is None:
            return None
        return self.model.predict_pose(self._last_rgb, rgb)

    def close(self) -> None:
        self._last_rgb = None
