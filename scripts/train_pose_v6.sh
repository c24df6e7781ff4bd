#!/usr/bin/env bash
# v6 = v5 with its PoseNet taught again: supervised on the phantom's true relative poses, both
# directions (t -> t - 1 and t -> t + 1, the pairs the service feeds), depth and normal networks
# frozen (their weights are v5's). Resumable: run it again after an interruption.
#   bash scripts/train_pose_v6.sh && .venv/bin/python scripts/ship_model.py --run runs/colde-v6-pose --dest models/colde-phantom
set -euo pipefail
cd "$(dirname "$0")/.."
RUN=${COLDE_RUN:-runs/colde-v6-pose}
resume=()
[ -f "$RUN/checkpoints/last.pt" ] && resume=(--resume)
stage='[{"name": "0-supervised-pose", "epochs": 1, "lr": 1e-4, "lambdas": [0, 0, 0, 0, 0], "train": ["pose"], "supervised": true, "truth": [0, 0, 0, 1], "augment": true}]'
.venv/bin/colde-train --data data/phantom/train-random/seed-* data/phantom/train/seed-* --height 128 --width 160 --batch-size 8 --seed 0 \
  --set frame_gap=1 --set checkpoint_every=50 --precision bf16 --init runs/colde-v5-sup/checkpoints/last.pt \
  --out "$RUN" --set "stages=$stage" --max-steps "${COLDE_POSE_STEPS:-600}" "${resume[@]}"
