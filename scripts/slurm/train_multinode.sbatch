#!/usr/bin/env bash
# `m3vsnet train` on several nodes: one torchrun per node (srun), which starts one process per GPU;
# DistributedDataParallel over NCCL (Gloo on CPUs), rank 0 writing the log and checkpoints.
#
#   sbatch --nodes=4 scripts/slurm/train_multinode.sbatch --data DATA --out RUN [TRAIN OPTIONS]
#
# --data and --out must be on storage every node sees.  GPUS_PER_NODE (default: the GPUs Slurm gives the
# job on each node, else 1) processes run per node; each takes the config's batch divided by the world size
# as `m3vsnet train` documents.  M3VSNET_PYTHON names the Python that has m3vsnet[train] (default: python).
#
#SBATCH --job-name=m3vsnet-train
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=32
#SBATCH --time=24:00:00
#SBATCH --output=m3vsnet-train-%j.out
set -euo pipefail

gpus=${GPUS_PER_NODE:-${SLURM_GPUS_ON_NODE:-1}}
head_node=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1)
port=${MASTER_PORT:-29500}
python=${M3VSNET_PYTHON:-python}

srun --kill-on-bad-exit=1 "$python" -m torch.distributed.run \
  --nnodes "$SLURM_NNODES" --nproc_per_node "$gpus" \
  --rdzv_id "$SLURM_JOB_ID" --rdzv_backend c10d --rdzv_endpoint "$head_node:$port" \
  -m m3vsnet train "$@"
