#!/usr/bin/env bash
# The shipped model fine-tuned on both image engines: supervised on the phantom's truth (depth,
# normals; PoseNet kept as it is) over the randomised ray-cast training colons and the path-traced
# ones (scripts/phantom_dataset.py splits train-random and train-mitsuba; the orange family held out
# in both; the classic colons too with COLDE_CLASSIC=1). Resumable: run it again after an interruption, on any machine, and it renders what
# is missing and continues from the run's checkpoints/last.pt.
#   bash scripts/train_engines.sh                     # COLDE_STEPS=300 by default
#   .venv/bin/colde-eval depth --model runs/colde-engines/model data/phantom/test-mitsuba/seed-*
# COLDE_TRAIN_ENGINES=raycast trains on the ray-cast colons alone (the other side of
# leave-one-engine-out: score it on test-mitsuba). COLDE_EDGES=W adds the depth error on the truth's
# depth edges at weight W (the stage's "edges"; 0 by default); COLDE_EPOCHS=N passes over the data (1).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
engines=${COLDE_TRAIN_ENGINES:-both}
RUN=${COLDE_RUN:-runs/colde-engines-$engines}
splits=(--split train-random)
data=(data/phantom/train-random/seed-*)
if [ "${COLDE_CLASSIC:-0}" = 1 ]; then
  splits+=(--split train)
  data+=(data/phantom/train/seed-*)
fi
if [ "$engines" = both ]; then
  splits+=(--split train-mitsuba)
fi
nice -n "${COLDE_NICE:-0}" $PY scripts/phantom_dataset.py data/phantom "${splits[@]}" --quiet
if [ "$engines" = both ]; then
  data+=(data/phantom/train-mitsuba/seed-*)
fi
resume=()
[ -f "$RUN/checkpoints/last.pt" ] && resume=(--resume)
stage='[{"name": "0-supervised-engines", "epochs": '"${COLDE_EPOCHS:-1}"', "lr": '"${COLDE_LR:-5e-5}"', "lambdas": [0, 0, 0, 0, 0], "train": ["encoder", "depth_decoder", "normal_decoder"], "supervised": true, "truth": [1.0, 0.5, 1.0, 0.0], "edges": '"${COLDE_EDGES:-0}"', "augment": true}]'
nice -n "${COLDE_NICE:-0}" .venv/bin/colde-train --data "${data[@]}" --height 128 --width 160 --batch-size 8 --seed 0 \
  --set frame_gap=3 --set checkpoint_every=25 --precision "${COLDE_PRECISION:-fp32}" --init models/colde-phantom \
  --out "$RUN" --set "stages=$stage" --max-steps "${COLDE_STEPS:-300}" "${resume[@]}"
