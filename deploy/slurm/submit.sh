#!/usr/bin/env bash
# Submits the sharded evaluation (mtro-paper.sbatch, a job array) and its
# report (report.sbatch, --dependency=afterany on the array). See
# deploy/README.md.
#
#   RUN=/shared/runs/paper deploy/slurm/submit.sh [sbatch options for the array]
#
# Environment (all optional):
#   RUN        output folder on the shared file system (default runs/paper);
#              shard I writes RUN/shard-I, the logs go to RUN/logs, the
#              merged summary to RUN/summary
#   SHARDS     N, the shard count (default 64)
#   TASKS      the array's indices (default 0-(N-1)); e.g. TASKS=3,17 reruns
#              two shards of the same N and reports the whole run again
#   MTRO_RUN   the mtro-run binary (default target/release/mtro-run of this repo)
#   MTRO_ARGS  the run's flags instead of the paper's (split at spaces;
#              without --threads, --shard, --out, --resume: the script adds them)
#   WEIGHTS, STATS  the paper run's weights file and statistics folder
# Site options for both jobs (partition, account, ...) go into sbatch's own
# environment variables (SBATCH_PARTITION, SBATCH_ACCOUNT, ...).
set -euo pipefail

die() {
  echo "submit.sh: error: $*" >&2
  exit 2
}

here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
repo=$(cd "$here/../.." && pwd)
command -v sbatch >/dev/null || die "sbatch not found: run this on a Slurm login node"

RUN=$(realpath -m -- "${RUN:-runs/paper}")
MTRO_RUN=$(realpath -m -- "${MTRO_RUN:-$repo/target/release/mtro-run}")
[ -x "$MTRO_RUN" ] || die "MTRO_RUN=$MTRO_RUN: expected the mtro-run binary (cargo build --release -p mtro-cli), found no executable file"
SHARDS=${SHARDS:-64}
case $SHARDS in '' | *[!0-9]* | 0*) die "SHARDS=$SHARDS: expected the shard count N (a positive integer)" ;; esac
TASKS=${TASKS:-0-$((SHARDS - 1))}
export RUN MTRO_RUN SHARDS

# Slurm does not create the folder of --output.
mkdir -p "$RUN/logs"
array=$(sbatch --parsable --array="$TASKS" --output="$RUN/logs/%A_%a.log" "$@" "$here/mtro-paper.sbatch")
array=${array%%;*}
report=$(sbatch --parsable --dependency="afterany:$array" \
  --output="$RUN/logs/report_%j.log" "$here/report.sbatch")
report=${report%%;*}
echo "array job $array (tasks $TASKS of $SHARDS shards, logs $RUN/logs/${array}_I.log)"
echo "report job $report (after every task has ended: $RUN/logs/report_$report.log, summary in $RUN/summary)"
