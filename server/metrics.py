"""Process-wide counters and latency histograms, written in Prometheus' text format."""

from __future__ import annotations

import threading
from collections import defaultdict

BUCKETS_MS = (5, 10, 20, 35, 50, 75, 100, 150, 250, 500, 1000, 2500, 5000)


class Histogram:
    def __init__(self) -> None:
        self.counts = [0] * (len(BUCKETS_MS) + 1)
        self.total = 0.0
        self.n = 0

    def observe(self, value_ms: float) -> None:
        for i, edge in enumerate(BUCKETS_MS):
            if value_ms <= edge:
                self.counts[i] += 1
                break
        else:
            self.counts[-1] += 1
        self.total += value_ms
        self.n += 1


class Metrics:
    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.frames = defaultdict(int)  # status -> count
        self.received = 0
        self.stages: dict[str, Histogram] = defaultdict(Histogram)
        self.sessions_created = 0
        self.sessions_active = 0
        self.frame_errors = 0
        """Frames whose handling raised (each answered ``rejected``, logged with its traceback)."""
        self.worker_restarts = 0
        self.snapshot_failures = 0
        self.restore_failures = 0
        self.stream_takeovers = 0
        self.auth_failures = 0
        """Session worker loops that ended on an error and were started again."""

    def error(self, restart: bool = False) -> None:
        with self._lock:
            if restart:
                self.worker_restarts += 1
            else:
                self.frame_errors += 1

    def snapshot_failed(self) -> None:
        with self._lock:
            self.snapshot_failures += 1

    def frame_received(self) -> None:
        with self._lock:
            self.received += 1

    def frame_done(self, status: str, latency_ms: float | None = None, stages: dict[str, float] | None = None) -> None:
        with self._lock:
            self.frames[status] += 1
            if latency_ms is not None:
                self.stages["end_to_end"].observe(latency_ms)
            for name, ms in (stages or {}).items():
                self.stages[name].observe(ms)

    def render(self) -> str:
        with self._lock:
            lines = [
                "# HELP colde_frames_received_total Frames received over websockets.",
                "# TYPE colde_frames_received_total counter",
                f"colde_frames_received_total {self.received}",
                "# HELP colde_frames_total Frames answered, by status (tracked, lost, dropped, rejected).",
                "# TYPE colde_frames_total counter",
            ]
            for status in ("tracked", "lost", "dropped", "rejected", "skipped"):
                lines.append(f'colde_frames_total{{status="{status}"}} {self.frames.get(status, 0)}')
            lines += [
                "# HELP colde_frame_errors_total Frames whose handling raised an exception (answered rejected).",
                "# TYPE colde_frame_errors_total counter",
                f"colde_frame_errors_total {self.frame_errors}",
                "# HELP colde_worker_restarts_total Session worker loops restarted after an error.",
                "# TYPE colde_worker_restarts_total counter",
                f"colde_worker_restarts_total {self.worker_restarts}",
                "# HELP colde_snapshot_failures_total Session snapshots to --data-dir that could not be written.",
                "# TYPE colde_snapshot_failures_total counter",
                f"colde_snapshot_failures_total {self.snapshot_failures}",
                "# HELP colde_restore_failures_total Snapshots that could not be restored (moved aside).",
                "# TYPE colde_restore_failures_total counter",
                f"colde_restore_failures_total {self.restore_failures}",
                "# HELP colde_stream_takeovers_total Websockets that took a session's stream over from an older one.",
                "# TYPE colde_stream_takeovers_total counter",
                f"colde_stream_takeovers_total {self.stream_takeovers}",
                "# HELP colde_auth_failures_total Requests and websockets refused for a missing or wrong token.",
                "# TYPE colde_auth_failures_total counter",
                f"colde_auth_failures_total {self.auth_failures}",
                "# HELP colde_sessions_active Sessions currently open.",
                "# TYPE colde_sessions_active gauge",
                f"colde_sessions_active {self.sessions_active}",
                "# HELP colde_sessions_created_total Sessions created (or restored) since start.",
                "# TYPE colde_sessions_created_total counter",
                f"colde_sessions_created_total {self.sessions_created}",
                "# HELP colde_stage_latency_ms Per-frame latency by pipeline stage, milliseconds.",
                "# TYPE colde_stage_latency_ms histogram",
            ]
            for name, h in sorted(self.stages.items()):
                cumulative = 0
                for edge, c in zip(BUCKETS_MS, h.counts):
                    cumulative += c
                    lines.append(f'colde_stage_latency_ms_bucket{{stage="{name}",le="{edge}"}} {cumulative}')
                lines.append(f'colde_stage_latency_ms_bucket{{stage="{name}",le="+Inf"}} {h.n}')
                lines.append(f'colde_stage_latency_ms_sum{{stage="{name}"}} {h.total:.3f}')
                lines.append(f'colde_stage_latency_ms_count{{stage="{name}"}} {h.n}')
        return "\n".join(lines) + "\n"
