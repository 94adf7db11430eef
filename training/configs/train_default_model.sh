#!/usr/bin/env bash
# The recipe of the bundled model, in two stages, both unsupervised (images and cameras only) with the full
# multi-metric loss, real VGG16 weights and normal-depth consistency, on 40 synthetic scenes (seeds 0..39,
# 320x256, 10 views) and the real DTU scan37 (640x512):
#   1. default_model.json: whole views resized to 160x128, D=48, to STAGE1_STEPS (3000) steps;
#   2. default_model_crops.json: resumed on 160x128 windows cut at the images' own scale (native_crop), D=192
#      (the exported D), to TOTAL_STEPS steps.
# Then the stage-2 checkpoint is exported at D=192 (the default model), the stage-1 one at D=48 (the demo's).
#   bash training/configs/train_default_model.sh DATA_DIR RUN_DIR [TOTAL_STEPS] [STAGE1_STEPS]
# Every stage resumes from RUN_DIR/last.pt, so the script can be stopped and run again.
# On GPUs, raise --resolution/--depth-num/--batch-size towards the paper's 640x512, D=192, batch 4.
set -euo pipefail
data=${1:?DATA_DIR}; run=${2:?RUN_DIR}; total=${3:-7000}; stage1=${4:-3000}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$data"
for seed in $(seq 0 39); do
  [ -f "$data/synthetic_$(printf %03d "$seed")/gt/scene.json" ] ||
    m3vsnet synth "$data/synthetic_$(printf %03d "$seed")" --seed "$seed" --width 320 --height 256 --views 10
done
dtu="$here/../../../shared/data/dtu/scan37_640"
[ -d "$dtu" ] && ln -sfn "$(cd "$dtu" && pwd)" "$data/dtu_scan37"
m3vsnet fetch-weights vgg16
step() { python3 -c "import sys, torch; print(torch.load(sys.argv[1], map_location='cpu', weights_only=False)['step'])" "$1"; }
done_steps=0; [ -f "$run/last.pt" ] && done_steps=$(step "$run/last.pt")
if [ "$done_steps" -lt "$stage1" ]; then
  resume=(); [ -f "$run/last.pt" ] && resume=(--resume)
  m3vsnet train --config "$here/default_model.json" --data "$data" --out "$run" --max-steps "$stage1" "${resume[@]}"
fi
[ -f "$run/stage1.pt" ] || cp "$run/last.pt" "$run/stage1.pt"
m3vsnet train --config "$here/default_model_crops.json" --data "$data" --out "$run" --max-steps "$total" --resume
m3vsnet export "$run/last.pt" --depth-num 192 --out "$run/m3vsnet_d192.onnx"
m3vsnet export "$run/stage1.pt" --depth-num 48 --out "$run/m3vsnet_d48.onnx"
