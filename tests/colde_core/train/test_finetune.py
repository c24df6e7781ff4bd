"""The fine-tuning recipe (``colde-train --finetune``): the anchor to the starting model, frame pairs
chosen by their motion, the photometric watch of the collapse guard, and the recipe run on a clip
from the shipped model, its depth scored before and after with the clip's truth."""

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from colde_core.phantom import PhantomConfig, simulate
from colde_core.train.cli import main as train_main
from colde_core.train.config import load_config
from colde_core.train.data import TripletDataset
from colde_core.train.finetune import anchor_loss
from colde_core.train.guard import CollapseError, CollapseGuard, GuardConfig

ROOT = Path(__file__).resolve().parents[3]
SHIPPED = ROOT / "models" / "colde-phantom"


def test_the_anchor_is_blind_to_scale_and_sees_a_flattened_depth():
    g = torch.Generator().manual_seed(0)
    start = torch.rand(2, 1, 16, 20, generator=g) * 5 + 1
    assert float(anchor_loss(3.7 * start, start)) == pytest.approx(0.0, abs=1e-10)
    flat = torch.full_like(start, float(start.mean()))
    log_var = float(torch.log(start).flatten(1).var(1, unbiased=False).mean())
    assert float(anchor_loss(flat, start)) == pytest.approx(log_var, rel=1e-4)  # all of the start's relief lost
    view = torch.zeros_like(start)
    view[..., :, :10] = 1
    half = start.clone()
    half[..., :, 10:] = 1.0  # wrong only outside the field of view
    assert float(anchor_loss(half * 2, start, view)) == pytest.approx(0.0, abs=1e-10)
    assert float(anchor_loss(half * 2, start)) > 0.01


def test_frame_pairs_are_chosen_by_their_motion(tiny_seq, tmp_path):
    """A clip whose scope rests (each frame shown four times): at gap 1 most pairs do not move;
    the chosen gaps reach across the rest, and a clip that never moves is refused."""
    import cv2

    from colde_core.readers import open_sequence

    seq = open_sequence(tiny_seq)
    still = tmp_path / "resting"
    still.mkdir()
    for i in range(len(seq)):
        for r in range(4):
            cv2.imwrite(str(still / f"{4 * i + r:04d}.png"), cv2.cvtColor(seq[i].rgb, cv2.COLOR_RGB2BGR))
    camera = tiny_seq / "camera.json"
    every = TripletDataset([still], 64, 96, 1, camera=camera)
    chosen = TripletDataset([still], 64, 96, 1, camera=camera, min_motion=0.02, max_gap=8)
    gaps = [g for _, _, g in chosen.index]
    assert {g for _, _, g in every.index} == {1} and len(every) == 4 * len(seq) - 2
    assert 0 < len(chosen) < len(every) and min(gaps) >= 2 and max(gaps) <= 8
    for k, t, g in chosen.index:  # every chosen pair moved: no source is a copy of its target
        assert t // 4 != (t - g) // 4 and t // 4 != (t + g) // 4
    frozen = tmp_path / "frozen"
    frozen.mkdir()
    for i in range(12):
        cv2.imwrite(str(frozen / f"{i:04d}.png"), cv2.cvtColor(seq[0].rgb, cv2.COLOR_RGB2BGR))
    from colde_core.readers import DatasetError

    with pytest.raises(DatasetError, match="no frame moves"):
        TripletDataset([frozen], 64, 96, 1, camera=camera, min_motion=0.02)


def test_the_guard_stops_a_stage_whose_photometric_error_climbs():
    guard = CollapseGuard(GuardConfig(check_every=2, patience=2), "ft-2-depth", 0.1, 100.0)
    depth = torch.rand(2, 1, 8, 8) + 1.0
    guard.check(0, depth)  # before any step: no photometric reading yet
    for v in (0.05, 0.05):
        guard.photometric(v)
    guard.check(2, depth)
    assert guard.start["photo"] == pytest.approx(0.05)
    for v in (0.06, 0.065):  # within 1.5x: no strike
        guard.photometric(v)
    guard.check(4, depth)
    assert guard.strikes == 0
    guard.photometric(0.09)
    guard.check(6, depth)
    guard.photometric(0.1)
    with pytest.raises(CollapseError, match=r"photometric error rose from 0.0500 to 0.1000"):
        guard.check(8, depth)


def test_finetune_needs_a_model_to_start_from(tiny_seq, tmp_path, capsys):
    assert train_main(["--finetune", "--data", str(tiny_seq), "--out", str(tmp_path / "o")]) == 2
    assert "--finetune adapts a trained model: give it with --init" in capsys.readouterr().err
    stages = '[{"name": "a", "epochs": 1, "lr": 1e-5, "lambdas": [0, 0, 0, 0, 0], "train": ["pose"], "anchor": 1.0}]'
    assert train_main(["--data", str(tiny_seq), "--out", str(tmp_path / "p"), "--set", f"stages={stages}"]) == 2
    assert "anchors the depth to the model the run started from: give it with --init" in capsys.readouterr().err
    with pytest.raises(ValueError, match="anchor is a loss weight"):
        load_config(None, {"stages": json.loads(stages.replace("1.0}", "-1}"))})


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    out = tmp_path_factory.mktemp("ft") / "clip"
    simulate(PhantomConfig(seed=2300, frames=14, width=160, height=128, fps=30.0), out, progress=False)
    return out


def test_the_recipe_keeps_the_shipped_models_depth_on_a_clip_without_truth(clip, tmp_path, capsys):
    """``--finetune`` from the shipped model on the clip's frames alone (an image folder: no depth,
    no pose); the depth scored with the clip's truth before and after, both fp32 through the same
    exporter. Stated margin: Abs Rel within 5% of the start's."""
    from colde_core.evaluate import evaluate_depth
    from colde_core.inference import ModelFolder
    from colde_core.train.export import export_model
    from colde_core.train.trainer import Trainer, run_metadata

    data = ["--data", str(clip / "rgb"), "--camera", str(clip / "camera.json")]
    trainer = Trainer(load_config(None, {"height": 128, "width": 160}), [str(clip / "rgb")], tmp_path / "s",
                      init=SHIPPED, camera=clip / "camera.json")  # fmt: skip
    start = export_model(trainer.depth_net, trainer.pose_net, tmp_path / "start", 128, 160, run_metadata(trainer))
    out = tmp_path / "tuned"
    args = ["--init", str(SHIPPED), *data, "--out", str(out), "--finetune", "--max-steps", "6", "--batch-size", "2"]
    assert train_main(args) == 0
    printed = capsys.readouterr().out
    assert "depth at the start: spread" in printed and "photometric error" in printed
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["stage"] for r in log] == ["ft-1-pose"] * 2 + ["ft-2-depth"] * 4
    assert all(r["anchor"] == 0 for r in log[:2]) and 0 <= log[2]["anchor"] < 1e-6  # the start is its own anchor
    before = evaluate_depth(ModelFolder(start), [str(clip)], progress=False)["overall"]["abs_rel"]
    after = evaluate_depth(ModelFolder(out / "model"), [str(clip)], progress=False)["overall"]["abs_rel"]
    assert np.isfinite(before) and after <= 1.05 * before, (before, after)
