"""Sessions: one Reconstruction each, fed in order by its own worker thread.

One frame's path: the websocket handler hands the encoded bytes to ``Session.submit`` (the
event loop only queues them); the session's worker thread decodes the image and calls
``Reconstruction.step``; the answer goes through the ``Outbox``, which keeps every message
until a connected client has been sent it, in frame order.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import secrets
import shutil
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from colde_core.camera import camera_from_json, camera_to_json, check_mask, mask_pixels
from colde_core.types import Frame, Intrinsics
from fusion.budget import Budget
from fusion.config import ReconConfig
from fusion.mesher import MeshUpdate
from fusion.pipeline import FramePipeline, Item
from fusion.reconstruction import REJECTED, SKIPPED, Reconstruction
from fusion.report import Timeline, model_summary
from server.exports import MeshExports
from server.frames import decode_frame, preview_image
from server.metrics import Metrics
from server.snapshots import read_snapshot, write_snapshot

log = logging.getLogger("colde.server")

OUTBOX_LIMIT = 10000
SESSION_ID = re.compile(r"(?:[a-z0-9]{1,16}-)?[0-9a-f]{16}")
"""A session id: 16 hex digits, after the server's name and a dash when it has one."""


class SessionError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def session_memory_mb(camera: Intrinsics, voxel_blocks: int, preallocate: bool = True) -> float:
    """What a session's camera costs before any frame beyond the fixed per-session part: the
    undistortion maps (CV_16SC2 + CV_16UC1: 6 bytes a pixel) and the TSDF's voxel budget
    (8^3 voxels of tsdf, weight and colour floats, 20 bytes each), twice where the mesher's
    mirror of the map holds the same budget from its first update (``VolumeConfig.preallocate``)."""
    maps = 6 * camera.width * camera.height if camera.distortion is not None else 0
    return (maps + (2 if preallocate else 1) * voxel_blocks * 512 * 20) / 2**20


def frame_message(
    index: int,
    status: str,
    T=None,
    latency_ms: float | None = None,
    coverage: dict | None = None,
    error: str = "",
    stages: dict | None = None,
) -> dict:
    """The ``frame`` message of docs/api.md section 3."""
    msg = {
        "type": "frame",
        "index": index,
        "status": status,
        "T_world_cam": [float(x) for x in np.asarray(T).reshape(-1)] if T is not None else None,
        "latency_ms": round(latency_ms, 2) if latency_ms is not None else None,
        "coverage": coverage if coverage is not None else {},
    }
    if error:
        msg["error" if status == REJECTED else "reason"] = error
    if stages:
        msg["stages_ms"] = {k: round(v, 2) for k, v in stages.items()}
    return msg


class Outbox:
    """Messages for the session's client, kept until sent; frame messages leave in index order."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.messages: deque[dict] = deque(maxlen=OUTBOX_LIMIT)
        self.event = asyncio.Event()
        self._lock = threading.Lock()
        self._ready: dict[int, dict] = {}
        self._next = 0
        self.ended: tuple[int, str] | None = None
        """(websocket close code, reason) once the session was deleted or expired."""
        self.writer = asyncio.Lock()  # one socket sends at a time: a newer one waits for the old one to stop

    def frame(self, index: int, message: dict) -> None:
        """Any thread: a frame's answer; released once every earlier frame's answer is out."""
        with self._lock:
            self._ready[index] = message
            while self._next in self._ready:
                self.messages.append(self._ready.pop(self._next))
                self._next += 1
        self.loop.call_soon_threadsafe(self.event.set)

    def other(self, message: dict) -> None:
        with self._lock:
            self.messages.append(message)
        self.loop.call_soon_threadsafe(self.event.set)

    def start_at(self, index: int) -> None:
        self._next = index

    def end(self, code: int, reason: str) -> None:
        """Any thread: the session is over; connected clients are closed with this code."""
        self.ended = (code, reason)
        self.loop.call_soon_threadsafe(self.event.set)

    async def send_all(self, send) -> None:
        """Send until cancelled or the session ended; a message leaves the box only after
        ``send`` returned. One caller at a time (``writer``)."""
        async with self.writer:
            await self._send_all(send)

    async def _send_all(self, send) -> None:
        while True:
            self.event.clear()
            while self.messages:
                await send(self.messages[0])
                with self._lock:
                    if self.messages:
                        self.messages.popleft()
            if self.ended is not None:
                return
            await self.event.wait()


class Session:
    def __init__(
        self,
        sid: str,
        camera: Intrinsics,
        model,
        recon_cfg: ReconConfig,
        settings,
        metrics: Metrics,
        loop: asyncio.AbstractEventLoop,
        data_dir: Path | None,
        mask: dict | None = None,
    ) -> None:
        self.id, self.camera, self.settings, self.metrics = sid, camera, settings, metrics
        self.mask = mask
        """The field of view as camera.json writes it (circle or PNG), or None (the whole frame)."""
        self.created = time.time()
        self.last_activity = time.time()
        pixels = mask_pixels(mask, camera.width, camera.height)
        self.recon = Reconstruction(
            camera, recon_cfg, model=model, background=True, on_update=self._on_update, mask=pixels
        )
        self.outbox = Outbox(loop)
        self.counts = {
            "received": 0,
            "processed": 0,
            "tracked": 0,
            "lost": 0,
            "dropped": 0,
            "rejected": 0,
            "skipped": 0,
        }
        self.skip_reason = ""
        self.state = "waiting"
        """Tracking state of the latest processed frame: waiting, tracked or lost."""
        self.connections = 0
        self.data_dir = data_dir
        self._last_snapshot = time.monotonic()
        self._dirty = False
        self._holes_signature = None
        self.recent: deque[tuple[float, float]] = deque(maxlen=200)  # (time, latency ms) of processed frames
        self.latest_images: tuple[int, np.ndarray, np.ndarray | None] | None = None
        """(frame index, RGB, depth) of the newest processed frame, in memory only (see ``preview``)."""
        self._count_lock = threading.Lock()
        self._snapshot_lock = threading.Lock()
        self._lock = threading.Lock()  # the Reconstruction is used by the worker and by snapshot/trajectory readers
        self.resized_from: list[int] | None = None
        """The size of the latest frame that was scaled to the camera's (None: none was)."""
        self.worker_restarts = 0
        self.exports = MeshExports()  # the mesh per version and format, encoded once (server/exports.py)
        self.budget = Budget()  # what it sustains, what it sheds (fusion/budget.py)
        self.timeline = Timeline(keep_pictures=settings.report_pictures)  # for the withdrawal report (fusion/report.py)
        self.model_info = model_summary(model)
        self.stream: asyncio.Event | None = None
        """Set when a newer websocket takes the session's stream over from the one holding it."""
        self.takeovers = 0
        self.restoring = False  # restored from a snapshot, its mesh and holes not rebuilt yet: they answer 503
        self.snapshot_error, self.snapshot_failures = "", 0  # why the last snapshot failed ("": written)
        self.closing = False  # the server is shutting down: frames still arriving are answered dropped
        # decode + networks overlap the previous frame's tracking + fusion; newest frame wins
        self.pipeline = FramePipeline(
            self._prepare,
            self._fuse,
            on_drop=lambda item: self._answer(item.index, "dropped", received=item.received),
            queue_frames=settings.queue_frames,
            on_error=self._worker_failed,
            on_idle=self._idle,
            hold=self.recon.behind,
            prepare_light=lambda item: self._prepare(item, light=True),
            mapping=self.recon.mapping,
            name=f"colde-{sid}",
        )

    # -- event-loop side ---------------------------------------------------------------------
    def submit(self, data: bytes) -> None:
        """Queue one encoded frame; when the queue is full the oldest waiting frame is dropped."""
        self.last_activity = time.time()
        self.metrics.frame_received()
        with self._count_lock:
            index = self.counts["received"]
            self.counts["received"] += 1
        if self.closing:
            self._answer(index, "dropped", error="the server is shutting down", received=time.perf_counter())
            return
        if len(data) > self.settings.max_frame_bytes:
            self._answer(
                index,
                REJECTED,
                error=f"message of {len(data)} bytes is over the {self.settings.max_frame_bytes}-byte limit",
                received=time.perf_counter(),
            )
            return
        self.pipeline.submit(index, data)

    def drain(self, timeout: float = 300.0) -> MeshUpdate:
        """Block until every queued frame is processed; then a final, up-to-date mesh and report."""
        self.pipeline.drain(timeout)
        with self._lock:
            update = self.recon.finish()
        self._publish_holes(update, force=True)
        self._snapshot_quietly()  # a failed snapshot is counted and shown; the client still hears ``end``
        return update

    # -- the pipeline's callbacks (its two worker threads) -------------------------------------
    def _worker_failed(self, stage: str, item: Item | None, e: Exception) -> None:
        """A worker loop ended on an error (the pipeline starts it again): the frame it held is
        answered, the client is told, and it is counted."""
        log.error("session %s: %s worker failed; restarted", self.id, stage)
        self.metrics.error(restart=True)
        self.worker_restarts += 1
        if item is not None:
            self._answer(item.index, REJECTED, error=f"internal error: {type(e).__name__}: {e}", received=item.received)
        self.outbox.other(
            {
                "type": "error",
                "error": f"the session's {stage} worker failed ({type(e).__name__}: {e}) "
                "and was restarted; the frames after it are processed as usual",
            }
        )

    def _prepare(self, item: Item, light: bool = False):
        """Check the header, decode, scale to the camera, then the networks (``light``: PoseNet
        alone, while the map is behind); None if answered here."""
        t0 = time.perf_counter()
        try:
            rgb, refusal, resized_from = decode_frame(item.data, self.camera)  # server/frames.py
            self.resized_from = resized_from or self.resized_from
            if refusal:
                self._answer(item.index, REJECTED, error=refusal, received=item.received)
                return None
            decode_ms = 1000 * (time.perf_counter() - t0)
            prepared = self.recon.prepare(Frame(item.index, rgb), light)
        except Exception as e:  # a bug must not end the session: report it for this frame
            self._failed(item, e)
            return None
        prepared.timings_ms["decode"] = decode_ms
        return prepared

    def _failed(self, item: Item, e: BaseException) -> None:
        """A frame whose handling raised: logged with its traceback, counted, answered rejected."""
        log.error("session %s frame %d failed", self.id, item.index, exc_info=(type(e), e, e.__traceback__))
        self.metrics.error()
        self._answer(item.index, REJECTED, error=f"internal error: {type(e).__name__}: {e}", received=item.received)

    def _fuse(self, item: Item, prepared) -> None:
        try:
            with self._lock:
                result = self.recon.fuse(prepared)
        except Exception as e:  # a bug must not end the session: report it for this frame
            self._failed(item, e)
            return
        self._dirty = True
        if result.status != REJECTED:
            self.state = result.status
            # a frame without depth shows the last with depth, or one computed behind its answer (fusion/live.py)
            shown = (
                (item.index, prepared.rgb, result.depth) if result.depth is not None else self.recon.live.depth_images
            )
            self.latest_images = shown or self.latest_images
            self.timeline.picture(item.index, prepared.rgb)
        if result.status == SKIPPED:
            self.skip_reason = result.error
        self._answer(item.index, result.status, result.T_world_cam, result.error, item.received, result.timings_ms)

    def preview(self, part: str) -> tuple[int, bytes] | None:
        """The newest processed frame ("frame": JPEG) or its depth ("depth": colour PNG), small;
        encoded when a viewer asks, not per frame (``server.frames.preview_image``)."""
        latest = self.latest_images
        return None if latest is None else preview_image(latest, part)

    def _answer(
        self, index: int, status: str, T=None, error: str = "", received: float | None = None, stages=None
    ) -> None:
        latency = 1000 * (time.perf_counter() - received) if received is not None else None
        budget_reason = keep_budget(self, status) if status != REJECTED else ""
        error = error or budget_reason
        if latency is not None and status in ("tracked", "lost"):
            self.recent.append((time.time(), latency))
        with self._count_lock:
            if status in ("tracked", "lost"):
                self.counts["processed"] += 1
            self.counts[status] += 1
        msg = frame_message(index, status, T, latency, self.recon.latest.report.coverage, error, stages)
        arrived = time.time() - (time.perf_counter() - received) if received is not None else time.time()
        self.timeline.frame(index, arrived, status, error)
        if status == REJECTED:
            log.info(json.dumps({"event": "frame_rejected", "session": self.id, "index": index, "error": error}))
        self.metrics.frame_done(status, latency if status in ("tracked", "lost") else None, stages)
        self.outbox.frame(index, msg)

    def _on_update(self, update: MeshUpdate) -> None:
        self.restoring = False
        self._publish_holes(update)

    def _publish_holes(self, update: MeshUpdate, force: bool = False) -> None:
        report = update.report
        signature = (
            tuple((h.id, round(h.area, 1)) for h in report.holes),
            round(report.coverage.get("fraction", 0.0), 3),
        )
        if not force and signature == self._holes_signature:
            return
        self._holes_signature = signature
        self.timeline.covered(self.timeline.time_of(report.frame) or time.time(), report.coverage)
        self.outbox.other({"type": "holes", **report.to_json()})

    # -- persistence -------------------------------------------------------------------------
    def _idle(self) -> None:
        """From the pipeline's workers between frames and, while no frame comes, once a second:
        the frames fused since the last mesh update reach the viewer even when the stream has
        paused (a frame's own update waits for the next frame), and a due snapshot is written."""
        try:
            self.recon.refresh()
        except Exception:  # the next frame's update tries again
            log.exception("session %s: mesh refresh failed", self.id)
        self._maybe_snapshot()

    def _maybe_snapshot(self) -> None:
        """From the pipeline's workers when idle: a due snapshot is written on a thread of its own,
        so that the copy and the write (tens of MB) never hold a frame up."""
        if (
            self.data_dir is not None
            and self._dirty
            and time.monotonic() - self._last_snapshot >= self.settings.snapshot_interval_s
        ):
            if self._snapshot_lock.acquire(blocking=False):  # none in progress
                self._snapshot_lock.release()
                self._last_snapshot = time.monotonic()
                threading.Thread(target=self._snapshot_quietly, name=f"colde-{self.id}-snapshot", daemon=True).start()

    def _snapshot_quietly(self) -> None:
        """A snapshot whose failure is recorded (``snapshot_error``, the metrics, /healthz), not raised."""
        try:
            self.snapshot()
        except Exception as e:
            self.snapshot_failures += 1
            self.snapshot_error = f"{type(e).__name__}: {e}"
            self.metrics.snapshot_failed()
            log.error(json.dumps({"event": "snapshot_failed", "session": self.id, "error": self.snapshot_error}))

    def snapshot(self, only_if_changed: bool = False) -> None:
        """Write session.json, state.npz and holes.json atomically under data_dir/sessions/<id>/.

        Any thread (the fuse worker at intervals, ``drain``, shutdown): one at a time.
        ``only_if_changed``: skip it when no frame was fused since the last one."""
        if self.data_dir is None or (only_if_changed and not self._dirty):
            return
        with self._snapshot_lock:
            self._snapshot()

    def _snapshot(self) -> None:
        folder = self.data_dir / "sessions" / self.id
        folder.mkdir(parents=True, exist_ok=True)
        # the map first, under its own lock alone: the frame path waits for neither the refiner nor the copy
        state = self.recon.state()
        with self._lock:
            meta = {
                "session_id": self.id,
                "camera": camera_to_json(self.camera, self.mask),
                "counts": dict(self.counts),
                "created": self.created,
                "saved": time.time(),
                "owner": self.settings.server_name,
                "timeline": self.timeline.to_json(),
            }
            report = self.recon.latest.report.to_json()
        self.timeline.write_pictures(folder / "pictures")
        write_snapshot(folder, state, meta, report)
        self._last_snapshot = time.monotonic()
        self._dirty = False
        self.snapshot_error = ""

    def restore(self, folder: Path) -> None:
        meta, state = read_snapshot(folder)
        counts = meta.get("counts", {})
        bad = {k: v for k, v in counts.items() if k not in self.counts or not isinstance(v, int) or v < 0}
        if bad or not isinstance(meta.get("created", 0.0), (int, float)):
            raise ValueError(
                f"session.json: counts must be whole numbers of 0 or more ({sorted(self.counts)}), got {bad}"
            )
        self.recon.restore(state)
        self.counts.update(meta.get("counts", {}))
        self.created = meta.get("created", self.created)
        self.timeline = Timeline.from_json(meta.get("timeline", {}), Timeline.read_pictures(folder / "pictures"))
        self.timeline.keep_pictures = self.settings.report_pictures
        self.outbox.start_at(self.counts["received"])
        self.state = "tracked" if self.recon.poses else "waiting"
        self.restoring = bool(self.recon.volumes)  # until the mesher's first update of the restored map

    def close(self, remove: bool = False) -> None:
        self.pipeline.close()
        self.recon.close()
        self.latest_images = None
        if (
            remove
            and self.data_dir is not None
            and snapshot_owner(self.data_dir / "sessions" / self.id) in (None, self.settings.server_name)
        ):
            # with a shared --data-dir, a session another server took over keeps its snapshot
            shutil.rmtree(self.data_dir / "sessions" / self.id, ignore_errors=True)


def keep_budget(session: Session, status: str) -> str:
    """A frame answered ``status`` into the session's budget; the mesher's pace set from its
    level. The reason a dropped frame is given ("" for the others)."""
    session.budget.note("dropped" if status == "dropped" else "answered")
    refiner = session.recon.refiner
    session.budget.update(refiner.refined if refiner is not None else session.counts["processed"])
    session.recon.mesh_interval_factor = session.budget.mesh_interval_factor
    if status != "dropped":
        return ""
    return "the service was behind: " + session.budget.describe()["summary"]


def live_rates(recent: list[tuple[float, float]], latest_images) -> dict:
    """Frame rate and latency over the last 5 s of ``recent`` (time, latency ms) processed frames."""
    now = time.time()
    recent = [(t, ms) for t, ms in recent if now - t <= 5.0]
    lat = np.array([ms for _, ms in recent]) if recent else np.zeros(0)
    span = (recent[-1][0] - recent[0][0]) if len(recent) > 1 else 0.0
    return {
        "fps": round((len(recent) - 1) / span, 2) if span > 0 else 0.0,
        "latency_ms": {
            "p50": round(float(np.percentile(lat, 50)), 1),
            "p95": round(float(np.percentile(lat, 95)), 1),
        }
        if len(lat)
        else None,
        "last_frame": latest_images[0] if latest_images else None,
    }


def describe_session(session: Session) -> dict:
    """The session's state: counts, tracking, coverage, the mesh's size, the camera and the refiner."""
    latest = session.recon.latest
    return {
        "live": live_rates(list(session.recent), session.latest_images),
        "session_id": session.id,
        "camera": camera_to_json(session.camera, session.mask),
        "frames": {k: v for k, v in session.counts.items()},
        "tracking": session.state,
        "skip_reason": session.skip_reason if session.state == SKIPPED else None,
        "segments": len(session.recon.volumes),
        "coverage": latest.report.coverage,
        "holes": len(latest.report.holes),
        "mesh": {
            "vertices": len(latest.vertices),
            "triangles": len(latest.triangles),
            "version": latest.version,
            "blocks": sum(v.blocks for v in list(session.recon.volumes)),
            "encoded": session.exports.encoded,
        },
        "connected": session.connections,
        "created": session.created,
        "idle_s": round(time.time() - session.last_activity, 1),
        "depth_scale": session.recon.scale,
        "resized_from": session.resized_from,
        "resized_to": [session.camera.width, session.camera.height] if session.resized_from else None,
        "undistorted_fov_deg": round(session.recon.camera.fov_deg, 1),
        "fov_narrowed": session.recon.camera.narrowed,
        "worker_restarts": session.worker_restarts,
        "restoring": session.restoring,
        "snapshot": {
            "ok": not session.snapshot_error,
            "error": session.snapshot_error or None,
            "failures": session.snapshot_failures,
        }
        if session.data_dir is not None
        else None,
        "stream_takeovers": session.takeovers,
        "budget": session.budget.describe(),
        "tracker": session.recon.cfg.tracker.method,
        "deferred": session.recon.refiner is not None,
        "refiner": {
            "refined": session.recon.refiner.refined,
            "passed_over": session.recon.refiner.passed_over,
            # refined frames the tracker placed against an anchor of the map (revisits, relocalisations)
            "placed_by_map": getattr(session.recon.tracker, "revisits", 0),
            "waiting": session.recon.refiner.waiting,
            "light": session.pipeline.light,  # frames answered from their motion alone while the map was behind
        }
        if session.recon.refiner
        else None,
    }


def snapshot_owner(folder: Path) -> str | None:
    """The server name recorded in a session's snapshot ("" for a single server), None if none."""
    try:
        return json.loads((folder / "session.json").read_text()).get("owner", "")
    except (OSError, ValueError):
        return None


class Registry:
    """All sessions of the process; created in the app's lifespan."""

    def __init__(self, settings, model, recon_cfg: ReconConfig, metrics: Metrics, loop) -> None:
        self.settings, self.model, self.recon_cfg, self.metrics, self.loop = settings, model, recon_cfg, metrics, loop
        self.sessions: dict[str, Session] = {}
        self.data_dir = Path(settings.data_dir) if settings.data_dir else None
        self._lock = threading.Lock()

    def default_camera(self) -> Intrinsics:
        cam = self.model.meta.get("camera")
        if cam:
            return camera_from_json(cam)
        return Intrinsics.from_fov(self.model.width, self.model.height, 110.0)

    def _new(self, sid: str, camera: Intrinsics, mask=None) -> Session:
        import copy

        s = Session(
            sid,
            camera,
            self.model,
            copy.deepcopy(self.recon_cfg),
            self.settings,
            self.metrics,
            self.loop,
            self.data_dir,
            mask,
        )
        self.sessions[sid] = s
        self.metrics.sessions_created += 1
        self.metrics.sessions_active = len(self.sessions)
        return s

    def create(self, camera: Intrinsics | None, mask: dict | None = None) -> Session:
        camera = camera or self.default_camera()
        need = session_memory_mb(camera, self.recon_cfg.volume.max_blocks, self.recon_cfg.volume.preallocate)
        if need > self.settings.session_memory_mb:
            raise SessionError(
                422,
                f"camera: a {camera.width}x{camera.height} session would need "
                f"about {need:.0f} MB (undistortion maps, the voxel budget and "
                f"the mesher's copy of it), over the {self.settings.session_memory_mb:.0f} "
                "MB per-session budget (--session-memory-mb)",
            )
        with self._lock:
            if len(self.sessions) >= self.settings.max_sessions:
                raise SessionError(
                    503, f"server is at its limit of {self.settings.max_sessions} sessions: DELETE one or try later"
                )
            prefix = f"{self.settings.server_name}-" if self.settings.server_name else ""
            s = self._new(prefix + secrets.token_hex(8), camera, mask)  # the prefix routes it (docs/service.md)
        log.info(json.dumps({"event": "session_created", "session": s.id, "camera": camera_to_json(s.camera)}))
        try:
            s.snapshot()  # with --data-dir the session survives a crash from its first second, not its first snapshot
        except Exception as e:  # nothing is kept that the client was not told about
            self.metrics.snapshot_failed()
            with self._lock:
                self.sessions.pop(s.id, None)
                self.metrics.sessions_active = len(self.sessions)
            s.close(remove=True)
            log.error(json.dumps({"event": "snapshot_failed", "session": s.id, "error": f"{type(e).__name__}: {e}"}))
            raise SessionError(503, f"cannot write the session's snapshot to --data-dir ({type(e).__name__}: {e})")
        return s

    def get(self, sid: str) -> Session:
        s = self.sessions.get(sid)
        if s is None:
            s = self.take_over(sid)
        if s is None:
            raise SessionError(404, f"no session {sid!r}")
        return s

    def take_over(self, sid: str) -> Session | None:
        """A session this server does not hold, whose snapshot in the shared --data-dir another
        server owns (that server died, and the load balancer sent its client here): restore it
        and own it."""
        if self.data_dir is None or not SESSION_ID.fullmatch(sid):
            return None
        folder = self.data_dir / "sessions" / sid
        if not (folder / "session.json").is_file() or not (folder / "state.npz").is_file():
            return None
        if snapshot_owner(folder) in (None, self.settings.server_name):
            return None  # ours and not held: deleted or expired here (a restart restores what it owns)
        with self._lock:
            if sid in self.sessions:
                return self.sessions[sid]
            s = self._restore(folder)
        if s is not None:
            s.snapshot()  # now ours: the owner field says so
            log.info(json.dumps({"event": "session_taken_over", "session": sid, "frames": s.counts["received"]}))
        return s

    def _restore(self, folder: Path) -> Session | None:
        try:
            meta = json.loads((folder / "session.json").read_text())
            cam = camera_from_json(meta["camera"])
            s = self._new(folder.name, cam, check_mask(meta["camera"].get("mask"), cam.width, cam.height))
            s.restore(folder)
            return s
        except Exception as e:  # one broken snapshot must not stop the server: it is set aside, by name
            self.sessions.pop(folder.name, None)
            self.restore_failed(folder, f"{type(e).__name__}: {e}")
            return None

    def restore_failed(self, folder: Path, error: str) -> None:
        """A snapshot that cannot be restored: counted, logged by name, and moved out of the way
        (``<id>.broken-<time>``), kept for a person to look at."""
        self.metrics.restore_failures += 1
        target = folder.with_name(f"{folder.name}.broken-{int(time.time())}")
        try:
            folder.rename(target)
            moved = str(target)
        except OSError:
            moved = ""
        log.error(json.dumps({"event": "restore_failed", "session": folder.name, "error": error, "moved_to": moved}))

    def latest(self) -> Session:
        if not self.sessions:
            raise SessionError(404, "no sessions yet")
        return max(self.sessions.values(), key=lambda s: s.last_activity)

    def delete(self, sid: str, reason: str = "deleted") -> None:
        with self._lock:
            s = self.sessions.pop(sid, None)
            self.metrics.sessions_active = len(self.sessions)
        if s is None:
            raise SessionError(404, f"no session {sid!r}")
        # a connected client hears why, then its websocket is closed with the contract's 4404
        s.outbox.other({"type": "error", "error": f"session {sid} was {reason}"})
        s.outbox.end(4404, f"session {reason}")
        s.close(remove=True)
        log.info(json.dumps({"event": "session_" + reason, "session": sid}))

    def restore_all(self) -> list[str]:
        if self.data_dir is None or not (self.data_dir / "sessions").is_dir():
            return []
        restored = []
        for folder in sorted((self.data_dir / "sessions").iterdir()):
            if not folder.is_dir() or not SESSION_ID.fullmatch(folder.name):
                continue  # set aside earlier, or not ours to read
            if not (folder / "session.json").is_file() or not (folder / "state.npz").is_file():
                missing = [n for n in ("session.json", "state.npz") if not (folder / n).is_file()]
                self.restore_failed(folder, f"missing {missing}")
                continue
            owner = snapshot_owner(folder)
            if owner is not None and owner != self.settings.server_name:
                continue  # another server's (a shared --data-dir): it restores its own, or takes it over on demand
            s = self._restore(folder)  # an unreadable session.json (owner None) fails here: logged, set aside
            if s is not None:
                restored.append(folder.name)
                log.info(
                    json.dumps({"event": "session_restored", "session": folder.name, "frames": s.counts["received"]})
                )
        return restored

    def expire_idle(self) -> list[str]:
        now = time.time()
        stale = [
            sid
            for sid, s in self.sessions.items()
            if s.connections == 0 and now - s.last_activity > self.settings.idle_timeout_s
        ]
        for sid in stale:
            self.delete(sid, reason="expired")
        return stale

    def snapshot_all(self) -> None:
        for s in list(self.sessions.values()):
            s.snapshot(only_if_changed=True)

    def faults(self) -> list[dict]:
        """What is wrong now: each session whose last snapshot failed (``/healthz`` says degraded)."""
        return [
            {"session": s.id, "snapshot": s.snapshot_error, "failures": s.snapshot_failures}
            for s in list(self.sessions.values())
            if s.snapshot_error
        ]

    def drain_all(self, timeout: float = 30.0) -> None:
        """Shutting down: no new frame is queued, and every frame already accepted is answered."""
        for s in list(self.sessions.values()):
            s.closing = True
        for s in list(self.sessions.values()):
            s.pipeline.drain(timeout)

    async def flush_all(self, timeout: float = 5.0) -> None:
        """Wait until each connected session's answers have left its outbox (or ``timeout``)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if not any(s.connections and s.outbox.messages for s in list(self.sessions.values())):
                return
            await asyncio.sleep(0.05)

    def close_all(self) -> None:
        for s in list(self.sessions.values()):
            s.close()
        self.sessions.clear()
