"""Torch weights back from a model folder's ONNX files, for ``colde-train --init`` on a folder
that carries no ``weights.pt`` (the shipped model: its int8 ONNX files are all there is).

The exporter folds each batch norm into the convolution before it and names most weights
anonymously, and the int8 files store each weight as int8 values with a scale
(``DequantizeLinear``). So each Conv node is matched to its torch module by the scope it ran
in (``/net/encoder/layer1/layer1.0/conv1/Conv``), its weights dequantized and checked shape by
shape. A folded batch
norm comes back as the identity (weight 1, running mean 0, running variance 1 - eps) with the
folded bias as its bias, so the torch networks compute in eval mode what the ONNX model does; in
training mode a batch norm would renormalise by the batch instead, so a run started from these
weights keeps the batch norms' statistics frozen (``freeze_batch_norm``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn


def _initializers(graph) -> dict[str, np.ndarray]:
    from onnx import numpy_helper

    return {i.name: numpy_helper.to_array(i) for i in graph.initializer}


def _value(name: str, inits: dict[str, np.ndarray], producers: dict) -> np.ndarray | None:
    """The constant an input of the graph carries: an initializer, or a DequantizeLinear of one."""
    if name in inits:
        return inits[name].astype(np.float32)
    node = producers.get(name)
    if node is None or node.op_type != "DequantizeLinear":
        return None
    q, scale = inits.get(node.input[0]), inits.get(node.input[1])
    if q is None or scale is None:
        return None
    zero = inits.get(node.input[2]) if len(node.input) > 2 and node.input[2] else None
    axis = next((a.i for a in node.attribute if a.name == "axis"), 1)
    shape = [1] * q.ndim
    if scale.ndim == 1 and scale.size > 1:
        shape[min(axis, q.ndim - 1)] = -1  # (a bias is 1-D whatever its axis says)
    scale = scale.astype(np.float32).reshape(shape)
    zero = np.zeros_like(scale) if zero is None else zero.astype(np.float32).reshape(shape)
    return (q.astype(np.float32) - zero) * scale


def module_name(node_name: str) -> str | None:
    """The torch module a node of torch's ONNX export ran in, from its scope name:
    ``/net/encoder/layer1/layer1.0/conv1/Conv`` -> ``encoder.layer1.0.conv1`` (each level is
    named relative to the last module that ran; the exporter's wrapper is ``net``)."""
    parts = node_name.strip("/").split("/")[:-1]
    if len(parts) < 2 or parts[0] != "net":
        return None
    out: list[str] = []
    for p in parts[1:]:
        if out and p.startswith(out[-1] + "."):
            out[-1] = p  # a child of a container: its name carries the container's
        else:
            out.append(p)
    return ".".join(out)


def onnx_conv_weights(path: str | Path) -> list[tuple[str, np.ndarray, np.ndarray | None]]:
    """(node name, weight, bias or None) of every Conv node of an ONNX file, in graph order."""
    import onnx

    graph = onnx.load(str(path)).graph
    inits = _initializers(graph)
    producers = {out: n for n in graph.node for out in n.output}
    convs = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        w = _value(node.input[1], inits, producers)
        if w is None:
            raise ValueError(f"{path}: the weights of {node.name or 'a Conv node'} are not constants")
        b = _value(node.input[2], inits, producers) if len(node.input) > 2 and node.input[2] else None
        convs.append((node.name, w, b))
    return convs


def _conv_order(net: nn.Module, *inputs: torch.Tensor) -> list[tuple[nn.Conv2d, nn.BatchNorm2d | None]]:
    """Every Conv2d call of one forward pass in order, each with the batch norm its output feeds."""
    calls: list[tuple[nn.Conv2d, torch.Tensor]] = []
    norms: dict[int, nn.BatchNorm2d] = {}
    hooks = []

    def conv_hook(mod, inp, out) -> None:  # (a hook that returns something replaces the output)
        calls.append((mod, out))

    def norm_hook(mod, inp, out) -> None:
        norms.setdefault(id(inp[0]), mod)

    for m in net.modules():
        if isinstance(m, nn.Conv2d):
            hooks.append(m.register_forward_hook(conv_hook))
        elif isinstance(m, nn.BatchNorm2d):
            hooks.append(m.register_forward_hook(norm_hook))
    try:
        with torch.no_grad():
            net.eval()(*inputs)
    finally:
        for h in hooks:
            h.remove()
    return [(conv, norms.get(id(out))) for conv, out in calls]  # (calls keeps each output alive: ids stay unique)


def load_onnx_weights(net: nn.Module, path: str | Path, *inputs: torch.Tensor) -> int:
    """Copy the Conv weights of the ONNX file at ``path`` into ``net`` (run on ``inputs`` to
    learn which batch norm follows which conv); a batch norm folded into a conv becomes the
    identity plus the folded bias. Each node is matched to its module by its scope name (torch's
    exporter), else by order where the counts agree. Returns how many convolutions were loaded;
    ValueError when the file and the networks do not match."""
    convs = onnx_conv_weights(path)
    order = _conv_order(net, *inputs)
    norm_of = {id(conv): norm for conv, norm in order}
    modules = dict(net.named_modules())
    names = [module_name(n) for n, _, _ in convs]
    if all(n in modules and isinstance(modules[n], nn.Conv2d) for n in names):
        targets = [modules[n] for n in names]  # (convs whose output the export pruned are left as they are)
    elif len(convs) == len(order):
        targets = [conv for conv, _ in order]
    else:
        raise ValueError(
            f"{path}: {len(convs)} convolutions, the networks run {len(order)}, "
            "and their names do not match: not a model of these networks"
        )
    with torch.no_grad():
        for k, ((name, w, b), conv) in enumerate(zip(convs, targets)):
            if tuple(w.shape) != tuple(conv.weight.shape):
                raise ValueError(
                    f"{path}: convolution {k} ({name}) has weights {list(w.shape)}, "
                    f"the networks' {list(conv.weight.shape)}"
                )
            conv.weight.copy_(torch.from_numpy(w))
            bias = torch.from_numpy(b) if b is not None else torch.zeros(conv.out_channels)
            norm = norm_of.get(id(conv))
            if norm is not None:
                norm.weight.fill_(1.0)
                norm.bias.copy_(bias)
                norm.running_mean.zero_()
                norm.running_var.fill_(1.0 - norm.eps)
                if conv.bias is not None:
                    conv.bias.zero_()
            elif conv.bias is not None:
                conv.bias.copy_(bias)
            elif b is not None and np.abs(b).max() > 0:
                raise ValueError(
                    f"{path}: convolution {k} ({name}) has a bias, the networks' has none and no batch norm follows it"
                )
    return len(convs)


def load_model_folder(depth_net: nn.Module, pose_net: nn.Module, folder: str | Path, height: int, width: int) -> None:
    """Both networks' weights from a model folder's ``depth_normal.onnx`` and ``pose.onnx``."""
    folder = Path(folder)
    image = torch.rand(1, 3, height, width)
    load_onnx_weights(depth_net, folder / "depth_normal.onnx", image)
    if not (folder / "pose.onnx").is_file():
        raise FileNotFoundError(f"{folder}: no pose.onnx; the training needs both networks")
    load_onnx_weights(pose_net, folder / "pose.onnx", image, image)


def freeze_batch_norm(*nets: nn.Module) -> None:
    """Every batch norm to eval mode (its statistics as loaded), after ``.train()``."""
    for net in nets:
        for m in net.modules():
            if isinstance(m, (nn.BatchNorm1d, nn.BatchNorm2d, nn.BatchNorm3d)):
                m.eval()
