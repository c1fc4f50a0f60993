#!/usr/bin/env bash
# Stop the cluster of .ci/slurm/up.sh DIR:  .ci/slurm/down.sh DIR  (./run slurm-down calls it).
# Cancels its jobs, stops slurmd, slurmctld and munged by their pid files, and then any
# slurmstepd that slurmd started (they carry ELLIPSLEPC_SLURM_DAEMON_OF=DIR in their environment)
# with the job processes under them.  Leaves DIR (logs) in place; idempotent.
set -uo pipefail
DIR="${1:?usage: down.sh DIR}"
[ -d "$DIR" ] || exit 0
DIR="$(cd "$DIR" && pwd)"
CONF="$DIR/slurm.conf"
log() { printf '[slurm-down] %s\n' "$*" >&2; }

alive() { [ -n "${1:-}" ] && kill -0 "$1" 2>/dev/null; }
# started by up.sh for this DIR (a stale pid file may name somebody else's process by now)
ours() { { tr '\0' '\n' < "/proc/$1/environ"; } 2>/dev/null | grep -qx "ELLIPSLEPC_SLURM_DAEMON_OF=$DIR"; }
pid_of() {
  local p
  p="$(cat "$DIR/run/$1.pid" 2>/dev/null)" || return 0
  [ -n "$p" ] && ours "$p" && echo "$p"
  return 0
}

# the processes started for this cluster: the daemons and the slurmstepd they forked
marked() {
  local p
  for p in /proc/[0-9]*; do
    p="${p#/proc/}"
    [ "$p" != "$munged" ] && ours "$p" && echo "$p"
  done
}
# a process and all its descendants (the job steps under a slurmstepd)
tree() {
  local p c
  for p in "$@"; do
    echo "$p"
    for c in $(cat /proc/"$p"/task/*/children 2>/dev/null); do tree "$c"; done
  done
}
stop() {      # TERM, up to 10 s, then KILL
  local pids=("$@") p k
  [ ${#pids[@]} -gt 0 ] || return 0
  kill -TERM "${pids[@]}" 2>/dev/null
  for k in $(seq 50); do
    local any=
    for p in "${pids[@]}"; do alive "$p" && any=1; done
    [ -z "$any" ] && return 0
    sleep 0.2
  done
  kill -KILL "${pids[@]}" 2>/dev/null
  return 0
}

ctld="$(pid_of slurmctld)"; slurmd="$(pid_of slurmd)"; munged="$(pid_of munged)"
if alive "$ctld" && [ -f "$CONF" ]; then
  SLURM_CONF="$CONF" scancel --full --quiet --partition=debug 2>/dev/null || true
  for _ in $(seq 75); do
    [ -z "$(SLURM_CONF="$CONF" squeue -h -o %i 2>/dev/null)" ] && break
    sleep 0.2
  done
fi
alive "$slurmd" && stop "$slurmd"
alive "$ctld" && stop "$ctld"
# anything left of the jobs: slurmstepd with their children
left=($(tree $(marked) | sort -u))
if [ ${#left[@]} -gt 0 ]; then
  log "stopping leftover processes ${left[*]}"
  stop "${left[@]}"
fi
# munged last: the others authenticate through it until they are gone
alive "$munged" && stop "$munged"
rm -f "$DIR"/run/*.pid
log "down ($DIR)"
exit 0
