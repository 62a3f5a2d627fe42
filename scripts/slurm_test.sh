#!/usr/bin/env bash
# End-to-end test of deploy/slurm/ on a REAL one-node Slurm cluster on this
# machine: installs slurm-wlm + munge with apt-get if missing, starts a private
# munged, slurmctld and slurmd (config, key, state and logs all in one temp
# dir; /etc/slurm is not touched), submits the EPA pipeline through
# deploy/slurm/submit.sh and checks that the merged aggregates equal a single
# run's. Needs root. Every daemon it starts is stopped on exit.
#   BEV_BATCH  the binary  [$CARGO_TARGET_DIR/debug/bev-batch]
#   PYTHON     a Python with polars  [$BEV_BATCH_HOME/venv/bin/python]
#   SHARDS [3], SLURM_TEST_TIMEOUT seconds for the jobs [600]
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
BEV_BATCH_HOME=${BEV_BATCH_HOME:-$HOME/.cache/bev-batch}
BEV_BATCH=$(realpath -m "${BEV_BATCH:-${CARGO_TARGET_DIR:-$ROOT/target}/debug/bev-batch}")
PYTHON=${PYTHON:-$BEV_BATCH_HOME/venv/bin/python}
SHARDS=${SHARDS:-3}
TIMEOUT=${SLURM_TEST_TIMEOUT:-600}
log() { echo "slurm-test: $*" >&2; }
die() { echo "slurm-test: FAILED: $*" >&2; exit 1; }
[ "$(id -u)" -eq 0 ] || die "run as root (apt-get, munged and slurmd need it)"
[ -x "$BEV_BATCH" ] || die "no bev-batch binary at $BEV_BATCH (just build, or set BEV_BATCH)"
"$PYTHON" -c 'import polars' 2>/dev/null || die "$PYTHON cannot import polars (just setup)"
start=$(date +%s)
T=$(mktemp -d /tmp/bev-slurm-test.XXXXXX)   # 0700: munged wants private dirs
pids=()
cleanup() {
  status=$?
  # On failure cancel what is left, so no slurmstepd outlives slurmd; then
  # stop our daemons, newest first.
  [ "$status" -eq 0 ] || [ -z "${jobs_ids:-}" ] || scancel ${jobs_ids//,/ } 2>/dev/null || true
  for ((k = ${#pids[@]} - 1; k >= 0; k--)); do kill "${pids[k]}" 2>/dev/null || true; wait "${pids[k]}" 2>/dev/null || true; done
  if [ "$status" -eq 0 ]; then rm -rf "$T"; else log "kept logs and config in $T"; fi
}
trap cleanup EXIT

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  log "installing slurm-wlm and munge with apt-get"
  # policy-rc.d exit 101 ("forbidden") keeps the packages' init scripts from
  # starting daemons with the stock config: we start our own below.
  policy=""
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    policy=/usr/sbin/policy-rc.d; printf '#!/bin/sh\nexit 101\n' >"$policy"; chmod +x "$policy"
  fi
  export DEBIAN_FRONTEND=noninteractive
  ok=1
  { apt-get update -q && apt-get install -y -q --no-install-recommends slurm-wlm munge; } \
    >"$T/apt.log" 2>&1 || ok=0
  [ -z "$policy" ] || rm -f "$policy"
  log "installed in $(($(date +%s) - start)) s"
  [ "$ok" -eq 1 ] || { tail -20 "$T/apt.log" >&2; die "apt-get install failed"; }
fi
log "$(slurmd -V), $(munged --version | cut -d' ' -f1)"

# munge: a private key and socket, so a munged of the machine (if any) is left alone.
mkdir -m 700 "$T/munge"
mungekey --create --keyfile="$T/munge/munge.key"
munged --foreground --force --socket="$T/munge/socket" --key-file="$T/munge/munge.key" \
  --pid-file="$T/munge/pid" --log-file="$T/munge/log" --seed-file="$T/munge/seed" 2>>"$T/munge/log" &
pids+=($!)
for _ in $(seq 50); do [ -S "$T/munge/socket" ] && break; sleep 0.1; done
[ -S "$T/munge/socket" ] || die "munged did not start: $(cat "$T/munge/log" 2>/dev/null)"

# slurm.conf: the node as `slurmd -C` sees it (sockets, cores, RealMemory), so
# slurmd never drains it for "low memory/CPUs"; loopback address; no cgroups
# (proctrack/linuxproc, task/none), no accounting database.
host=$(hostname -s)
node=$(slurmd -C | head -1)
[[ $node == NodeName=* ]] || die "slurmd -C printed: $node"
mkdir -p "$T/ctld" "$T/spool" "$T/work"
export SLURM_CONF=$T/slurm.conf
cat >"$SLURM_CONF" <<EOF
ClusterName=bevtest
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
AuthType=auth/munge
CredType=cred/munge
AuthInfo=socket=$T/munge/socket
StateSaveLocation=$T/ctld
SlurmdSpoolDir=$T/spool
SlurmctldPidFile=$T/slurmctld.pid
SlurmdPidFile=$T/slurmd.pid
SlurmctldLogFile=$T/slurmctld.log
SlurmdLogFile=$T/slurmd.log
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
ReturnToService=2
# Keep finished jobs visible to scontrol show job (no sacct without accounting).
MinJobAge=3600
$node NodeAddr=127.0.0.1 State=UNKNOWN
PartitionName=debug Nodes=ALL Default=YES MaxTime=INFINITE State=UP
EOF
# -D: stay in the foreground, so $! is the daemon and the trap can stop it.
slurmctld -D -f "$SLURM_CONF" >>"$T/slurmctld.log" 2>&1 &
pids+=($!)
slurmd -D -f "$SLURM_CONF" >>"$T/slurmd.log" 2>&1 &
pids+=($!)
for _ in $(seq 60); do [ "$(sinfo -h -n "$host" -o %t 2>/dev/null)" = idle ] && break; sleep 1; done
[ "$(sinfo -h -n "$host" -o %t 2>/dev/null)" = idle ] ||
  die "node not idle: $(sinfo -N 2>&1); see $T/slurmctld.log, $T/slurmd.log"
log "cluster up: $(sinfo -h -N -o '%N %t %c CPUs %m MB') ($(($(date +%s) - start)) s)"

# The pipeline of tests/it/fleet.rs (epa_pipeline): epa_cycles.yaml with its
# ../data/ paths made absolute, so it runs from any directory.
export PIPELINE=$T/epa.yaml OUT=$T/shared BEV_BATCH BEV_BATCH_HOME
sed "s#\.\./data/#$ROOT/data/#g" pipelines/epa_cycles.yaml >"$PIPELINE"
"$BEV_BATCH" run --quiet "$PIPELINE" --out "$T/single" >"$T/single.log" 2>&1 ||
  { cat "$T/single.log" >&2; die "single run failed"; }

# The scripts ask for 4 CPUs and 4G per shard; fit them to this node (the
# overrides win over #SBATCH lines). --chdir: job logs go to $T/work, not the repo.
cpus=$(sinfo -h -o %c | head -1)
export SBATCH_EXTRA="--cpus-per-task=$((cpus < 4 ? cpus : 4)) --mem=1G --chdir=$T/work"
sub=$(deploy/slurm/submit.sh "$SHARDS") || die "submit.sh failed: $sub"
echo "$sub" >&2
mid=$(sed -n 's/^Submitted batch job \([0-9]*\)$/\1/p' <<<"$sub")
jid=$(sed -n 's/^submitted shards as job \([0-9]*\).*/\1/p' <<<"$sub")
[ -n "$mid" ] && [ -n "$jid" ] || die "could not read job ids from submit.sh"
jobs_ids="$jid,$mid"

# Wait until neither job is queued or running any more.
deadline=$(($(date +%s) + TIMEOUT))
while [ -n "$(squeue -h -t PD,CF,R,CG,RQ,S -j "$jobs_ids" -o %i)" ]; do
  [ "$(date +%s)" -lt "$deadline" ] || die "jobs still queued after $TIMEOUT s: $(squeue -j "$jobs_ids")"
  sleep 1
done
states() { scontrol -o show job "$1" | grep -o 'JobState=[A-Z_]*' | sort | uniq -c | tr -s ' ' | tr '\n' ' '; }
log "shards: $(states "$jid")| merge: $(states "$mid")"
bad=$({ scontrol -o show job "$jid"; scontrol -o show job "$mid"; } | grep -v 'JobState=COMPLETED .*ExitCode=0:0' |
  sed -E 's/^(JobId=[0-9]+) (JobName=[^ ]+).* (JobState=[A-Z_]+).* (ExitCode=[0-9:]+).*/\1 \2 \3 \4;/' || true)
if [ -n "$bad" ] || [ "$(scontrol -o show job "$jid" | wc -l)" -ne "$SHARDS" ]; then
  tail -n 20 "$T"/work/*.log >&2 || true
  die "a job did not complete: ${bad:-wrong number of array tasks}"
fi

# Same check as tests/it/fleet.rs same_aggregates: the frames are equal, nulls included.
"$PYTHON" - "$T/single/aggregates.parquet" "$OUT/merged/aggregates.parquet" <<'PY' || die "merged aggregates differ from the single run"
import sys, polars as pl
a, b = (pl.read_parquet(p) for p in sys.argv[1:])
print(f"single {a.shape} vs merged {b.shape}: ", end="")
if not a.equals(b, null_equal=True):
    print(f"DIFFERENT\n{a}\n{b}"); sys.exit(1)
print("equal")
PY
log "PASSED: $SHARDS Slurm shards + merge == single run ($(($(date +%s) - start)) s)"
