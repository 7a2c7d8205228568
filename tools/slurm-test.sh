#!/usr/bin/env bash
# tools/slurm-test.sh: the Slurm scripts of deploy/slurm on a real Slurm.
#
# Run by CI after the test command (it installs packages and starts daemons;
# run as root on Debian):
#   tools/slurm-test.sh
#   MTRO_RUN=target/debug/mtro-run MTRO_STATS=target/debug/mtro-stats tools/slurm-test.sh
#
# What it does, for real:
#  1. installs Debian's slurm-wlm and munge (apt-get) when missing;
#  2. starts munged, slurmctld and slurmd as a one-node cluster on localhost
#     (private config, ports, sockets and state under a temporary folder);
#  3. plays the run on one machine, in one process, for reference;
#  4. submits the same run with deploy/slurm/submit.sh as a 4-task array
#     (tiny random model, 2 games x 2 strategies x 3 episodes) with a
#     1-minute time limit (Slurm's minimum): at least one task must get
#     SIGTERM before its time limit and requeue itself; another task is
#     requeued by hand (`scontrol requeue`) in the middle of an episode;
#  5. waits for the report job (afterany), which must succeed;
#  6. checks that the merged episodes and summary equal the single
#     machine's (timings and paths aside), and that report.sbatch fails,
#     listing what is missing, on an incomplete run;
#  7. stops the daemons. Exit status 0 only if every check passed; each
#     failure is printed. The folder is kept on failure (KEEP=1: always).
#
# The binaries: MTRO_RUN and MTRO_STATS, or else
# `cargo build --release -p mtro-cli --bin mtro-run --bin mtro-stats`.
# Environment: SLURM_TEST_PORT (slurmctld's port, slurmd's is the next;
# default 16817), SLURM_TEST_TIMEOUT (seconds for the whole array and the
# report, default 1500), SLURM_TEST_MAX_STEPS (the episodes' step cap,
# default 3000), SLURM_TEST_MID_WAIT (seconds a task has run when it is
# requeued by hand, default 8).
set -euo pipefail

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
start_time=$(date +%s)
say() { echo "slurm-test [$(($(date +%s) - start_time)) s]: $*" >&2; }
failures=()
daemons=()
fail() {
  say "FAILED: $*"
  failures+=("$*")
}
die() {
  fail "$*"
  exit 1
}

[ "$(id -u)" = 0 ] || {
  echo "slurm-test: error: run as root (it installs slurm-wlm and munge and starts their daemons)" >&2
  exit 2
}

port=${SLURM_TEST_PORT:-16817}
timeout_s=${SLURM_TEST_TIMEOUT:-1500}
work=$(mktemp -d /tmp/mtro-slurm-test.XXXXXX)
chmod 755 "$work"
export SLURM_CONF="$work/etc/slurm.conf"

# shellcheck disable=SC2317 # called by the EXIT trap
cleanup() {
  local rc=$?
  set +e
  if [ "${#daemons[@]}" -gt 0 ]; then
    # Jobs first (their slurmstepd must report to slurmctld), then the daemons.
    scancel --quiet --user=root 2>/dev/null
    for _ in $(seq 1 90); do
      [ -z "$(squeue -h 2>/dev/null)" ] && break
      sleep 1
    done
    scontrol shutdown >/dev/null 2>&1
    for _ in $(seq 1 30); do
      alive=
      for p in "${daemons[@]}"; do kill -0 "$p" 2>/dev/null && alive=1; done
      [ -n "$alive" ] || break
      sleep 0.5
    done
    for p in "${daemons[@]}"; do kill -KILL "$p" 2>/dev/null; done
  fi
  if [ -n "${single_pid:-}" ] && kill -0 "$single_pid" 2>/dev/null; then
    pkill -TERM -P "$single_pid" 2>/dev/null
    wait "$single_pid" 2>/dev/null
  fi
  [ -f "$work/run/munged.pid" ] && munged --stop --socket="$work/run/munge.socket" >/dev/null 2>&1
  if [ "${#failures[@]}" -gt 0 ] || [ "$rc" != 0 ]; then
    [ "$rc" != 0 ] || rc=1
    say "${#failures[@]} check(s) FAILED (logs kept in $work):"
    for f in "${failures[@]}"; do echo "  - $f" >&2; done
  else
    say "PASSED in $(($(date +%s) - start_time)) s"
    if [ "${KEEP:-0}" = 1 ]; then say "kept $work"; else rm -rf "$work"; fi
  fi
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

# ---------------------------------------------------------------- 1. packages
if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null ||
  ! command -v sbatch >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge (apt-get)"
  export DEBIAN_FRONTEND=noninteractive
  apt-get install -y --no-install-recommends slurm-wlm munge >"$work/apt.log" 2>&1 || {
    apt-get update >>"$work/apt.log" 2>&1
    apt-get install -y --no-install-recommends slurm-wlm munge >>"$work/apt.log" 2>&1
  } || die "apt-get install slurm-wlm munge failed (see $work/apt.log)"
fi
say "$(slurmctld -V)"

# ---------------------------------------------------------------- 2. cluster
mkdir -p "$work"/{etc,run,state,spool,log,munge}
chmod 700 "$work/munge"
for p in "$port" $((port + 1)); do
  if (exec 3<>"/dev/tcp/127.0.0.1/$p") 2>/dev/null; then
    die "port $p on localhost is taken (another Slurm?): set SLURM_TEST_PORT"
  fi
done
dd if=/dev/urandom of="$work/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$work/munge/munge.key"
munged --force --socket="$work/run/munge.socket" --key-file="$work/munge/munge.key" \
  --pid-file="$work/run/munged.pid" --log-file="$work/log/munged.log" \
  --seed-file="$work/munge/munged.seed" || die "munged did not start (see $work/log/munged.log)"

node=$(hostname -s)
cpus=$(nproc)
# Four slots whatever the cores (config_overrides: slurmd accepts more CPUs
# than it finds), so that the four tasks run at once and share the cores.
slots=4
cat >"$SLURM_CONF" <<EOF
# A one-node cluster on localhost for tools/slurm-test.sh.
ClusterName=mtrotest
SlurmctldHost=$node(127.0.0.1)
SlurmUser=root
SlurmdUser=root
SlurmctldPort=$port
SlurmdPort=$((port + 1))
AuthType=auth/munge
CredType=cred/munge
# cred_expire: a requeued job waits this long before it starts again (120 s by default).
AuthInfo=socket=$work/run/munge.socket,cred_expire=10
StateSaveLocation=$work/state
SlurmdSpoolDir=$work/spool
SlurmctldPidFile=$work/run/slurmctld.pid
SlurmdPidFile=$work/run/slurmd.pid
SlurmctldLogFile=$work/log/slurmctld.log
SlurmdLogFile=$work/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=5,bf_interval=5
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
SlurmdParameters=config_overrides
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
# Finished jobs stay visible to scontrol for the checks below.
MinJobAge=3600
KillWait=30
NodeName=$node NodeAddr=127.0.0.1 CPUs=$slots RealMemory=$(($(awk '/MemTotal/ { print int($2 / 1024) }' /proc/meminfo) / 2)) State=UNKNOWN
PartitionName=test Nodes=$node Default=YES MaxTime=INFINITE State=UP
EOF
# Each daemon's pid, from its pid file (written just after it forks).
pid_of() {
  for _ in $(seq 1 50); do
    [ -s "$work/run/$1.pid" ] && { cat "$work/run/$1.pid"; return 0; }
    sleep 0.1
  done
  return 1
}
for d in slurmctld slurmd; do
  if [ "$d" = slurmctld ]; then slurmctld -i; else slurmd; fi || die "$d did not start (see $work/log/$d.log)"
  p=$(pid_of "$d") || die "$d wrote no pid file (see $work/log/$d.log)"
  daemons+=("$p")
done
for _ in $(seq 1 60); do
  state=$(sinfo -h -n "$node" -o %T 2>/dev/null || true)
  [ "$state" = idle ] && break
  sleep 1
done
[ "$state" = idle ] || die "the node did not come up (sinfo: ${state:-nothing}; see $work/log/)"
say "cluster up: node $node, $slots CPU slots on $cpus cores, slurmctld on port $port"

# ---------------------------------------------------------------- binaries
if [ -z "${MTRO_RUN:-}" ] || [ -z "${MTRO_STATS:-}" ]; then
  say "building mtro-run and mtro-stats (cargo build --release)"
  (cd "$repo" && cargo build --release --quiet -p mtro-cli --bin mtro-run --bin mtro-stats) ||
    die "cargo build --release -p mtro-cli failed"
  MTRO_RUN=${MTRO_RUN:-$repo/target/release/mtro-run}
  MTRO_STATS=${MTRO_STATS:-$repo/target/release/mtro-stats}
fi
MTRO_RUN=$(realpath -- "$MTRO_RUN")
MTRO_STATS=$(realpath -- "$MTRO_STATS")
[ -x "$MTRO_RUN" ] || die "MTRO_RUN=$MTRO_RUN is not an executable file"
[ -x "$MTRO_STATS" ] || die "MTRO_STATS=$MTRO_STATS is not an executable file"

# ---------------------------------------------------------------- statistics
# MTRO needs each game's offline statistics: built by mtro-stats from replay
# logs in the DQN Replay Dataset's format (20 episodes of returns i % 7).
# Two games with a fixed clock (their episodes last the same whatever the
# model does): Boxing 1786 agent steps, IceHockey 3251 (cut at 3000).
games=Boxing,IceHockey
python3 - "$work/replay" <<'EOF' || die "writing the replay logs failed"
import gzip, sys
from pathlib import Path
import numpy as np
out = Path(sys.argv[1]); out.mkdir(parents=True)
rewards, terminals = [], []
for i in range(20):
    ret = i % 7
    rewards += [0.0, 0.0]; terminals += [0, 0]
    for k in range(8):
        rewards.append(1.0 if k < ret else 0.0); terminals.append(1 if k == 7 else 0)
n = len(rewards)  # one checkpoint of an unfilled buffer: its cursor is n
for name, arr in [("$store$_reward_ckpt.0.gz", np.array(rewards + [0.0], "<f4")),
                  ("$store$_terminal_ckpt.0.gz", np.array(terminals + [0], "u1")),
                  ("add_count_ckpt.0.gz", np.array(n, "<i8"))]:
    with gzip.open(out / name, "wb") as f:
        np.save(f, arr)
EOF
for g in ${games//,/ }; do
  "$MTRO_STATS" build --replay-dir "$work/replay" --game "$g" --out "$work/stats/$g.json" \
    --expert-fraction 0.2 >"$work/log/stats-$g.log" 2>&1 ||
    die "mtro-stats build --game $g failed (see $work/log/stats-$g.log)"
done

# ---------------------------------------------------------------- 3, 4. one machine, and the array
# The episodes are long enough that every task is still playing when its
# time limit's signal comes (at slurmctld's first time check after the
# start, within 30 s with --signal=B:TERM@30 and a 1-minute limit).
max_steps=${SLURM_TEST_MAX_STEPS:-3000}
export MTRO_ARGS="--game $games --strategy mgdt,mtro --episodes 3 --seed 7 --max-steps $max_steps --weights random --random-size tiny --stats $work/stats"
RUN="$work/cluster"
logs="$RUN/logs"
submit_out=$(cd "$repo" && RUN="$RUN" SHARDS=4 MTRO_RUN="$MTRO_RUN" deploy/slurm/submit.sh \
  --time=1 --signal=B:TERM@30 --cpus-per-task=1 --mem=1G 2>&1) || die "submit.sh failed: $submit_out"
echo "$submit_out" >&2
array=$(sed -n 's/^array job \([0-9]*\).*/\1/p' <<<"$submit_out")
report=$(sed -n 's/^report job \([0-9]*\).*/\1/p' <<<"$submit_out")
if [ -z "$array" ] || [ -z "$report" ]; then die "no job ids in submit.sh's output"; fi
deadline=$(($(date +%s) + timeout_s))

# The reference, in one process, at the same time (it shares the cores; one
# thread, like each task: a thread pool on busy cores is slower than one).
say "one machine: mtro-run $MTRO_ARGS"
t0=$(date +%s)
(
  # shellcheck disable=SC2086 # MTRO_ARGS is split at spaces, as the batch script splits it
  "$MTRO_RUN" $MTRO_ARGS --threads 1 --out "$work/single" >"$work/log/single.log" 2>&1
  echo $? >"$work/log/single.rc"
  echo $(($(date +%s) - t0)) >"$work/log/single.seconds"
) &
single_pid=$!

# FIELD of `scontrol show job -o JOB` (empty if unknown).
field() {
  { scontrol show job -o "$1" 2>/dev/null || true; } |
    awk -v k="$2=" '{ for (i = 1; i <= NF; i++) if (index($i, k) == 1) { print substr($i, length(k) + 1); exit } }'
}
# Whether task I's log has a line matching PATTERN; how many.
tgrep() { grep -q -- "$2" "$logs/${array}_$1.log" 2>/dev/null; }
tcount() { grep -c -- "$2" "$logs/${array}_$1.log" 2>/dev/null || true; }
# The marker lines of mtro-paper.sbatch.
tl_marker="SIGTERM while the job is RUNNING"
requeued_marker="requeued ${array}_"

# Requeue by hand the first task seen running mtro-run for a while, in the
# middle of an episode: before its time limit's signal and before its shard's
# episodes are all written.
manual=
mid_wait=${SLURM_TEST_MID_WAIT:-8}
while [ -z "$manual" ]; do
  [ "$(date +%s)" -lt "$deadline" ] || die "no task ran long enough to be requeued by hand"
  for i in 0 1 2 3; do
    [ "$(field "${array}_$i" JobState)" = RUNNING ] || continue
    tgrep "$i" "--shard $i/4" || continue
    began=$(field "${array}_$i" StartTime)
    ran=$(($(date +%s) - $(date -d "$began" +%s)))
    tgrep "$i" SIGTERM && continue
    [ "$ran" -ge "$mid_wait" ] || continue
    done_eps=0
    [ -f "$RUN/shard-$i/episodes.jsonl" ] && done_eps=$(wc -l <"$RUN/shard-$i/episodes.jsonl")
    [ "$done_eps" -lt 3 ] || continue
    inflight=$({ find "$RUN/shard-$i/inflight" -type f 2>/dev/null || true; } | wc -l)
    say "requeueing task ${array}_$i by hand after ${ran} s: $done_eps of its 3 episodes written, $inflight in-flight snapshot file(s)"
    scontrol requeue "${array}_$i" || die "scontrol requeue ${array}_$i failed"
    manual=$i
    break
  done
  sleep 1
done

# Wait for a task to requeue itself at its time limit; then lift the limit
# so that every task can finish (a minute per start is the test's, not a
# real cluster's).
timed=
while [ -z "$timed" ]; do
  for i in 0 1 2 3; do
    [ "$i" = "$manual" ] && continue
    if tgrep "$i" "$tl_marker" && tgrep "$i" "$requeued_marker"; then timed=$i; fi
  done
  if [ -z "$timed" ]; then
    if [ "$(field "$report" JobState)" != PENDING ] || [ "$(date +%s)" -ge "$deadline" ]; then
      fail "no task requeued itself at its time limit"
      break
    fi
    sleep 2
  fi
done
if [ -n "$timed" ]; then
  say "task ${array}_$timed got SIGTERM before its time limit and requeued itself"
  scontrol update JobId="$array" TimeLimit=30 || fail "scontrol update TimeLimit=30 failed"
  for i in 0 1 2 3; do scontrol update JobId="${array}_$i" TimeLimit=30 2>/dev/null || true; done
fi

# ---------------------------------------------------------------- 5. the report
while :; do
  rstate=$(field "$report" JobState)
  case $rstate in COMPLETED | FAILED | CANCELLED | TIMEOUT | NODE_FAIL | OUT_OF_MEMORY) break ;; esac
  [ "$(date +%s)" -lt "$deadline" ] || die "the array and its report did not end within $timeout_s s (report: $rstate)"
  sleep 3
done
say "report job $report: $rstate, exit $(field "$report" ExitCode)"
[ "$rstate" = COMPLETED ] || fail "the report job ended $rstate (see $logs/report_$report.log): $(tail -n 5 "$logs/report_$report.log" 2>/dev/null)"

for i in 0 1 2 3; do
  st=$(field "${array}_$i" JobState)
  rs=$(field "${array}_$i" Restarts)
  say "task ${array}_$i: $st, $rs restart(s), $(tcount "$i" "$tl_marker") time-limit signal(s)"
  [ "$st" = COMPLETED ] || fail "task ${array}_$i ended $st (see $logs/${array}_$i.log)"
done
if [ -n "$manual" ]; then
  [ "$(field "${array}_$manual" Restarts)" -ge 1 ] || fail "the task requeued by hand (${array}_$manual) did not start again"
  tgrep "$manual" "job state COMPLETING.*not forwarding" ||
    fail "the task requeued by hand (${array}_$manual) did not log Slurm's own SIGTERM"
fi
if [ -n "$timed" ]; then
  [ "$(field "${array}_$timed" Restarts)" -ge 1 ] || fail "the task requeued at its time limit (${array}_$timed) did not start again"
fi

# ---------------------------------------------------------------- 6. the results
wait "$single_pid" || true
[ "$(cat "$work/log/single.rc" 2>/dev/null)" = 0 ] || die "the single-machine run failed (see $work/log/single.log)"
say "one machine: $(cat "$work/log/single.seconds") s"
python3 - "$work/single" "$RUN/summary" <<'EOF' || fail "the merged run differs from the single-machine run (above)"
import json, sys
from pathlib import Path
single, merged = map(Path, sys.argv[1:])
bad = []
def episodes(d):
    out = {}
    for line in (d / "episodes.jsonl").read_text().splitlines():
        e = json.loads(line)
        e.pop("wall_time_s", None)  # timing: differs by nature
        out[(e["game"], e["strategy"], e["episode"])] = e
    return out
a, b = episodes(single), episodes(merged)
if len(a) != 12:
    bad.append(f"the single-machine run has {len(a)} episodes, expected 12")
for k in sorted(set(a) | set(b)):
    if k not in b:
        bad.append(f"episode {k} missing from the merged run")
    elif k not in a:
        bad.append(f"episode {k} only in the merged run")
    elif a[k] != b[k]:
        bad.append(f"episode {k}: single {a[k]} != merged {b[k]}")
def summary(d):
    s = json.loads((d / "summary.json").read_text())
    # Where each was written and when: not results.
    for key in ("generated", "out", "invocation", "sources"):
        s.pop(key, None)
    return s
sa, sb = summary(single), summary(merged)
for key in sorted(set(sa) | set(sb)):
    if sa.get(key) != sb.get(key):
        bad.append(f"summary.json[{key!r}]: single {json.dumps(sa.get(key))[:300]} != merged {json.dumps(sb.get(key))[:300]}")
for line in bad:
    print("  " + line, file=sys.stderr)
n_steps = sum(e["steps"] for e in a.values())
print(f"slurm-test: {len(a)} episodes, {n_steps} agent steps; merged == single: {not bad}", file=sys.stderr)
sys.exit(1 if bad else 0)
EOF

# report.sbatch on an incomplete run: a shard folder missing.
out=$(RUN="$RUN" SHARDS=5 MTRO_RUN="$MTRO_RUN" bash "$repo/deploy/slurm/report.sbatch" 2>&1) && rc=0 || rc=$?
if [ "$rc" = 0 ] || ! grep -q "INCOMPLETE: 1 of 5 shards.*I = 4" <<<"$out"; then
  fail "report.sbatch with SHARDS=5 (shard-4 missing) exited $rc without naming shard 4: $out"
fi
# ... and an episode missing from a shard: mtro-run report's own check.
partial="$work/partial"
mkdir -p "$partial"
cp -r "$RUN"/shard-{0,1,2,3} "$partial/"
sed -i '$d' "$partial/shard-0/episodes.jsonl"
out=$(RUN="$partial" SHARDS=4 MTRO_RUN="$MTRO_RUN" bash "$repo/deploy/slurm/report.sbatch" 2>&1) && rc=0 || rc=$?
if "$MTRO_RUN" report --help 2>&1 | grep -q -- --allow-partial; then
  [ "$rc" != 0 ] || fail "report.sbatch accepted a run with an episode missing from shard-0: $out"
else
  say "SKIPPED: an episode missing from a shard (this mtro-run report has no --allow-partial, so no completeness check; report.sbatch exited $rc)"
fi

exit 0
