"""The per-session reconstruction: one frame in, a typed result out.

    result = recon.step(frame)     # undistort, depth and normals, pose guess, track, integrate
    recon.latest.report            # the newest hole report (refreshed in the background)
    recon.finish()                 # a last, up-to-date mesh and report

Everything the per-frame path needs lives here; mesh extraction and hole finding run in
``fusion.mesher`` so that they never hold a frame up. With ``ReconConfig.deferred`` (the live
service) ``step`` answers at once with PoseNet's motion on the newest refined pose, and tracking
and integration run behind it on ``fusion.refiner``'s thread; ``trajectory()`` gives the poses.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from contextlib import contextmanager
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from colde_core.camera import camera_fov_deg, horizontal_fov_deg, narrowed_K
from colde_core.fovmask import fill_outside
from colde_core.geometry import backproject, invert_pose, orthonormalize, project, transform_points
from colde_core.quality import check_frame
from colde_core.types import Frame, Intrinsics
from fusion.config import ReconConfig, resolve_tracker, resolve_unseen_area
from fusion.depthscale import DepthScale, DepthScaleError
from fusion.mesher import Handover, Mesher, MeshUpdate
from fusion.refiner import Refiner
from fusion.tracking import LOST, TRACKED, GuessTracker, Tracker, TrackResult, make_tracker
from fusion.volume import TSDFVolume

REJECTED = "rejected"
SKIPPED = "skipped"
"""A frame that decodes but carries no geometry (``colde_core.quality``): kept out, with its reason."""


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
    """PoseNet's motion from the previous usable frame (None without PoseNet)."""
    prev_rgb: np.ndarray | None = None
    """That previous usable frame (for the photometric check)."""
    error: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    skip: str = ""
    """Why the frame carries no geometry (the quality check), or empty."""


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


class DepthWindow:
    """RNNSLAM-style windowed depth averaging: the frame's depth averaged with the previous
    frames' depths warped into it (same surface: within 10% of this frame's depth)."""

    def __init__(self, size: int, K: np.ndarray) -> None:
        self.size, self.K = size, K
        self.history: list[tuple[np.ndarray, np.ndarray]] = []

    def __call__(self, depth: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
        if self.size <= 1:
            return depth
        h, w = depth.shape
        total, count = depth.astype(np.float64).copy(), (depth > 0).astype(np.float64)
        T_cam_world = invert_pose(T_world_cam)
        for d_prev, T_prev in self.history:
            ok = d_prev > 0
            pts = transform_points(T_cam_world @ T_prev, backproject(d_prev, self.K)[ok])
            uv, z = project(pts, self.K)
            u, v = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
            inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
            u, v, z = u[inside], v[inside], z[inside]
            here = depth[v, u]
            same = (here > 0) & (np.abs(z - here) < 0.1 * here)
            np.add.at(total, (v[same], u[same]), z[same])
            np.add.at(count, (v[same], u[same]), 1.0)
        self.history = (self.history + [(depth, T_world_cam)])[-(self.size - 1) :]
        return np.where(count > 0, total / np.maximum(count, 1), 0).astype(np.float32)


class LivePoses:
    """The poses of live answers (``ReconConfig.deferred``): PoseNet's motion chained on the
    newest refined pose. When the refiner reports frame r's pose, every pose answered since r
    moves by the same correction, so the chain starts again from the refined one."""

    def __init__(self, keep: int = 256) -> None:
        self.pose: np.ndarray | None = None
        self._answered: OrderedDict[int, np.ndarray] = OrderedDict()
        self._keep = keep
        self._anchor: tuple[int, np.ndarray] | None = None
        self._lock = threading.Lock()

    def refined(self, index: int, T_world_cam: np.ndarray) -> None:
        """The refiner's thread: frame ``index``'s refined (or, lost, guessed) pose."""
        with self._lock:
            self._anchor = (index, T_world_cam)

    def next(self, index: int, T_cur_prev: np.ndarray | None) -> np.ndarray:
        """The answer's pose for frame ``index`` (PoseNet's motion from the previous answered frame)."""
        with self._lock:
            anchor, self._anchor = self._anchor, None
        if anchor is not None and anchor[0] in self._answered and self.pose is not None:
            self.pose = anchor[1] @ invert_pose(self._answered[anchor[0]]) @ self.pose
        if self.pose is None:
            self.pose = np.eye(4)
        elif T_cur_prev is not None:
            self.pose = self.pose @ invert_pose(T_cur_prev)
        self.pose = orthonormalize(self.pose)
        self._answered[index] = self.pose
        while len(self._answered) > self._keep:
            self._answered.popitem(last=False)
        return self.pose


class Reconstruction:
    """One session: frames in order through ``step``; mesh and holes at any time from ``latest``."""

    def __init__(
        self,
        intrinsics: Intrinsics,
        config: ReconConfig | None = None,
        model=None,
        background: bool = True,
        on_update=None,
        mask: np.ndarray | None = None,
    ) -> None:
        self.cfg = resolve_tracker(config or ReconConfig())  # 'auto' decided here, once
        self.cfg.validate()
        if self.cfg.depth_source == "gt":  # the view-angle limit is for the network's depth
            self.cfg = replace(self.cfg, volume=replace(self.cfg.volume, max_view_angle_deg=None))
        self.cfg = resolve_unseen_area(self.cfg)  # after the view-angle limit it depends on
        if self.cfg.depth_source == "model" and model is None:
            raise ValueError("depth_source 'model' needs a model folder (or use depth_source 'gt' on a phantom)")
        fov = self.cfg.max_fov_deg
        if fov == "model":
            fov = model_fov_deg(model) if self.cfg.depth_source == "model" else None
        self.camera = Camera(intrinsics, mask, fov)
        self._track_mask = self.camera.inner(int(round(self.cfg.tracker.fov_margin_rel * intrinsics.width)))
        self.model = model
        self.depth_scale = DepthScale(self.cfg, model)
        self.background, self.on_update = background, on_update
        self.volumes: list[TSDFVolume] = []
        self.tracker: Tracker | None = None
        self.mesher = Mesher(self.cfg, background, on_update)
        self.mesher.full_state = self._full_handover
        # The first segment's block budget (about 600 MiB at 60 000 blocks) is allocated with the
        # first frame, not here: an idle session costs little (docs/reliability.md).
        self.window = DepthWindow(self.cfg.depth_window, self.camera.intrinsics.K)
        self.poses: list[np.ndarray] = []
        self.frames: list[int] = []
        # every fused frame's decimated depth and pose, for the mesher's free-space grid
        n = self.cfg.holes.ray_stride
        self.views_K = self.camera.intrinsics.K.copy()
        self.views_K[:2] /= n
        self.views: list[tuple[np.ndarray, np.ndarray]] = []
        self._views_sent = 0
        self._last_rgb: np.ndarray | None = None  # the previous usable frame, for PoseNet (prepare side)
        self._exposure: float | None = None  # steady_exposure: the running log brightness
        self._last_good: np.ndarray | None = None  # the last tracked T_world_cam (fuse side)
        self._last_pose: np.ndarray | None = None  # the previous usable frame's pose: tracked or guessed
        self._lost_run = 0
        self._segment_frames = 0
        self._last_update = 0.0
        self._version = 0
        self.counts = {"tracked": 0, "lost": 0, "rejected": 0, "skipped": 0}
        self._tracked_index: int | None = None  # the last frame that reached the tracker
        """Frames by what became of them in the map (deferred: the refiner's verdict)."""
        self._map_lock = threading.RLock()  # deferred: the refiner's thread against readers of the map
        self.refiner: Refiner | None = None
        self.live_poses = LivePoses()
        self._quick: GuessTracker | None = None  # deferred: the answers' checks
        self._answer_log: list[tuple[int, np.ndarray | None, bool]] = []
        """Deferred: every answered frame with geometry: (index, PoseNet's T_cur_prev, answered tracked)."""
        self._refined: dict[int, np.ndarray] = {}
        """Deferred: each refined frame's pose (tracked, or the guess where the refiner lost it)."""
        self._early: tuple[threading.Thread, list[TSDFVolume]] | None = None
        if self.cfg.deferred and self.cfg.pose_source != "gt":
            self.refiner = Refiner(self._refine, name="colde", nice=self.cfg.refiner_nice)
            if self.cfg.volume.preallocate and self.scale is not None:
                # Allocating the first segment's budget holds the GIL for about 0.25 s (600 MiB):
                # at the first frame that stalled the answers and dropped the next three frames,
                # so a live session allocates it now, at the depth scale it expects; a first
                # frame of another scale allocates again then.
                made: list[TSDFVolume] = []
                thread = threading.Thread(
                    target=lambda: made.append(
                        TSDFVolume(self.cfg.volume, self.scale, preallocate=True, mm_per_unit=self.units()[0])
                    ),
                    name="colde-allocate",
                    daemon=True,
                )
                thread.start()
                self._early = (thread, made)

    @property
    def scale(self) -> float | None:
        """The map's unit (``depth_scale.scale``): every ``*_rel`` setting is a multiple of it."""
        return self.depth_scale.scale

    # -- the per-frame step -------------------------------------------------------------------
    def step(self, frame: Frame) -> FrameResult:
        """One frame: ``fuse(prepare(frame))``."""
        return self.fuse(self.prepare(frame))

    def prepare(self, frame: Frame) -> Prepared:
        """The per-frame work that needs no map: undistort, depth (and normals), PoseNet's
        relative motion. It may run for frame i + 1 while ``fuse`` runs for frame i."""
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
            with timer("depth"):
                depth = self._depth(frame, rgb, timer.ms)
                if verdict.unusable is not None:  # water, bubbles, red: no wall shows there
                    depth = np.where(verdict.unusable, np.float32(0.0), depth)
            with timer("pose"):
                T_cur_prev = self._relative_motion(frame, rgb)
        except FrameError as e:
            return Prepared(frame, None, None, None, None, str(e), timer.ms)
        prev, self._last_rgb = self._last_rgb, rgb
        return Prepared(frame, rgb, depth, T_cur_prev, prev, "", timer.ms)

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

    def fuse(self, p: Prepared) -> FrameResult:
        """Track the prepared frame against the map and integrate it (frames in order). Deferred
        (``ReconConfig.deferred``): answer it now and leave tracking and fusion to the refiner."""
        if self.refiner is not None:
            return self._answer(p)
        with self._map_lock:
            return self._fuse_now(p)

    def _answer(self, p: Prepared) -> FrameResult:
        """Deferred: the frame's answer from PoseNet's motion on the newest refined pose and the
        quick checks of tracker ``none`` (plausible motion, an image the motion explains); the
        frame then waits for the refiner."""
        timer = StageTimer()
        timer.ms.update(p.timings_ms)
        if p.error or p.skip:
            status = REJECTED if p.error else SKIPPED
            self.counts[status] += 1
            return FrameResult(p.frame.index, status, None, p.error or p.skip, timer.ms, max(0, len(self.volumes) - 1))
        with timer("track"):
            scale = self.depth_scale.settle(p.depth)
            if self._quick is None:
                self._quick = GuessTracker(
                    replace(self.cfg.tracker, method="none"), self.camera.intrinsics, scale, self._view()
                )
            T = self.live_poses.next(p.frame.index, p.T_cur_prev)
            # the motion alone is judged: a refined pose may have just moved the chain
            T_prev = T @ p.T_cur_prev if p.T_cur_prev is not None else None
            result = self._quick.track(
                p.depth, p.rgb, T, None, T_prev=T_prev, prev_rgb=p.prev_rgb, T_cur_prev=p.T_cur_prev
            )
        self._answer_log.append((p.frame.index, p.T_cur_prev, result.state == TRACKED))
        self.refiner.submit(p)
        pose = T if result.state == TRACKED else None
        return FrameResult(
            p.frame.index, result.state, pose, result.reason, timer.ms, max(0, len(self.volumes) - 1), result, p.depth
        )

    def _refine(self, p: Prepared) -> None:
        """Deferred, the refiner's thread: track and fuse as offline, then re-anchor the answers."""
        with self._map_lock:
            self._fuse_now(p)
            self._refined[p.frame.index] = self._last_pose
            self.live_poses.refined(p.frame.index, self._last_pose)

    def behind(self, coming: int = 0) -> bool:
        """Deferred (with ``refiner_hold``): the refiner is busy and a frame waits for it, or is
        on its way (``coming``: frames prepared and not yet answered, the pipeline's in flight).
        The service prepares no new frame meanwhile (``FramePipeline``'s ``hold``): a frame
        prepared now would only be passed over, its networks' time lost, and the refined frames
        would come further apart than the tracker follows."""
        if self.refiner is None or not self.cfg.refiner_hold:
            return False
        return self.refiner.busy and self.refiner.waiting + coming > 0

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        """(frame indices, T_world_cam) of every tracked frame. Offline: the fused frames' poses.
        Deferred: every frame answered tracked, at its refined pose, or (passed over by the
        refiner) PoseNet's motion chained on the refined pose before it."""
        if self.refiner is None:
            with self._map_lock:
                return list(self.frames), list(self.poses)
        with self._map_lock:
            refined = dict(self._refined)
            log = list(self._answer_log)
        frames, poses, pose = [], [], None
        for index, motion, tracked in log:
            if index in refined:
                pose = refined[index]
            elif pose is None:
                continue  # nothing refined before it yet
            elif motion is not None:
                pose = orthonormalize(pose @ invert_pose(motion))
            if tracked:
                frames.append(index)
                poses.append(pose)
        return frames, poses

    def _fuse_now(self, p: Prepared) -> FrameResult:
        timer = StageTimer()
        timer.ms.update(p.timings_ms)
        if p.error:
            self.counts[REJECTED] += 1
            return FrameResult(p.frame.index, REJECTED, None, p.error, timer.ms, max(0, len(self.volumes) - 1))
        if p.skip:
            self.counts[SKIPPED] += 1
            return FrameResult(p.frame.index, SKIPPED, None, p.skip, timer.ms, max(0, len(self.volumes) - 1))
        depth, rgb = p.depth, p.rgb
        self.depth_scale.settle(depth)
        guess = self._guess(p)
        if self.tracker is not None and self._tracked_index is not None and p.frame.index > self._tracked_index + 1:
            self.tracker.gap()  # frames skipped or passed over since the last one: the camera moved on
        self._tracked_index = p.frame.index
        with timer("track"):
            track = self._track(self._for_tracker(depth), rgb, guess, p)
            track.T_world_cam = orthonormalize(track.T_world_cam)  # every later pose chains on it
        if track.state == TRACKED or self._lost_run > self.cfg.tracker.max_lost:
            if track.depth_gain != 1.0:
                depth = depth * np.float32(track.depth_gain)  # the frame tracker's scale (fusion.tracking)
            with timer("integrate"):
                depth = self.window(depth, track.T_world_cam)
                self._integrate(p.frame.index, depth, rgb, track.T_world_cam, new_segment=track.state != TRACKED)
                self.tracker.accept(self._for_tracker(depth), rgb, track.T_world_cam, track, self.volumes[-1])
        if track.state == TRACKED or self._last_good is None:
            self._last_good = track.T_world_cam
        self._last_pose = track.T_world_cam  # tracked, or (lost) the guess: PoseNet chains on it
        self.counts[track.state] += 1
        with timer("handover"):
            self._maybe_update()
        pose = track.T_world_cam if track.state == TRACKED else None
        return FrameResult(
            p.frame.index, track.state, pose, track.reason, timer.ms, len(self.volumes) - 1, track, depth
        )

    # -- stages --------------------------------------------------------------------------------
    def _depth(self, frame: Frame, rgb: np.ndarray, timings: dict[str, float] | None = None) -> np.ndarray:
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

    def _relative_motion(self, frame: Frame, rgb: np.ndarray) -> np.ndarray | None:
        """PoseNet's T_cur_prev against the previous usable frame (None: no PoseNet or no previous)."""
        if self.cfg.pose_source == "gt":
            if frame.T_world_cam is None:
                raise FrameError("pose_source gt, but the frame has no ground-truth pose")
            return None
        if self._last_rgb is None or self.model is None or self.model.pose_session is None:
            return None
        return self.model.predict_pose(self._last_rgb, rgb)

    def _guess(self, p: Prepared) -> np.ndarray:
        if self.cfg.pose_source == "gt":
            return np.asarray(p.frame.T_world_cam, np.float64)
        if self._last_good is None:
            return np.eye(4)
        if p.T_cur_prev is not None:
            # PoseNet's motion is from the previous usable frame, so it chains on that frame's
            # pose, the guess if it was lost (dead reckoning until the tracker locks on again)
            return self._last_pose @ invert_pose(p.T_cur_prev)
        # No PoseNet: guess no motion. A constant-velocity guess fed the tracker's slide along
        # the lumen back into itself on the phantom (docs/reconstruction.md).
        return self._last_good

    def _for_tracker(self, depth: np.ndarray) -> np.ndarray:
        """``depth`` without the rim of the field of view (``tracker.fov_margin_rel``): the image
        there is the border's dark blend (and, from a video, its compression ringing), whose
        edge the odometry's image gradients would lock onto as if it were wall."""
        if self._track_mask is None or self._track_mask is self.camera.mask:
            return depth
        return np.where(self._track_mask, depth, np.float32(0.0))

    def _track(self, depth: np.ndarray, rgb: np.ndarray, guess: np.ndarray, p: Prepared) -> TrackResult:
        if not self.volumes:
            return TrackResult(guess, TRACKED, False, 1.0, 0.0, "first frame")
        if self.cfg.pose_source == "gt":
            return TrackResult(guess, TRACKED, False, 1.0, 0.0)
        result = self.tracker.track(
            depth,
            rgb,
            guess,
            self.volumes[-1],
            young=self._segment_frames < 3,
            T_prev=self._last_pose,
            prev_rgb=p.prev_rgb,
            T_cur_prev=p.T_cur_prev,
        )
        self._lost_run = self._lost_run + 1 if result.state == LOST else 0
        return result

    def _integrate(
        self, index: int, depth: np.ndarray, rgb: np.ndarray, T_world_cam: np.ndarray, new_segment: bool
    ) -> None:
        if not self.volumes or new_segment:
            # one memory budget for the whole session, shared by its segments
            remaining = self.cfg.volume.max_blocks - sum(v.blocks for v in self.volumes)
            if self.volumes and remaining < 0.05 * self.cfg.volume.max_blocks:
                self._lost_run = 0  # the budget is spent: keep the map, start nothing new
                return
            volume = self._early_volume() if not self.volumes else None
            if volume is None:
                volume = TSDFVolume(
                    self.cfg.volume,
                    self.scale,
                    budget=remaining,
                    preallocate=not self.volumes and self.cfg.volume.preallocate,
                    mm_per_unit=self.units()[0],
                )
            self.volumes.append(volume)
            self._lost_run = 0
            self._segment_frames = 0
            if self.tracker is None:
                self.tracker = self._new_tracker()
            self.tracker.reset()
        self.volumes[-1].integrate(depth, rgb, self.camera.intrinsics.K, T_world_cam)
        if self.cfg.holes.method == "frontier":
            n = self.cfg.holes.ray_stride
            # only the rays whose wall was fused carve free space; those it looked at too obliquely
            # to fuse ride along negated (fusion.freespace.FreeSpace.carve), for the coverage figure
            volume = self.volumes[-1]
            view = np.where(volume.last_fused > 0, volume.last_fused, -volume.last_looked)
            self.views.append((T_world_cam, np.ascontiguousarray(view[::n, ::n]).astype(np.float16)))
        self._segment_frames += 1
        self.poses.append(T_world_cam)
        self.frames.append(index)

    def _early_volume(self) -> TSDFVolume | None:
        """The first segment allocated with the session (deferred), if its scale is the map's."""
        if self._early is None:
            return None
        thread, made = self._early
        self._early = None
        thread.join()
        return made[0] if made and made[0].scale == float(self.scale) else None

    def _new_tracker(self) -> Tracker:
        return make_tracker(self.cfg.tracker, self.camera.intrinsics, self.scale, self._view())

    def _view(self) -> float:
        """The share of the frame inside the field of view (1 without a mask)."""
        return 1.0 if self.camera.mask is None else float(np.mean(self.camera.mask))

    # -- mesh and holes ------------------------------------------------------------------------
    def _handover(self, limit: int | None = None) -> Handover:
        blocks = []
        for k, vol in enumerate(self.volumes):
            keys, values = vol.take_touched(limit)
            if len(keys):
                blocks.append((k, keys, values))
        self._version += 1
        poses = np.array(self.poses) if self.poses else np.zeros((0, 4, 4))
        views, self._views_sent = self.views[self._views_sent :], len(self.views)
        return Handover(
            blocks,
            poses,
            np.array(self.frames, np.int64),
            self._version,
            self.scale,
            views,
            self.views_K,
            *self.units(),
        )

    def _full_handover(self, latest: Handover) -> Handover:
        with self._map_lock:
            blocks = [(k, *vol.all_blocks()) for k, vol in enumerate(self.volumes)]
        return Handover(
            blocks,
            latest.poses,
            latest.frames,
            latest.version,
            latest.scale,
            list(self.views),
            self.views_K,
            *self.units(),
        )

    def units(self) -> tuple[float | None, str]:
        """The map's metric scale and its source: mm itself on ground-truth depth or poses, the
        config's calibration, or None (the hole finder then uses its lumen prior)."""
        if self.cfg.depth_source == "gt" or self.cfg.pose_source == "gt":
            return 1.0, "ground truth (the map is in mm)"
        if self.cfg.mm_per_unit is not None:
            return float(self.cfg.mm_per_unit), "calibration (mm_per_unit)"
        return None, ""

    def _maybe_update(self) -> None:
        now = time.monotonic()
        if not self.volumes or self.mesher.busy or now - self._last_update < self.cfg.holes.interval_s:
            return
        self._last_update = now
        self.mesher.submit(self._handover(self.cfg.volume.handover_blocks))

    def refresh(self) -> bool:
        """An update, when one is due (``holes.interval_s``), none is in flight and the map holds
        wall or views the mesher was not handed yet: for a caller whose stream has paused, so the
        last frames reach the mesh and the holes without waiting for another frame (a frame's own
        update is sent from ``fuse``). Whether one was sent."""
        with self._map_lock:
            pending = any(v.touched for v in self.volumes) or len(self.views) > self._views_sent
            if not pending or self.mesher.busy or time.monotonic() - self._last_update < self.cfg.holes.interval_s:
                return False
            self._maybe_update()
            return True

    @property
    def latest(self) -> MeshUpdate:
        return self.mesher.latest

    def finish(self, timeout: float = 120.0) -> MeshUpdate:
        """Wait for the update in flight, then make one with everything integrated so far."""
        if self.refiner is not None:
            self.refiner.drain(timeout)
        if not self.volumes:
            return MeshUpdate.empty()
        self.mesher.wait(timeout)
        with self._map_lock:
            self.mesher.submit(self._handover())
        if not self.mesher.wait(timeout):
            raise TimeoutError(f"mesher did not answer within {timeout} s")
        if self.mesher.error:
            raise RuntimeError(self.mesher.error)
        return self.mesher.latest

    # -- persistence ---------------------------------------------------------------------------
    def state(self) -> dict[str, np.ndarray]:
        """Everything needed to continue later: fused volumes, trajectory, counts (arrays only)."""
        with self._map_lock:
            return self._state()

    def _state(self) -> dict[str, np.ndarray]:
        out = {
            "scale": np.array(self.scale if self.scale is not None else np.nan),
            "poses": np.array(self.poses).reshape(-1, 4, 4),
            "frames": np.array(self.frames, np.int64),
            "counts": np.array(
                [self.counts["tracked"], self.counts["lost"], self.counts["rejected"], self.counts["skipped"]], np.int64
            ),
            "segments": np.array(len(self.volumes)),
            "view_poses": np.array([T for T, _ in self.views]).reshape(-1, 4, 4),
            "view_depths": np.array([d for _, d in self.views], np.float16)
            if self.views
            else np.zeros((0, 1, 1), np.float16),
        }
        if self.refiner is not None:  # the answers' poses (``trajectory``)
            log = list(self._answer_log)
            out["answer_frames"] = np.array([i for i, _, _ in log], np.int64)
            out["answer_motions"] = np.array(
                [m if m is not None else np.full((4, 4), np.nan) for _, m, _ in log]
            ).reshape(-1, 4, 4)
            out["answer_tracked"] = np.array([t for _, _, t in log], bool)
            out["refined_frames"] = np.array(list(self._refined), np.int64)
            out["refined_poses"] = np.array(list(self._refined.values())).reshape(-1, 4, 4)
        for k, vol in enumerate(self.volumes):
            keys, values = vol.all_blocks()
            out[f"seg{k}_keys"] = keys
            for name, v in zip(("tsdf", "weight", "color"), values):
                out[f"seg{k}_{name}"] = v
        return out

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Load a ``state()`` into this fresh Reconstruction (same camera and config)."""
        if self.volumes or self.poses:
            raise RuntimeError("restore() needs a fresh Reconstruction")
        if self._early is not None:  # the restored segments are allocated below
            self._early[0].join()
            self._early = None
        scale = float(state["scale"])
        if not np.isfinite(scale):
            return  # nothing had been integrated
        self.depth_scale.restore(scale)
        self.poses = [p for p in np.asarray(state["poses"])]
        self.frames = [int(i) for i in state["frames"]]
        self.counts.update(zip(("tracked", "lost", "rejected", "skipped"), (int(c) for c in state["counts"])))
        if "view_poses" in state:  # snapshots from before the free-space grid have none
            self.views = list(zip(np.asarray(state["view_poses"]), np.asarray(state["view_depths"])))
        count = int(state["segments"])
        used = sum(len(state[f"seg{k}_keys"]) for k in range(count))
        for k in range(count):
            # the last segment goes on growing: it gets the rest of the budget up front, as a first one does
            last = k == count - 1 and self.cfg.volume.preallocate
            vol = TSDFVolume(
                self.cfg.volume,
                scale,
                budget=self.cfg.volume.max_blocks - used + len(state[f"seg{k}_keys"]) if last else None,
                preallocate=last,
                mm_per_unit=self.units()[0],
            )
            vol.load_blocks(state[f"seg{k}_keys"], [state[f"seg{k}_{n}"] for n in ("tsdf", "weight", "color")])
            self.volumes.append(vol)
        self.tracker = self._new_tracker()
        self._segment_frames = 3
        if "answer_frames" in state:
            motions = np.asarray(state["answer_motions"])
            self._answer_log = [
                (int(i), None if np.isnan(m).any() else m, bool(t))
                for i, m, t in zip(state["answer_frames"], motions, state["answer_tracked"])
            ]
            self._refined = {int(i): T for i, T in zip(state["refined_frames"], np.asarray(state["refined_poses"]))}
        else:  # a snapshot of a session that fused every frame in order
            self._answer_log = [(i, None, True) for i in self.frames]
            self._refined = dict(zip(self.frames, self.poses))
        if self.poses:
            self._last_good = self._last_pose = self.poses[-1]
            self.live_poses.pose = self.poses[-1]  # deferred answers go on from here
        self.mesher.submit(self._handover())  # the restored mesh and holes, without waiting for a frame

    def close(self) -> None:
        """Stop the mesher and let the map's memory go now: the volumes (hundreds of MB) are
        dropped here, not whenever the garbage collector breaks the session's reference cycles."""
        if self.refiner is not None:
            self.refiner.close()
        if self._early is not None:
            self._early[0].join()
            self._early = None
        self.mesher.close()
        self.volumes, self.tracker = [], None
        self.window.history = []
        self.views = []
        self._last_rgb = None

    def __enter__(self) -> Reconstruction:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
