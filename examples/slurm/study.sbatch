#!/bin/bash
# A study over many nodes: one MPI rank per core; the study's tasks (dim, N, alpha, variant,
# seed) are dealt to the ranks round robin, each finished task is its own shard file, so a
# job killed at the time limit is resubmitted and resumes where it stopped (see chain.sh).
#
#   sbatch examples/slurm/study.sbatch studies/paper-3d.toml
#
#SBATCH --job-name=ellipslepc-study
#SBATCH --nodes=8
#SBATCH --ntasks-per-node=32
#SBATCH --cpus-per-task=1
#SBATCH --mem-per-cpu=2G
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
#SBATCH --signal=B:USR1@300
set -euo pipefail

CONFIG="${1:?usage: sbatch study.sbatch CONFIG.toml [RESULTS.h5]}"
NAME="$(basename "$CONFIG" .toml)"
OUT="${2:-$SLURM_SUBMIT_DIR/out/$NAME/results.h5}"
ROOT="${ELLIPSLEPC_ROOT:-$SLURM_SUBMIT_DIR}"
mkdir -p "$(dirname "$OUT")"

# one rank per core: no hidden threads under the ranks
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# Numba's cache on a node-local disk (shared file systems and many writers do not mix)
export NUMBA_CACHE_DIR="${TMPDIR:-/tmp}/ellipslepc-numba-$SLURM_JOB_ID"

# PETSc / SLEPc options for the spectra of large packings (spectra.solver = "slepc" or "auto"
# above 4000 DOF): shift-and-invert Krylov-Schur on MUMPS.  They reach PETSc through
# PETSC_OPTIONS (or append them to the command line after `--`).
export PETSC_OPTIONS="${PETSC_OPTIONS:--eps_tol 1e-10 -eps_max_it 500 -st_type sinvert \
-st_ksp_type preonly -st_pc_type cholesky -st_pc_factor_mat_solver_type mumps \
-mat_mumps_icntl_14 50}"

# Python environment: the repository's ./run setup venv, or a module/conda env of your site
PY="${ELLIPSLEPC_PYTHON:-$ROOT/.venv/bin/python}"

# On the time-limit warning, stop cleanly: finished tasks are already on disk.
trap 'echo "time limit near: stopping; resubmit to resume"; kill -TERM "$PID"; wait "$PID"' USR1

srun --kill-on-bad-exit=1 "$PY" -m ellipslepc study "$CONFIG" --out "$OUT" --no-figures &
PID=$!
wait "$PID"

# all tasks done (the results file exists and no .parts directory): figures + report, serially
if [ -f "$OUT" ] && [ ! -d "$OUT.parts" ]; then
  "$PY" -m ellipslepc figures "$OUT" --quiet
fi
