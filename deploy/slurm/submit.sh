#!/bin/bash
# Submit SHARDS array tasks (default 8) and a merge that runs once all of
# them have finished: deploy/slurm/submit.sh [SHARDS]
set -euo pipefail
cd "$(dirname "$0")/../.."
SHARDS=${1:-8}
export SHARDS
jid=$(sbatch --parsable --array="0-$((SHARDS - 1))" --export=ALL deploy/slurm/shard.sbatch)
sbatch --dependency="afterany:$jid" --export=ALL deploy/slurm/merge.sbatch
echo "submitted shards as job $jid; the merge waits for them"
