#!/usr/bin/env bash
# Bring up a one-node Slurm cluster (slurmctld + slurmd, Debian's slurm-wlm 22.05) with its own
# munged, for the Slurm tests:  .ci/slurm/up.sh DIR   (./run slurm-up calls it).
#
# Everything lives under DIR: slurm.conf, the munge key and socket, the state, spool, log and
# pid files.  Nothing under /etc, /var or /run is touched, the ports are free ones picked now,
# and .ci/slurm/down.sh DIR stops exactly the daemons started here (by their pid files).
# Prints the line `export SLURM_CONF=DIR/slurm.conf` that the client commands need.
# Needs root (slurmd starts the jobs as their user) and the packages slurmctld slurmd
# slurm-client munge.
set -euo pipefail
HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
DIR="${1:?usage: up.sh DIR}"
mkdir -p "$DIR"
DIR="$(cd "$DIR" && pwd)"
CONF="$DIR/slurm.conf"
log() { printf '[slurm-up] %s\n' "$*" >&2; }

alive() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

if alive "$DIR/run/slurmctld.pid" && alive "$DIR/run/slurmd.pid" && alive "$DIR/run/munged.pid"
then
  log "already up in $DIR"
  echo "export SLURM_CONF=$CONF"
  exit 0
fi
# half up (a crash, a kill -9): clear it first
[ -d "$DIR/run" ] && "$HERE/down.sh" "$DIR" >/dev/null 2>&1 || true

for b in munged slurmctld slurmd sbatch srun sinfo; do
  command -v "$b" >/dev/null || { log "missing $b: apt-get install slurmctld slurmd slurm-client munge (./run slurm-up does it)"; exit 1; }
done
[ "$(id -u)" -eq 0 ] || { log "needs root (slurmd runs the jobs as the submitting user)"; exit 1; }

rm -rf "$DIR/state" "$DIR/spool" "$DIR/log" "$DIR/run" "$DIR/munge"
mkdir -p "$DIR/state" "$DIR/spool" "$DIR/log" "$DIR/run" "$DIR/munge"
chmod 0700 "$DIR/munge"

# ---- munge: our own key and socket
dd if=/dev/urandom of="$DIR/munge/munge.key" bs=1024 count=1 status=none
chmod 0400 "$DIR/munge/munge.key"
env ELLIPSLEPC_SLURM_DAEMON_OF="$DIR" munged --force \
  --key-file="$DIR/munge/munge.key" --socket="$DIR/munge/munge.socket" \
  --pid-file="$DIR/run/munged.pid" --log-file="$DIR/log/munged.log" \
  --seed-file="$DIR/munge/munged.seed"
for _ in $(seq 50); do [ -S "$DIR/munge/munge.socket" ] && break; sleep 0.1; done
echo ok | munge -S "$DIR/munge/munge.socket" | unmunge -S "$DIR/munge/munge.socket" >/dev/null \
  || { log "munged does not answer; see $DIR/log/munged.log"; exit 1; }

# ---- slurm.conf from the template: this host, free ports, CPUs and memory
free_port() {
  python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])'
}
HOST="$(hostname -s)"
CTLD_PORT="${ELLIPSLEPC_SLURMCTLD_PORT:-$(free_port)}"
SLURMD_PORT="${ELLIPSLEPC_SLURMD_PORT:-$(free_port)}"
while [ "$SLURMD_PORT" = "$CTLD_PORT" ]; do SLURMD_PORT="$(free_port)"; done
CPUS="${ELLIPSLEPC_SLURM_CPUS:-2}"
# memory Slurm may hand out: 3/4 of the machine's, at most 16 GiB
MEM_MB="$(awk '/^MemTotal:/ { m = int($2 / 1024 * 3 / 4); print (m > 16384 ? 16384 : m) }' /proc/meminfo)"
MEM_MB="${ELLIPSLEPC_SLURM_MEM_MB:-$MEM_MB}"
sed -e "s|@DIR@|$DIR|g" -e "s|@HOST@|$HOST|g" -e "s|@CTLD_PORT@|$CTLD_PORT|g" \
    -e "s|@SLURMD_PORT@|$SLURMD_PORT|g" -e "s|@CPUS@|$CPUS|g" -e "s|@MEM_MB@|$MEM_MB|g" \
    "$HERE/slurm.conf.in" > "$CONF.tmp"
mv "$CONF.tmp" "$CONF"
: > "$DIR/plugstack.conf"          # not /etc/slurm/plugstack.conf
export SLURM_CONF="$CONF"

# ---- the daemons (they fork into the background and write their pid files)
cd "$DIR"
env ELLIPSLEPC_SLURM_DAEMON_OF="$DIR" slurmctld -f "$CONF"
for _ in $(seq 100); do scontrol ping 2>/dev/null | grep -q UP && break; sleep 0.2; done
scontrol ping | grep -q UP || { log "slurmctld is not up; see $DIR/log/slurmctld.log"; exit 1; }
env ELLIPSLEPC_SLURM_DAEMON_OF="$DIR" slurmd -f "$CONF"
for _ in $(seq 150); do
  state="$(sinfo -h -N -o '%t' 2>/dev/null | head -n 1)"
  case "$state" in idle|mix|alloc) break ;; esac
  sleep 0.2
done
case "$state" in
  idle|mix|alloc) ;;
  *) log "node state '$state'; see $DIR/log/slurmd.log"; exit 1 ;;
esac
log "up: one node $HOST, $CPUS CPUs, ${MEM_MB} MB, slurmctld :$CTLD_PORT, slurmd :$SLURMD_PORT ($DIR)"
echo "export SLURM_CONF=$CONF"
