#!/usr/bin/env bash
# Train the shipped default model (models/colde-phantom/) from the phantom dataset recipe.
# Resumable: run it again after an interruption and it continues from runs/colde-phantom/checkpoints.
#   bash scripts/train_default_model.sh            # then: see docs/model-card.md for evaluation
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
RUN=${COLDE_RUN:-runs/colde-phantom}
$PY scripts/phantom_dataset.py data/phantom --split train --split val --split test
resume=()
[ -f "$RUN/checkpoints/last.pt" ] && resume=(--resume)
.venv/bin/colde-train --data data/phantom/train/seed-* --out "$RUN" \
    --height 128 --width 160 --batch-size 4 --max-steps "${COLDE_STEPS:-4000}" --seed 0 \
    --set frame_gap=3 --set checkpoint_every=100 "${resume[@]}" "$@"
