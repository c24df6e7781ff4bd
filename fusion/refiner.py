"""Live refinement behind the answers: tracking and fusion at their own rate.

    refiner = Refiner(fuse, name="colde-s1")
    refiner.submit(prepared)     # the frame path, after the frame was answered; never blocks
    refiner.drain()              # every submitted frame refined or passed over
    refiner.close()

The live service answers a frame as soon as its networks ran (its motion chained on the
newest refined pose, ``fusion.reconstruction.LivePoses``) and hands it here. One thread takes
the *newest* waiting frame, refines its pose against the previous refined frame (the ``frame``
tracker's ICP, as ``colde-reconstruct`` does) and integrates it. When frames arrive faster than
that, the older waiting ones are passed over: their motions are chained into the one
that is refined (so the ICP still starts from a good guess) and they are not fused. The map is
then made of refined frames only, as the offline map is; at worst every second or third frame
of a 20 fps stream, which still sees every part of the wall many times over.

A light frame (``Prepared.light``: a motion without depth, prepared while the refiner
was behind) is never refined itself: it waits until a frame with depth comes after it, and its
motion is chained into that one's.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import replace
from typing import Any, Callable

log = logging.getLogger("colde.refiner")


def has_depth(p: Any) -> bool:
    return not getattr(p, "light", False)


def take_newest(waiting: deque) -> list:
    """The waiting frames up to the newest one with depth, taken off ``waiting`` (oldest first;
    the light frames after it stay for the next one); empty when none has depth."""
    last = max((k for k, p in enumerate(waiting) if has_depth(p)), default=-1)
    return [waiting.popleft() for _ in range(last + 1)]


def chain_motions(waiting: list) -> Any:
    """The newest of ``waiting`` (Prepared frames, oldest first) with its PoseNet motion and
    previous image taken from the last refined frame before them: the motions of the frames
    passed over are composed into it (None when any of them has none)."""
    newest = waiting[-1]
    if len(waiting) == 1:
        return newest
    T = newest.T_cur_prev
    for p in reversed(waiting[:-1]):
        T = None if T is None or p.T_cur_prev is None else T @ p.T_cur_prev
    return replace(newest, T_cur_prev=T, prev_rgb=waiting[0].prev_rgb)


class Refiner:
    def __init__(self, fuse: Callable[[Any], None], name: str = "colde", nice: int = 0) -> None:
        self._fuse = fuse
        self.nice = nice
        self._waiting: deque = deque()
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self.refined = 0
        """Frames refined and handed to fusion."""
        self.passed_over = 0
        """Frames not refined because a newer one was waiting (their motion is kept, their depth is not fused)."""
        self.errors = 0
        self._thread = threading.Thread(target=self._loop, name=f"{name}-refine", daemon=True)
        self._thread.start()

    def submit(self, prepared: Any) -> None:
        with self._cond:
            self._waiting.append(prepared)
            self._cond.notify_all()

    def fill(self, full: Any) -> bool:
        """A waiting light frame now with its depth (``fusion.live.DepthBehind``): it replaces the one
        of the same index; False where that was already chained into a later frame."""
        with self._cond:
            for k, p in enumerate(self._waiting):
                if p.frame.index == full.frame.index:
                    self._waiting[k] = full
                    self._cond.notify_all()
                    return True
        return False

    def tail(self) -> Any:
        """The newest waiting frame where it has no depth (a stream's last frames, answered from their
        motion alone, wait for a frame with depth that will not come), else None."""
        with self._cond:
            return self._waiting[-1] if self._waiting and not has_depth(self._waiting[-1]) else None

    @property
    def waiting(self) -> int:
        """Frames with depth waiting to be refined."""
        return sum(has_depth(p) for p in list(self._waiting))

    @property
    def busy(self) -> bool:
        """Refining a frame now."""
        return self._busy

    def drain(self, timeout: float = 300.0) -> bool:
        """Wait until nothing waits and nothing is being refined; False on time-out."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self.waiting or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(0.1, left))
        return True

    def close(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout=timeout)

    def _loop(self) -> None:
        if self.nice:  # Linux: a thread has its own niceness; the frame path comes first
            try:
                os.setpriority(
                    os.PRIO_PROCESS,
                    threading.get_native_id(),
                    min(19, os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) + self.nice),
                )
            except (OSError, AttributeError):
                log.warning("could not lower the refiner thread's priority")
        while True:
            with self._cond:
                while not self.waiting and not self._closed:
                    self._cond.wait(1.0)
                if self._closed:
                    return
                waiting = take_newest(self._waiting)
                self._busy = True
            try:
                self.passed_over += len(waiting) - 1
                self._fuse(chain_motions(waiting))
                self.refined += 1
            except Exception:  # the frame was answered already; the map goes on with the next one
                self.errors += 1
                log.exception("refinement failed; going on with the next frame")
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
