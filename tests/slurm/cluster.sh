#!/usr/bin/env bash
# A one-node Slurm cluster on this machine for the tests (`tests/slurm.rs`): `cluster.sh start` installs Debian's
# slurm-wlm and munge when they are missing, writes a one-node slurm.conf from this machine's cores and memory,
# starts munged, slurmctld and slurmd, and waits until the node is idle; `cluster.sh stop` stops the three by
# the PIDs they wrote; `cluster.sh status` says whether it answers. Settings that work without systemd or
# cgroup delegation (../shared/CLUSTER.md): process tracking by /proc, no task or accounting-gather plugins.
# State, spool and logs live in $VOLCANO_SLURM_DIR (default /tmp/volcano-slurm). It needs root (the daemons and
# apt-get); it refuses to replace a slurm.conf it did not write.
set -euo pipefail
dir=${VOLCANO_SLURM_DIR:-/tmp/volcano-slurm}
conf=/etc/slurm/slurm.conf
marker="# written by volcano tests/slurm/cluster.sh"

need_root() {
    if [ "$(id -u)" != 0 ]; then
        echo "cluster.sh: the Slurm daemons and apt-get need root" >&2
        exit 2
    fi
}

install() {
    if command -v slurmctld >/dev/null && command -v slurmd >/dev/null && command -v munged >/dev/null; then
        return
    fi
    echo "cluster.sh: installing slurm-wlm and munge (apt-get)" >&2
    export DEBIAN_FRONTEND=noninteractive
    apt-get update -qq
    apt-get install -y -qq slurm-wlm munge >/dev/null
}

write_conf() {
    if [ -f "$conf" ] && ! grep -qF "$marker" "$conf"; then
        echo "cluster.sh: $conf exists and was not written here; not replacing it" >&2
        exit 3
    fi
    local host cpus mem
    host=$(hostname -s)
    cpus=$(nproc)
    # MiB, a little under MemTotal (slurmd refuses a node that claims more than it has).
    mem=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.9 }' /proc/meminfo)
    mkdir -p /etc/slurm "$dir/state" "$dir/spool" "$dir/log"
    cat >"$conf" <<CONF
$marker
ClusterName=volcano-test
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
ReturnToService=2
StateSaveLocation=$dir/state
SlurmdSpoolDir=$dir/spool
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SchedulerType=sched/backfill
MinJobAge=300
KillWait=30
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
}

answers() {
    timeout 5 sinfo -h >/dev/null 2>&1
}

start() {
    need_root
    install
    write_conf
    mkdir -p /run/munge
    chown munge:munge /run/munge 2>/dev/null || true
    if ! (munge -n | unmunge) >/dev/null 2>&1; then
        su -s /bin/sh munge -c /usr/sbin/munged 2>/dev/null || /usr/sbin/munged --force
    fi
    if ! answers; then
        slurmctld
        slurmd
    fi
    for _ in $(seq 60); do
        if timeout 5 sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
            echo "cluster.sh: one-node cluster up ($(hostname -s), $(nproc) CPUs)" >&2
            return
        fi
        sleep 1
    done
    echo "cluster.sh: the node did not come up; see $dir/log" >&2
    tail -n 20 "$dir/log/slurmctld.log" "$dir/log/slurmd.log" >&2 || true
    exit 1
}

stop() {
    for pidfile in "$dir/slurmd.pid" "$dir/slurmctld.pid" /run/munge/munged.pid; do
        if [ -f "$pidfile" ]; then
            kill "$(cat "$pidfile")" 2>/dev/null || true
        fi
    done
    echo "cluster.sh: stopped" >&2
}

case "${1:-}" in
    start) start ;;
    stop) stop ;;
    status) if answers; then echo up; else echo down; exit 1; fi ;;
    *) echo "usage: $0 start|stop|status" >&2; exit 2 ;;
esac
