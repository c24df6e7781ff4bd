"""ONNX Runtime inference on a model folder, and colde-eval depth on it."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from colde_core.eval_cli import main as eval_main
from colde_core.inference import ModelFolder
from colde_core.train.export import export_model
from colde_core.train.networks import DepthNormalNet, PoseNet


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    torch.manual_seed(0)
    return export_model(
        DepthNormalNet().eval(), PoseNet().eval(), tmp_path_factory.mktemp("m") / "model", 64, 96, {"note": "untrained"}
    )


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


@pytest.mark.parametrize("providers", [None, ["CPUExecutionProvider"]], ids=["default", "onnxruntime"])
def test_depth_alone_is_the_same_depth_without_the_normal_decoder(model_dir, providers):
    whole = ModelFolder(model_dir, providers=providers, openvino_precision="f32")
    alone = ModelFolder(model_dir, providers=providers, openvino_precision="f32", normals=False)
    rgb = np.random.default_rng(2).integers(0, 255, (128, 160, 3), dtype=np.uint8)
    depth, none = alone.predict(rgb, normals=False)
    assert none is None
    assert np.abs(depth - whole.predict(rgb, normals=False)[0]).max() <= 1e-5 * np.abs(depth).max()
    if providers:  # the graph itself was cut: no normal output left in it
        assert [o.name for o in alone.depth_session.session.get_outputs()] == ["depth"]
    with pytest.raises(ValueError, match="opened with normals=False"):
        alone.predict(rgb)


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


def test_openvino_is_chosen_when_installed_and_agrees_with_onnx_runtime(model_dir):
    pytest.importorskip("openvino")
    auto = ModelFolder(model_dir)
    assert auto.providers == ["OpenVINO"] and auto.fallbacks == {}
    ort_cpu = ModelFolder(model_dir, providers=["CPUExecutionProvider"])
    assert ort_cpu.providers == ["CPUExecutionProvider"] and ort_cpu.runtime_precision == "fp32"
    exact = ModelFolder(model_dir, openvino_precision="f32")
    rgb = np.random.default_rng(1).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    rgb_b = np.roll(rgb, 2, axis=1)
    ref_depth, ref_normals = ort_cpu.predict(rgb)
    depth, normals = exact.predict(rgb)
    assert np.abs(depth - ref_depth).max() <= 1e-4 * np.abs(ref_depth).max()
    assert np.abs(normals - ref_normals).max() < 1e-3
    assert np.allclose(exact.predict_pose(rgb, rgb_b), ort_cpu.predict_pose(rgb, rgb_b), atol=1e-5)
    # bf16 (where the CPU has it) is close, not exact: the accuracy gate in benchmarks/bench.py judges it
    rel = np.abs(auto.predict(rgb)[0] - ref_depth).max() / np.abs(ref_depth).max()
    assert rel < 0.05


def test_a_missing_provider_is_an_error_naming_what_is_there(model_dir):
    with pytest.raises(
        ValueError,
        match=r"provider\(s\) \['NoSuchExecutionProvider'\] not available here; available: \[.*'CPUExecutionProvider'",
    ):
        ModelFolder(model_dir, providers=["NoSuchExecutionProvider"])
    pytest.importorskip("openvino")
    with pytest.raises(ValueError, match="openvino_precision must be bf16 or f32, got 'int4'"):
        ModelFolder(model_dir, openvino_precision="int4")


def test_a_file_openvino_cannot_compile_runs_on_onnx_runtime(model_dir, monkeypatch):
    pytest.importorskip("openvino")
    import colde_core.inference as inference

    real = inference._OpenVinoRunner

    def refuse_pose(path, threads, precision, only=None):
        if path.name == "pose.onnx":
            raise RuntimeError("Exception from src/core: index '0' out of range")
        return real(path, threads, precision, only)

    monkeypatch.setattr(inference, "_OpenVinoRunner", refuse_pose)
    with pytest.warns(UserWarning, match="pose.onnx: OpenVINO could not compile it"):
        model = ModelFolder(model_dir)
    assert model.providers == ["OpenVINO"] and model.fallbacks == {"pose.onnx": "CPUExecutionProvider"}
    rgb = np.random.default_rng(2).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    assert np.allclose(
        model.predict_pose(rgb, rgb),
        ModelFolder(model_dir, providers=["CPUExecutionProvider"]).predict_pose(rgb, rgb),
        atol=1e-5,
    )


def test_openvino_is_compiled_for_no_more_threads_than_the_process_limit(model_dir):
    # Open3D's set_max_threads is oneTBB's process-wide limit, which OpenVINO shares; compiled for
    # more threads than that limit, each inference left memory behind (docs/service.md, "Memory")
    pytest.importorskip("openvino")

    def compiled_threads(model):
        return [
            int(s.compiled.get_property("INFERENCE_NUM_THREADS")) for s in (model.depth_session, model.pose_session)
        ]

    assert compiled_threads(ModelFolder(model_dir, thread_limit=1)) == [1, 1]
    assert compiled_threads(ModelFolder(model_dir, threads=4, thread_limit=1)) == [1, 1]
    assert compiled_threads(ModelFolder(model_dir, threads=1, thread_limit=2)) == [1, 1]
    assert compiled_threads(ModelFolder(model_dir, thread_limit=0)) == compiled_threads(ModelFolder(model_dir))
