"""int8 QDQ quantization of a model folder: a working, smaller folder that agrees with fp32."""

import json

import numpy as np

from colde_core.inference import ModelFolder
from colde_core.readers import open_sequence
from exporters.quantize import quantize_model


def test_quantized_folder_is_smaller_and_agrees(tiny_model, tiny_seq, tmp_path):
    out = quantize_model(tiny_model, tmp_path / "int8", [str(tiny_seq)], frames=6)
    meta = json.loads((out / "model.json").read_text())
    assert meta["precision"].startswith("int8") and meta["calibration"]["frames"] >= 2
    for name in ("depth_normal.onnx", "pose.onnx"):
        assert (out / name).stat().st_size < 0.4 * (tiny_model / name).stat().st_size
    fp32, int8 = ModelFolder(tiny_model), ModelFolder(out)
    rgb = open_sequence(tiny_seq)[3].rgb
    d32, n32 = fp32.predict(rgb)
    d8, n8 = int8.predict(rgb)
    assert d8.shape == d32.shape and np.all(d8 > 0)
    assert np.median(np.abs(d8 - d32) / d32) < 0.05
    assert np.median(np.abs(np.sum(n8 * n32, axis=-1))) > 0.95
