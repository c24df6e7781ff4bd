"""Live answers (``ReconConfig.deferred``): every frame is answered at once with its motion on the
newest refined pose, and tracked and fused behind the answer on ``fusion.refiner``'s thread. The
motion is found by aligning the last frame with depth onto the frame's image (``fusion.direct``)
while that frame was answered tracked, by PoseNet otherwise (and always with ``live_motion``
"posenet"). A light frame (prepared while the refiner was behind: no depth) is answered the same
way; only its motion's plausibility and photometric agreement are checked, and the refiner chains
it into the next frame it refines.

With ``live_depth`` "behind" a frame is answered before its depth too: every frame while the one
before it was answered tracked is prepared light (``Prepared.behind``) and answered from its motion
against the last frame with depth; the depth network then runs on ``DepthBehind``'s thread for the
newest frame so answered while that thread is free and the refiner is not busy with another frame
waiting (``Reconstruction.behind``), and that frame becomes the refiner's next frame with depth and
the next answers' reference. The answer waits for no network.

``LiveAnswers`` keeps what the answers need and what they said: the quick checks, the log of
answered frames and the refined poses that ``Reconstruction.trajectory`` and the snapshots read.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from colde_core.geometry import invert_pose, orthonormalize
from fusion.direct import align
from fusion.frames import REJECTED, SKIPPED, FrameError, FrameResult, Prepared, StageTimer, refused
from fusion.tracking import LOST, TRACKED, GuessTracker, TrackResult

__all__ = ["LIGHT_REASON", "REJECTED", "SKIPPED", "DepthBehind", "LiveAnswers", "LivePoses"]
log = logging.getLogger("colde.live")

LIGHT_REASON = "motion alone: the map was behind, so this frame's depth was not computed"
"""The ``reason`` of a light frame answered tracked (``Prepared.light``)."""


PAUSE_S = 0.5
"""A stream that sent no frame for this long has paused: its newest frame has its depth computed, so
that the frames after the last one with depth reach the map, the mesh and the holes (``LiveAnswers.paused``)."""


def compose(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``A @ B``, made rigid again. A motion found from a guess composed of earlier motions feeds the
    next guess: unchecked, rounding would grow in every such loop (doubling a frame, from 1e-16 to a
    rotation block scaled tenfold within a minute of frames answered from their motion alone)."""
    return orthonormalize(A @ B)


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


class DepthBehind:
    """``live_depth`` "behind": one answered frame at a time has its depth computed on a thread of
    its own (``work(prepared)``); ``offer`` a frame while ``idle``."""

    def __init__(self, work, name: str = "colde") -> None:
        self._work = work
        self._job: Prepared | None = None
        self._cond = threading.Condition()
        self._closed = False
        self.computed = 0
        """Frames whose depth was computed here."""
        self._thread = threading.Thread(target=self._loop, name=f"{name}-depth", daemon=True)
        self._thread.start()

    @property
    def idle(self) -> bool:
        return self._job is None

    def offer(self, p: Prepared) -> bool:
        """Take frame ``p`` if no other is in hand (False: busy, the frame stays without depth)."""
        with self._cond:
            if self._job is not None or self._closed:
                return False
            self._job = p
            self._cond.notify_all()
            return True

    def drain(self, timeout: float = 120.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self._job is None, timeout)

    def close(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._job is not None or self._closed)
                if self._closed:
                    return
                job = self._job
            try:
                self._work(job)
                self.computed += 1
            except Exception:  # the frame was answered; the map goes on with the next one
                log.exception("depth behind the answer failed for frame %d", job.frame.index)
            finally:
                with self._cond:
                    self._job = None
                    self._cond.notify_all()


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
        self.behind: DepthBehind | None = None  # live_depth "behind" (``Reconstruction`` starts it)
        self._pending: list | None = None
        """The frame whose depth ``behind`` computes: [index, its answer, the motion from it to the newest]."""
        self._arrived: Prepared | None = None  # that frame with its depth, from ``behind``'s thread
        self._arrived_lock = threading.Lock()
        self._tracked = False  # the newest answer was tracked
        self._answered_at = time.monotonic()  # when the newest frame was answered
        self._tail_tried: int | None = None  # the last frame ``paused`` or ``drain`` asked the depth of
        self.depth_images: tuple[int, np.ndarray, np.ndarray] | None = None
        """The newest frame whose depth was computed behind its answer: (index, image, depth), for viewers."""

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
            self._take_arrived()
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
                self._last_full, self._since_full, self._pending = (result, p.depth, p.rgb), np.eye(4), None
            if self._pending is not None:
                since = self._pending[2]
                self._pending[2] = None if since is None or p.T_cur_prev is None else compose(p.T_cur_prev, since)
        self._tracked = result.state == TRACKED
        self._answered_at = time.monotonic()
        self.log.append((p.frame.index, p.T_cur_prev, self._tracked))
        recon.refiner.submit(p)
        # a depth the refiner would take next: none while it is busy with another waiting (``refiner_hold``)
        if p.behind and self._tracked and self.behind is not None and self.behind.idle and not recon.behind():
            self._pending = [p.frame.index, result, np.eye(4)]
            self.behind.offer(p)
        pose = T if result.state == TRACKED else None
        return FrameResult(p.frame.index, result.state, pose, result.reason, timer.ms, segment, result, p.depth)

    @property
    def ready(self) -> bool:
        """The last frame with depth was answered tracked: the next may be light (``Prepared.light``)."""
        return self._last_full is not None and self._last_full[0].state == TRACKED

    @property
    def early(self) -> bool:
        """``live_depth`` "behind", the last frame with depth and the newest answer tracked: the next
        frame is answered before its depth (``Prepared.behind``)."""
        return self.behind is not None and self.ready and self._tracked

    def complete(self, p: Prepared) -> None:
        """``DepthBehind``'s thread: frame ``p``'s depth; it becomes the refiner's frame with depth
        and, at the next answer, the answers' reference (``_take_arrived``)."""
        try:
            full = self.recon.preparer.complete(p)
        except FrameError as e:
            log.info("frame %d: no depth behind its answer: %s", p.frame.index, e)
            return
        self.recon.refiner.fill(full)
        with self._arrived_lock:
            self._arrived = full
        self.depth_images = (full.frame.index, full.rgb, full.depth)

    def _take_arrived(self) -> None:
        """The frame whose depth came from ``behind`` since the last answer becomes the reference of
        the direct motion and the light checks, unless a frame with depth was answered after it."""
        with self._arrived_lock:
            full, self._arrived = self._arrived, None
        pending = self._pending
        if full is None or pending is None or pending[0] != full.frame.index:
            return
        self._pending = None
        if pending[2] is not None:
            self.recon.depth_scale.settle(full.depth)
            self._last_full, self._since_full = (pending[1], full.depth, full.rgb), pending[2]

    def _direct_motion(self, p: Prepared) -> np.ndarray | None:
        """``live_motion`` "direct": the frame's motion from the one before it, found by aligning the
        last frame with depth onto its image (``fusion.direct``), from where the frame before it was;
        None where no frame with depth came before."""
        if self._last_full is None or self._since_full is None:
            return None
        _, depth, rgb = self._last_full
        found = align(depth, rgb, p.rgb, self.recon.camera.intrinsics.K, self._since_full)
        return compose(found.T_cur_ref, invert_pose(self._since_full))

    def _check_light(self, p: Prepared, T: np.ndarray, T_prev: np.ndarray | None) -> TrackResult:
        """A light frame's answer: lost after a lost frame with depth; else its motion must be
        plausible and explain the image as seen from the last frame with depth (that frame's depth
        warps this image into it)."""
        full, depth, rgb = self._last_full
        if full.state != TRACKED:
            return TrackResult(T, full.state, False, 0.0, 0.0, full.reason)
        result = self.quick.track(None, p.rgb, T, None, T_prev=T_prev)  # the motion's plausibility
        since = self._since_full = (
            None if self._since_full is None or p.T_cur_prev is None else compose(p.T_cur_prev, self._since_full)
        )
        if result.state != TRACKED or since is None:
            return result
        residual = self.quick.photometric_residual(depth, rgb, p.rgb, invert_pose(since))
        if residual > self.quick.cfg.max_photometric:
            why = f"the motion does not explain the image (photometric error {residual:.3f}, motion alone)"
            return TrackResult(T, LOST, False, 0.0, residual, why)
        return TrackResult(T, TRACKED, False, 1.0, residual, "" if p.behind else LIGHT_REASON)

    def drain(self, timeout: float) -> None:
        """Every frame's depth computed behind its answer, and every frame with depth refined. The
        newest frame has its depth computed too where it has none: the frames answered from their
        motion alone after the last frame with depth are then chained into it and reach the map,
        where they would wait for ever (the last 7 frames of a 30-frame clip streamed at 20 fps to a
        server sharing one core with two busy programs)."""
        if self.behind is not None:
            self.behind.drain(timeout)
        self._depth_for_tail(wait=True)
        if self.behind is not None:
            self.behind.drain(timeout)
        self.recon.refiner.drain(timeout)

    def paused(self) -> bool:
        """Between frames (``Reconstruction.refresh``): where no frame came for ``PAUSE_S`` and the
        depth thread and the refiner are both free, the newest frame's depth, as at the end of the
        stream (``drain``). Whether it was handed on."""
        if time.monotonic() - self._answered_at < PAUSE_S or (self.behind is not None and not self.behind.idle):
            return False
        if self.recon.refiner.busy or self.recon.refiner.waiting:
            return False
        return self._depth_for_tail(wait=False)

    def _depth_for_tail(self, wait: bool) -> bool:
        """The newest waiting frame's depth where it has none: on the depth thread, or here where there
        is none (``live_depth`` "inline") or, with ``wait``, where it has taken another frame meanwhile."""
        tail = self.recon.refiner.tail()
        if tail is None or (not wait and tail.frame.index == self._tail_tried):
            return False  # none, or its depth was unusable (``complete``) and it is still the newest
        self._tail_tried = tail.frame.index
        if self.behind is not None:
            if self.behind.offer(tail):
                return True
            if not wait:
                return False
        self.complete(tail)
        return True

    def close(self) -> None:
        if self.behind is not None:
            self.behind.close()
        self.recon.refiner.close()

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
