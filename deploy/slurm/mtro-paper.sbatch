#!/usr/bin/env bash
# The paper's evaluation (39 games x 5 strategies x 50 episodes = 9,750 episodes)
# as a Slurm job array: array task I runs `mtro-run --shard I/N` (N =
# $SHARDS, 64) into $RUN/shard-I, and report.sbatch merges the shards.
# Submit both with deploy/slurm/submit.sh (see deploy/README.md):
#
#   RUN=/shared/runs/paper deploy/slurm/submit.sh
#
# At the time limit or on pre-emption the task requeues itself: Slurm sends
# SIGTERM to this shell (--signal=B:TERM@120), the shell forwards it to
# mtro-run, waits until mtro-run has stopped cleanly, runs
# `scontrol requeue` for its own array task and exits 0. The requeued task
# starts again with --resume and continues where it stopped. scancel,
# `scontrol requeue` and the hard time limit are Slurm's own: it signals
# mtro-run itself, and this script neither signals again nor requeues.
#SBATCH --job-name=mtro-paper
#SBATCH --array=0-63
#SBATCH --cpus-per-task=8
#SBATCH --mem=16G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --signal=B:TERM@120
#SBATCH --open-mode=append

set -euo pipefail

# This array task. ${SLURM_JOB_ID} alone is not safe: one task carries the
# array's own id, and `scontrol requeue <array id>` requeues every task.
task="${SLURM_ARRAY_JOB_ID:?not an array task: submit with deploy/slurm/submit.sh}_${SLURM_ARRAY_TASK_ID}"

log() { echo "mtro-paper.sbatch [task $task, start $((${SLURM_RESTART_COUNT:-0} + 1)), $(date -u +%FT%TZ)]: $*" >&2; }
die() {
  log "error: $*"
  exit 2
}

# N, the shard count: the whole array is 0..N-1 (submit.sh); a resubmission
# of some shards keeps N and names only those tasks (TASKS=3,17 submit.sh).
SHARDS=${SHARDS:-64}
case $SHARDS in '' | *[!0-9]* | 0*) die "SHARDS=$SHARDS: expected the shard count N (a positive integer)" ;; esac
if [ "${SLURM_ARRAY_TASK_ID}" -ge "$SHARDS" ]; then
  die "array task ${SLURM_ARRAY_TASK_ID} is not a shard of SHARDS=$SHARDS (expected --array indices 0-$((SHARDS - 1)))"
fi

# Absolute paths (relative ones are taken from the submit directory): the
# task may start on any node, in any working directory.
abs() { case $1 in /*) printf '%s\n' "$1" ;; *) printf '%s\n' "${SLURM_SUBMIT_DIR}/$1" ;; esac }
RUN=$(abs "${RUN:-runs/paper}")                              # shared file system
MTRO_RUN=$(abs "${MTRO_RUN:-target/release/mtro-run}")
[ -x "$MTRO_RUN" ] || die "MTRO_RUN=$MTRO_RUN: expected the mtro-run binary (cargo build --release -p mtro-cli), found no executable file"

# The run's flags. MTRO_ARGS (split at spaces) replaces the paper's; this
# script adds --threads, --shard, --out and --resume itself.
if [ -n "${MTRO_ARGS:-}" ]; then
  read -r -a flags <<<"$MTRO_ARGS"
else
  # shellcheck disable=SC2054 # the commas are mtro-run's list syntax
  flags=(--game paper39
    --strategy mgdt,naive,mtro-no-barp,mtro-no-derd,mtro
    --episodes 50 --seed 0
    --weights "$(abs "${WEIGHTS:-weights/mgdt-200m.safetensors}")"
    --stats "$(abs "${STATS:-stats}")"
    --batch 8)
fi
out="$RUN/shard-${SLURM_ARRAY_TASK_ID}"
mkdir -p "$RUN"

# The task's state as slurmctld sees it (empty if it cannot be asked).
job_state() { { scontrol show job -o "$task" 2>/dev/null || true; } | sed -n 's/.*JobState=\([A-Z_]*\).*/\1/p'; }

child=
signals=0
# shellcheck disable=SC2317 # called by the TERM trap
on_term() {
  signals=$((signals + 1))
  local state
  state=$(job_state)
  if [ "$state" = RUNNING ]; then
    # --signal=B:TERM reaches this shell only: pass it on.
    log "SIGTERM while the job is RUNNING (time limit near, or pre-emption): forwarding it to mtro-run${child:+ (pid $child)}"
    [ -z "$child" ] || kill -TERM "$child" 2>/dev/null || true
  else
    # Cancel, requeue and the hard time limit signal every process of the
    # job (state COMPLETING); a second SIGTERM would stop mtro-run at once.
    log "SIGTERM, job state ${state:-unknown}: Slurm is ending the job and signalled mtro-run itself; not forwarding"
  fi
}
trap on_term TERM

log "mtro-run --shard ${SLURM_ARRAY_TASK_ID}/${SHARDS} --out $out --resume"
# In the background, so that this shell can take Slurm's SIGTERM (bash runs
# a trap only between commands; `wait` is interrupted by it).
"$MTRO_RUN" "${flags[@]}" --threads "${SLURM_CPUS_PER_TASK:-1}" \
  --shard "${SLURM_ARRAY_TASK_ID}/${SHARDS}" --out "$out" --resume &
child=$!
# A SIGTERM that came before mtro-run existed.
if [ "$signals" -gt 0 ] && [ "$(job_state)" = RUNNING ]; then kill -TERM "$child" 2>/dev/null || true; fi

# Wait for mtro-run's own exit status: a trap interrupts `wait` (status
# 128+15), after which mtro-run still runs and is waited for again.
rc=
while :; do
  seen=$signals
  r=0
  wait "$child" || r=$?
  if [ "$r" = 127 ] && [ -n "$rc" ]; then break; fi # collected before the trap ran
  rc=$r
  [ "$signals" != "$seen" ] || break
done

case $rc in
  0)
    log "mtro-run finished shard ${SLURM_ARRAY_TASK_ID}/${SHARDS}"
    exit 0
    ;;
  130 | 143)
    # mtro-run stopped cleanly on the signal (130: SIGINT or, before
    # mtro-run's 143, SIGTERM) and --resume continues its work.
    state=$(job_state)
    if [ "$state" = RUNNING ]; then
      trap '' TERM # the requeue ends this job: its SIGTERM is expected now
      if scontrol requeue "$task"; then
        log "mtro-run stopped (status $rc); requeued $task, it continues with --resume"
        exit 0
      fi
      log "mtro-run stopped (status $rc); scontrol requeue $task FAILED: requeue or resubmit it by hand"
      exit 1
    fi
    log "mtro-run stopped (status $rc); job state ${state:-unknown}: Slurm ends or requeues this job itself, no requeue from here"
    exit 0
    ;;
  *)
    # Input errors (2) and runtime failures (1) are not requeued: a retry
    # would fail again. The log above says what went wrong.
    log "mtro-run FAILED with status $rc; not requeued"
    exit "$rc"
    ;;
esac
