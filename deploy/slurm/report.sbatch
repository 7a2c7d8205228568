#!/usr/bin/env bash
# Merges the shards of mtro-paper.sbatch into one summary (seconds of work).
#   sbatch --dependency=afterok:<array job id> deploy/slurm/report.sbatch
#SBATCH --job-name=mtro-report
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=00:10:00
#SBATCH --output=runs/paper/logs/report_%j.log

set -euo pipefail
RUN=${RUN:-runs/paper}
exec target/release/mtro-run report "$RUN"/shard-* --out "$RUN/summary" --plot
