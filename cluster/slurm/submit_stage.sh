#!/usr/bin/env bash
# Submit a per-item stage as N Slurm array tasks on one shared store, in three jobs:
#   1. upstream: build whatever the stage needs, once (shards never build upstream stages);
#   2. the array: shard I of N per task (stage_array.sbatch), after 1 succeeded;
#   3. merge: publish the union (the last shard to finish already does; this makes sure), after 2.
# Usage: cluster/slurm/submit_stage.sh STAGE N [extra sbatch options]
#   with STORE (shared), PROFILE, SET, REPO in the environment, e.g.
#   STORE=/shared/disprcnn/artifacts PROFILE=kitti cluster/slurm/submit_stage.sh fit-shapes 32 --partition=cpu
set -euo pipefail
STAGE=${1:?usage: submit_stage.sh STAGE N [sbatch options]}
N=${2:?usage: submit_stage.sh STAGE N [sbatch options]}
shift 2
: "${STORE:?STORE: the artifact store on shared storage}"
export STAGE STORE PROFILE=${PROFILE:-demo} SET=${SET:-} REPO=${REPO:-$PWD}
HERE=$(cd "$(dirname "$0")" && pwd)
DISPRCNN=${DISPRCNN:-$REPO/.venv/bin/disprcnn}
read -r -a OVERRIDES <<< "$SET"
SET_ARGS=""
for o in "${OVERRIDES[@]}"; do SET_ARGS+=" --set $o"; done

up=$(sbatch --parsable --job-name="disprcnn-upstream-$STAGE" --export=ALL "$@" \
    --wrap="cd $REPO && $DISPRCNN upstream $STAGE --profile $PROFILE --artifacts $STORE$SET_ARGS")
array=$(sbatch --parsable --dependency="afterok:$up" --array="0-$((N - 1))" --export=ALL "$@" \
    "$HERE/stage_array.sbatch")
merge=$(sbatch --parsable --dependency="afterok:$array" --job-name="disprcnn-merge-$STAGE" --export=ALL "$@" \
    --wrap="cd $REPO && $DISPRCNN $STAGE --profile $PROFILE --artifacts $STORE$SET_ARGS --merge")
echo "upstream $up, shards $array (0-$((N - 1))), merge $merge"
