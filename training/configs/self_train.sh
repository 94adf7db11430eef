#!/usr/bin/env bash
# Stage 5 of the recipe (train_default_model.sh): self-training on multi-view-consistent pseudo-labels, still
# unsupervised (images and cameras only).  Rounds of
#   1. labels: `m3vsnet pseudo-label` of every view of every training scene with the current model (round 1: the
#      bundled model, runtime/models/m3vsnet_d192.onnx, exported from stage 4's default_model.pt; round r > 1: the
#      checkpoint round r-1 ended with, exported at D=192 into the labels folder), kept where consistent with
#      at least K=3 of 10 sources within 1 px and a relative depth of 0.005;
#   2. STEPS training steps on the same data and recipe as stage 4 (lr 1e-4, pixel-wise terms at the input
#      resolution) with the pseudo-label term (--pseudo-label-weight W) beside the unchanged multi-metric loss,
#      validated on the 50 held-out windows at the end of every round.
#   bash training/configs/self_train.sh DATA_DIR RUN_DIR [ROUNDS] [STEPS] [WEIGHT]
# DATA_DIR is the recipe's (its DATA-mixed and DATA-val, made by train_default_model.sh; DATA-mixed links
# ../shared/data/bk_building too, 43 real views in the IDR cameras.npz layout, read as it is); RUN_DIR/stage5 holds
# the run (last.pt, train_log.csv, validation.csv), RUN_DIR/stage5/labels_rN the labels of round N and
# RUN_DIR/stage5/round_N.pt the checkpoint round N ended with.  Every step resumes: run it again after a stop.
set -euo pipefail
data=${1:?DATA_DIR}; run=${2:?RUN_DIR}; rounds=${3:-4}; steps=${4:-500}; weight=${5:-0.5}
here=$(cd "$(dirname "$0")" && pwd)
out="$run/stage5"
mkdir -p "$out"
for round in $(seq 1 "$rounds"); do
  [ -f "$out/round_$round.pt" ] && continue
  labels="$out/labels_r$round"
  if [ "$round" -eq 1 ]; then model="$here/../../runtime/models/m3vsnet_d192.onnx"; else model="$out/round_$((round - 1)).pt"; fi
  if [ ! -f "$labels/summary.json" ]; then
    resume=(); [ -f "$labels/pseudo_labels.json" ] && resume=(--resume)
    m3vsnet pseudo-label "$data-mixed" --model "$model" --out "$labels" --geo-depth 0.005 --geo-views 3 \
      --quiet "${resume[@]}"
  fi
  start=(--init-from "$here/default_model.pt"); [ -f "$out/last.pt" ] && start=(--resume)
  m3vsnet train --config "$here/default_model_mixed.json" --data "$data-mixed" --val-data "$data-val" \
    --out "$out" --pixel-loss-resolution input --lr 1e-4 --lr-decay 1 --epochs 100 --steps-per-epoch "$steps" \
    --val-max-samples 0 --max-steps $((round * steps)) --pseudo-labels "$labels" --pseudo-label-weight "$weight" \
    --quiet "${start[@]}"
  cp "$out/last.pt" "$out/round_$round.pt"
done
