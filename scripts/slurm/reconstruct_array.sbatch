#!/usr/bin/env bash
# A batch reconstruction as a Slurm job array: array task K reconstructs shard K of N of the scenes
# (reconstruct --shard I/N, I from 0), each into its own batch folder OUT/shard-I-of-N/, with --resume so
# that a requeued or rerun task redoes only what is missing.  Afterwards one merge step writes
# OUT/index.html, OUT/batch.json and the summary table over every shard's scenes.
#
#   sbatch --array=0-7 scripts/slurm/reconstruct_array.sbatch OUT INPUT... [-- RECONSTRUCT OPTIONS]
#   sbatch --dependency=afterany:JOBID --wrap "m3vsnet reconstruct --merge OUT"
#
# OUT and the inputs must be on storage every node sees (docs/cluster.md).  The options after `--` go to
# `m3vsnet reconstruct` as they are (e.g. -- --model model.onnx --mesh).  M3VSNET names the command
# (default: m3vsnet; e.g. M3VSNET="python -m m3vsnet", or the m3vsnet of a virtual environment).
#
#SBATCH --job-name=m3vsnet-reconstruct
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --output=m3vsnet-reconstruct-%A_%a.out
set -euo pipefail

if [ "$#" -lt 2 ]; then
  echo "usage: sbatch --array=0-(N-1) $0 OUT INPUT... [-- RECONSTRUCT OPTIONS]" >&2
  exit 2
fi
out=$1
shift
inputs=()
while [ "$#" -gt 0 ] && [ "$1" != "--" ]; do
  inputs+=("$1")
  shift
done
[ "${1:-}" = "--" ] && shift

: "${SLURM_ARRAY_TASK_ID:?not a Slurm array task: submit with sbatch --array=0-(N-1)}"
count=${SLURM_ARRAY_TASK_COUNT:?not a Slurm array task: submit with sbatch --array=0-(N-1)}
# reconstruct numbers shards from 0; the array's ids may start elsewhere (--array=1-8).
index=$((SLURM_ARRAY_TASK_ID - ${SLURM_ARRAY_TASK_MIN:-0}))
threads=${SLURM_CPUS_PER_TASK:-}

read -r -a command <<< "${M3VSNET:-m3vsnet}"
echo "shard $index/$count of ${inputs[*]} -> $out/shard-$index-of-$count"
exec "${command[@]}" reconstruct "${inputs[@]}" --out "$out/shard-$index-of-$count" \
  --shard "$index/$count" --resume --quiet ${threads:+--threads "$threads"} "$@"
