#!/usr/bin/env bash
# The recipe of the bundled model, in three stages, all unsupervised (images and cameras only) with the full
# multi-metric loss, real VGG16 weights and normal-depth consistency:
#   1. default_model.json: 40 synthetic scenes (seeds 0..39, 320x256, 10 views) and DTU scan37, whole views
#      resized to 160x128, D=48, to STAGE1_STEPS (3000) steps;
#   2. default_model_crops.json: resumed on 160x128 windows cut at the images' own scale (native_crop), D=192
#      (the exported D), to STAGE2_STEPS (7000) steps;
#   3. default_model_mixed.json: a new run from stage 2's weights (init_from) on more real data (DTU scan37 and
#      scan65, the three Strecha scenes, LLFF fern) with the synthetic scenes, each view's depth range from its
#      own cam file (scenes in mm and in metres), bfloat16 autocast, lr 5e-4 then the paper's halvings, for
#      STAGE3_STEPS (3300) steps, validated on held-out seeds 1000..1004;
#   4. the same data and recipe from stage 3's weights with the pixel-wise terms at the input resolution
#      (--pixel-loss-resolution input, the step-2 ablation's winner), a constant lr 1e-4, STAGE4_STEPS (2400) steps,
#      validated on all 50 held-out windows every 400 steps.
# Then stage 4's checkpoint is exported at D=192 (the default model), stage 1's at D=48 (the demo's).
#   bash training/configs/train_default_model.sh DATA_DIR RUN_DIR [STAGE2_STEPS] [STAGE1_STEPS] [STAGE3_STEPS] \
#        [STAGE4_STEPS]
# Every stage resumes from its run folder's last.pt, so the script can be stopped and run again.
# On GPUs, raise --size/--depth-num/--batch-size towards the paper's 640x512, D=192, batch 4.
set -euo pipefail
data=${1:?DATA_DIR}; run=${2:?RUN_DIR}; total=${3:-7000}; stage1=${4:-3000}; stage3=${5:-3300}; stage4=${6:-2400}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$data"
for seed in $(seq 0 39); do
  [ -f "$data/synthetic_$(printf %03d "$seed")/gt/scene.json" ] ||
    m3vsnet synth "$data/synthetic_$(printf %03d "$seed")" --seed "$seed" --width 320 --height 256 --views 10
done
shared="${M3VSNET_DATA:-$here/../../../shared/data}"
[ -d "$shared/dtu/scan37_640" ] && ln -sfn "$(cd "$shared/dtu/scan37_640" && pwd)" "$data/dtu_scan37"
mkdir -p "$data-mixed" "$data-val"
for scene in "$data"/*; do ln -sfn "$(cd "$scene" && pwd)" "$data-mixed/$(basename "$scene")"; done
for pair in dtu/scan65_640:dtu_scan65 strecha/herzjesu_768:strecha_herzjesu strecha/castle_768:strecha_castle \
            strecha/entry_768:strecha_entry llff/fern_1008:llff_fern bk_building:bk_building; do
  [ -d "$shared/${pair%%:*}" ] && ln -sfn "$(cd "$shared/${pair%%:*}" && pwd)" "$data-mixed/${pair##*:}"
done
for seed in 1000 1001 1002 1003 1004; do
  [ -f "$data-val/synthetic_$seed/gt/scene.json" ] ||
    m3vsnet synth "$data-val/synthetic_$seed" --seed "$seed" --width 320 --height 256 --views 10
done
m3vsnet fetch-weights vgg16
step() { python3 -c "import sys, torch; print(torch.load(sys.argv[1], map_location='cpu', weights_only=False)['step'])" "$1"; }
done_steps=0; [ -f "$run/last.pt" ] && done_steps=$(step "$run/last.pt")
if [ "$done_steps" -lt "$stage1" ]; then
  resume=(); [ -f "$run/last.pt" ] && resume=(--resume)
  m3vsnet train --config "$here/default_model.json" --data "$data" --out "$run" --max-steps "$stage1" "${resume[@]}"
fi
[ -f "$run/stage1.pt" ] || cp "$run/last.pt" "$run/stage1.pt"
m3vsnet train --config "$here/default_model_crops.json" --data "$data" --out "$run" --max-steps "$total" --resume
[ -f "$run/stage2.pt" ] || cp "$run/last.pt" "$run/stage2.pt"
resume=(--init-from "$run/stage2.pt"); [ -f "$run/stage3/last.pt" ] && resume=(--resume)
m3vsnet train --config "$here/default_model_mixed.json" --data "$data-mixed" --val-data "$data-val" \
  --out "$run/stage3" --max-steps "$stage3" "${resume[@]}"
resume=(--init-from "$run/stage3/last.pt"); [ -f "$run/stage4/last.pt" ] && resume=(--resume)
m3vsnet train --config "$here/default_model_mixed.json" --data "$data-mixed" --val-data "$data-val" \
  --out "$run/stage4" --pixel-loss-resolution input --lr 1e-4 --lr-decay 1 --epochs 100 --steps-per-epoch 400 \
  --val-max-samples 0 --max-steps "$stage4" "${resume[@]}"
m3vsnet export "$run/stage4/last.pt" --depth-num 192 --out "$run/m3vsnet_d192.onnx"
m3vsnet export "$run/stage1.pt" --depth-num 48 --out "$run/m3vsnet_d48.onnx"
