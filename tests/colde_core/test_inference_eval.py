"""ONNX Runtime inference on a model folder, and colde-eval depth on it."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from colde_core.eval_cli import main as eval_main
from colde_core.inference import ModelFolder
from colde_core.train.networks import DepthNormalNet, PoseNet
from exporters.onnx_model import export_model


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(0)
    return export_model(DepthNormalNet().eval(), PoseNet().eval(), tmp_path_factory.mktemp("m") / "model", 64, 96, {"note": "untrained"})


def test_predict_resizes_to_and_from_the_model_input(model_dir):
    model = ModelFolder(model_dir)
    assert (model.height, model.width) == (64, 96)
    rgb = np.random.default_rng(0).integers(0, 255, (128, 160, 3), dtype=np.uint8)
    depth, normals = model.predict(rgb)
    assert depth.shape == (128, 160) and depth.dtype == np.float32 and depth.min() > 0
    assert normals.shape == (128, 160, 3) and np.abs(np.linalg.norm(normals, axis=2) - 1).max() < 1e-3
    T = model.predict_pose(rgb, rgb)
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    with pytest.raises(ValueError, match=r"rgb must be an \(H, W, 3\) uint8 RGB image, got float32"):
        model.predict(rgb.astype(np.float32))
    with pytest.raises(FileNotFoundError, match="not a ColDE model folder"):
        ModelFolder(model_dir.parent)


def test_colde_eval_depth_prints_and_writes_the_seven_metrics(model_dir, tiny_seq, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert eval_main(["depth", "--model", str(model_dir), str(tiny_seq), "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "abs_rel" in text and "overall" in text and "ms" in text
    result = json.loads(out.read_text())
    overall = result["overall"]
    assert overall["frames"] == 8
    assert set(result["sequences"]) == {"seq"}
    assert 0 < overall["abs_rel"] < 5 and 0 <= overall["a1"] <= overall["a2"] <= overall["a3"] <= 1
    assert result["speed_ms"]["p50"] > 0


def test_colde_eval_refuses_a_sequence_without_depth(model_dir, tmp_path, capsys):
    import cv2

    for i in range(3):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), np.zeros((64, 96, 3), np.uint8))
    assert eval_main(["depth", "--model", str(model_dir), str(tmp_path)]) == 2
    assert "has no ground-truth depth" in capsys.readouterr().err
