#!/bin/bash
# Merge a finished study (after slice.sbatch) and draw its figures and report; with
# PARTIAL=1, merge whatever is finished so far (results marked partial) and draw that.
#   sbatch examples/slurm/merge.sbatch studies/paper-3d.toml
#SBATCH --job-name=ellipslepc-merge
#SBATCH --ntasks=1
#SBATCH --mem=8G
#SBATCH --time=01:00:00
set -euo pipefail
CONFIG="${1:?usage: sbatch merge.sbatch CONFIG.toml}"
NAME="$(basename "$CONFIG" .toml)"
ROOT="${ELLIPSLEPC_ROOT:-$SLURM_SUBMIT_DIR}"
PY="${ELLIPSLEPC_PYTHON:-$ROOT/.venv/bin/python}"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 NUMBA_NUM_THREADS=1
"$PY" -m ellipslepc study "$CONFIG" --out "$SLURM_SUBMIT_DIR/out/$NAME/results.h5" \
  ${PARTIAL:+--partial}
