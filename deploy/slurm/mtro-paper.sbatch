#!/usr/bin/env bash
# The paper's evaluation (39 games x 5 strategies x 50 episodes = 9,750 episodes)
# as a Slurm job array: array task I runs `mtro-run --shard I/N`, every shard
# writes its own folder, and `report.sbatch` merges them (see deploy/README.md).
#
#   sbatch deploy/slurm/mtro-paper.sbatch                      # 64 shards
#   sbatch --dependency=afterok:<jobid> deploy/slurm/report.sbatch
#
# Requeued or preempted tasks continue where they stopped: Slurm sends
# SIGTERM first, mtro-run keeps every finished episode, and --resume skips
# them on the next start.
#SBATCH --job-name=mtro-paper
#SBATCH --array=0-63
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
#SBATCH --output=runs/paper/logs/%A_%a.log

set -euo pipefail
SHARDS=64                                   # keep equal to the --array size
RUN=${RUN:-runs/paper}                      # shared file system, same on every node
WEIGHTS=${WEIGHTS:-weights/mgdt-200m.safetensors}
STATS=${STATS:-stats}                       # <Game>.json per game, from mtro-stats build

mkdir -p "$RUN/logs"
# exec: mtro-run itself receives Slurm's SIGTERM (no shell in between).
exec target/release/mtro-run \
  --game paper39 \
  --strategy mgdt,naive,mtro-no-barp,mtro-no-derd,mtro \
  --episodes 50 --seed 0 \
  --weights "$WEIGHTS" --stats "$STATS" \
  --threads "${SLURM_CPUS_PER_TASK}" --batch 8 \
  --shard "${SLURM_ARRAY_TASK_ID}/${SHARDS}" \
  --out "$RUN/shard-${SLURM_ARRAY_TASK_ID}" \
  --resume
