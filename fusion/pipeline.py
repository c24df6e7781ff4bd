"""The live frame pipeline: two worker threads and newest-wins backpressure.

    pipeline = FramePipeline(prepare, fuse, on_drop, queue_frames=2)
    pipeline.submit(index, data)      # any thread; never blocks (block=True: waits instead of dropping)
    pipeline.drain()                  # every submitted frame prepared and fused
    pipeline.close()

Frame i + 1's ``prepare`` (decode, networks) overlaps frame i's ``fuse`` (tracking, fusion);
a one-slot hand-off between them keeps the order. When more than ``queue_frames`` frames wait
to be prepared, the oldest waiting one is given to ``on_drop`` (the service answers it
``dropped``): the newest frame wins, and latency stays bounded. ``prepare(item)`` returns what
``fuse(item, prepared)`` needs, or None when it already answered the frame itself. While
``hold(in_flight)`` is true (a stage after ``fuse`` is behind; ``in_flight``: the frames prepared
in full and not yet fused), a waiting frame is given to ``prepare_light`` instead (the service:
the motion alone, no depth), and so is one with another frame waiting behind it, once the
queue is within a frame of full (at the default of 2, always), while ``mapping(in_flight)`` is
true (a frame with depth is on its way to the later stage or in its hands): a frame is dropped
only when even that cannot keep up, the later stage is never left without a frame with depth, and
a long queue (``queue_frames`` 64: every frame in full, late) stays as it was. Without
``prepare_light`` no waiting frame is taken while held: they wait, the oldest dropped, and the
newest is prepared once it is false.

With ``prepare_light``, the queue stretches to hold the frames that arrive while one frame is
prepared in full (its measured time over the measured time between frames, ``MAX_STRETCH`` more
at most): on a CPU where the depth network takes longer than a frame's interval, those frames wait
and are then prepared light, where a fixed queue dropped one at every frame with depth; and a
backlog goes light, even with the later stage waiting for a frame with depth, where one more
frame prepared in full would make the stretched queue overflow. On a CPU where a full frame fits
in an interval, the queue stays at ``queue_frames`` and neither rule changes anything.

Each prepared frame's ``timings_ms`` (where it has one) gains the two waits: ``queue``, from its
arrival until its prepare began, and ``handoff``, from its prepare's end until its fuse began.

Neither worker can die: an exception that escapes a callback is handed to ``on_error(stage,
item, exc)`` with the frame it held (or None), and the worker's loop starts again. The service
(``server/session.py``) and the real-time benchmark (``benchmarks/bench.py``) both drive this
one object.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

log = logging.getLogger("colde.pipeline")
HOLD_POLL_S = 0.002
MAX_STRETCH = 6
"""Frames the queue may stretch by beyond ``queue_frames`` (``FramePipeline.limit``)."""
EMA = 0.2  # the weight of the newest sample in the running full-prepare and frame-interval times


@dataclass
class Item:
    index: int
    data: Any
    received: float
    """time.perf_counter() when the frame arrived (latency is measured from here)."""


class FramePipeline:
    def __init__(
        self,
        prepare: Callable[[Item], Any],
        fuse: Callable[[Item, Any], None],
        on_drop: Callable[[Item], None],
        queue_frames: int = 2,
        on_error: Callable[[str, Item | None, Exception], None] | None = None,
        on_idle: Callable[[], None] | None = None,
        hold: Callable[[int], bool] | None = None,
        prepare_light: Callable[[Item], Any] | None = None,
        mapping: Callable[[int], bool] | None = None,
        name: str = "colde",
    ) -> None:
        if queue_frames < 1:
            raise ValueError(f"queue_frames must be at least 1, got {queue_frames}")
        self._prepare, self._fuse, self._on_drop = prepare, fuse, on_drop
        self._on_error = on_error or (lambda stage, item, e: None)
        self._on_idle = on_idle or (lambda: None)
        self._hold = hold or (lambda in_flight: False)
        self._prepare_light = prepare_light
        self._mapping = mapping or (lambda in_flight: True)
        self.queue_frames = queue_frames
        self.restarts = 0
        """Worker loops started again after an error escaped a callback."""
        self._waiting: deque[Item] = deque()
        self._cond = threading.Condition()
        self._handoff: queue.Queue = queue.Queue(maxsize=1)
        self._busy = False  # the prepare worker holds a frame
        self._in_flight = 0  # frames handed to the fuse worker and not yet fused
        self._in_flight_full = 0  # of them, those prepared in full (``hold``'s argument)
        self.light = 0
        """Frames prepared light (by ``prepare_light``, and without depth where the result says so)."""
        self._current: dict[str, Item | None] = {"prepare": None, "fuse": None}
        self._fusing_light = False
        self._full_s: float | None = None  # running time of a full prepare
        self._interval_s: float | None = None  # running time between submitted frames
        self._last_submit: float | None = None
        self._closed = False
        self._threads = [
            threading.Thread(target=self._supervise, args=(stage, loop), name=f"{name}-{stage}", daemon=True)
            for stage, loop in (("prepare", self._prepare_loop), ("fuse", self._fuse_loop))
        ]
        for t in self._threads:
            t.start()

    # -- the caller's side ---------------------------------------------------------------------
    def submit(self, index: int, data: Any, block: bool = False) -> None:
        """Queue a frame. Full queue: the oldest waiting frame goes to ``on_drop``, or, with
        ``block``, wait until there is room (as fast as possible, nothing dropped)."""
        with self._cond:
            if block:
                while len(self._waiting) >= self.queue_frames and not self._closed:
                    self._cond.wait(0.001)
            item = Item(index, data, time.perf_counter())  # latency counts from here, after any wait
            if self._last_submit is not None:
                self._interval_s = _ema(self._interval_s, item.received - self._last_submit)
            self._last_submit = item.received
            dropped = self._waiting.popleft() if len(self._waiting) >= self.limit else None
            self._waiting.append(item)
            self._cond.notify_all()
        if dropped is not None:
            self._on_drop(dropped)

    @property
    def limit(self) -> int:
        """Frames that may wait before the oldest is dropped: ``queue_frames``, stretched (with
        ``prepare_light``) to the frames that arrive while one is prepared in full, plus one."""
        if self._prepare_light is None:
            return self.queue_frames
        return min(self.queue_frames + MAX_STRETCH, max(self.queue_frames, self._arriving() + 1))

    def _arriving(self) -> int:
        """Frames that arrive while one is prepared in full (0 until both times are measured)."""
        if self._full_s is None or not self._interval_s:
            return 0
        return math.ceil(self._full_s / max(self._interval_s, 1e-3))

    def _overflows(self, waiting: int) -> bool:
        """``waiting`` frames left, and one prepared in full now: the queue would drop one."""
        return waiting + self._arriving() > self.limit

    def drain(self, timeout: float = 300.0) -> bool:
        """Wait until every submitted frame is prepared and fused; False on time-out."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._waiting or self._busy or self._in_flight:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(0.1, left))
        return True

    @property
    def alive(self) -> bool:
        return all(t.is_alive() for t in self._threads)

    def close(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._threads[0].join(timeout=timeout)
        self._handoff.put(None)
        self._threads[1].join(timeout=timeout)

    # -- the workers ---------------------------------------------------------------------------
    def _supervise(self, stage: str, loop) -> None:
        while True:
            try:
                loop()
                return  # closed
            except Exception as e:
                item = self._current[stage]
                log.error("%s worker failed; restarting it", stage, exc_info=(type(e), e, e.__traceback__))
                self.restarts += 1
                with self._cond:
                    if stage == "prepare":
                        self._busy = False
                    elif item is not None:
                        self._in_flight -= 1
                        self._in_flight_full -= not self._fusing_light
                    self._current[stage] = None
                    self._cond.notify_all()
                try:
                    self._on_error(stage, item, e)
                except Exception:
                    log.exception("on_error failed")
                if self._closed:
                    return

    def _prepare_loop(self) -> None:
        while True:
            light = False
            with self._cond:
                if not self._waiting and not self._closed:
                    self._cond.wait(1.0)
                if self._closed:
                    return
                waiting = len(self._waiting)
                light_ok = self._prepare_light is not None and waiting >= max(1, self.queue_frames - 1)
                held = waiting > 0 and self._hold(self._in_flight_full)
                if held and not light_ok:  # a later stage is behind: no frame is taken yet
                    item = None
                else:
                    item = self._waiting.popleft() if self._waiting else None
                    # a backlog goes light while the later stage has a frame with depth, or when one
                    # more frame prepared in full now would make the queue overflow
                    behind = waiting > 1 and (self._mapping(self._in_flight_full) or self._overflows(waiting - 1))
                    light = item is not None and light_ok and (behind or held)
                self._busy = item is not None
                self._current["prepare"] = item
            if held and item is None:
                time.sleep(HOLD_POLL_S)
                continue
            if item is None:
                self._on_idle()
                continue
            started = time.perf_counter()
            prepared = (self._prepare_light if light else self._prepare)(item)
            timings = getattr(prepared, "timings_ms", None)  # the waits, beside the stages' own times
            if timings is not None:
                timings["queue"] = 1000 * (started - item.received)
            light = bool(getattr(prepared, "light", light))  # asked light, it may still come with depth
            if not light and getattr(prepared, "depth", None) is not None:
                self._full_s = _ema(self._full_s, time.perf_counter() - started)
            self.light += light and not getattr(prepared, "behind", False)  # behind: light by design
            with self._cond:
                self._current["prepare"] = None
                if prepared is not None:
                    self._in_flight += 1
                    self._in_flight_full += not light
            if prepared is not None:
                self._handoff.put((item, prepared, light, time.perf_counter()))
            with self._cond:
                self._busy = False
                self._cond.notify_all()

    def _fuse_loop(self) -> None:
        while True:
            job = self._handoff.get()
            if job is None:
                return
            item, prepared, light, handed = job
            self._current["fuse"], self._fusing_light = item, light
            timings = getattr(prepared, "timings_ms", None)
            if timings is not None:
                timings["handoff"] = 1000 * (time.perf_counter() - handed)
            self._fuse(item, prepared)
            with self._cond:
                self._current["fuse"] = None
                self._in_flight -= 1
                self._in_flight_full -= not light
                self._cond.notify_all()
            self._on_idle()


def _ema(mean: float | None, sample: float) -> float:
    return sample if mean is None else mean + EMA * (sample - mean)
