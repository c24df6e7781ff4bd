"""The model folder (docs/api.md section 2) through ONNX Runtime or OpenVINO: depth, normals, pose.

Frames of any size go in; they are resized to the model's input and the outputs resized
back, so callers work at their camera's resolution.

The runtime is chosen from what the machine has, in ``PREFERRED_PROVIDERS`` order: ONNX
Runtime's TensorRT and CUDA providers on a GPU, then OpenVINO on an Intel CPU (ONNX Runtime's
OpenVINO provider, or the OpenVINO runtime itself, "OpenVINO", which the base install brings),
then ONNX Runtime's CPU provider. OpenVINO runs an fp32 model in bf16 where the CPU has it
(AMX / AVX512-BF16) and an int8 QDQ model with its int8 kernels (VNNI / AMX).
"""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import cv2
import numpy as np

OPENVINO = "OpenVINO"
"""The OpenVINO runtime directly (not an ONNX Runtime provider): CPU only here."""
PREFERRED_PROVIDERS = (
    "TensorrtExecutionProvider",
    "CUDAExecutionProvider",
    "OpenVINOExecutionProvider",
    OPENVINO,
    "CPUExecutionProvider",
)
"""Chosen automatically in this order from what is installed here; override with ``providers``."""


def available_providers() -> list[str]:
    import onnxruntime as ort

    found = list(ort.get_available_providers())
    try:
        import openvino  # noqa: F401

        found.append(OPENVINO)
    except ImportError:
        pass
    return found


def depth_only_onnx(path: Path) -> bytes | None:
    """``depth_normal.onnx`` cut to its ``depth`` output (the normal decoder's nodes dropped), or
    None where the ``onnx`` package is not installed (the base install: the whole graph runs)."""
    try:
        import onnx
        from onnx.utils import Extractor
    except ImportError:
        return None
    return Extractor(onnx.load(str(path))).extract_model(["image"], ["depth"]).SerializeToString()


class _OrtRunner:
    def __init__(self, path: Path, providers: list[str], threads: int | None, only: str | None = None) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        if threads:
            options.intra_op_num_threads = threads
        # Idle ONNX Runtime threads spin by default, taking the core that tracking, fusion
        # and the mesher share with the network.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        graph = depth_only_onnx(path) if only == "depth" else None
        self.session = ort.InferenceSession(graph or str(path), options, providers=providers)
        self.input_shape = self.session.get_inputs()[0].shape

    def __call__(self, outputs: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        return self.session.run(outputs, feeds)


class _OpenVinoRunner:
    def __init__(self, path: Path, threads: int | None, precision: str, only: str | None = None) -> None:
        import openvino as ov

        core = ov.Core()
        config = {"PERFORMANCE_HINT": "LATENCY", "INFERENCE_PRECISION_HINT": precision}
        if threads:
            config["INFERENCE_NUM_THREADS"] = threads
        model = core.read_model(str(path))
        if only is not None:  # that output alone: OpenVINO compiles only the nodes it needs
            model = ov.Model([o for o in model.outputs if only in o.get_names()], model.get_parameters(), only)
        # Batch 1, as the pipeline runs it: a static shape lets OpenVINO plan its kernels once.
        model.reshape(
            {i.get_any_name(): [1, *[d.get_length() for d in i.get_partial_shape()[1:]]] for i in model.inputs}
        )
        self.compiled = core.compile_model(model, "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.input_shape = list(self.compiled.inputs[0].get_shape())

    def __call__(self, outputs: list[str], feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        result = self.request.infer(feeds)
        return [result[name].copy() for name in outputs]  # the request reuses its buffers


def default_openvino_precision(model_precision: str) -> str:
    """bf16 for an fp32 model where the CPU computes it natively, else f32 (int8 stays int8)."""
    import openvino as ov

    if model_precision.startswith("fp32") and "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        return "bf16"
    return "f32"


def _check_rgb(rgb: np.ndarray, name: str = "rgb") -> None:
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        got = f"{rgb.dtype} {rgb.shape}" if isinstance(rgb, np.ndarray) else type(rgb).__name__
        raise ValueError(f"{name} must be an (H, W, 3) uint8 RGB image, got {got}")


class ModelFolder:
    """Runtime sessions for ``depth_normal.onnx`` and, when present, ``pose.onnx``.

    ``providers``: ONNX Runtime execution providers in order, or ``["OpenVINO"]`` for the
    OpenVINO runtime; default the first of ``PREFERRED_PROVIDERS`` installed here.
    ``openvino_precision``: "bf16" or "f32" to override OpenVINO's automatic choice.
    ``normals``: False for depth alone (``predict(normals=False)``, fusion's case): the depth
    network is compiled without the normal decoder, which took about 40% of its time on a 2-core
    CPU (OpenVINO prunes it itself; ONNX Runtime needs the ``onnx`` package to cut the graph).
    ``thread_limit``: the process-wide thread limit set with ``open3d.utility.set_max_threads``
    (0 or None: none). It is oneTBB's global limit, and OpenVINO runs on the same oneTBB library:
    an OpenVINO network is compiled for no more threads than that. Compiled for more (its default
    is every core) under a limit of one, each inference left about 75 KB behind and the server grew
    by 70 KB a frame (docs/service.md, "Memory"); compiled for the limit it stays flat, as fast."""

    def __init__(
        self,
        path: str | Path,
        providers: list[str] | None = None,
        threads: int | None = None,
        openvino_precision: str | None = None,
        thread_limit: int | None = None,
        normals: bool = True,
    ) -> None:
        self.path = Path(path)
        self.normals = normals
        meta_path = self.path / "model.json"
        if not (self.path / "depth_normal.onnx").is_file():
            raise FileNotFoundError(f"{self.path}: no depth_normal.onnx (not a ColDE model folder)")
        self.meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        self.precision = self.meta.get("precision", "fp32")
        available = available_providers()
        if providers:
            missing = [p for p in providers if p not in available]
            if missing:
                raise ValueError(f"provider(s) {missing} not available here; available: {available}")
            self.providers = list(providers)
        else:
            self.providers = [next(p for p in PREFERRED_PROVIDERS if p in available)]
            if self.providers[0] != "CPUExecutionProvider" and self.providers[0] != OPENVINO:
                self.providers.append("CPUExecutionProvider")
        short = self.precision.split(" ")[0]
        self.runtime_precision = short
        """What the runtime computes in: the model's precision (fp32, int8), or bf16 on OpenVINO."""
        if self.providers[0] == OPENVINO:
            hint = openvino_precision or default_openvino_precision(self.precision)
            if hint not in ("bf16", "f32"):
                raise ValueError(f"openvino_precision must be bf16 or f32, got {hint!r}")
            self.runtime_precision = "bf16" if hint == "bf16" and short == "fp32" else short

            ov_threads = min(threads or thread_limit, thread_limit) if thread_limit else threads

            def make(p: Path, only: str | None = None):
                try:
                    return _OpenVinoRunner(p, ov_threads, hint, only)
                except RuntimeError as e:  # an operator OpenVINO cannot compile: that file on ONNX Runtime
                    first = str(e).strip().splitlines()[-1][:200] if str(e).strip() else type(e).__name__
                    warnings.warn(
                        f"{p.name}: OpenVINO could not compile it ({first}); running it on ONNX Runtime's CPU provider"
                    )
                    self.fallbacks[p.name] = "CPUExecutionProvider"
                    return _OrtRunner(p, ["CPUExecutionProvider"], threads, only)
        else:
            make = lambda p, only=None: _OrtRunner(p, self.providers, threads, only)
        self.fallbacks: dict[str, str] = {}
        """Files run on another runtime than ``providers[0]``, and which."""
        self.depth_session = make(self.path / "depth_normal.onnx", None if normals else "depth")
        shape = self.depth_session.input_shape
        size = self.meta.get("input", {})
        self.height = int(size.get("height") or shape[2])
        self.width = int(size.get("width") or shape[3])
        pose_path = self.path / "pose.onnx"
        self.pose_session = make(pose_path) if pose_path.is_file() else None
        # One run each now: a runtime's first inference plans its kernels (OpenVINO: ~100 ms),
        # which would otherwise stall a session's first frame.
        blank = np.zeros((self.height, self.width, 3), np.uint8)
        self.predict(blank, normals=normals)
        if self.pose_session is not None:
            self.predict_pose(blank, blank)

    def input_tensor(self, rgb: np.ndarray) -> np.ndarray:
        if rgb.shape[:2] != (self.height, self.width):
            rgb = cv2.resize(rgb, (self.width, self.height), interpolation=cv2.INTER_AREA)
        return (rgb.astype(np.float32) / np.float32(255.0)).transpose(2, 0, 1)[None]

    def predict(
        self, rgb: np.ndarray, timings: dict[str, float] | None = None, normals: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """(H, W, 3) uint8 RGB -> depth (H, W) float32 (relative units) and normals (H, W, 3)
        (None with ``normals=False``: the depth alone, without resizing the normals; fusion's case).

        ``timings``, when given, receives milliseconds for "resize" (both ways) and "net"."""
        _check_rgb(rgb)
        if normals and not self.normals:
            raise ValueError(f"{self.path}: opened with normals=False, so it predicts depth alone")
        t0 = time.perf_counter()
        x = self.input_tensor(rgb)
        t1 = time.perf_counter()
        outputs = self.depth_session(["depth", "normal"] if self.normals else ["depth"], {"image": x})
        t2 = time.perf_counter()
        h, w = rgb.shape[:2]
        depth = outputs[0][0, 0]
        normal = outputs[1][0].transpose(1, 2, 0) if self.normals else None
        if (h, w) != (self.height, self.width):
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_LINEAR)
            if normals:
                normal = cv2.resize(normal, (w, h), interpolation=cv2.INTER_LINEAR)
                normal /= np.maximum(np.linalg.norm(normal, axis=2, keepdims=True), 1e-6)
        if timings is not None:
            timings["resize"] = timings.get("resize", 0.0) + 1000 * (t1 - t0 + time.perf_counter() - t2)
            timings["net"] = timings.get("net", 0.0) + 1000 * (t2 - t1)
        return depth.astype(np.float32), normal.astype(np.float32) if normals else None

    def predict_pose(self, rgb_a: np.ndarray, rgb_b: np.ndarray) -> np.ndarray:
        """``T_b_a`` (4, 4) float64: camera a's points into camera b's frame, depth units."""
        if self.pose_session is None:
            raise FileNotFoundError(f"{self.path}: no pose.onnx")
        _check_rgb(rgb_a, "rgb_a")
        _check_rgb(rgb_b, "rgb_b")
        (T,) = self.pose_session(["T_b_a"], {"image_a": self.input_tensor(rgb_a), "image_b": self.input_tensor(rgb_b)})
        return T[0].astype(np.float64)
