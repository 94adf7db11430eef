#!/usr/bin/env bash
# The recipe of the bundled model: 40 synthetic scenes (seeds 0..39, 320x256, 10 views) and the real
# DTU scan37 (images and cameras only), trained unsupervised with the full multi-metric loss and real
# VGG16 weights at 160x128, D=48 on the CPU, then exported at D=192 (default) and D=48 (the demo's).
#   bash training/configs/train_default_model.sh DATA_DIR RUN_DIR [MAX_STEPS]
# On GPUs, raise --resolution/--depth-num/--batch-size towards the paper's 640x512, D=192, batch 4.
set -euo pipefail
data=${1:?DATA_DIR}; run=${2:?RUN_DIR}; steps=${3:-1200}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$data"
for seed in $(seq 0 39); do
  [ -f "$data/synthetic_$(printf %03d "$seed")/gt/scene.json" ] ||
    m3vsnet synth "$data/synthetic_$(printf %03d "$seed")" --seed "$seed" --width 320 --height 256 --views 10
done
dtu="$here/../../../shared/data/dtu/scan37_640"
[ -d "$dtu" ] && ln -sfn "$(cd "$dtu" && pwd)" "$data/dtu_scan37"
m3vsnet fetch-weights vgg16
resume=(); [ -f "$run/last.pt" ] && resume=(--resume)
m3vsnet train --config "$here/default_model.json" --data "$data" --out "$run" --max-steps "$steps" "${resume[@]}"
m3vsnet export "$run/last.pt" --depth-num 192 --out "$run/m3vsnet_d192.onnx"
m3vsnet export "$run/last.pt" --depth-num 48 --out "$run/m3vsnet_d48.onnx"
