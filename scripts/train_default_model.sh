#!/usr/bin/env bash
# The first step of the shipped default model (models/colde-phantom, v6.1): its depth and normal
# networks, trained from the phantom dataset recipe as they were on a 2-core CPU, resumable (run the
# script again after an interruption and it continues from the run's checkpoints/last.pt):
#   runs/colde-v5-sup: supervised pre-training on the phantom's truth (depth, normals, pose;
#   colde_core/train/supervised.py) with colour jitter, on the randomised-style colons (the
#   orange family held out) and the classic training colons, from random weights (this was v5).
# Then scripts/train_pose_v6.sh teaches PoseNet again from its weights (v6), and
# scripts/ship_model.py makes the int8 copy, scores it and writes models/colde-phantom (v6.1):
#   bash scripts/train_default_model.sh && bash scripts/train_pose_v6.sh \
#     && .venv/bin/python scripts/ship_model.py --run runs/colde-v6-pose --dest models/colde-phantom
# COLDE_SELF_SUPERVISED=1 also runs the paper's three self-supervised stages from its weights
# (runs/colde-v5, --init), as one adapts it to video without ground truth; on the phantom's
# validation colons that run was worse (docs/model-card.md).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
SUP=${COLDE_RUN_SUP:-runs/colde-v5-sup}
RUN=${COLDE_RUN:-runs/colde-v5}
$PY scripts/phantom_dataset.py data/phantom --split train --split train-random --quiet
common=(--data data/phantom/train-random/seed-* data/phantom/train/seed-* --height 128 --width 160 --batch-size 8 --seed 0
        --set frame_gap=3 --set checkpoint_every=50 --precision bf16)
resume=()
[ -f "$SUP/checkpoints/last.pt" ] && resume=(--resume)
sup='[{"name": "0-supervised", "epochs": 2, "lr": 2e-4, "lambdas": [0, 0, 0, 0, 0], "train": ["encoder", "depth_decoder", "normal_decoder", "pose"], "supervised": true, "augment": true},
      {"name": "0-supervised-low-lr", "epochs": 0.5, "lr": 5e-5, "lambdas": [0, 0, 0, 0, 0], "train": ["encoder", "depth_decoder", "normal_decoder", "pose"], "supervised": true, "augment": true}]'
.venv/bin/colde-train "${common[@]}" --out "$SUP" --set "stages=$sup" --max-steps "${COLDE_SUP_STEPS:-1700}" "${resume[@]}"

[ "${COLDE_SELF_SUPERVISED:-0}" = 1 ] || exit 0
stages='[{"name": "1-depth-pose", "epochs": 0.25, "lr": 2e-5, "lambdas": [0.1, 0.1, 0, 0, 0.01], "train": ["encoder", "depth_decoder", "pose"]},
         {"name": "2-normal", "epochs": 0.1, "lr": 2e-5, "lambdas": [0.1, 0.1, 0.1, 0.5, 0.01], "train": ["normal_decoder"]},
         {"name": "3-finetune", "epochs": 0.1, "lr": 1e-5, "lambdas": [0.1, 0.1, 0.005, 0.001, 0.01], "train": ["encoder", "depth_decoder", "normal_decoder", "pose"]}]'
.venv/bin/colde-train "${common[@]}" --out "$RUN" --init "$SUP/checkpoints/last.pt" --resume --set "stages=$stages" "$@"
