#!/bin/bash
# A job array instead of one large MPI job: element K of M takes the slice of the study's
# tasks with index % M == K (its own ranks deal that slice round robin).  Every element writes
# its finished tasks as shards into the same OUT.parts/; none of them merges.  When the array
# is done, merge.sbatch (a plain `ellipslepc study` run: all tasks done -> merge) writes OUT,
# the figures and the report.  An element killed at its time limit is simply resubmitted.
#
#   jid=$(sbatch --parsable --array=0-15 examples/slurm/slice.sbatch studies/paper-2d.toml)
#   sbatch --dependency=afterok:$jid examples/slurm/merge.sbatch studies/paper-2d.toml
#
#SBATCH --job-name=ellipslepc-slice
#SBATCH --ntasks=4
#SBATCH --cpus-per-task=1
#SBATCH --mem-per-cpu=2G
#SBATCH --time=12:00:00
#SBATCH --output=%x-%A_%a.out
set -euo pipefail
CONFIG="${1:?usage: sbatch --array=0-M1 slice.sbatch CONFIG.toml}"
NAME="$(basename "$CONFIG" .toml)"
OUT="$SLURM_SUBMIT_DIR/out/$NAME/results.h5"
ROOT="${ELLIPSLEPC_ROOT:-$SLURM_SUBMIT_DIR}"
PY="${ELLIPSLEPC_PYTHON:-$ROOT/.venv/bin/python}"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# Numba's cache, srun's PMI flavour: as in study.sbatch
if [ -z "${NUMBA_CACHE_DIR:-}" ]; then
  export NUMBA_CACHE_DIR="${TMPDIR:-/tmp}/ellipslepc-numba-${SLURM_JOB_ID}"
  trap 'rm -rf "$NUMBA_CACHE_DIR"' EXIT
fi
export SLURM_MPI_TYPE="${SLURM_MPI_TYPE:-pmix}"
mkdir -p "$(dirname "$OUT")"
srun "$PY" -m ellipslepc study "$CONFIG" --out "$OUT" --no-figures \
  --slice "$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT"
