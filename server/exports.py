"""Mesh downloads that never starve a live stream: each session's mesh is encoded once per mesh
version and format, in a process of its own (OBJ and GLB encoding is Python work that would hold
the GIL the frame workers need), one export at a time; a client asking again for the same version
gets the cached bytes."""

from __future__ import annotations

import multiprocessing
import threading
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from colde_core.meshio import mesh_bytes

_pool: ProcessPoolExecutor | None = None
_pool_lock = threading.Lock()


def _exporter() -> ProcessPoolExecutor:
    """The one export process, started at the first download (spawned: the server's threads are not
    forked into it)."""
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
        return _pool


def shutdown() -> None:
    """Stop the export process (the app's shutdown)."""
    global _pool
    with _pool_lock:
        if _pool is not None:
            _pool.shutdown(wait=False, cancel_futures=True)
            _pool = None


class MeshExports:
    """One session's encoded meshes: ``get(version, vertices, triangles, colors, fmt)`` returns the
    bytes for that mesh version, encoding them (in the export process) only the first time."""

    def __init__(self) -> None:
        self.cache: dict[str, tuple[int, bytes]] = {}
        self.lock = threading.Lock()  # one encoding per session at a time; later askers wait for it
        self.encoded = 0
        """How many encodings were made (a repeated download of one version adds none)."""

    def get(self, version: int, vertices: np.ndarray, triangles: np.ndarray, colors, fmt: str) -> bytes:
        with self.lock:
            hit = self.cache.get(fmt)
            if hit is not None and hit[0] == version:
                return hit[1]
            if fmt == "ply":  # numpy writes it: fast, no GIL-bound loop
                data = mesh_bytes(vertices, triangles, colors, fmt)
            else:
                data = _exporter().submit(mesh_bytes, vertices, triangles, colors, fmt).result()
            self.cache[fmt] = (version, data)
            self.encoded += 1
            return data
