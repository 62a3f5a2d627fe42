#!/bin/bash
# One shard of a bev-batch plan per Slurm array task, written to a shared
# filesystem. Submit all tasks and the merge with deploy/slurm/submit.sh.
#
#SBATCH --job-name=bev-batch-shard
#SBATCH --array=0-7
#SBATCH --cpus-per-task=4
#SBATCH --mem=4G
#SBATCH --time=02:00:00
#SBATCH --requeue
#SBATCH --output=bev-batch-%A_%a.log
#
# Environment (defaults in brackets):
#   PIPELINE  the pipeline file            [pipelines/fleet_helsinki.yaml]
#   OUT       shared output directory      [/shared/bev-batch/<pipeline name>]
#   BEV_BATCH the bev-batch binary         [bev-batch]
# A task that is requeued or resubmitted resumes from its shard's journal:
# only the items it had not finished are computed again.
set -euo pipefail
PIPELINE=${PIPELINE:-pipelines/fleet_helsinki.yaml}
OUT=${OUT:-/shared/bev-batch/$(basename "$PIPELINE" .yaml)}
BEV_BATCH=${BEV_BATCH:-bev-batch}
I=${SLURM_ARRAY_TASK_ID:?run as a Slurm array task}
N=${SLURM_ARRAY_TASK_COUNT:?run as a Slurm array task}
status=0
"$BEV_BATCH" run "$PIPELINE" --quiet --shard "$I/$N" --jobs "${SLURM_CPUS_PER_TASK:-1}" \
  --out "$OUT/shard-$I-of-$N" || status=$?
# Exit 3: the shard finished but some items failed (their rows say why); the
# merge still runs, and a resubmission of this task retries just those.
if [ "$status" -ne 0 ] && [ "$status" -ne 3 ]; then
  exit "$status"
fi
