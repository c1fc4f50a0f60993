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
# already finished (results and no OUT.parts: a later piece of chain.sh): nothing to do
if [ -f "$OUT" ] && [ ! -d "$OUT.parts" ]; then echo "$OUT is complete: nothing to do"; exit 0; fi

# one rank per core: no hidden threads under the ranks
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 NUMBA_NUM_THREADS=1
# Numba's cache: a directory you set (NUMBA_CACHE_DIR, e.g. one warmed by a first run: every
# job then skips the minutes of compiling), else a per-job one on node-local disk (shared file
# systems and many writers do not mix), removed at the end
if [ -z "${NUMBA_CACHE_DIR:-}" ]; then
  export NUMBA_CACHE_DIR="${TMPDIR:-/tmp}/ellipslepc-numba-$SLURM_JOB_ID"
  trap 'rm -rf "$NUMBA_CACHE_DIR"' EXIT
fi
# srun starts the MPI ranks through Slurm's PMIx plugin: Debian's Open MPI 4.1 is built with
# PMIx only (no PMI-1/PMI-2 components), and with --mpi=none or pmi2 every rank aborts in
# MPI_Init.  An MPI built for PMI-2 (MPICH, Intel MPI): SLURM_MPI_TYPE=pmi2 sbatch ...
export SLURM_MPI_TYPE="${SLURM_MPI_TYPE:-pmix}"

# PETSc / SLEPc options for the spectra of large packings (spectra.solver = "slepc" or "auto"
# above 4000 DOF): shift-and-invert Krylov-Schur on MUMPS.  They reach PETSc through
# PETSC_OPTIONS (or append them to the command line after `--`).
export PETSC_OPTIONS="${PETSC_OPTIONS:--eps_tol 1e-10 -eps_max_it 500 -st_type sinvert \
-st_ksp_type preonly -st_pc_type cholesky -st_pc_factor_mat_solver_type mumps \
-mat_mumps_icntl_14 50}"

# Python environment: the repository's ./run setup venv, or a module/conda env of your site
PY="${ELLIPSLEPC_PYTHON:-$ROOT/.venv/bin/python}"

# On the time-limit warning (USR1 to this script), stop cleanly: finished tasks are already on
# disk.  SIGTERM goes to the ranks (scancel signals the job's steps, not this script), which end
# their run and remove their temporaries; a SIGTERM to srun itself would SIGKILL them instead.
trap 'echo "time limit near: stopping; resubmit to resume"; scancel --signal=TERM "$SLURM_JOB_ID"' USR1

srun --kill-on-bad-exit=1 "$PY" -m ellipslepc study "$CONFIG" --out "$OUT" --no-figures &
PID=$!
# a trapped signal ends `wait` early: wait on until srun itself has ended
status=0
wait "$PID" || status=$?
while kill -0 "$PID" 2>/dev/null; do status=0; wait "$PID" || status=$?; done

# all tasks done (the results file exists and no .parts directory): figures + report, serially
if [ "$status" -eq 0 ] && [ -f "$OUT" ] && [ ! -d "$OUT.parts" ]; then
  "$PY" -m ellipslepc figures "$OUT" --quiet
fi
exit "$status"
