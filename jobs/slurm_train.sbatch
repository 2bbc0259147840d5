#!/usr/bin/env bash
# SLURM: one task per node; torchrun on each node starts one process per GPU.
#   DATA=manifests/scr_ft_mix OUT=/shared/runs/scr_ft sbatch --nodes 2 jobs/slurm_train.sbatch
# --resume latest makes a requeued (preempted) job continue bit-identically from its newest
# checkpoint, and a first run start from step 0. OUT must be on a filesystem all nodes share.
#SBATCH --job-name=scr-ft-train
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --output=slurm-scr-ft-%j.out
set -euo pipefail
: "${DATA:?set DATA to the manifest folder}" "${OUT:?set OUT to the run folder}"
GPUS_PER_NODE=${GPUS_PER_NODE:-8}
HEAD=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n1)
srun --kill-on-bad-exit=1 torchrun \
  --nnodes "$SLURM_NNODES" --nproc_per_node "$GPUS_PER_NODE" \
  --rdzv_id "$SLURM_JOB_ID" --rdzv_backend c10d --rdzv_endpoint "$HEAD:29500" \
  -m scr_ft.train --config jobs/train_paper.yaml --data "$DATA" --output-dir "$OUT" \
  --gpus "$GPUS_PER_NODE" --nodes "$SLURM_NNODES" --num-workers $(( SLURM_CPUS_PER_TASK / GPUS_PER_NODE - 1 )) \
  --resume latest "$@"
