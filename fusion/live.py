"""Live answers (``ReconConfig.deferred``): every frame is answered at once with PoseNet's motion on
the newest refined pose, and tracked and fused behind the answer on ``fusion.refiner``'s thread.

``LiveAnswers`` keeps what the answers need and what they said: the quick checks, the log of
answered frames and the refined poses that ``Reconstruction.trajectory`` and the snapshots read.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from colde_core.geometry import invert_pose, orthonormalize
from fusion.frames import REJECTED, SKIPPED, FrameResult, Prepared, StageTimer, refused
from fusion.tracking import TRACKED, GuessTracker

__all__ = ["REJECTED", "SKIPPED", "LiveAnswers", "LivePoses"]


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


class LiveAnswers:
    """The answers of a deferred session: ``answer`` each prepared frame now, ``refined`` as the
    refiner places it, ``trajectory`` from both."""

    def __init__(self, recon) -> None:
        self.recon = recon
        self.poses = LivePoses()
        self.quick: GuessTracker | None = None  # the answers' checks
        self.log: list[tuple[int, np.ndarray | None, bool]] = []
        """Every answered frame with geometry: (index, PoseNet's T_cur_prev, answered tracked)."""
        self.refined_poses: dict[int, np.ndarray] = {}
        """Each refined frame's pose (tracked, or the guess where the refiner lost it)."""

    def answer(self, p: Prepared) -> FrameResult:
        """The frame's answer from PoseNet's motion on the newest refined pose and the quick checks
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
            scale = recon.depth_scale.settle(p.depth)
            if self.quick is None:
                self.quick = GuessTracker(
                    replace(recon.cfg.tracker, method="none"), recon.camera.intrinsics, scale, recon.view_share()
                )
            T = self.poses.next(p.frame.index, p.T_cur_prev)
            # the motion alone is judged: a refined pose may have just moved the chain
            T_prev = T @ p.T_cur_prev if p.T_cur_prev is not None else None
            result = self.quick.track(
                p.depth, p.rgb, T, None, T_prev=T_prev, prev_rgb=p.prev_rgb, T_cur_prev=p.T_cur_prev
            )
        self.log.append((p.frame.index, p.T_cur_prev, result.state == TRACKED))
        recon.refiner.submit(p)
        pose = T if result.state == TRACKED else None
        return FrameResult(p.frame.index, result.state, pose, result.reason, timer.ms, segment, result, p.depth)

    def refined(self, index: int, T_world_cam: np.ndarray) -> None:
        """The refiner placed frame ``index``: the answers after it chain on this pose."""
        self.refined_poses[index] = T_world_cam
        self.poses.refined(index, T_world_cam)

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        """Every frame answered tracked, at its refined pose, or (passed over by the refiner)
        PoseNet's motion chained on the refined pose before it. The caller holds the map lock."""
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
