#!/usr/bin/env bash
# Ship a checkpoint as the default model and measure again every figure the README and docs quote for it:
#   1. the checkpoint becomes training/configs/default_model.pt and is exported at D=192 to
#      runtime/models/m3vsnet_d192.onnx (int8 head, precision errors measured at export, the default exporter);
#   2. its confidence threshold calibrated on the held-out synthetic seeds and stored in the model
#      (bench/results/calibration_d192.json);
#   3. the quality reports at 320x256 and 640x512 (bench/results/quality_report_d192*.json) and the depth maps'
#      picture of the first (bench/results/quality_depth_maps.png);
#   4. its bf16 head's agreement with fp32 on a real view, recorded for --precision auto where this CPU has the
#      units (bench/results/bf16_agreement_d192.json and runtime/models/precision_real_views.json).
# Each results file names the shipped file's SHA-256 (tests/test_results_provenance.py checks the docs' figures
# against it).  The demo model (m3vsnet_d48.onnx) and its figures are not touched.
#   bash bench/ship_model.sh CHECKPOINT.pt WORK_DIR
set -euo pipefail
checkpoint=${1:?CHECKPOINT.pt}; work=${2:?WORK_DIR}
repo=$(cd "$(dirname "$0")/.." && pwd)
cd "$repo"
model=runtime/models/m3vsnet_d192.onnx
mkdir -p "$work"
work=$(cd "$work" && pwd)
[ "$(realpath "$checkpoint")" = "$(realpath training/configs/default_model.pt)" ] || cp "$checkpoint" training/configs/default_model.pt
echo "[ship] exporting training/configs/default_model.pt to $model" >&2
m3vsnet export training/configs/default_model.pt --depth-num 192 --out "$work/m3vsnet_d192.onnx"
mv "$work/m3vsnet_d192.onnx" "$model"
record() { python bench/record.py --scratch "$work/$1" --out "bench/results/$2" --json "$work/$1/$3" -- "${@:4}"; }
echo "[ship] calibrating the confidence threshold" >&2
record cal calibration_d192.json calibration.json \
  python bench/calibrate_confidence.py --model "$model" --write --out "$work/cal"
echo "[ship] quality reports" >&2
record q320 quality_report_d192.json quality_report.json \
  python bench/quality_report.py --model "$model" --size 320x256 --seeds 1000 1001 1002 1003 1004 --photometric 0 \
  --out "$work/q320"
record q640 quality_report_d192_640x512.json quality_report.json \
  python bench/quality_report.py --model "$model" --size 640x512 --seeds 1000 1001 1002 1003 1004 --photometric 0 \
  --no-dtu --out "$work/q640"
cp "$work/q320/depth_maps.png" bench/results/quality_depth_maps.png
if grep -q avx512_bf16 /proc/cpuinfo 2>/dev/null || grep -q amx_bf16 /proc/cpuinfo 2>/dev/null; then
  echo "[ship] bf16 agreement on a real view" >&2
  record bf16 bf16_agreement_d192.json agreement.json \
    python bench/bf16_agreement.py --out "$work/bf16" --write bench/results/bf16_agreement_d192.json
else
  echo "[ship] no bf16 units on this CPU: --precision auto stays fp32 for this model until measured" >&2
fi
sha256sum "$model"
