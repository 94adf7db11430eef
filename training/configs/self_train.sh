#!/usr/bin/env bash
# Self-training, the recipe's stage after stage 4 (train_default_model.sh): still unsupervised (images and
# cameras only).  Rounds of
#   1. labels: `m3vsnet pseudo-label --method both` of every view of every real training scene (DATA-real:
#      the scenes of DATA-mixed that are not synthetic, which train on the unsupervised loss alone) by the
#      round's teacher, kept where the teacher and the plane sweep (the same N views each) agree and the teacher's depth
#      is consistent with at least K of 10 sources within 1 px and a relative depth T; the label is the fused
#      depth of the consistent views, weighted by their agreeing share and the teacher's confidence.  Round 1's
#      teacher is TEACHER; round r > 1's the best checkpoint so far (bench/select_model.py on real data).  The
#      thresholds tighten as rounds go: T = 0.005, 0.004, 0.003, ...; K = 3, 4, 5 (at most);
#   2. a fresh student from stage 4's weights (stage4_model.pt: no round inherits the errors of the last one's
#      weights) trained STEPS steps on the same data and loss as stage 4 (lr 1e-4, pixel-wise terms at the input
#      resolution) with the pseudo-label term (weight W, each sample's term capped at 8 hypothesis spacings),
#      a checkpoint every EVERY steps (RUN/round_N/epoch_*.pt), each a candidate; the learning rate is
#      multiplied by DECAY after each of them (default 0.5: stage 6's constant rate passed its teacher within
#      250 steps and then drifted);
#   3. the candidates and the teacher scored on the real scenes (bench/select_model.py: DTU two-view sample,
#      BK building masks, held-out synthetic seeds); the rule of docs/model-card.md picks RUN/best.pt.
#   bash training/configs/self_train.sh DATA_DIR RUN_DIR TEACHER.pt [ROUNDS] [STEPS] [WEIGHT] [EVERY] [DECAY]
# DATA_DIR is the recipe's (its DATA-mixed and DATA-val, made by train_default_model.sh: 40 synthetic scenes and
# the real DTU scan37/65, Strecha castle/entry/herzjesu, LLFF fern and BK building).  Every step resumes: run it
# again after a stop and it goes on where it stopped.
set -euo pipefail
data=${1:?DATA_DIR}; run=${2:?RUN_DIR}; teacher=${3:?TEACHER.pt}; rounds=${4:-2}; steps=${5:-1000}
weight=${6:-0.5}; every=${7:-250}; decay=${8:-0.5}
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
mkdir -p "$run" "$data-real"
for scene in "$data-mixed"/*; do
  case $(basename "$scene") in synthetic_*) ;; *) ln -sfn "$(cd "$scene" && pwd -P)" "$data-real/$(basename "$scene")" ;; esac
done
[ -f "$run/best.pt" ] || cp "$teacher" "$run/best.pt"
for round in $(seq 1 "$rounds"); do
  out="$run/round_$round"
  [ -f "$out/selected.json" ] && continue
  mkdir -p "$out"
  [ -f "$out/teacher.pt" ] || cp "$run/best.pt" "$out/teacher.pt"
  geo_depth=$(python3 -c "print(round(0.005 - 0.001 * ($round - 1), 4))")
  geo_views=$(( round + 2 < 5 ? round + 2 : 5 ))
  labels="$out/labels"
  if [ ! -f "$labels/summary.json" ]; then
    resume=(); [ -f "$labels/pseudo_labels.json" ] && resume=(--resume)
    m3vsnet pseudo-label "$data-real" --model "$out/teacher.pt" --out "$labels" --method both \
      --geo-depth "$geo_depth" --geo-views "$geo_views" --quiet "${resume[@]}"
  fi
  start=(--init-from "$here/stage4_model.pt"); [ -f "$out/last.pt" ] && start=(--resume)
  m3vsnet train --config "$here/default_model_mixed.json" --data "$data-mixed" --val-data "$data-val" \
    --out "$out" --pixel-loss-resolution input --lr 1e-4 --lr-decay "$decay" --lr-decay-epochs 1 --epochs 100 --steps-per-epoch "$every" \
    --val-max-samples 0 --max-steps "$steps" --pseudo-labels "$labels" --pseudo-label-weight "$weight" \
    --pseudo-label-cap 8 --quiet "${start[@]}"
  python3 "$repo/bench/select_model.py" "$out/teacher.pt" "$out"/epoch_*.pt --out "$out/select" --no-bundled
  python3 - "$out" "$run/best.pt" <<'EOF'
import json, shutil, sys
from pathlib import Path
out, best = Path(sys.argv[1]), Path(sys.argv[2])
report = json.loads((out / "select" / "select_model.json").read_text())
chosen = report["chosen"]
source = out / "teacher.pt" if chosen in (None, "teacher") else out / f"{chosen}.pt"
shutil.copyfile(source, best)
(out / "selected.json").write_text(json.dumps({"chosen": str(source), "reasons": report["reasons"]}, indent=1) + "\n")
EOF
done
