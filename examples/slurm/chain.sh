#!/bin/bash
# Submit a study as a chain of dependent jobs: each resumes the previous one (finished tasks
# are shards on disk), the last one merges and draws the figures.
#   examples/slurm/chain.sh studies/paper-3d.toml 5
set -euo pipefail
CONFIG="${1:?usage: chain.sh CONFIG.toml [JOBS]}"
JOBS="${2:-3}"
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
prev=""
for k in $(seq 1 "$JOBS"); do
  dep=${prev:+--dependency=afterany:$prev}
  prev=$(sbatch --parsable $dep "$HERE/study.sbatch" "$CONFIG")
  echo "job $k: $prev"
done
