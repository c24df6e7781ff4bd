"""colde-train end to end on a tiny phantom, on CPU: all three stages, the exported model
folder (docs/api.md section 2) through ONNX Runtime, resume, bad input, torchrun."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")

from colde_core.train.cli import main as train_main
from colde_core.train.config import load_config
from colde_core.train.export import PARITY_RTOL
from colde_core.train.trainer import Trainer, run_metadata

TINY = ["--height", "64", "--width", "96", "--batch-size", "2", "--max-steps", "5", "--set", "checkpoint_every=2"]


@pytest.fixture(scope="module")
def trained(tiny_seq, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "run"
    assert train_main(["--data", str(tiny_seq), "--out", str(out), *TINY]) == 0
    return out


def test_three_stages_write_a_contract_model_folder(trained):
    model = trained / "model"
    info = json.loads((model / "model.json").read_text())
    assert info["input"] == {"height": 64, "width": 96, "layout": "NCHW", "range": [0, 1], "color": "RGB"}
    assert [s["name"] for s in info["stages"]] == ["1-depth-pose", "2-normal", "3-finetune"]
    assert all(s["steps"] >= 1 for s in info["stages"]) and info["steps"] == sum(s["steps"] for s in info["stages"])
    assert info["command"].startswith("colde-train --data")
    assert (
        info["train_precision"] == "fp32" and "precision" not in info
    )  # "precision" names the weights' (docs/api.md section 2, quantize)
    assert max(info["onnx_parity_relative_error"].values()) <= PARITY_RTOL
    # the session's depth scale before its first frame: the model's median depth on its training frames
    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence

    seq, net = open_sequence(info["training_data"][0]), ModelFolder(model)
    medians = [float(np.median(net.predict(seq[i].rgb, normals=False)[0])) for i in range(len(seq))]
    assert min(medians) <= info["depth_median"] <= max(medians)

    sess = ort.InferenceSession(str(model / "depth_normal.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["image"]
    assert [o.name for o in sess.get_outputs()] == ["depth", "normal"]
    image = np.random.default_rng(0).random((3, 3, 64, 96), dtype=np.float32)
    depth, normal = sess.run(None, {"image": image})
    assert depth.shape == (3, 1, 64, 96) and depth.dtype == np.float32 and depth.min() > 0
    assert normal.shape == (3, 3, 64, 96) and np.abs(np.linalg.norm(normal, axis=1) - 1).max() < 1e-3

    pose = ort.InferenceSession(str(model / "pose.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in pose.get_inputs()] == ["image_a", "image_b"]
    (T,) = pose.run(["T_b_a"], {"image_a": image, "image_b": image[::-1].copy()})
    assert T.shape == (3, 4, 4) and np.allclose(T[:, 3], [0, 0, 0, 1])


def test_log_has_every_term_per_step(trained):
    rows = [json.loads(line) for line in (trained / "train_log.jsonl").read_text().splitlines()]
    assert len(rows) == json.loads((trained / "model" / "model.json").read_text())["steps"]
    for key in ("loss", "photo", "feat", "depth", "norm", "orth", "smooth", "mask", "s_per_step"):
        assert all(key in r and np.isfinite(r[key]) for r in rows)
    stage2 = [r for r in rows if r["stage"] == "2-normal"]
    assert stage2 and all(r["norm"] > 0 and r["orth"] > 0 for r in stage2)
    stage1 = [r for r in rows if r["stage"] == "1-depth-pose"]
    assert all(r["norm"] == 0 and r["orth"] == 0 for r in stage1)  # lambda3 = lambda4 = 0 in stage 1


def test_stage_two_trains_the_normal_decoder_alone(tiny_seq, tmp_path):
    cfg = load_config(overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 5})
    trainer = Trainer(cfg, [str(tiny_seq)], tmp_path)
    before = {k: v.clone() for k, v in trainer.depth_net.state_dict().items()}
    pose_before = {k: v.clone() for k, v in trainer.pose_net.state_dict().items()}
    trainer.position.stage = 1
    assert trainer._run_stage(1, None)
    after = trainer.depth_net.state_dict()
    changed = {k.split(".")[0] for k in before if not torch.equal(before[k], after[k])}
    assert changed == {"normal_decoder"}
    assert all(torch.equal(pose_before[k], v) for k, v in trainer.pose_net.state_dict().items())


def test_interrupt_and_resume_gives_the_same_weights(tiny_seq, tmp_path):
    cfg = load_config(overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 5, "checkpoint_every": 100})
    straight = Trainer(cfg, [str(tiny_seq)], tmp_path / "a")
    assert straight.run()
    interrupted = Trainer(cfg, [str(tiny_seq)], tmp_path / "b")
    import colde_core.train.trainer as trainer_module

    real_loss, calls = trainer_module.colde_loss, []

    def loss_then_interrupt(*args, **kwargs):  # Ctrl-C arrives during the second step
        calls.append(1)
        if len(calls) == 2:
            interrupted._on_interrupt(None, None)
        return real_loss(*args, **kwargs)

    trainer_module.colde_loss = loss_then_interrupt
    try:
        assert interrupted.run() is False
    finally:
        trainer_module.colde_loss = real_loss
    ckpt = torch.load(tmp_path / "b" / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["position"]["global_step"] == 2
    resumed = Trainer(cfg, [str(tiny_seq)], tmp_path / "b", resume=True)
    assert resumed.run()
    assert resumed.position.global_step == straight.position.global_step
    for k, v in straight.depth_net.state_dict().items():
        assert torch.allclose(v.float(), resumed.depth_net.state_dict()[k].float(), atol=1e-5), k


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--height", "100"], "height must be a positive multiple of 32"),
        (["--set", "loss.nonsense=1"], "unknown key(s) ['nonsense']"),
        (["--set", "frame_gap=10"], "too short for frame gap 10"),
        (["--encoder-weights", "/nonexistent.pth"], "no such file"),
    ],
)
def test_bad_input_fails_before_training(tiny_seq, tmp_path, capsys, extra, message):
    args = ["--data", str(tiny_seq), "--out", str(tmp_path / "o"), *TINY]
    for i in range(0, len(extra), 2):  # later flags win
        args += extra[i : i + 2]
    assert train_main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "checkpoints").exists()


def test_no_frames_found(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert train_main(["--data", str(tmp_path / "empty"), "--out", str(tmp_path / "o"), *TINY]) == 2
    assert "no images" in capsys.readouterr().err


def test_torchrun_trains_data_parallel_on_two_cpu_processes(tiny_seq, tmp_path):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        "29533",
        "-m",
        "colde_core.train.cli",
        "--data",
        str(tiny_seq),
        "--out",
        str(out),
        "--device",
        "cpu",
        *TINY,
    ]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    info = json.loads((out / "model" / "model.json").read_text())
    assert info["world_size"] == 2
    rows = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert len(rows) == info["steps"]  # only rank 0 logs


def test_resume_with_more_steps_goes_on_with_the_last_stage(tiny_seq, tmp_path):
    short = load_config(overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 5, "checkpoint_every": 100})
    first = Trainer(short, [str(tiny_seq)], tmp_path)
    assert first.run()
    done = first.stage_steps
    assert first.position.global_step == sum(done)
    longer = load_config(
        overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 10, "checkpoint_every": 100}
    )
    resumed = Trainer(longer, [str(tiny_seq)], tmp_path, resume=True)
    more = resumed.stage_steps
    assert more[-1] > done[-1]
    before = {k: v.clone() for k, v in resumed.depth_net.state_dict().items()}
    assert resumed.run()
    # Stages 1 and 2 were finished; only the last one goes on, from where it stopped.
    assert resumed.position.global_step == sum(done) + more[-1] - done[-1]
    assert any(not torch.equal(before[k], v) for k, v in resumed.depth_net.state_dict().items())
    rows = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    last_stage = [r["step"] for r in rows if r["stage"] == "3-finetune"]
    assert last_stage == list(range(more[-1]))


def test_a_stage_with_nothing_to_train_is_skipped(tiny_seq, tmp_path, capsys):
    off = {"use_feature": False, "use_depth": False, "use_normal": False, "use_orthogonality": False}
    cfg = load_config(
        overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 5, "checkpoint_every": 100, "loss": off}
    )
    trainer = Trainer(cfg, [str(tiny_seq)], tmp_path)
    assert trainer.run()
    assert (
        "stage 2-normal: no enabled loss term depends on normal_decoder; nothing to train, stage skipped"
        in capsys.readouterr().out
    )
    steps = trainer.stage_steps
    assert trainer.position.global_step == steps[0] + steps[2]
    rows = [json.loads(line) for line in (tmp_path / "train_log.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in rows].count("2-normal") == 0 and [r["stage"] for r in rows].count(
        "3-finetune"
    ) == steps[2]


def test_init_starts_a_fresh_schedule_from_another_runs_weights(trained, tiny_seq, tmp_path):
    source = trained / "checkpoints" / "last.pt"
    weights = torch.load(source, map_location="cpu", weights_only=False)["depth_net"]
    cfg = load_config(overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 3, "checkpoint_every": 100})
    fresh = Trainer(cfg, [str(tiny_seq)], tmp_path / "b", init=source)
    assert fresh.position.global_step == 0
    assert all(torch.equal(v, fresh.depth_net.state_dict()[k]) for k, v in weights.items())
    assert fresh.run()
    assert fresh.position.global_step == sum(fresh.stage_steps)
    assert run_metadata(fresh)["init"] == str(source)
    # --resume with --init: the run's own checkpoint wins, and still names where it started.
    again = Trainer(cfg, [str(tiny_seq)], tmp_path / "b", resume=True, init=tiny_seq / "nothing-here.pt")
    assert again.position.global_step == sum(fresh.stage_steps) and again.init == str(source)


@pytest.mark.parametrize(
    "content, message", [(None, "no such file"), (b"not a checkpoint", "cannot read it as a checkpoint")]
)
def test_init_with_a_bad_file_fails_before_training(tiny_seq, tmp_path, capsys, content, message):
    path = tmp_path / "weights.pt"
    if content is not None:
        path.write_bytes(content)
    assert train_main(["--data", str(tiny_seq), "--out", str(tmp_path / "o"), *TINY, "--init", str(path)]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o" / "checkpoints").exists()


def test_init_with_weights_of_other_networks_is_refused(tiny_seq, tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"depth_net": {"nonsense": torch.zeros(1)}, "pose_net": {}}, path)
    cfg = load_config(overrides={"height": 64, "width": 96, "batch_size": 2, "max_steps": 3})
    with pytest.raises(ValueError, match="weights do not fit these networks"):
        Trainer(cfg, [str(tiny_seq)], tmp_path / "o", init=path)


def test_bf16_autocast_gives_the_fp32_loss_and_float32_outputs(tiny_seq):
    from colde_core.train.data import TripletDataset, collate
    from colde_core.train.networks import DepthNormalNet, PoseNet
    from colde_core.train.objective import colde_loss

    cfg = load_config(overrides={"height": 64, "width": 96})
    batch = collate([TripletDataset([str(tiny_seq)], 64, 96, 1)[i] for i in range(2)])
    torch.manual_seed(0)
    depth_net, pose_net = DepthNormalNet(), PoseNet()
    lambdas = cfg.stages[2].lambdas  # every term on
    full, terms = colde_loss(depth_net, pose_net, batch, cfg.loss, lambdas, 3)
    half, half_terms = colde_loss(depth_net, pose_net, batch, cfg.loss, lambdas, 3, bf16=True)
    assert float(half) == pytest.approx(float(full), rel=0.02)
    assert all(
        half_terms[k] == pytest.approx(terms[k], rel=0.05, abs=1e-4) for k in ("photo", "feat", "depth", "norm", "orth")
    )
    half.backward()
    assert all(p.grad is None or torch.isfinite(p.grad).all() for p in depth_net.parameters())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        depths, normals, _ = depth_net(batch.target)
        T = pose_net(batch.target, batch.target)
    assert depths[0].dtype == normals[0].dtype == T.dtype == torch.float32
    with pytest.raises(ValueError, match="precision must be fp32 or bf16"):
        load_config(overrides={"precision": "fp16"})


def test_training_frames_are_cached_within_the_byte_budget(tiny_seq):
    from colde_core.train.data import TripletDataset

    full = TripletDataset([str(tiny_seq)], 64, 96, 1)
    small = TripletDataset([str(tiny_seq)], 64, 96, 1, cache_bytes=64 * 96 * 3 * 2)  # room for two frames
    for i in range(len(full)):
        a, b = full[i][0], small[i][0]
        assert torch.equal(a, b) and torch.equal(a, full[i][0])  # the cached read is the first read
    assert len(full._cache) == len(full.sequences[0]) and full._cached == len(full._cache) * 64 * 96 * 3
    assert len(small._cache) == 2 and small._cached <= small.cache_bytes


def test_warmup_ramps_the_consistency_weights_but_not_smoothness():
    from colde_core.train.config import StageConfig
    from colde_core.train.trainer import ramped_lambdas

    stage = StageConfig("1", 1, 1e-4, (0.1, 0.2, 0.3, 0.4, 0.01), ("encoder",), warmup=0.5)
    first, mid, after = (ramped_lambdas(stage, s, 100) for s in (0, 24, 60))
    assert first == pytest.approx((0.002, 0.004, 0.006, 0.008, 0.01))
    assert mid == pytest.approx((0.05, 0.1, 0.15, 0.2, 0.01))
    assert after == pytest.approx(stage.lambdas)
    assert ramped_lambdas(StageConfig("3", 1, 1e-5, stage.lambdas, ("encoder",)), 0, 100) == stage.lambdas
    with pytest.raises(ValueError, match="warmup is a share of the stage's steps"):
        load_config(
            overrides={
                "stages": [
                    {"name": "1", "epochs": 1, "lr": 1e-4, "lambdas": [0.1] * 5, "train": ["encoder"], "warmup": 2}
                ]
            }
        )


SUPERVISED = (
    '[{"name": "0-supervised", "epochs": 10, "lr": 1e-3, "lambdas": [0, 0, 0, 0, 0], "train": ["encoder", '
    '"depth_decoder", "normal_decoder", "pose"], "supervised": true, "augment": true}]'
)


def test_supervised_pretraining_learns_the_truth_and_is_recorded(tiny_seq, tmp_path):
    out = tmp_path / "sup"
    args = [
        "--data",
        str(tiny_seq),
        "--out",
        str(out),
        "--height",
        "64",
        "--width",
        "96",
        "--batch-size",
        "2",
        "--max-steps",
        "30",
        "--set",
        "checkpoint_every=100",
        "--set",
        f"stages={SUPERVISED}",
    ]
    assert train_main(args) == 0
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert {"si_depth", "grad", "normal", "pose"} <= set(log[0])
    first, last = np.mean([e["loss"] for e in log[:5]]), np.mean([e["loss"] for e in log[-5:]])
    assert last < 0.8 * first
    meta = json.loads((out / "model" / "model.json").read_text())
    assert (
        meta["pretraining"]["supervised"]
        and meta["pretraining"]["steps"] == 30
        and meta["pretraining"]["unit_mm"] == 10.0
    )


def test_a_supervised_stage_on_video_without_truth_is_refused(tmp_path, capsys):
    import cv2

    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 20, (96, 64))
    for i in range(8):
        writer.write(np.full((64, 96, 3), 40 + 10 * i, np.uint8))
    writer.release()
    args = [
        "--data",
        str(video),
        "--out",
        str(tmp_path / "run"),
        "--height",
        "64",
        "--width",
        "96",
        "--batch-size",
        "2",
        "--max-steps",
        "2",
        "--set",
        f"stages={SUPERVISED}",
    ]
    assert train_main(args) == 2
    err = capsys.readouterr().err
    assert "clip.avi" in err and "no ground-truth depth" in err
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_the_normal_head_always_returns_unit_vectors():
    from colde_core.train.networks import unit_normals

    raw = torch.randn(2, 3, 4, 5)
    raw[0, :, 1, 2] = 0.0
    n = unit_normals(raw)
    assert torch.allclose(n.norm(dim=1), torch.ones(2, 4, 5), atol=1e-5)
    assert n[0, :, 1, 2].tolist() == [0.0, 0.0, -1.0]


def test_auto_mask_sees_the_source_the_loss_chose():
    """A pixel whose only better-than-identity source falls outside the view is masked out."""
    from colde_core.train import losses as L

    photo = torch.tensor([0.1, 0.5]).view(1, 2, 1, 1)  # source 0 matches best but is out of view
    valid = torch.tensor([0.0, 1.0]).view(1, 2, 1, 1)
    identity = torch.tensor([0.3, 0.3]).view(1, 2, 1, 1)
    choose = photo + (1.0 - valid) * 1e3
    assert L.auto_mask(choose, identity).item() == 0.0
    assert L.auto_mask(photo, identity).item() == 1.0  # what the unpenalised minimum said


def test_fine_tune_a_model_folder_on_a_plain_video_and_serve_it(trained, tiny_seq, tmp_path):
    """Your own clip, end to end: an MP4 and its camera.json, colde-train --init MODEL_FOLDER
    (the weights it carries), self-supervised, then the new folder loads for serving."""
    import cv2

    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence

    seq = open_sequence(tiny_seq)
    video = tmp_path / "my_clip.mp4"
    writer = cv2.VideoWriter(
        str(video), cv2.VideoWriter_fourcc(*"mp4v"), 20.0, (seq.intrinsics.width, seq.intrinsics.height)
    )
    for i in range(len(seq)):
        writer.write(cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    camera = tmp_path / "camera.json"
    camera.write_text((tiny_seq / "camera.json").read_text())
    assert (trained / "model" / "weights.pt").is_file()
    out = tmp_path / "tuned"
    assert (
        train_main(
            ["--init", str(trained / "model"), "--data", str(video), "--camera", str(camera), "--out", str(out), *TINY]
        )
        == 0
    )
    info = json.loads((out / "model" / "model.json").read_text())
    assert info["init"] == str(trained / "model" / "weights.pt")
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in log if "loss" in r]
    assert len(losses) >= 5 and all(np.isfinite(losses))  # self-supervised steps on the video alone
    model = ModelFolder(out / "model")
    depth, normals = model.predict(seq[3].rgb)
    assert depth.shape == (seq.intrinsics.height, seq.intrinsics.width) and (depth > 0).all()


def test_init_from_a_folder_without_a_model_says_so(tmp_path, tiny_seq, capsys):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "model.json").write_text("{}")
    assert train_main(["--data", str(tiny_seq), "--out", str(tmp_path / "o"), *TINY, "--init", str(folder)]) == 2
    assert "not a model folder (no weights.pt, no depth_normal.onnx)" in capsys.readouterr().err


def test_an_onnx_only_model_folder_is_read_back_into_the_networks(trained, tiny_seq, tmp_path):
    """A model folder with only its ONNX files (as the shipped model, int8 too): the weights come
    back into the torch networks, which then compute what the ONNX files do; colde-train --init
    fine-tunes from it at its own input size, with the batch norms kept as loaded."""
    import shutil

    from colde_core.inference import ModelFolder
    from colde_core.readers import open_sequence
    from colde_core.train.from_onnx import load_model_folder, module_name
    from colde_core.train.networks import DepthNormalNet, PoseNet
    from exporters.quantize import quantize_model

    assert module_name("/net/encoder/layer1/layer1.0/conv1/Conv") == "encoder.layer1.0.conv1"
    assert module_name("/net/depth_decoder/outconv.0/outconv.0.1/Conv") == "depth_decoder.outconv.0.1"
    seq = open_sequence(tiny_seq)
    fp32 = tmp_path / "fp32"
    shutil.copytree(trained / "model", fp32)
    (fp32 / "weights.pt").unlink()
    int8 = quantize_model(fp32, tmp_path / "int8", [str(tiny_seq)], frames=6)
    for folder, depth_tol, pose_tol in ((fp32, 1e-4, 1e-5), (int8, 0.05, 0.01)):
        onnx_model = ModelFolder(folder, providers=["CPUExecutionProvider"])
        depth_net, pose_net = DepthNormalNet(), PoseNet()
        torch.manual_seed(1)  # other weights than the run's
        load_model_folder(depth_net, pose_net, folder, 64, 96)
        a, b = onnx_model.input_tensor(seq[2].rgb), onnx_model.input_tensor(seq[3].rgb)
        with torch.no_grad():
            depths, normals, _ = depth_net.eval()(torch.from_numpy(a))
            T = pose_net.eval()(torch.from_numpy(a), torch.from_numpy(b))[0].numpy()
        depth, _ = onnx_model.depth_session(["depth", "normal"], {"image": a})
        rel = np.abs(depths[0][0, 0].numpy() / depth[0, 0] - 1)
        assert np.median(rel) < depth_tol, (folder.name, np.median(rel))
        assert np.abs(T - onnx_model.predict_pose(seq[2].rgb, seq[3].rgb)).max() < pose_tol
    out = tmp_path / "tuned"
    assert (
        train_main(
            ["--init", str(int8), "--data", str(tiny_seq), "--out", str(out), "--batch-size", "2", "--max-steps", "3"]
        )
        == 0
    )
    info = json.loads((out / "model" / "model.json").read_text())
    assert "read back from its ONNX files" in info["init"]
    assert info["input"]["height"] == 64 and info["input"]["width"] == 96  # the --init folder's size, none given
    state = torch.load(out / "checkpoints" / "last.pt", weights_only=False)
    assert state["frozen_batch_norm"] is True
    var = [v for k, v in state["depth_net"].items() if k.endswith("running_var")]
    assert var and all(torch.allclose(v, torch.full_like(v, 1 - 1e-5)) for v in var)  # statistics as loaded


def test_the_field_of_view_keeps_the_losses_inside_it(tmp_path):
    """A clip with the scope's round border (camera.json's mask): the dataset carries the view at
    the training size, and no loss reads a pixel outside it."""
    from colde_core.phantom import PhantomConfig, simulate
    from colde_core.train.data import TripletDataset, collate
    from colde_core.train.networks import DepthNormalNet, PoseNet
    from colde_core.train.objective import colde_loss

    seq = tmp_path / "round"
    simulate(
        PhantomConfig(seed=7, frames=6, width=96, height=64, overrides={"appearance.border": 0.8}), seq, progress=False
    )
    data = TripletDataset([str(seq)], 64, 96, 1)
    view = data.views[0]
    assert view is not None and view.shape == (1, 64, 96) and 0.3 < float(view.mean()) < 0.7
    batch = collate([data[i] for i in range(2)])
    assert batch.view.shape == (2, 1, 64, 96)
    cfg = load_config(overrides={"height": 64, "width": 96})
    torch.manual_seed(0)
    depth_net, pose_net = DepthNormalNet(), PoseNet()
    lambdas = cfg.stages[0].lambdas
    # the auto-mask already drops most of a static black border (it matches itself); without it
    # the view is what keeps the border out
    loss_cfg = dataclasses.replace(cfg.loss, auto_mask=False)
    _, terms = colde_loss(depth_net, pose_net, batch, loss_cfg, lambdas, 3)
    assert terms["mask"] <= float(view.mean()) + 1e-6  # nothing outside the view counts
    batch.view = None
    _, whole = colde_loss(depth_net, pose_net, batch, loss_cfg, lambdas, 3)
    assert whole["mask"] > terms["mask"] + 0.1  # without it, the border's pixels would


def test_a_wide_lens_is_trained_on_the_centre_of_its_view(tmp_path):
    """A 140-degree barrel lens with max_fov_deg 110: the dataset's frames and K are those of a
    110-degree pinhole (as fusion undistorts them for the model), and an --init model folder's
    training camera gives the limit when none is set."""
    from colde_core.camera import horizontal_fov_deg
    from colde_core.phantom import PhantomConfig, simulate
    from colde_core.train.data import TripletDataset, collate
    from colde_core.train.trainer import init_fov_deg

    seq = tmp_path / "wide"
    simulate(
        PhantomConfig(
            seed=7,
            frames=4,
            width=96,
            height=64,
            hfov_deg=140.0,
            overrides={"appearance.distortion": ["opencv", [-0.3, 0.08, 0.0, 0.0, 0.0]]},
        ),
        seq,
        progress=False,
    )
    own = TripletDataset([str(seq)], 64, 96, 1)
    narrow = TripletDataset([str(seq)], 64, 96, 1, max_fov_deg=110.0)
    assert horizontal_fov_deg(96, own.pinholes[0].K) == pytest.approx(140.0, abs=0.5)
    assert horizontal_fov_deg(96, narrow.pinholes[0].K) == pytest.approx(110.0, abs=1e-6)
    b_own, b_narrow = collate([own[0]]), collate([narrow[0]])
    assert float(b_narrow.K[0, 0, 0]) / float(b_own.K[0, 0, 0]) == pytest.approx(
        narrow.pinholes[0].K[0, 0] / own.pinholes[0].K[0, 0], rel=1e-5
    )
    # the 140-degree pinhole of its own K reaches past the raw frame at its corners (black);
    # the 110-degree one lies inside it
    dark = lambda b: float((b.target.sum(dim=1) == 0).float().mean())
    assert dark(b_own) > 0.02 and dark(b_narrow) < 0.002
    folder = tmp_path / "model"
    folder.mkdir()
    (folder / "model.json").write_text(
        json.dumps({"camera": {"width": 288, "height": 224, "K": [[100.83, 0, 143.5], [0, 100.83, 111.5], [0, 0, 1]]}})
    )
    assert init_fov_deg(folder) == pytest.approx(110.0, abs=0.1)
    assert init_fov_deg(None) is None and init_fov_deg(tmp_path / "nothing") is None


def test_a_run_made_to_collapse_stops_with_a_clear_message_and_exports_nothing(trained, tiny_seq, tmp_path, capsys):
    """The collapse guard: fine-tuning at a learning rate far too high turns the depth into a constant
    at the clamp; the stage stops, names what collapsed, and no model folder is written. The same run
    at a sane rate finishes, and an --init run prints the depth at its start and end."""
    stage = (
        '[{"name": "1-depth-pose", "epochs": 50, "lr": %s, "lambdas": [0.1, 0.1, 0, 0, 0.01], '
        '"train": ["encoder", "depth_decoder", "pose"]}]'
    )
    common = ["--init", str(trained / "model"), "--data", str(tiny_seq), "--height", "64", "--width", "96"]
    common += ["--batch-size", "2", "--max-steps", "40", "--set", "checkpoint_every=10"]
    out = tmp_path / "collapsing"
    assert train_main([*common, "--out", str(out), "--set", f"stages={stage % '1.0'}"]) == 3
    err = capsys.readouterr().err
    assert "collapsed at step" in err and "nothing exported" in err and "at the clamp" in err
    assert not (out / "model").exists()
    sane = tmp_path / "sane"
    assert train_main([*common, "--max-steps", "10", "--out", str(sane), "--set", f"stages={stage % '1e-4'}"]) == 0
    assert (sane / "model" / "depth_normal.onnx").is_file()
    assert "depth at the start: spread" in capsys.readouterr().out
