"""The per-session reconstruction: one frame in, a typed result out.

    result = recon.step(frame)     # undistort, depth and normals, pose guess, track, integrate
    recon.latest.report            # the newest hole report (refreshed in the background)
    recon.finish()                 # a last, up-to-date mesh and report

The frame's preparation (undistort, depth, PoseNet) is ``fusion.frames``, the live answers
``fusion.live``, saving and restoring ``fusion.snapshot``; tracking and fusion are here. Mesh
extraction and hole finding run in
``fusion.mesher`` so that they never hold a frame up. With ``ReconConfig.deferred`` (the live
service) ``step`` answers at once with PoseNet's motion on the newest refined pose, and tracking
and integration run behind it on ``fusion.refiner``'s thread; ``trajectory()`` gives the poses.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from colde_core.camera import horizontal_fov_deg  # noqa: F401 (where the tests look for it)
from colde_core.geometry import backproject, invert_pose, orthonormalize, project, transform_points
from colde_core.types import Frame, Intrinsics
from fusion import snapshot
from fusion.config import ReconConfig, map_units, session_config
from fusion.depthscale import DepthScale
from fusion.frames import (
    REJECTED,
    SKIPPED,
    Camera,
    FrameError,
    FramePreparer,
    FrameResult,
    Prepared,
    StageTimer,
    model_fov_deg,
    refused,
)
from fusion.live import DepthBehind, LiveAnswers, LivePoses
from fusion.mesher import Handover, Mesher, MeshUpdate, Outgoing
from fusion.refiner import Refiner
from fusion.tracking import LOST, TRACKED, Tracker, TrackResult, guess_pose, make_tracker
from fusion.volume import EarlyVolume, TSDFVolume

__all__ = ["Camera", "FrameError", "FrameResult", "LivePoses", "Prepared", "REJECTED", "Reconstruction", "SKIPPED"]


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
        self.cfg = session_config(config or ReconConfig())  # every 'auto' decided here, once
        if self.cfg.depth_source == "model" and model is None:
            raise ValueError("depth_source 'model' needs a model folder (or use depth_source 'gt' on a phantom)")
        fov = self.cfg.max_fov_deg  # "model": the model's training camera, on the network's depth only
        if fov == "model":
            fov = model_fov_deg(model) if self.cfg.depth_source == "model" else None
        self.camera = Camera(intrinsics, mask, fov)
        self._track_mask = self.camera.inner(int(round(self.cfg.tracker.fov_margin_rel * intrinsics.width)))
        self.model = model
        self.depth_scale = DepthScale(self.cfg, model)
        self.preparer = FramePreparer(self.cfg, self.camera, model, self.depth_scale)
        self.background, self.on_update = background, on_update
        self.volumes: list[TSDFVolume] = []
        self.tracker: Tracker | None = None
        self.mesher = Mesher(self.cfg, background, on_update)
        self.mesher.full_state = self._full_handover
        self.window = DepthWindow(self.cfg.depth_window, self.camera.intrinsics.K)
        self.poses: list[np.ndarray] = []
        self.frames: list[int] = []
        # every fused frame's decimated depth and pose, for the mesher's free-space grid
        self.outgoing = Outgoing(self.camera.intrinsics.K, self.cfg.holes.ray_stride)
        self._last_good: np.ndarray | None = None  # the last tracked T_world_cam (fuse side)
        self._last_pose: np.ndarray | None = None  # the previous usable frame's pose: tracked or guessed
        self._lost_run = 0
        self._segment_frames = 0
        self._last_update, self.mesh_interval_factor = 0.0, 1.0  # the factor: fusion/budget.py's shedding
        self.counts = {"tracked": 0, "lost": 0, "rejected": 0, "skipped": 0}
        self._tracked_index: int | None = None  # the last frame that reached the tracker
        self._map_lock = threading.RLock()  # deferred: the refiner's thread against readers of the map
        self.refiner: Refiner | None = None
        self.live = LiveAnswers(self)  # deferred: the answers, their poses and the refined ones
        self._early: EarlyVolume | None = None
        if self.cfg.deferred and self.cfg.pose_source != "gt":
            self.refiner = Refiner(self._refine, name="colde", nice=self.cfg.refiner_nice)
            if self.cfg.live_motion == "direct" and self.cfg.live_depth == "behind":
                self.live.behind = DepthBehind(self.live.complete, name="colde")
            if self.cfg.volume.preallocate and self.scale is not None:
                # a live session allocates its first segment now, at the depth scale it expects
                self._early = EarlyVolume(self.cfg.volume, self.scale, self.units()[0])

    @property
    def scale(self) -> float | None:
        """The map's unit (``depth_scale.scale``): every ``*_rel`` setting is a multiple of it."""
        return self.depth_scale.scale

    def step(self, frame: Frame) -> FrameResult:
        """One frame: ``fuse(prepare(frame))``."""
        return self.fuse(self.prepare(frame))

    def prepare(self, frame: Frame, light: bool = False) -> Prepared:
        """``FramePreparer.prepare``; ``light`` where it can be (deferred, the last depth frame tracked, a motion)."""
        live = self.refiner is not None and self.live.ready
        direct = live and self.cfg.live_motion == "direct" and self.cfg.pose_source != "gt"
        light = light and live and (direct or self.preparer.has_posenet)
        return self.preparer.prepare(frame, light, motion=not direct, behind=direct and self.live.early)

    def fuse(self, p: Prepared) -> FrameResult:
        """Track and integrate the prepared frame (in order); deferred: answer now, refine behind."""
        if self.refiner is not None:
            return self.live.answer(p)
        with self._map_lock:
            return self._fuse_now(p)

    def _refine(self, p: Prepared) -> None:
        """Deferred, the refiner's thread: track and fuse as offline, then re-anchor the answers."""
        with self._map_lock:
            self._fuse_now(p)
            self.live.refined(p.frame.index, self._last_pose)

    def behind(self, coming: int = 0) -> bool:
        """Deferred (``refiner_hold``): the refiner is busy and a frame waits for it or is on its way
        (``coming``: frames in flight); no frame is then prepared in full (``FramePipeline``'s ``hold``)."""
        return bool(self.cfg.refiner_hold and self.refiner and self.refiner.busy and self.refiner.waiting + coming > 0)

    def mapping(self, coming: int = 0) -> bool:
        """Deferred: the refiner holds a frame with depth, or one waits or comes (``FramePipeline``'s ``mapping``)."""
        return self.refiner is not None and (self.refiner.busy or self.refiner.waiting + coming > 0)

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        """(frame indices, T_world_cam) of every tracked frame: the fused frames' or (deferred) the answers'."""
        with self._map_lock:
            if self.refiner is None:
                return list(self.frames), list(self.poses)
            return self.live.trajectory()

    def _fuse_now(self, p: Prepared) -> FrameResult:
        timer = StageTimer()
        timer.ms.update(p.timings_ms)
        result = refused(p, self.counts, timer.ms, max(0, len(self.volumes) - 1))
        if result is not None:
            return result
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
    def _guess(self, p: Prepared) -> np.ndarray:
        truth = p.frame.T_world_cam if self.cfg.pose_source == "gt" else None
        return guess_pose(truth, self._last_good, self._last_pose, p.T_cur_prev)

    def _for_tracker(self, depth: np.ndarray) -> np.ndarray:
        """``depth`` without the rim of the field of view (``tracker.fov_margin_rel``): the border's dark blend
        (and a video's compression ringing) has edges the odometry would lock onto as if they were wall."""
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
            volume = self._early.take(self.scale) if self._early is not None and not self.volumes else None
            self._early = None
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
            self.outgoing.views.append((T_world_cam, np.ascontiguousarray(view[::n, ::n]).astype(np.float16)))
        self._segment_frames += 1
        self.poses.append(T_world_cam)
        self.frames.append(index)

    def _new_tracker(self) -> Tracker:
        return make_tracker(self.cfg.tracker, self.camera.intrinsics, self.scale, self.view_share())

    def view_share(self) -> float:
        """The share of the frame inside the field of view (1 without a mask)."""
        return 1.0 if self.camera.mask is None else float(np.mean(self.camera.mask))

    # -- mesh and holes ------------------------------------------------------------------------
    def _handover(self, limit: int | None = None) -> Handover:
        return self.outgoing.handover(self.volumes, self.poses, self.frames, self.scale, self.units(), limit)

    def _full_handover(self, latest: Handover) -> Handover:
        with self._map_lock:
            return self.outgoing.full(self.volumes, latest, self.units())

    def units(self) -> tuple[float | None, str]:
        """The map's metric scale and its source (``fusion.config.map_units``)."""
        return map_units(self.cfg)

    def _maybe_update(self) -> None:
        now = time.monotonic()
        if not self.volumes or not self._update_due(now):
            return
        self._last_update = now
        self.mesher.submit(self._handover(self.cfg.volume.handover_blocks))

    def _update_due(self, now: float) -> bool:  # none in flight and the (shed) interval passed
        return not self.mesher.busy and now - self._last_update >= self.cfg.holes.interval_s * self.mesh_interval_factor

    def refresh(self) -> bool:
        """Send an update when one is due, none is in flight and the map holds wall or views not sent yet
        (deferred: ``LiveAnswers.paused`` first), so a paused stream's last frames reach the mesh and holes.
        Whether one was sent. It never waits for the map: while the refiner holds it, its frame sends one."""
        if self.refiner is not None:
            self.live.paused()
        if not self._map_lock.acquire(blocking=False):
            return False
        try:
            due = (any(v.touched for v in self.volumes) or self.outgoing.pending) and self._update_due(time.monotonic())
            if due:
                self._maybe_update()
            return due
        finally:
            self._map_lock.release()

    @property
    def latest(self) -> MeshUpdate:
        return self.mesher.latest

    def finish(self, timeout: float = 120.0) -> MeshUpdate:
        """Wait for the update in flight, then make one with everything integrated so far."""
        if self.refiner is not None:
            self.live.drain(timeout)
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
            return snapshot.snapshot(self)

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Load a ``state()`` into this fresh Reconstruction (same camera and config; ``fusion.snapshot``)."""
        if self.volumes or self.poses:
            raise RuntimeError("restore() needs a fresh Reconstruction")
        if self._early is not None:  # the restored segments are allocated by the restore
            self._early.cancel()
            self._early = None
        if not snapshot.restore(self, state):
            return  # nothing had been integrated
        self.tracker = self._new_tracker()
        self._segment_frames = 3
        if self.poses:
            self._last_good = self._last_pose = self.poses[-1]
        self.mesher.submit(self._handover())  # the restored mesh and holes, without waiting for a frame

    def close(self) -> None:
        """Stop the mesher and let the map's memory (hundreds of MB) go now, not at garbage collection."""
        if self.refiner is not None:
            self.live.close()
        if self._early is not None:
            self._early.cancel()
            self._early = None
        self.mesher.close()
        self.volumes, self.tracker = [], None
        self.window.history = []
        self.outgoing.views = []
        self.preparer.close()

    def __enter__(self) -> Reconstruction:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
