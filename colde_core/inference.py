"""The model folder (CONTRACTS.md section 2) through ONNX Runtime: depth, normals, pose.

Frames of any size go in; they are resized to the model's input and the outputs resized
back, so callers work at their camera's resolution.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np

PREFERRED_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider", "OpenVINOExecutionProvider", "CPUExecutionProvider")
"""Chosen automatically in this order from what ONNX Runtime offers here; override with ``providers``."""


def _check_rgb(rgb: np.ndarray, name: str = "rgb") -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"{name} must be an (H, W, 3) uint8 RGB image, got {got}")


class ModelFolder:
    """ONNX Runtime sessions for ``depth_normal.onnx`` and, when present, ``pose.onnx``."""

    def __init__(self, path: str | Path, providers: list[str] | None = None, threads: int | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        meta_path = self.path / "model.json"
        if not (self.path / "depth_normal.onnx").is_file():
            raise FileNotFoundError(f"{self.path}: no depth_normal.onnx (not a ColDE model folder)")
        self.meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        self.providers = providers or [p for p in PREFERRED_PROVIDERS if p in ort.get_available_providers()]
        self.precision = self.meta.get("precision", "fp32")
        self.depth_session = ort.InferenceSession(str(self.path / "depth_normal.onnx"), options, providers=self.providers)
        shape = self.depth_session.get_inputs()[0].shape
        size = self.meta.get("input", {})
        self.height = int(size.get("height") or shape[2])
        self.width = int(size.get("width") or shape[3])
        pose_path = self.path / "pose.onnx"
        self.pose_session = ort.InferenceSession(str(pose_path), options, providers=self.providers) if pose_path.is_file() else None

    def _tensor(self, rgb: np.ndarray) -> np.ndarray:
        if rgb.shape[:2] != (self.height, self.width):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return (rgb.astype(np.float32) / np.float32(255.0)).transpose(2, 0, 1)[None]

    def predict(self, rgb: np.ndarray, timings: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB -> depth (H, W) float32 (relative units) and normals (H, W, 3).

        ``timings``, when given, receives milliseconds for "resize" (both ways) and "net"."""
        _check_rgb(rgb)
        t0 = time.perf_counter()
        x = self._tensor(rgb)
        t1 = time.perf_counter()
        depth, normal = self.depth_session.run(["depth", "normal"], {"image": x})
        t2 = time.perf_counter()
        h, w = rgb.shape[:2]
        depth, normal = depth[0, 0], normal[0].transpose(1, 2, 0)
        if (h, w) != (self.height, self.width):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
            normal = cv2.resize(normal, (w, h), interpolation=cv2.INTER_LINEAR)
            normal /= np.maximum(np.linalg.norm(normal, axis=2, keepdims=True), 1e-6)
        if timings is not None:
            timings["resize"] = timings.get("resize", 0.0) + 1000 * (t1 - t0 + time.perf_counter() - t2)
            timings["net"] = timings.get("net", 0.0) + 1000 * (t2 - t1)
        return depth.astype(np.float32), normal.astype(np.float32)

    def predict_pose(self, rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
        """``T_b_a`` (4, 4) float64: camera a's points into camera b's frame, depth units."""
        if self.pose_session is None:
            raise FileNotFoundError(f"{self.path}: no pose.onnx")
        _check_rgb(rgb_a, "rgb_a")
        _check_rgb(rgb_b, "rgb_b")
        (T,) = self.pose_session.run(["T_b_a"], {"image_a": self._tensor(rgb_a), "image_b": self._tensor(rgb_b)})
        return T[0].astype(np.float64)
