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
import os
import queue
import secrets
import shutil
import threading
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from colde_core.types import Distortion, Frame, Intrinsics
from fusion.config import ReconConfig
from fusion.mesher import MeshUpdate
from fusion.reconstruction import REJECTED, Reconstruction
from server.metrics import Metrics

log = logging.getLogger("colde.server")

OUTBOX_LIMIT = 10000


class SessionError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def camera_from_json(value: dict) -> Intrinsics:
    """The contract's camera object -> Intrinsics; errors name the field."""
    if not isinstance(value, dict):
        raise ValueError("camera: expected an object {width, height, K, distortion?}")
    for key in ("width", "height", "K"):
        if key not in value:
            raise ValueError(f"camera.{key}: missing")
    try:
        width, height = int(value["width"]), int(value["height"])
    except (TypeError, ValueError):
        raise ValueError("camera.width / camera.height: expected integers") from None
    try:
        K = np.array(value["K"], dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("camera.K: expected a 3x3 list of numbers") from None
    if K.shape != (3, 3):
        raise ValueError(f"camera.K: expected 3x3, got shape {list(K.shape)}")
    try:
        distortion = Distortion.from_json(value.get("distortion"))
    except ValueError as e:
        raise ValueError(f"camera.distortion: {e}") from None
    try:
        return Intrinsics(width, height, K, distortion)
    except ValueError as e:
        raise ValueError(f"camera: {e}") from None


def camera_to_json(cam: Intrinsics) -> dict:
    return {"width": cam.width, "height": cam.height, "K": cam.K.tolist(), "distortion": cam.distortion.to_json() if cam.distortion else None}


class Outbox:
    """Messages for the session's client, kept until sent; frame messages leave in index order."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop
        self.messages: deque[dict] = deque(maxlen=OUTBOX_LIMIT)
        self.event = asyncio.Event()
        self._lock = threading.Lock()
        self._ready: dict[int, dict] = {}
        self._next = 0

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

    async def send_all(self, send) -> None:
        """Send until cancelled; a message leaves the box only after ``send`` returned."""
        while True:
            self.event.clear()
            while self.messages:
                await send(self.messages[0])
                with self._lock:
                    if self.messages:
                        self.messages.popleft()
            await self.event.wait()


@dataclass
class Item:
    index: int
    data: bytes
    received: float


class Session:
    def __init__(self, sid: str, camera: Intrinsics, model, recon_cfg: ReconConfig, settings, metrics: Metrics, loop: asyncio.AbstractEventLoop, data_dir: Path | None) -> None:
        self.id, self.camera, self.settings, self.metrics = sid, camera, settings, metrics
        self.created = time.time()
        self.last_activity = time.time()
        self.recon = Reconstruction(camera, recon_cfg, model=model, background=True, on_update=self._on_update)
        self.outbox = Outbox(loop)
        self.counts = {"received": 0, "processed": 0, "tracked": 0, "lost": 0, "dropped": 0, "rejected": 0}
        self.state = "waiting"
        """Tracking state of the latest processed frame: waiting, tracked or lost."""
        self.connections = 0
        self.data_dir = data_dir
        self._queue: deque[Item] = deque()
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self._last_snapshot = time.monotonic()
        self._dirty = False
        self._holes_signature = None
        self._recent: deque[tuple[float, float]] = deque(maxlen=200)  # (time, latency ms) of processed frames
        self.latest_images: tuple[int, np.ndarray, np.ndarray | None] | None = None
        """(frame index, RGB, depth) of the newest processed frame, in memory only (see ``preview``)."""
        self._count_lock = threading.Lock()
        self._snapshot_lock = threading.Lock()
        self._lock = threading.Lock()  # the Reconstruction is used by the worker and by snapshot/trajectory readers
        # Two workers, so frame i + 1's decode and networks overlap frame i's tracking and
        # fusion; the one-slot hand-off keeps the order and the backpressure.
        self._fuse_queue: queue.Queue = queue.Queue(maxsize=1)
        self._in_flight = 0
        self._worker = threading.Thread(target=self._run, name=f"colde-prepare-{sid}", daemon=True)
        self._fuser = threading.Thread(target=self._run_fuse, name=f"colde-fuse-{sid}", daemon=True)
        self._worker.start()
        self._fuser.start()

    # -- event-loop side ---------------------------------------------------------------------
    def submit(self, data: bytes) -> None:
        """Queue one encoded frame; when the queue is full the oldest waiting frame is dropped."""
        self.last_activity = time.time()
        self.metrics.frame_received()
        now = time.perf_counter()
        with self._cond:
            index = self.counts["received"]
            self.counts["received"] += 1
            if len(data) > self.settings.max_frame_bytes:
                self._answer(index, REJECTED, error=f"message of {len(data)} bytes is over the {self.settings.max_frame_bytes}-byte limit", received=now)
                return
            if len(self._queue) >= self.settings.queue_frames:
                old = self._queue.popleft()
                self._answer(old.index, "dropped", received=old.received)
            self._queue.append(Item(index, data, now))
            self._cond.notify()

    def drain(self, timeout: float = 300.0) -> MeshUpdate:
        """Block until every queued frame is processed; then a final, up-to-date mesh and report."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while (self._queue or self._busy or self._in_flight) and time.monotonic() < deadline:
                self._cond.wait(0.1)
        with self._lock:
            update = self.recon.finish()
        self._publish_holes(update, force=True)
        self.snapshot()
        return update

    # -- worker thread -----------------------------------------------------------------------
    def _run(self) -> None:
        """First worker: decode and ``Reconstruction.prepare`` (networks), in arrival order."""
        while True:
            with self._cond:
                if not self._queue and not self._closed:
                    self._cond.wait(1.0)
                if self._closed:
                    return
                item = self._queue.popleft() if self._queue else None
                self._busy = item is not None
            if item is not None:
                prepared = self._prepare(item)
                if prepared is not None:
                    with self._cond:
                        self._in_flight += 1
                    self._fuse_queue.put((item, prepared))
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()
            else:
                self._maybe_snapshot()

    def _prepare(self, item: Item):
        t0 = time.perf_counter()
        bgr = cv2.imdecode(np.frombuffer(item.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            self._answer(item.index, REJECTED, error="undecodable image: send one JPEG or PNG per binary message", received=item.received)
            return None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        decode_ms = 1000 * (time.perf_counter() - t0)
        try:
            prepared = self.recon.prepare(Frame(item.index, rgb))
        except Exception as e:  # a bug must not end the session: report it for this frame
            log.exception("session %s frame %d failed", self.id, item.index)
            self._answer(item.index, REJECTED, error=f"internal error: {type(e).__name__}: {e}", received=item.received)
            return None
        prepared.timings_ms["decode"] = decode_ms
        return prepared

    def _run_fuse(self) -> None:
        """Second worker: ``Reconstruction.fuse`` (tracking, integration) and the answer, in order."""
        while True:
            job = self._fuse_queue.get()
            if job is None:
                return
            item, prepared = job
            try:
                self._fuse(item, prepared)
            finally:
                with self._cond:
                    self._in_flight -= 1
                    self._cond.notify_all()
            self._maybe_snapshot()

    def _fuse(self, item: Item, prepared) -> None:
        try:
            with self._lock:
                result = self.recon.fuse(prepared)
        except Exception as e:  # a bug must not end the session: report it for this frame
            log.exception("session %s frame %d failed", self.id, item.index)
            self._answer(item.index, REJECTED, error=f"internal error: {type(e).__name__}: {e}", received=item.received)
            return
        self._dirty = True
        if result.status != REJECTED:
            self.state = result.status
            self.latest_images = (item.index, prepared.rgb, result.depth)
        self._answer(item.index, result.status, result.T_world_cam, result.error, item.received, result.timings_ms)

    def preview(self, part: str) -> tuple[int, bytes] | None:
        """The newest processed frame ("frame": JPEG) or its depth ("depth": colour PNG), small.

        Encoded when a viewer asks, not per frame: the fuse worker only keeps references."""
        latest = self.latest_images
        if latest is None:
            return None
        index, rgb, depth = latest
        h, w = rgb.shape[:2]
        scale = min(1.0, 320 / w)
        size = (max(1, int(w * scale)), max(1, int(h * scale)))
        if part == "frame":
            small = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            return index, cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
        if depth is None:
            return None
        d = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        ok = d > 0
        lo, hi = (np.percentile(d[ok], 2), np.percentile(d[ok], 98)) if ok.any() else (0.0, 1.0)
        norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        colour = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_TURBO)
        colour[~ok] = 0
        return index, cv2.imencode(".png", colour)[1].tobytes()

    def _answer(self, index: int, status: str, T=None, error: str = "", received: float | None = None, stages=None) -> None:
        latency = 1000 * (time.perf_counter() - received) if received is not None else None
        if latency is not None and status in ("tracked", "lost"):
            self._recent.append((time.time(), latency))
        with self._count_lock:
            if status in ("tracked", "lost"):
                self.counts["processed"] += 1
            self.counts[status] += 1
        msg = {
            "type": "frame",
            "index": index,
            "status": status,
            "T_world_cam": [float(x) for x in np.asarray(T).reshape(-1)] if T is not None else None,
            "latency_ms": round(latency, 2) if latency is not None else None,
            "coverage": self.recon.latest.report.coverage,
        }
        if error:
            msg["error" if status == REJECTED else "reason"] = error
        if stages:
            msg["stages_ms"] = {k: round(v, 2) for k, v in stages.items()}
        if status == REJECTED:
            log.info(json.dumps({"event": "frame_rejected", "session": self.id, "index": index, "error": error}))
        self.metrics.frame_done(status, latency if status in ("tracked", "lost") else None, stages)
        self.outbox.frame(index, msg)

    def _on_update(self, update: MeshUpdate) -> None:
        self._publish_holes(update)

    def _publish_holes(self, update: MeshUpdate, force: bool = False) -> None:
        report = update.report
        signature = (tuple((h.id, round(h.area, 1)) for h in report.holes), round(report.coverage.get("fraction", 0.0), 3))
        if not force and signature == self._holes_signature:
            return
        self._holes_signature = signature
        self.outbox.other({"type": "holes", **report.to_json()})

    # -- queries -----------------------------------------------------------------------------
    def live(self) -> dict:
        """Frame rate and latency over the last few seconds of processed frames."""
        now = time.time()
        recent = [(t, ms) for t, ms in list(self._recent) if now - t <= 5.0]
        lat = np.array([ms for _, ms in recent]) if recent else np.zeros(0)
        span = (recent[-1][0] - recent[0][0]) if len(recent) > 1 else 0.0
        return {
            "fps": round((len(recent) - 1) / span, 2) if span > 0 else 0.0,
            "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 1), "p95": round(float(np.percentile(lat, 95)), 1)} if len(lat) else None,
            "last_frame": self.latest_images[0] if self.latest_images else None,
        }

    def describe(self) -> dict:
        latest = self.recon.latest
        return {
            "live": self.live(),
            "session_id": self.id,
            "camera": camera_to_json(self.camera),
            "frames": {k: v for k, v in self.counts.items()},
            "tracking": self.state,
            "segments": len(self.recon.volumes),
            "coverage": latest.report.coverage,
            "holes": len(latest.report.holes),
            "mesh": {"vertices": len(latest.vertices), "triangles": len(latest.triangles), "version": latest.version},
            "connected": self.connections,
            "created": self.created,
            "idle_s": round(time.time() - self.last_activity, 1),
            "depth_scale": self.recon.scale,
            "tracker": self.recon.cfg.tracker.method,
        }

    def trajectory(self) -> tuple[list[int], list[np.ndarray]]:
        with self._lock:
            return list(self.recon.frames), list(self.recon.poses)

    # -- persistence -------------------------------------------------------------------------
    def _maybe_snapshot(self) -> None:
        if self.data_dir is not None and self._dirty and time.monotonic() - self._last_snapshot >= self.settings.snapshot_interval_s:
            self.snapshot()

    def snapshot(self) -> None:
        """Write session.json, state.npz and holes.json atomically under data_dir/sessions/<id>/.

        Any thread (the fuse worker at intervals, ``drain``, shutdown): one at a time."""
        if self.data_dir is None:
            return
        with self._snapshot_lock:
            self._snapshot()

    def _snapshot(self) -> None:
        folder = self.data_dir / "sessions" / self.id
        folder.mkdir(parents=True, exist_ok=True)
        with self._lock:
            state = self.recon.state()
            meta = {"session_id": self.id, "camera": camera_to_json(self.camera), "counts": dict(self.counts), "created": self.created, "saved": time.time()}
            report = self.recon.latest.report.to_json()
        tmp = folder / "state.tmp.npz"
        np.savez(tmp, **state)
        os.replace(tmp, folder / "state.npz")
        for name, value in (("holes.json", report), ("session.json", meta)):
            t = folder / (name + ".tmp")
            t.write_text(json.dumps(value))
            os.replace(t, folder / name)
        self._last_snapshot = time.monotonic()
        self._dirty = False

    def restore(self, folder: Path) -> None:
        meta = json.loads((folder / "session.json").read_text())
        with np.load(folder / "state.npz") as z:
            state = {k: z[k] for k in z.files}
        self.recon.restore(state)
        self.counts.update(meta.get("counts", {}))
        self.created = meta.get("created", self.created)
        self.outbox.start_at(self.counts["received"])
        self.state = "tracked" if self.recon.poses else "waiting"

    def close(self, remove: bool = False) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._worker.join(timeout=10)
        self._fuse_queue.put(None)
        self._fuser.join(timeout=30)
        self.recon.close()
        if remove and self.data_dir is not None:
            shutil.rmtree(self.data_dir / "sessions" / self.id, ignore_errors=True)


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

    def _new(self, sid: str, camera: Intrinsics) -> Session:
        import copy

        s = Session(sid, camera, self.model, copy.deepcopy(self.recon_cfg), self.settings, self.metrics, self.loop, self.data_dir)
        self.sessions[sid] = s
        self.metrics.sessions_created += 1
        self.metrics.sessions_active = len(self.sessions)
        return s

    def create(self, camera: Intrinsics | None) -> Session:
        with self._lock:
            if len(self.sessions) >= self.settings.max_sessions:
                raise SessionError(503, f"server is at its limit of {self.settings.max_sessions} sessions: DELETE one or try later")
            s = self._new(secrets.token_hex(8), camera or self.default_camera())
        log.info(json.dumps({"event": "session_created", "session": s.id, "camera": camera_to_json(s.camera)}))
        return s

    def get(self, sid: str) -> Session:
        s = self.sessions.get(sid)
        if s is None:
            raise SessionError(404, f"no session {sid!r}")
        return s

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
        s.close(remove=True)
        log.info(json.dumps({"event": "session_" + reason, "session": sid}))

    def restore_all(self) -> list[str]:
        if self.data_dir is None or not (self.data_dir / "sessions").is_dir():
            return []
        restored = []
        for folder in sorted((self.data_dir / "sessions").iterdir()):
            if not (folder / "session.json").is_file() or not (folder / "state.npz").is_file():
                continue
            try:
                meta = json.loads((folder / "session.json").read_text())
                s = self._new(folder.name, camera_from_json(meta["camera"]))
                s.restore(folder)
                restored.append(folder.name)
                log.info(json.dumps({"event": "session_restored", "session": folder.name, "frames": s.counts["received"]}))
            except Exception as e:  # one broken snapshot must not stop the server
                log.error(json.dumps({"event": "restore_failed", "session": folder.name, "error": f"{type(e).__name__}: {e}"}))
                self.sessions.pop(folder.name, None)
        return restored

    def expire_idle(self) -> list[str]:
        now = time.time()
        stale = [sid for sid, s in self.sessions.items() if s.connections == 0 and now - s.last_activity > self.settings.idle_timeout_s]
        for sid in stale:
            self.delete(sid, reason="expired")
        return stale

    def snapshot_all(self) -> None:
        for s in list(self.sessions.values()):
            if s._dirty:
                s.snapshot()

    def close_all(self) -> None:
        for s in list(self.sessions.values()):
            s.close()
        self.sessions.clear()
