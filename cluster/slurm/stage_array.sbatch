#!/usr/bin/env bash
# One shard of a per-item stage per task of a Slurm job array; the store lives on shared storage.
# Submit it with submit_stage.sh, which first builds the stage's upstream once and ends with a
# merge. By hand: `sbatch --array=0-15 --export=ALL,STAGE=fit-shapes,PROFILE=kitti,STORE=/shared/store
# cluster/slurm/stage_array.sbatch` after `disprcnn upstream fit-shapes ...` has finished.
#SBATCH --job-name=disprcnn-shard
#SBATCH --cpus-per-task=4
#SBATCH --mem=16G
#SBATCH --time=04:00:00
#SBATCH --output=disprcnn-%x-%A_%a.log
set -euo pipefail

: "${STAGE:?STAGE: the per-item stage to run, e.g. fit-shapes}"
: "${STORE:?STORE: the artifact store on shared storage, the same for every task}"
PROFILE=${PROFILE:-demo}
REPO=${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
DISPRCNN=${DISPRCNN:-$REPO/.venv/bin/disprcnn}
# SET: extra profile overrides, "section.key=value section.key=value" (no spaces inside one).
read -r -a OVERRIDES <<< "${SET:-}"
SET_ARGS=()
for o in "${OVERRIDES[@]}"; do SET_ARGS+=(--set "$o"); done

# Array ids may start anywhere (--array=1-16 or 0-15): the shard index counts from the first.
INDEX=$((SLURM_ARRAY_TASK_ID - ${SLURM_ARRAY_TASK_MIN:-0}))
COUNT=${SLURM_ARRAY_TASK_COUNT:?run as a job array (sbatch --array=0-N)}
# One process per allotted core; each keeps its own BLAS single-threaded (the runner does that).
WORKERS=${WORKERS:-${SLURM_CPUS_PER_TASK:-1}}

cd "$REPO"
exec "$DISPRCNN" "$STAGE" --profile "$PROFILE" --artifacts "$STORE" "${SET_ARGS[@]}" \
    --shard "$INDEX/$COUNT" --workers "$WORKERS"
