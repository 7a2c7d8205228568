#!/usr/bin/env bash
# Merges the shards of mtro-paper.sbatch into $RUN/summary (seconds of
# work) and fails, listing what is missing, unless the run is complete.
# deploy/slurm/submit.sh submits it with --dependency=afterany on the array:
# it runs once every task has ended, however it ended, so that an
# incomplete run is reported instead of waiting forever.
#SBATCH --job-name=mtro-report
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=00:10:00

set -euo pipefail

log() { echo "report.sbatch [$(date -u +%FT%TZ)]: $*" >&2; }
die() {
  log "error: $*"
  exit 2
}

abs() { case $1 in /*) printf '%s\n' "$1" ;; *) printf '%s\n' "${SLURM_SUBMIT_DIR:-$PWD}/$1" ;; esac }
RUN=$(abs "${RUN:-runs/paper}")
MTRO_RUN=$(abs "${MTRO_RUN:-target/release/mtro-run}")
[ -x "$MTRO_RUN" ] || die "MTRO_RUN=$MTRO_RUN: expected the mtro-run binary (cargo build --release -p mtro-cli), found no executable file"
SHARDS=${SHARDS:-64}
case $SHARDS in '' | *[!0-9]* | 0*) die "SHARDS=$SHARDS: expected the shard count N (a positive integer)" ;; esac

# Every shard's folder by name (a glob would pass over a shard that never
# started): a missing one names the task to rerun.
dirs=()
missing=()
for ((i = 0; i < SHARDS; i++)); do
  d="$RUN/shard-$i"
  if [ -f "$d/run.json" ]; then dirs+=("$d"); else missing+=("$i"); fi
done
if [ "${#missing[@]}" -gt 0 ]; then
  list=$(
    IFS=,
    echo "${missing[*]}"
  )
  log "INCOMPLETE: ${#missing[@]} of $SHARDS shards have no $RUN/shard-I/run.json (never started, or failed before their first episode): I = $list"
  log "their logs: $RUN/logs/<array job id>_I.log; rerun them with: TASKS=$list SHARDS=$SHARDS RUN=$RUN deploy/slurm/submit.sh"
  exit 1
fi

# Without --allow-partial, `mtro-run report` compares the episodes present
# with the work list in run.json and fails listing the missing ones.
log "mtro-run report: $SHARDS shards of $RUN -> $RUN/summary"
rc=0
"$MTRO_RUN" report "${dirs[@]}" --out "$RUN/summary" --plot || rc=$?
if [ "$rc" != 0 ]; then
  log "INCOMPLETE or inconsistent run: mtro-run report failed with status $rc (what is missing or disagrees is listed above)"
  log "rerun the shards named there (--resume continues them): TASKS=I,J,... SHARDS=$SHARDS RUN=$RUN deploy/slurm/submit.sh"
  exit "$rc"
fi
log "complete: $RUN/summary/summary.md"
