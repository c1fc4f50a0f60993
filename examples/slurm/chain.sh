#!/bin/bash
# Submit a study as a chain of dependent jobs: each resumes the previous one (finished tasks
# are shards on disk), the one that finishes the study merges and draws the figures, any later
# one finds the results complete and ends at once.  Further arguments go to every sbatch:
#   examples/slurm/chain.sh studies/paper-3d.toml 5
#   examples/slurm/chain.sh studies/quick.toml 2 --nodes=1 --ntasks-per-node=2 --time=00:10:00
set -euo pipefail
CONFIG="${1:?usage: chain.sh CONFIG.toml [JOBS [SBATCH OPTIONS...]]}"
JOBS="${2:-3}"
shift $(( $# < 2 ? $# : 2 ))
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
prev=""
for k in $(seq 1 "$JOBS"); do
  dep=${prev:+--dependency=afterany:$prev}
  prev=$(sbatch --parsable $dep "$@" "$HERE/study.sbatch" "$CONFIG")
  echo "job $k: $prev"
done
