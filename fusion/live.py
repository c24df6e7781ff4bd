"""Live answers (``ReconConfig.deferred``): every frame is answered at once with its motion on the
newest refined pose, and tracked and fused behind the answer on ``fusion.refiner``'s thread. The
motion is found by aligning the last frame with depth onto the frame's image (``fusion.direct``)
while that frame was answered tracked, by PoseNet otherwise (and always with ``live_motion``
"posenet"). A light frame (prepared while the refiner was behind: no depth) is answered the same
way; only its motion's plausibility and photometric agreement are checked, and the refiner chains
it into the next frame it refines.

``LiveAnswers`` keeps what the answers need and what they said: the quick checks, the log of
answered frames and the refined poses that ``Reconstruction.trajectory`` and the snapshots read.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from colde_core.geometry import invert_pose, orthonormalize
from fusion.direct import align
from fusion.frames import REJECTED, SKIPPED, FrameResult, Prepared, StageTimer, refused
from fusion.tracking import LOST, TRACKED, GuessTracker, TrackResult

__all__ = ["LIGHT_REASON", "REJECTED", "SKIPPED", "LiveAnswers", "LivePoses"]

LIGHT_REASON = "motion alone: the map was behind, so this frame's depth was not computed"
"""The ``reason`` of a light frame answered tracked (``Prepared.light``)."""


class LivePoses:
    """The poses of live answers (``ReconConfig.deferred``): each frame's motion chained on the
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
        """The answer's pose for frame ``index`` (its motion from the previous answered frame)."""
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


class LiveAnswers:
    """The answers of a deferred session: ``answer`` each prepared frame now, ``refined`` as the
    refiner places it, ``trajectory`` from both."""

    def __init__(self, recon) -> None:
        self.recon = recon
        self.poses = LivePoses()
        self.quick: GuessTracker | None = None  # the answers' checks
        self.log: list[tuple[int, np.ndarray | None, bool]] = []
        """Every answered frame with geometry: (index, its T_cur_prev, answered tracked)."""
        self.refined_poses: dict[int, np.ndarray] = {}
        """Each refined frame's pose (tracked, or the guess where the refiner lost it)."""
        self._last_full: tuple[TrackResult, np.ndarray, np.ndarray] | None = None
        """The last frame with depth: its answer, depth and image (a light frame's check)."""
        self._since_full: np.ndarray | None = None  # the motion from that frame to the newest

    def answer(self, p: Prepared) -> FrameResult:
        """The frame's answer from its motion on the newest refined pose and the quick checks
        of tracker ``none`` (plausible motion, an image the motion explains); the frame then waits
        for the refiner."""
        recon = self.recon
        timer = StageTimer()
        timer.ms.update(p.timings_ms)
        segment = max(0, len(recon.volumes) - 1)
        result = refused(p, recon.counts, timer.ms, segment)
        if result is not None:
            return result
        with timer("track"):
            if self.quick is None:
                scale = recon.depth_scale.settle(p.depth)
                self.quick = GuessTracker(
                    replace(recon.cfg.tracker, method="none"), recon.camera.intrinsics, scale, recon.view_share()
                )
            elif not p.light:
                recon.depth_scale.settle(p.depth)
            if p.direct:
                p.T_cur_prev = self._direct_motion(p)
            T = self.poses.next(p.frame.index, p.T_cur_prev)
            # the motion alone is judged: a refined pose may have just moved the chain
            T_prev = T @ p.T_cur_prev if p.T_cur_prev is not None else None
            if p.light:
                result = self._check_light(p, T, T_prev)
            else:
                result = self.quick.track(
                    p.depth, p.rgb, T, None, T_prev=T_prev, prev_rgb=p.prev_rgb, T_cur_prev=p.T_cur_prev
                )
                self._last_full, self._since_full = (result, p.depth, p.rgb), np.eye(4)
        self.log.append((p.frame.index, p.T_cur_prev, result.state == TRACKED))
        recon.refiner.submit(p)
        pose = T if result.state == TRACKED else None
        return FrameResult(p.frame.index, result.state, pose, result.reason, timer.ms, segment, result, p.depth)

    @property
    def ready(self) -> bool:
        """The last frame with depth was answered tracked: the next may be light (``Prepared.light``)."""
        return self._last_full is not None and self._last_full[0].state == TRACKED

    def _direct_motion(self, p: Prepared) -> np.ndarray | None:
        """``live_motion`` "direct": the frame's motion from the one before it, found by aligning the
        last frame with depth onto its image (``fusion.direct``), from where the frame before it was;
        None where no frame with depth came before."""
        if self._last_full is None or self._since_full is None:
            return None
        _, depth, rgb = self._last_full
        found = align(depth, rgb, p.rgb, self.recon.camera.intrinsics.K, self._since_full)
        return found.T_cur_ref @ invert_pose(self._since_full)

    def _check_light(self, p: Prepared, T: np.ndarray, T_prev: np.ndarray | None) -> TrackResult:
        """A light frame's answer: lost after a lost frame with depth; else its motion must be
        plausible and explain the image as seen from the last frame with depth (that frame's depth
        warps this image into it)."""
        full, depth, rgb = self._last_full
        if full.state != TRACKED:
            return TrackResult(T, full.state, False, 0.0, 0.0, full.reason)
        result = self.quick.track(None, p.rgb, T, None, T_prev=T_prev)  # the motion's plausibility
        since = self._since_full = (
            None if self._since_full is None or p.T_cur_prev is None else p.T_cur_prev @ self._since_full
        )
        if result.state != TRACKED or since is None:
            return result
        residual = self.quick.photometric_residual(depth, rgb, p.rgb, invert_pose(since))
        if residual > self.quick.cfg.max_photometric:
            why = f"the motion does not explain the image (photometric error {residual:.3f}, motion alone)"
            return TrackResult(T, LOST, False, 0.0, residual, why)
        return TrackResult(T, TRACKED, False, 1.0, residual, LIGHT_REASON)

    def refined(self, index: int, T_world_cam: np.ndarray) -> None:
        """The refiner placed frame ``index``: the answers after it chain on this pose."""
        self.refined_poses[index] = T_world_cam
        self.poses.refined(index, T_world_cam)

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        """Every frame answered tracked, at its refined pose, or (passed over by the refiner)
        its motion chained on the refined pose before it. The caller holds the map lock."""
        refined = dict(self.refined_poses)
        frames, poses, pose = [], [], None
        for index, motion, tracked in list(self.log):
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
