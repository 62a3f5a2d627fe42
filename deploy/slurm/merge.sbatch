#!/bin/bash
# Merge the shards of deploy/slurm/shard.sbatch into one output directory
# (the same files a single run writes). Submitted by submit.sh after all
# array tasks have finished.
#
#SBATCH --job-name=bev-batch-merge
#SBATCH --cpus-per-task=1
#SBATCH --mem=2G
#SBATCH --time=00:30:00
#SBATCH --output=bev-batch-merge-%j.log
set -euo pipefail
PIPELINE=${PIPELINE:-pipelines/fleet_helsinki.yaml}
OUT=${OUT:-/shared/bev-batch/$(basename "$PIPELINE" .yaml)}
BEV_BATCH=${BEV_BATCH:-bev-batch}
N=${SHARDS:?set SHARDS to the array size}
shards=()
for ((i = 0; i < N; i++)); do shards+=("$OUT/shard-$i-of-$N"); done
status=0
"$BEV_BATCH" merge "${shards[@]}" --out "$OUT/merged" || status=$?
if [ "$status" -ne 0 ] && [ "$status" -ne 3 ]; then
  exit "$status"
fi
