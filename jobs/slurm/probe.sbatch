#!/bin/bash
# scr-ft probe as a SLURM array: one probe unit (encoder x task x seed chunk) per array index.
#   1. plan (writes the demos once, prints the units and the array size N):
#        scr-ft probe BASE --unet runs/x/checkpoint-*/unet_ema --encoder scr,random,pixels --protocol small \
#          --out probes/ckpts --plan
#   2. the array, the same probe words after the script name:
#        sbatch --array=0-$((N-1)) jobs/slurm/probe.sbatch BASE --unet ... --out probes/ckpts
#   3. the merge once the array is done (exit 2 naming unfinished indices, if any):
#        sbatch --dependency=afterok:<array job id> --wrap "scr-ft probe BASE --unet ... --out probes/ckpts --merge"
#   then: scr-ft compare probes/ckpts/results.json
# A failed index reruns alone: sbatch --array=7 jobs/slurm/probe.sbatch ... (finished units are kept: --resume).
# Run the plan, the array and the merge with the same words and the same kind of node (--device and the
# CUDA defaults are part of a unit's key). OUT must be a path every node sees.
#SBATCH --job-name=scr-ft-probe
#SBATCH --cpus-per-task=8
#SBATCH --gpus-per-task=1
#SBATCH --mem=32G
#SBATCH --time=06:00:00
#SBATCH --output=logs/%x-%A_%a.out
set -euo pipefail
[ $# -gt 0 ] || { echo "usage: sbatch --array=0-N jobs/slurm/probe.sbatch PROBE_ARGS... (see the header)" >&2; exit 2; }
# the unit is the one SLURM_ARRAY_TASK_ID names (scr_ft/probe/units.py); with a GPU the unit takes it
# and renders on it with EGL
export MUJOCO_GL=${MUJOCO_GL:-egl}
srun scr-ft probe "$@" --executor slurm --resume
