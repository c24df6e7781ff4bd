"""The ``colde-seq`` version 1 folder (docs/api.md section 1): encoding and writing.

Depth: 16-bit PNG, ``round(depth_mm / 100 * 65535)``, 0 = unknown or deeper than 100 mm.
Normals: 16-bit RGB PNG, ``round((n + 1) / 2 * 65535)``, camera frame.
Reading lives in :mod:`colde_core.readers.colde_seq`.
"""

from __future__ import annotations

import json
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from colde_core import tum
from colde_core.camera import camera_file_json
from colde_core.types import Frame, Intrinsics

DEPTH_MAX_MM = 100.0
FRAME_NAME = "{:06d}.png"
# Huffman-only PNG at level 1: measured on phantom frames, 1.7x faster to encode than
# level 1's default strategy and no larger (filtering + Huffman is all these images gain from).
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY]


def encode_depth(depth_mm: np.ndarray) -> np.ndarray:
    """(H, W) float mm -> uint16 with the contract's scaling; invalid, <= 0 or > 100 mm -> 0."""
    d = np.asarray(depth_mm, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0) & (d <= DEPTH_MAX_MM)
    out = np.zeros(d.shape, dtype=np.uint16)
    out[valid] = np.round(d[valid] / DEPTH_MAX_MM * 65535.0).astype(np.uint16)
    return out


def decode_depth(raw: np.ndarray) -> np.ndarray:
    """uint16 -> (H, W) float32 mm; 0 stays 0 (unknown)."""
    return (raw.astype(np.float32) * np.float32(DEPTH_MAX_MM / 65535.0)).astype(np.float32)


def encode_normals(normals: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """(H, W, 3) unit normals -> uint16 RGB; invalid pixels become 0 (which decodes to (-1,-1,-1))."""
    n = np.clip(np.nan_to_num(normals, nan=-1.0), -1.0, 1.0)
    out = np.round((n + 1.0) / 2.0 * 65535.0).astype(np.uint16)
    if valid is not None:
        out[~valid] = 0
    return out


def decode_normals(raw: np.ndarray) -> np.ndarray:
    """uint16 RGB -> (H, W, 3) float32 normals; all-zero pixels (no normal) -> (0, 0, 0)."""
    n = raw.astype(np.float32) / np.float32(65535.0) * 2.0 - 1.0
    n[np.all(raw == 0, axis=-1)] = 0.0
    return n


def _imwrite(path: Path, image: np.ndarray) -> None:
    if not cv2.imwrite(str(path), image, _PNG_FAST):
        raise OSError(f"could not write {path}")


class SequenceWriter:
    """Writes frames into a ``colde-seq`` folder; call :meth:`close` (or use ``with``) to finish."""

    def __init__(self, root: str | Path, intrinsics: Intrinsics, fps: float, **camera_extra) -> None:
        self.root = Path(root)
        self.intrinsics = intrinsics
        self.root.mkdir(parents=True, exist_ok=True)
        for sub in ("rgb", "depth", "normals"):
            (self.root / sub).mkdir(exist_ok=True)
        with open(self.root / "camera.json", "w") as f:
            json.dump(camera_file_json(intrinsics, fps, **camera_extra), f, indent=2)
        self._poses = open(self.root / "poses.txt", "w")
        self._count = 0
        # PNG encoding releases the GIL: encode on worker threads while the caller renders on.
        self._pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="colde-seq-writer")
        self._pending: list[Future] = []

    def write(self, frame: Frame) -> None:
        if frame.index != self._count:
            raise ValueError(f"frames must be written in order without gaps: expected {self._count}, got {frame.index}")
        h, w = self.intrinsics.height, self.intrinsics.width
        if frame.rgb.shape != (h, w, 3) or frame.rgb.dtype != np.uint8:
            raise ValueError(
                f"frame {frame.index}: rgb must be ({h}, {w}, 3) uint8, got {frame.rgb.shape} {frame.rgb.dtype}"
            )
        if len(self._pending) > 8:  # bound the queue: keep memory flat on long clips
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(self._write_images, frame))
        if frame.T_world_cam is not None:
            self._poses.write(tum.line(frame.index, frame.T_world_cam) + "\n")
        self._count += 1

    def _write_images(self, frame: Frame) -> None:
        name = FRAME_NAME.format(frame.index)
        _imwrite(self.root / "rgb" / name, cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        if frame.depth_mm is not None:
            _imwrite(self.root / "depth" / name, encode_depth(frame.depth_mm))
        if frame.normals is not None:
            valid = np.any(frame.normals != 0, axis=-1)
            _imwrite(self.root / "normals" / name, encode_normals(frame.normals, valid)[..., ::-1])

    def close(self) -> None:
        try:
            for future in self._pending:
                future.result()
        finally:
            self._pool.shutdown()
            self._poses.close()

    def __enter__(self) -> SequenceWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
