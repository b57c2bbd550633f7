#!/usr/bin/env bash
# Stop the one-node cluster that up.sh started (by the pid files it wrote); keeps the packages.
set -u
state=${SLURM_CI_DIR:-/var/tmp/dimreturn-slurm}
for daemon in slurmd slurmctld; do
  pidfile=$state/$daemon.pid
  if [ -s "$pidfile" ] && kill -0 "$(cat "$pidfile")" 2>/dev/null; then
    echo "[slurm-ci] stopping $daemon ($(cat "$pidfile"))"
    kill "$(cat "$pidfile")"
  fi
done
