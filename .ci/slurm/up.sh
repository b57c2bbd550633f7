#!/usr/bin/env bash
# Bring up a one-node SLURM cluster on this machine (Debian; run as root), for the executor test.
#
# Idempotent: a cluster that already answers (`scontrol ping`, node idle) is left as it is.
# No systemd needed: munged, slurmctld and slurmd are started as plain daemons. No cgroups
# either: process tracking by /proc (proctrack/linuxproc) and no task plugin, so it also runs
# inside containers. State and logs live under $SLURM_CI_DIR (default /var/tmp/dimreturn-slurm).
set -euo pipefail

state=${SLURM_CI_DIR:-/var/tmp/dimreturn-slurm}
conf=/etc/slurm/slurm.conf

say() { echo "[slurm-ci] $*"; }

node_ready() {
  scontrol ping 2>/dev/null | grep -q UP &&
    sinfo -h -N -o '%T' 2>/dev/null | grep -qE '^(idle|mixed|allocated)'
}

if command -v scontrol >/dev/null && node_ready; then
  say "cluster already up: $(sinfo -h -N -o '%N %T %c CPUs')"
  exit 0
fi

if [ "$(id -u)" != 0 ]; then
  say "needs root (installs packages, writes $conf, starts daemons)"; exit 1
fi

if ! command -v slurmctld >/dev/null || ! command -v slurmd >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurmctld slurmd slurm-client munge from Debian"
  export DEBIAN_FRONTEND=noninteractive
  apt-get update -qq
  # policy-rc.d / no systemd: the packages' own service start fails harmlessly; we start them below.
  apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge >/dev/null
fi

mkdir -p "$state"/{ctld,d,log} /run/munge /var/log/munge /var/lib/munge /etc/munge
chown munge:munge /run/munge /var/log/munge /var/lib/munge /etc/munge
if [ ! -s /etc/munge/munge.key ]; then
  say "creating munge key"
  if command -v mungekey >/dev/null; then mungekey --create --keyfile=/etc/munge/munge.key
  else dd if=/dev/urandom of=/etc/munge/munge.key bs=1 count=1024 status=none; fi
  chown munge:munge /etc/munge/munge.key; chmod 400 /etc/munge/munge.key
fi
if ! munge -n 2>/dev/null | unmunge >/dev/null 2>&1; then
  say "starting munged"
  runuser -u munge -- /usr/sbin/munged
  for _ in $(seq 50); do munge -n 2>/dev/null | unmunge >/dev/null 2>&1 && break; sleep 0.1; done
  munge -n | unmunge >/dev/null
fi

host=$(hostname -s)
# The node's hardware as slurmd sees it (CPUs, sockets, cores, memory), less 1 GB of memory.
hw=$(slurmd -C | head -1 | sed -e 's/^NodeName=[^ ]* //' -e 's/ *UpTime.*//')
mem=$(sed -n 's/.*RealMemory=\([0-9]*\).*/\1/p' <<<"$hw")
hw=$(sed "s/RealMemory=[0-9]*/RealMemory=$((mem > 2048 ? mem - 1024 : mem))/" <<<"$hw")
mkdir -p /etc/slurm
cat > "$conf" <<CONF
# Written by dimreturn's .ci/slurm/up.sh: a one-node cluster on $host for tests.
ClusterName=dimreturn-ci
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$state/ctld
SlurmdSpoolDir=$state/d
SlurmctldPidFile=$state/slurmctld.pid
SlurmdPidFile=$state/slurmd.pid
SlurmctldLogFile=$state/log/slurmctld.log
SlurmdLogFile=$state/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
DefMemPerCPU=1024
SchedulerType=sched/backfill
SchedulerParameters=sched_interval=2
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
MpiDefault=none
ReturnToService=2
SlurmctldTimeout=30
SlurmdTimeout=30
InactiveLimit=0
KillWait=5
MinJobAge=300
NodeName=$host $hw State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF

if ! scontrol ping 2>/dev/null | grep -q UP; then
  say "starting slurmctld"
  /usr/sbin/slurmctld -c -i
fi
alive() { [ -s "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }
if ! alive "$state/slurmd.pid"; then
  say "starting slurmd"
  /usr/sbin/slurmd
fi

for _ in $(seq 60); do node_ready && break; sleep 0.5; done
if ! node_ready; then
  scontrol update nodename="$host" state=resume 2>/dev/null || true
  for _ in $(seq 20); do node_ready && break; sleep 0.5; done
fi
if node_ready; then
  say "cluster up: $(sinfo -h -N -o '%N %T %c CPUs %m MB')"
else
  say "cluster did not come up; logs follow"
  scontrol ping || true; sinfo -N -l || true
  tail -n 30 "$state"/log/slurmctld.log "$state"/log/slurmd.log || true
  exit 1
fi
