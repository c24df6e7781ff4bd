"""What a live session sustains, and the work it sheds when the cores are short.

    budget = Budget()
    budget.note("answered")          # every frame answered tracked, lost or skipped
    budget.note("dropped")           # every frame dropped to stay real-time
    level = budget.update(refined)   # refined: the frames mapped so far; the shedding level now
    budget.describe()                # rates, level, what is shed, "mapping 12 of 20 frames a second"

Over the last ``WINDOW_S`` seconds the session counts the frames it received, answered and
mapped (the refiner's). When more than ``1 - LOW`` of them are dropped, or more than
``1 - MAP_LOW`` were not mapped (the refiner passed them over), it sheds the next step of
``SHED_ORDER``, least harm to the map first; when no more than ``1 - HIGH`` are dropped and no
more than ``1 - MAP_HIGH`` passed over, for ``HOLD_S`` seconds, it takes the last step back.
Nothing is set by hand. The steps touch neither the networks nor the refined frames: only how
often the mesh and the holes are rebuilt (the mesher's process took a quarter of the CPU on a
2-core machine: ``docs/performance.md``).
"""

from __future__ import annotations

import threading
import time
from collections import deque

WINDOW_S = 4.0
LOW, HIGH = 0.92, 0.99
"""Shed a step when fewer than LOW of the window's frames were answered; step back above HIGH."""
MAP_LOW, MAP_HIGH = 0.8, 0.95
"""... or fewer than MAP_LOW of them were mapped; a step back also needs more than MAP_HIGH mapped. A frame passed
over leaves a gap that the next refined frame's tracking must bridge: the live map is made of the refined frames."""
HOLD_S = 8.0
"""A step is kept at least this long, and a step back waits this long after the last change."""
MIN_FRAMES = 20
"""No judgement on fewer frames in the window."""
SHED_ORDER = (
    (3.0, "the mesh and holes rebuilt every 3 s instead of every 1 s"),
    (6.0, "the mesh and holes rebuilt every 6 s"),
)
"""(mesh interval factor, what a person is told), step by step."""


class Budget:
    def __init__(self) -> None:
        self._events: deque[tuple[float, str]] = deque()
        self._refined: deque[tuple[float, int]] = deque()
        self.level = 0
        self._changed = float("-inf")  # no step yet
        self._lock = threading.Lock()

    def note(self, kind: str, now: float | None = None) -> None:
        """One frame ``answered`` or ``dropped``."""
        with self._lock:
            self._events.append((time.monotonic() if now is None else now, kind))

    def _trim(self, now: float) -> None:
        while self._events and now - self._events[0][0] > WINDOW_S:
            self._events.popleft()
        while len(self._refined) > 1 and now - self._refined[0][0] > WINDOW_S:
            self._refined.popleft()

    def update(self, refined: int, now: float | None = None) -> int:
        """The shedding level after the latest frames (``refined``: frames mapped so far)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self._refined.append((now, refined))
            self._trim(now)
            n = len(self._events)
            if n < MIN_FRAMES:
                return self.level
            share = sum(kind == "answered" for _, kind in self._events) / n
            mapped = min(1.0, (self._refined[-1][1] - self._refined[0][1]) / (n - 1))  # n frames, n - 1 steps
            since = now - self._changed
            if (share < LOW or mapped < MAP_LOW) and self.level < len(SHED_ORDER) and since >= HOLD_S / 4:
                self.level, self._changed = self.level + 1, now
            elif share > HIGH and mapped > MAP_HIGH and self.level > 0 and since >= HOLD_S:
                self.level, self._changed = self.level - 1, now
            return self.level

    @property
    def mesh_interval_factor(self) -> float:
        return SHED_ORDER[self.level - 1][0] if self.level else 1.0

    def describe(self, now: float | None = None) -> dict:
        """Frames a second received, answered and mapped over the window; what is shed."""
        now = time.monotonic() if now is None else now
        with self._lock:
            self._trim(now)
            events, refined = list(self._events), list(self._refined)
        span = max(now - events[0][0], 1e-6) if events else 0.0
        received = len(events) / span if span else 0.0
        answered = sum(k == "answered" for _, k in events) / span if span else 0.0
        dt = refined[-1][0] - refined[0][0] if len(refined) > 1 else 0.0
        mapped = min((refined[-1][1] - refined[0][1]) / dt if dt > 0 else 0.0, received)  # a backlog's burst
        shed = [text for _, text in SHED_ORDER[: self.level]]
        return {
            "received_fps": round(received, 1),
            "answered_fps": round(answered, 1),
            "mapped_fps": round(mapped, 1),
            "level": self.level,
            "shedding": shed,
            "summary": f"mapping {mapped:.0f} of {received:.0f} frames a second"
            + (f"; shedding: {'; '.join(shed)}" if shed else ""),
        }
