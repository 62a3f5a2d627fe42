#!/bin/bash
# Submit SHARDS array tasks (default 8) and a merge that runs once all of
# them have finished: deploy/slurm/submit.sh [SHARDS]
# SBATCH_EXTRA (optional): more sbatch options for both jobs, overriding the
# scripts' #SBATCH lines, e.g. "--cpus-per-task=1 --mem=1G" on a small node.
set -euo pipefail
cd "$(dirname "$0")/../.."
SHARDS=${1:-8}
export SHARDS
# shellcheck disable=SC2086 # SBATCH_EXTRA is split into options on purpose
jid=$(sbatch --parsable ${SBATCH_EXTRA:-} --array="0-$((SHARDS - 1))" --export=ALL deploy/slurm/shard.sbatch)
# shellcheck disable=SC2086
sbatch ${SBATCH_EXTRA:-} --dependency="afterany:$jid" --export=ALL deploy/slurm/merge.sbatch
echo "submitted shards as job $jid; the merge waits for them"
