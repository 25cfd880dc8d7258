#!/usr/bin/env bash
# A training stage over several nodes: this script (on the job's first node) runs the stage as a
# coordinator, which prepares the training's payload in the shared store and waits
# (DISPRCNN_EXTERNAL_LAUNCH), while `srun` starts torchrun on every node with NPROC_PER_NODE ranks
# each, meeting at the first node (c10d rendezvous). When rank 0 has written the result, the
# coordinator publishes the version. The version names the total rank count
# (training.nproc = nodes x NPROC_PER_NODE): the global batch splits over the ranks.
# Usage: sbatch --nodes=4 --export=ALL,STAGE=train-smrcnn,PROFILE=paper,STORE=/shared/store,NPROC_PER_NODE=8 \
#            --gpus-per-node=8 cluster/slurm/train_multinode.sbatch
#SBATCH --job-name=disprcnn-train-nodes
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=24:00:00
#SBATCH --output=disprcnn-%x-%j.log
set -euo pipefail
: "${STAGE:?STAGE: the training stage}"
: "${STORE:?STORE: the artifact store on shared storage}"
PROFILE=${PROFILE:-demo}
REPO=${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
DISPRCNN=${DISPRCNN:-$REPO/.venv/bin/disprcnn}
PYTHON=${PYTHON:-$REPO/.venv/bin/python}
NODES=${SLURM_NNODES:-1}
NPROC_PER_NODE=${NPROC_PER_NODE:-1}
NPROC=$((NODES * NPROC_PER_NODE))
THREADS=$(( ${SLURM_CPUS_PER_TASK:-$(nproc)} / NPROC_PER_NODE ))
[ "$THREADS" -ge 1 ] || THREADS=1
read -r -a OVERRIDES <<< "${SET:-}"
SET_ARGS=()
for o in "${OVERRIDES[@]}"; do SET_ARGS+=(--set "$o"); done
POINTER=$STORE/.launch/${SLURM_JOB_ID:-$$}.spec
# The ranks' launcher: srun on a cluster; LAUNCH_RANKS replaces it (the project's test runs one
# local torchrun in its place: LAUNCH_RANKS="" runs it directly).
LAUNCH_RANKS=${LAUNCH_RANKS-srun --ntasks-per-node=1}
MASTER=${MASTER_ADDR:-$(scontrol show hostnames "${SLURM_JOB_NODELIST:-localhost}" 2>/dev/null | head -n1 || hostname)}

cd "$REPO"
DISPRCNN_EXTERNAL_LAUNCH=$POINTER "$DISPRCNN" "$STAGE" --profile "$PROFILE" --artifacts "$STORE" "${SET_ARGS[@]}" \
    --set "training.nproc=$NPROC" --set "training.threads=$THREADS" &
coordinator=$!
# Wait for the payload; a version that is already complete needs no ranks (the coordinator exits).
while [ ! -s "$POINTER" ] && kill -0 "$coordinator" 2>/dev/null; do sleep 2; done
if [ -s "$POINTER" ]; then
    # shellcheck disable=SC2086  # LAUNCH_RANKS is a command line
    if ! OMP_NUM_THREADS=$THREADS $LAUNCH_RANKS "$PYTHON" -m torch.distributed.run --nnodes="$NODES" \
        --nproc_per_node="$NPROC_PER_NODE" --rdzv_backend=c10d --rdzv_endpoint="$MASTER:${RDZV_PORT:-29500}" \
        --rdzv_id="${SLURM_JOB_ID:-$$}" -m networks.tasks "$(cat "$POINTER")"; then
        # A rank that died without writing its error leaves the coordinator waiting: stop it.
        kill "$coordinator" 2>/dev/null || true
        echo "the training ranks failed; the coordinator was stopped (rerun to resume from the last checkpoint)" >&2
        exit 1
    fi
fi
wait "$coordinator"
