#!/bin/bash
# levee workers on HPC cluster nodes: each task is one `levee worker` that claims jobs from the
# shared PostgreSQL and runs them in the shared data directory, until the allocation ends.
#
#   export LEVEE_DATABASE_URL=postgres://levee:…@db.example.org:5432/levee
#   export LEVEE_DATA_DIR=/scratch/$USER/levee-data   # on the cluster's shared file system
#   sbatch deploy/slurm/levee-workers.sbatch
#
# Two minutes before the time limit Slurm sends SIGTERM to the workers: their running jobs
# checkpoint and go back to the queue, and resume on the next allocation (or anywhere else).
#SBATCH --job-name=levee-workers
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=32
#SBATCH --mem=16G
#SBATCH --time=12:00:00
#SBATCH --signal=TERM@120
#SBATCH --output=levee-workers-%j.log
set -euo pipefail

: "${LEVEE_DATABASE_URL:?set LEVEE_DATABASE_URL to the shared PostgreSQL (postgres://...)}"
DATA_DIR="${LEVEE_DATA_DIR:-$HOME/levee-data}"
LEVEE="${LEVEE_BIN:-levee}"
# threads per simulation, and as many simulations per node as the cores allow
THREADS="${LEVEE_THREADS_PER_JOB:-8}"
CPUS="${SLURM_CPUS_PER_TASK:-8}"
MAX_JOBS=$(( CPUS / THREADS > 0 ? CPUS / THREADS : 1 ))

mkdir -p "$DATA_DIR"
echo "levee workers: ${SLURM_JOB_NUM_NODES:-1} node(s) x ${MAX_JOBS} job(s) x ${THREADS} thread(s); data in ${DATA_DIR}"
srun --kill-on-bad-exit=0 "$LEVEE" worker \
    --database "$LEVEE_DATABASE_URL" \
    --data-dir "$DATA_DIR" \
    --threads-per-job "$THREADS" \
    --max-jobs "$MAX_JOBS"
