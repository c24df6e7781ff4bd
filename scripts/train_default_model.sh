#!/usr/bin/env bash
# Train the shipped default model (models/colde-phantom/) from the phantom dataset recipe, as it
# was trained: two runs on this CPU, each resumable (run the script again after an interruption
# and it continues from the run's checkpoints/last.pt).
#   1. runs/colde-phantom: the three stages capped at COLDE_STEPS (1600 / 960 / 1500 steps ran),
#   2. runs/colde-phantom-v3: the three stages again from run 1's weights (--init), with
#      stage 1 six more epochs at lr 1e-4, stage 2 half an epoch, stage 3 one epoch,
#      the networks under bf16 autocast (1.8x faster stage-1 steps on this CPU).
#   bash scripts/train_default_model.sh            # then: see docs/model-card.md for evaluation
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
RUN=${COLDE_RUN:-runs/colde-phantom}
RUN3=${COLDE_RUN3:-runs/colde-phantom-v3}
$PY scripts/phantom_dataset.py data/phantom --split train --split val --split test
common=(--data data/phantom/train/seed-* --height 128 --width 160 --batch-size 4 --seed 0
        --set frame_gap=3 --set checkpoint_every=100)
resume=()
[ -f "$RUN/checkpoints/last.pt" ] && resume=(--resume)
# run 1 trained before stage 1 had a warm-up by default (config.paper_stages): the paper's stages as they were
paper='[{"name": "1-depth-pose", "epochs": 20, "lr": 1e-4, "lambdas": [0.1, 0.1, 0, 0, 0.01], "train": ["encoder", "depth_decoder", "pose"], "warmup": 0},
        {"name": "2-normal", "epochs": 20, "lr": 1e-4, "lambdas": [0.1, 0.1, 0.1, 0.5, 0.01], "train": ["normal_decoder"]},
        {"name": "3-finetune", "epochs": 10, "lr": 1e-5, "lambdas": [0.1, 0.1, 0.005, 0.001, 0.01], "train": ["encoder", "depth_decoder", "normal_decoder", "pose"]}]'
.venv/bin/colde-train "${common[@]}" --out "$RUN" --max-steps "${COLDE_STEPS:-4000}" --set "stages=$paper" "${resume[@]}"

stages='[{"name": "1-depth-pose", "epochs": 6, "lr": 1e-4, "lambdas": [0.1, 0.1, 0, 0, 0.01], "train": ["encoder", "depth_decoder", "pose"]},
         {"name": "2-normal", "epochs": 0.5, "lr": 1e-4, "lambdas": [0.1, 0.1, 0.1, 0.5, 0.01], "train": ["normal_decoder"]},
         {"name": "3-finetune", "epochs": 1, "lr": 1e-5, "lambdas": [0.1, 0.1, 0.005, 0.001, 0.01], "train": ["encoder", "depth_decoder", "normal_decoder", "pose"]}]'
.venv/bin/colde-train "${common[@]}" --out "$RUN3" --init "$RUN/checkpoints/last.pt" --resume \
    --precision bf16 --set "stages=$stages" "$@"   # (its first 216 steps ran in fp32)
