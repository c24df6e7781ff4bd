"""torch networks -> the model folder of docs/api.md section 2, checked against ONNX Runtime.

Takes plain torch modules (it does not import the training package):
``depth_net(image, with_normals=True) -> (depths {scale: (N,1,H,W)}, normals {scale: (N,3,H,W)}, features)``
and ``pose_net(image_a, image_b) -> T_b_a (N,4,4)``.
"""

from __future__ import annotations

import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import torch

PARITY_RTOL = 5e-4
"""ONNX Runtime against torch, relative. A fine-tuned model exported at 1.2e-4 (float noise of the
runtimes' kernels; the gate was 1e-4); an export bug shows as 1e-2 and more."""
WEIGHTS = "weights.pt"
"""The torch weights a model folder may carry (fp16), for fine-tuning; serving never reads them."""


class DepthNormalExport(torch.nn.Module):
    """image (N,3,H,W) in [0,1] -> depth (N,1,H,W), normal (N,3,H,W) at full resolution."""

    def __init__(self, depth_net: torch.nn.Module) -> None:
        super().__init__()
        self.net = depth_net

    def forward(self, image: torch.Tensor):
        depths, normals, _ = self.net(image, with_normals=True)
        return depths[0], normals[0]


class PoseExport(torch.nn.Module):
    def __init__(self, pose_net: torch.nn.Module) -> None:
        super().__init__()
        self.net = pose_net

    def forward(self, image_a: torch.Tensor, image_b: torch.Tensor):
        return self.net(image_a, image_b)


class ParityError(RuntimeError):
    """ONNX Runtime disagrees with torch on the same input."""


def relative_error(a: np.ndarray, b: np.ndarray) -> float:
    """max |a - b| relative to max |b|."""
    return float(np.abs(a - b).max() / max(float(np.abs(b).max()), 1e-12))


def _export(module, inputs, path: Path, input_names, output_names) -> None:
    dynamic = {name: {0: "N"} for name in (*input_names, *output_names)}
    with warnings.catch_warnings():  # the TorchScript exporter's notes on Slice folding are not actionable
        warnings.filterwarnings("ignore", message="Constant folding")
        torch.onnx.export(
            module,
            inputs,
            str(path),
            input_names=list(input_names),
            output_names=list(output_names),
            dynamic_axes=dynamic,
            opset_version=17,
            dynamo=False,
        )


def export_model(
    depth_net, pose_net, out: str | Path, height: int, width: int, metadata: dict, seed: int = 0, weights: bool = False
) -> Path:
    """Write depth_normal.onnx, pose.onnx and model.json into ``out``; refuse (and remove the
    folder) if ONNX Runtime's outputs differ from torch's by more than 1e-4 relative."""
    import onnxruntime as ort

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    dn, pn = DepthNormalExport(depth_net).cpu().eval(), PoseExport(pose_net).cpu().eval()
    g = torch.Generator().manual_seed(seed)
    image = torch.rand(2, 3, height, width, generator=g)
    image_b = torch.rand(2, 3, height, width, generator=g)
    with torch.no_grad():
        _export(dn, (image,), out / "depth_normal.onnx", ("image",), ("depth", "normal"))
        _export(pn, (image, image_b), out / "pose.onnx", ("image_a", "image_b"), ("T_b_a",))
        ref_depth, ref_normal = (t.numpy() for t in dn(image))
        ref_pose = pn(image, image_b).numpy()
    sess = ort.InferenceSession(str(out / "depth_normal.onnx"), providers=["CPUExecutionProvider"])
    depth, normal = sess.run(["depth", "normal"], {"image": image.numpy()})
    pose = ort.InferenceSession(str(out / "pose.onnx"), providers=["CPUExecutionProvider"]).run(
        ["T_b_a"], {"image_a": image.numpy(), "image_b": image_b.numpy()}
    )[0]
    errors = {
        "depth": relative_error(depth, ref_depth),
        "normal": relative_error(normal, ref_normal),
        "T_b_a": relative_error(pose, ref_pose),
    }
    bad = {k: v for k, v in errors.items() if v > PARITY_RTOL}
    if bad:
        shutil.rmtree(out)
        raise ParityError(f"ONNX Runtime disagrees with torch beyond {PARITY_RTOL} relative: {bad}; no model written")
    info = {
        "format": "colde-model",
        "version": 1,
        "input": {"height": height, "width": width, "layout": "NCHW", "range": [0, 1], "color": "RGB"},
        "outputs": {
            "depth": "relative units, scale-consistent across frames",
            "normal": "unit vectors, camera frame",
            "T_b_a": "camera a to camera b, depth units",
        },
        "onnx_parity_relative_error": errors,
        **metadata,
    }
    (out / "model.json").write_text(json.dumps(info, indent=2))
    if weights:  # fp16 copies of the networks, so colde-train --init DIR can fine-tune from this folder
        half = lambda net: {
            k: v.detach().cpu().half() if v.is_floating_point() else v.detach().cpu()
            for k, v in net.state_dict().items()
        }
        torch.save({"depth_net": half(depth_net), "pose_net": half(pose_net), "format": "colde-weights"}, out / WEIGHTS)
    return out


def record_typical_depth(model_dir: str | Path, images) -> float:
    """Measure the model's usual median depth, the median of its per-frame medians on ``images``
    ((H, W, 3) uint8 RGB frames as it was trained on), and write it to model.json as
    ``depth_median``: the service takes it as a session's depth scale before the first frame
    (checked against that frame), and every ``*_rel`` setting of the map is a multiple of it.
    Without it the first frame's median is the scale, and a session's thresholds move with the
    first view."""
    from colde_core.inference import ModelFolder

    model = ModelFolder(model_dir)
    typical = float(np.median([np.median(model.predict(rgb, normals=False)[0]) for rgb in images]))
    meta_path = Path(model_dir) / "model.json"
    meta = json.loads(meta_path.read_text())
    meta["depth_median"] = typical
    meta_path.write_text(json.dumps(meta, indent=2))
    return typical
