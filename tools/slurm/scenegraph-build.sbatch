#!/bin/bash
# Build the graph cache of a converted WOMD split with a Slurm job array: task I of N builds the
# Parquet shards at positions k (sorted by name) with k % N == I, all into one cache root.
# Submit from the repository root, after the conversion (tools/slurm/womd-io-convert.sbatch):
#   jid=$(sbatch --parsable tools/slurm/scenegraph-build.sbatch)
#   sbatch --dependency=afterok:$jid --wrap "uv run --frozen scenegraph build $PARQUET --out $GRAPHS --no-progress"
# The last job builds whatever a task left missing (killed, preempted) and opens the cache, which
# checks every shard's sidecar and the sources, and prints the scene count. A failed task can
# simply be resubmitted (--array=<its index>): shards it finished are kept.
#SBATCH --job-name=sparscene-graphs
#SBATCH --array=0-49
#SBATCH --cpus-per-task=8
#SBATCH --mem=8G
#SBATCH --time=01:00:00
#SBATCH --output=logs/sparscene-graphs-%A_%a.out
#SBATCH --requeue
set -euo pipefail

PARQUET=${PARQUET:-/scratch/$USER/womd/parquet/training}
GRAPHS=${GRAPHS:-/scratch/$USER/womd/graphs}
PRESET=${PRESET:-paper}
NUM_TASKS=${SLURM_ARRAY_TASK_COUNT:-50}

# remote instead: PARQUET=gs://my-bucket/womd/parquet/training GRAPHS=gs://my-bucket/womd/graphs
# (needs scenegraph[gcs]; each source shard is downloaded once to $TMPDIR, each cache shard
# uploaded with its sidecar last)
uv run --frozen scenegraph build "$PARQUET" --out "$GRAPHS" --preset "$PRESET" \
    --shard-index "$SLURM_ARRAY_TASK_ID" --num-shards "$NUM_TASKS" \
    --workers "$SLURM_CPUS_PER_TASK" --no-progress
