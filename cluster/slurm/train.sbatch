#!/usr/bin/env bash
# A training stage (train-idisp, train-smrcnn, train-fullframe, train-box3d*) on one node with
# NPROC torchrun ranks (DistributedDataParallel; gloo on CPUs, nccl on GPUs), checkpoints in the
# shared store: a preempted or requeued job resumes from its last checkpoint.
# Usage: sbatch --export=ALL,STAGE=train-idisp,PROFILE=paper,STORE=/shared/store,NPROC=4 \
#            --gpus-per-node=4 cluster/slurm/train.sbatch
# Several nodes: train_multinode.sbatch.
#SBATCH --job-name=disprcnn-train
#SBATCH --nodes=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=64G
#SBATCH --time=24:00:00
#SBATCH --requeue
#SBATCH --output=disprcnn-%x-%j.log
set -euo pipefail
: "${STAGE:?STAGE: the training stage}"
: "${STORE:?STORE: the artifact store on shared storage}"
PROFILE=${PROFILE:-demo}
REPO=${REPO:-${SLURM_SUBMIT_DIR:-$PWD}}
DISPRCNN=${DISPRCNN:-$REPO/.venv/bin/disprcnn}
NPROC=${NPROC:-1}
THREADS=$(( ${SLURM_CPUS_PER_TASK:-$(nproc)} / NPROC ))
[ "$THREADS" -ge 1 ] || THREADS=1
read -r -a OVERRIDES <<< "${SET:-}"
SET_ARGS=()
for o in "${OVERRIDES[@]}"; do SET_ARGS+=(--set "$o"); done
cd "$REPO"
exec "$DISPRCNN" "$STAGE" --profile "$PROFILE" --artifacts "$STORE" "${SET_ARGS[@]}" \
    --set "training.nproc=$NPROC" --set "training.threads=$THREADS"
