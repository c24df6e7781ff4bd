"""Mesh extraction and hole finding off the per-frame path, in a child process.

Open3D's mesh extraction holds the GIL, so a thread would stall the frame loop; the mesher
runs in its own (spawned) process instead. The parent hands over the voxel blocks touched
since the last update with the tracked trajectory; the child folds them into its mirrors,
extracts the mesh, finds the holes and sends back a ``MeshUpdate``. One update is in flight
at a time, so the hand-over stays small and the newest state always wins.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from fusion.config import ReconConfig
from fusion.freespace import FreeSpace
from fusion.holes import HoleFinder, HoleReport
from fusion.volume import BlockMirror, assemble

_SPAWN_LOCK = threading.Lock()


@dataclass
class MeshUpdate:
    vertices: np.ndarray  # (n, 3) float32, world
    triangles: np.ndarray  # (m, 3) int32
    colors: np.ndarray  # (n, 3) float32 in [0, 1]
    report: HoleReport
    version: int
    timings_ms: dict[str, float] = field(default_factory=dict)

    @classmethod
    def empty(cls) -> MeshUpdate:
        z = np.zeros((0, 3), np.float32)
        return cls(z, np.zeros((0, 3), np.int32), z, HoleReport.empty(), 0)


@dataclass
class Handover:
    """What the per-frame side sends: changed blocks per segment and the trajectory so far."""

    blocks: list[tuple[int, np.ndarray, list[np.ndarray]]]
    poses: np.ndarray  # (N, 4, 4) T_world_cam of tracked frames
    frames: np.ndarray  # (N,) their indices
    version: int
    scale: float  # the session's depth scale (known from its first frame)
    views: list = field(default_factory=list)
    """(T_world_cam, decimated depth (h, w) float16) of the frames fused since the last hand-over
    (all of them in a full one): carved into the free-space grid (the pixels seen too obliquely to
    fuse negated: kept only as wall looked at, ``FreeSpace.looked``)."""
    K_views: np.ndarray | None = None
    """The decimated depth's camera matrix."""
    mm_per_unit: float | None = None
    """The map's metric scale when known (None: the hole finder's lumen prior), and its source."""
    units_source: str = ""


class Outgoing:
    """The per-frame side's record of what the mesher was handed: every fused frame's view (pose and
    decimated depth, for the free-space grid), how many were sent, and the updates' count."""

    def __init__(self, K: np.ndarray, stride: int) -> None:
        self.K_views = K.copy()
        self.K_views[:2] /= stride
        self.stride = stride
        self.views: list[tuple[np.ndarray, np.ndarray]] = []
        self.sent = 0
        self.version = 0

    @property
    def pending(self) -> bool:
        """Views fused since the last hand-over."""
        return len(self.views) > self.sent

    def handover(self, volumes, poses, frames, scale, units, limit: int | None = None) -> Handover:
        """The blocks changed since the last hand-over (at most ``limit`` per segment), the
        trajectory so far and the views not sent yet."""
        blocks = []
        for k, vol in enumerate(volumes):
            keys, values = vol.take_touched(limit)
            if len(keys):
                blocks.append((k, keys, values))
        self.version += 1
        views, self.sent = self.views[self.sent :], len(self.views)
        trajectory = np.array(poses) if poses else np.zeros((0, 4, 4))
        return Handover(
            blocks, trajectory, np.array(frames, np.int64), self.version, scale, views, self.K_views, *units
        )

    def full(self, volumes, latest: Handover, units) -> Handover:
        """Every block and every view, at ``latest``'s trajectory (for a mesher that starts over)."""
        blocks = [(k, *vol.all_blocks()) for k, vol in enumerate(volumes)]
        return Handover(
            blocks, latest.poses, latest.frames, latest.version, latest.scale, list(self.views), self.K_views, *units
        )


class MeshState:
    """The mesher's side: one mirror per map segment and the hole finder."""

    def __init__(self, cfg: ReconConfig) -> None:
        self.cfg = cfg
        self.scale: float | None = None
        self.mirrors: dict[int, BlockMirror] = {}
        self.finder: HoleFinder | None = None
        self.space: FreeSpace | None = None

    def update(self, h: Handover) -> MeshUpdate:
        t0 = time.perf_counter()
        if self.finder is None:  # the first hand-over brings the depth scale
            self.scale = h.scale
            self.finder = HoleFinder(self.cfg.holes, h.scale, h.mm_per_unit, h.units_source)
            if self.cfg.holes.method == "frontier":
                self.space = FreeSpace(
                    self.cfg.holes.space_cell_rel * h.scale,
                    self.cfg.volume.depth_max(h.scale, h.mm_per_unit),
                    fill=self.cfg.holes.ray_fill,
                )
        if self.space is not None:
            for T, depth in h.views:
                self.space.carve(T, depth, h.K_views)
        t_carve = time.perf_counter()
        for segment, keys, values in h.blocks:
            if segment not in self.mirrors:
                spacing = None if self.cfg.holes.sample_rel is None else self.cfg.holes.sample_rel * self.scale
                # the first segment's mirror holds its whole budget from the start, as the frame
                # side's map does (VolumeConfig.preallocate): a full hash map grows by rehashing
                first = segment == 0 and self.cfg.volume.preallocate
                self.mirrors[segment] = BlockMirror(
                    self.cfg.volume,
                    self.scale,
                    sample_spacing=spacing,
                    capacity=self.cfg.volume.max_blocks if first else 4096,
                )
            self.mirrors[segment].update(keys, values)
        vertices, triangles, colors = assemble([p for _, m in sorted(self.mirrors.items()) for p in m.parts()])
        t1 = time.perf_counter()
        mirrors = [m for _, m in sorted(self.mirrors.items())]
        if self.space is not None:
            fresh = [m.fresh_samples() for m in mirrors]  # wall the space has not been told of
            self.space.mark_occupied(np.concatenate(fresh) if fresh else np.zeros((0, 3), np.float32))
        parts = [part for m in mirrors for part in m.sample_parts()]
        total = sum(len(p) for p, _ in parts)
        cap = self.cfg.holes.max_samples
        # the finder reads statistics of the wall: an even share is enough, taken in each chunk
        # (the same share of an unchanged chunk next time, so what was unrolled is kept)
        every = int(np.ceil(total / cap)) if cap and total > cap else 1
        samples = np.concatenate([p[::every] for p, _ in parts]) if parts else np.zeros((0, 3), np.float32)
        keys = np.concatenate([k[::every] for _, k in parts]) if parts else np.zeros(0, np.int64)
        report = self.finder.find(samples, sum(m.area() for m in mirrors), h.poses, h.frames, self.space, keys=keys)
        t2 = time.perf_counter()
        return MeshUpdate(
            vertices,
            triangles,
            colors,
            report,
            h.version,
            {"carve": 1000 * (t_carve - t0), "mesh": 1000 * (t1 - t_carve), "holes": 1000 * (t2 - t1)},
        )


def send_handover(conn, h: Handover) -> None:
    """A small pickled head, then every array as raw bytes: pickling would copy tens of MB while
    holding the GIL (stalling the frame threads); ``send_bytes`` writes the arrays' own memory
    and releases the GIL while it writes."""
    arrays, layout = [], []
    for segment, keys, values in h.blocks:
        layout.append((segment, len(values)))
        arrays += [keys, *values]
    specs = [(a.dtype.str, a.shape) for a in arrays]
    conn.send((layout, specs, h.poses, h.frames, h.version, h.scale, h.views, h.K_views, h.mm_per_unit, h.units_source))
    for a in arrays:
        conn.send_bytes(memoryview(np.ascontiguousarray(a)).cast("B"))


def recv_handover(conn) -> Handover | None:
    head = conn.recv()
    if head is None:
        return None
    layout, specs, poses, frames, version, scale, views, K_views, mm_per_unit, units_source = head
    arrays = iter([np.frombuffer(bytearray(conn.recv_bytes()), np.dtype(d)).reshape(shape) for d, shape in specs])
    blocks = [(segment, next(arrays), [next(arrays) for _ in range(n)]) for segment, n in layout]
    return Handover(blocks, poses, frames, version, scale, views, K_views, mm_per_unit, units_source)


def _child(conn, cfg: ReconConfig) -> None:
    if cfg.holes.mesher_nice and not hasattr(os, "setpriority"):  # elsewhere the parent set it (Mesher)
        os.nice(cfg.holes.mesher_nice)
    state = MeshState(cfg)
    while True:
        try:
            msg = recv_handover(conn)
        except EOFError:
            return
        if msg is None:
            return
        try:
            conn.send(state.update(msg))
        except Exception as e:  # report, keep serving: one bad update must not end the session
            conn.send(RuntimeError(f"mesher: {type(e).__name__}: {e}"))


class Mesher:
    """Parent-side handle. ``background=False`` runs updates inline (tests, tiny jobs).

    The child is spawned (not forked: the parent runs ONNX Runtime and Open3D thread pools),
    so, as with any ``multiprocessing`` user, a script must keep its top level under
    ``if __name__ == "__main__":``.
    """

    @property
    def child_pid(self) -> int | None:
        """The mesher process's pid (None in the foreground or after it ended): for memory figures."""
        return self._proc.pid if self._proc is not None else None

    def __init__(self, cfg: ReconConfig, background: bool = True, on_update=None) -> None:
        """Started before the session's first frame, so the child's start-up (importing Open3D,
        a second or two of one core) is not paid by the first frames."""
        self.cfg, self.on_update = cfg, on_update
        self.latest = MeshUpdate.empty()
        self.error: str | None = None
        self._idle = threading.Event()
        self._idle.set()
        self._closed = False
        self._failed = False
        self.full_state = None
        """Set by the owner: a callable giving a Handover with every block (used after a child failure)."""
        if background:
            ctx = mp.get_context("spawn")
            self._conn, child = ctx.Pipe()
            self._proc = ctx.Process(target=_child, args=(child, cfg), daemon=True, name="colde-mesher")
            with _SPAWN_LOCK:  # the child reads OpenMP's thread count from its environment at import
                saved = os.environ.get("OMP_NUM_THREADS")
                os.environ["OMP_NUM_THREADS"] = str(cfg.holes.mesher_threads)
                try:
                    self._proc.start()
                    if cfg.holes.mesher_nice and hasattr(os, "setpriority"):
                        # from here, not in the child: a spawned child imports its modules before its
                        # own code runs, and those imports would take the cores beside a session's first frames
                        self._lower_priority(cfg.holes.mesher_nice)
                finally:
                    if saved is None:
                        os.environ.pop("OMP_NUM_THREADS")
                    else:
                        os.environ["OMP_NUM_THREADS"] = saved
            child.close()
            self._reader = threading.Thread(target=self._read, daemon=True, name="colde-mesher-reader")
            self._reader.start()
            # Pickling and writing a hand-over (several MB) takes tens of milliseconds: a sender
            # thread does it, so the frame path only queues it.
            self._outgoing: queue.Queue = queue.Queue()
            self._sender = threading.Thread(target=self._send_loop, daemon=True, name="colde-mesher-sender")
            self._sender.start()
            self._state = None
        else:
            self._proc = None
            self._state = MeshState(cfg)

    @property
    def busy(self) -> bool:
        return not self._idle.is_set()

    def submit(self, handover: Handover) -> None:
        """Send an update; the caller checks ``busy`` first (one in flight)."""
        self._idle.clear()
        if self._proc is not None and not self._failed:
            self._outgoing.put(handover)
            return
        if self._state is None:  # the child died: mesh inline from now on, starting from every block
            self._state = MeshState(self.cfg)
            self._proc = None
            handover = self._resend(handover)
        self._deliver(self._state.update(handover))

    def _send_loop(self) -> None:
        while True:
            handover = self._outgoing.get()
            if handover is None:
                return
            try:
                send_handover(self._conn, handover)
            except (OSError, BrokenPipeError) as e:  # the child died: the next submit meshes inline
                self.error = f"mesher process failed ({e}); meshing inline from now on"
                self._failed = True
                self._idle.set()
                return

    def _resend(self, handover: Handover) -> Handover:
        """After losing the child, the new inline state needs every block, not just the latest."""
        return handover if self.full_state is None else self.full_state(handover)

    def wait(self, timeout: float | None = None) -> bool:
        return self._idle.wait(timeout)

    def _deliver(self, result) -> None:
        if isinstance(result, Exception):
            self.error = str(result)
        else:
            self.latest = result
            self.error = None
            if self.on_update is not None:
                self.on_update(result)
        self._idle.set()

    def _lower_priority(self, nice: int) -> None:
        pid = self._proc.pid
        try:
            os.setpriority(os.PRIO_PROCESS, pid, min(19, os.getpriority(os.PRIO_PROCESS, pid) + nice))
        except OSError:  # it exited already: the reader reports that
            pass

    def _read(self) -> None:
        while True:
            try:
                result = self._conn.recv()
            except (EOFError, OSError):
                self._idle.set()
                return
            self._deliver(result)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._proc is not None:
            if not self._failed:
                self._outgoing.put(None)
                self._sender.join(timeout=30)
            try:
                self._conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.kill()
            self._conn.close()
