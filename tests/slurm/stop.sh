#!/usr/bin/env bash
# Stop the test cluster started by start.sh DIR. Idempotent: missing or stale
# pid files are ignored. Only processes that belong to DIR are signalled.
#
# Usage: tests/slurm/stop.sh DIR
set -uo pipefail

[ $# -eq 1 ] || { echo "usage: $0 DIR" >&2; exit 1; }
[ -d "$1" ] || exit 0
DIR=$(cd "$1" && pwd)
export SLURM_CONF=$DIR/slurm.conf

# Is PID alive and still the program we started? (comm check guards against
# PID reuse). A zombie counts as dead: the daemons are orphans once start.sh
# exits, and a lazy PID 1 (this VM's reaps every ~1-2 s) keeps them as
# zombies, which `kill -0` still reports as alive.
alive() {
    [ "$(cat "/proc/$1/comm" 2>/dev/null)" = "$2" ] || return 1
    ! grep -q '^State:[[:space:]]*Z' "/proc/$1/status" 2>/dev/null
}

pid_of() { [ -s "$DIR/$1.pid" ] && cat "$DIR/$1.pid"; }

# 1. Cancel jobs while the daemons are still up. Stopping slurmd does NOT
#    stop running jobs: their slurmstepd would outlive the cluster.
ctld=$(pid_of slurmctld || true)
if [ -n "$ctld" ] && alive "$ctld" slurmctld && [ -f "$SLURM_CONF" ]; then
    jobs=$(squeue -h -o '%i' 2>/dev/null || true)
    if [ -n "$jobs" ]; then
        # shellcheck disable=SC2086
        scancel $jobs 2>/dev/null || true
        # Running jobs get TERM, then KILL after KillWait (5 s); allow 15 s.
        for _ in $(seq 1 75); do
            [ -z "$(squeue -h -o '%i' 2>/dev/null)" ] && break
            sleep 0.2
        done
    fi
fi

stop_pid() {  # stop_pid PID NAME: TERM, wait up to ~10 s, then KILL
    local pid=$1 name=$2
    alive "$pid" "$name" || return 0
    kill -TERM "$pid" 2>/dev/null
    for _ in $(seq 1 100); do
        alive "$pid" "$name" || return 0
        sleep 0.1
    done
    echo "slurm/stop.sh: $name ($pid) ignored TERM, sending KILL" >&2
    kill -KILL "$pid" 2>/dev/null
    for _ in $(seq 1 50); do alive "$pid" "$name" || return 0; sleep 0.1; done
}

# 2. Daemons: slurmd first, then the controller, munged last since both
#    authenticate through it while shutting down.
for name in slurmd slurmctld munged; do
    pid=$(pid_of "$name" || true)
    [ -n "$pid" ] && stop_pid "$pid" "$name"
    rm -f "$DIR/$name.pid"
done

# 3. Fallback: slurmstepd left over (e.g. controller already dead, so step 1
#    could not cancel). They inherited SLURM_CONF=DIR/slurm.conf from slurmd,
#    which identifies them; kill each one's process tree, children first.
kill_tree() {
    local c
    for c in $(pgrep -P "$1"); do kill_tree "$c"; done
    kill -KILL "$1" 2>/dev/null
}
for env in /proc/[0-9]*/environ; do
    p=${env#/proc/}; p=${p%/environ}
    alive "$p" slurmstepd || continue
    { tr '\0' '\n' <"$env"; } 2>/dev/null | grep -qxF "SLURM_CONF=$SLURM_CONF" || continue
    echo "slurm/stop.sh: killing leftover slurmstepd $p and its children" >&2
    kill_tree "$p"
done
exit 0
