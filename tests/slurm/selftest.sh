#!/usr/bin/env bash
# Self-test for start.sh / stop.sh: runs ROUNDS (default 2) start/stop cycles
# in fresh temp dirs and checks dependencies, failed dependencies, cancel and
# that nothing is left running afterwards. Needs root. Exit 0 = all good.
set -euo pipefail
HERE=$(cd "$(dirname "$0")" && pwd)
ROUNDS=${1:-2}

fail() { echo "FAIL: $*" >&2; "$HERE/stop.sh" "$DIR"; exit 1; }

# wait_state JOB STATE [SECS]: poll `squeue -t all` until JOB is in STATE.
wait_state() {
    local t=$((SECONDS + ${3:-30})) s
    while [ $SECONDS -lt $t ]; do
        s=$(squeue -h -t all -j "$1" -o '%T' 2>/dev/null || true)
        [ "$s" = "$2" ] && return 0
        sleep 0.2
    done
    fail "job $1: wanted $2, last state '$s'"
}

for round in $(seq 1 "$ROUNDS"); do
    DIR=$(mktemp -d)
    t0=$(date +%s.%N)
    eval "$("$HERE/start.sh" "$DIR")"   # sets SLURM_CONF
    t1=$(date +%s.%N)
    echo "round $round: start took $(awk "BEGIN{printf \"%.2f\", $t1 - $t0}") s ($DIR)"

    # Ordering: B (afterok:A) must see A's output.
    A=$(sbatch --parsable --output="$DIR/A.out" --wrap "sleep 1; echo a > $DIR/a.txt")
    B=$(sbatch --parsable --output="$DIR/B.out" --dependency=afterok:"$A" --wrap "cat $DIR/a.txt > $DIR/b.txt")
    [ "$(squeue -h -j "$B" -o '%T %r')" = "PENDING Dependency" ] || fail "B not waiting on dependency"
    wait_state "$B" COMPLETED
    [ "$(cat "$DIR/b.txt")" = a ] || fail "b.txt wrong"

    # Failed parent: plain dependent stays PENDING/DependencyNeverSatisfied,
    # the --kill-on-invalid-dep=yes one is CANCELLED by slurm itself.
    F=$(sbatch --parsable --wrap 'exit 1' --output=/dev/null)
    G=$(sbatch --parsable --dependency=afterok:"$F" --output=/dev/null --wrap "touch $DIR/never")
    H=$(sbatch --parsable --kill-on-invalid-dep=yes --dependency=afterok:"$F" --output=/dev/null --wrap "touch $DIR/never")
    wait_state "$F" FAILED
    wait_state "$H" CANCELLED
    t=$((SECONDS + 10))
    until [ "$(squeue -h -j "$G" -o '%r')" = DependencyNeverSatisfied ]; do
        [ $SECONDS -lt $t ] || fail "G never got DependencyNeverSatisfied"; sleep 0.2
    done
    scancel "$G"; wait_state "$G" CANCELLED
    [ ! -e "$DIR/never" ] || fail "dependent job ran"

    # A running job at stop time must not survive stop.sh.
    R=$(sbatch --parsable --output=/dev/null --wrap 'sleep 300')
    wait_state "$R" RUNNING
    squeue -h -o '%i %j %T %r'

    t0=$(date +%s.%N)
    "$HERE/stop.sh" "$DIR"
    "$HERE/stop.sh" "$DIR"   # idempotent
    t1=$(date +%s.%N)
    echo "round $round: stop took $(awk "BEGIN{printf \"%.2f\", $t1 - $t0}") s"
    sleep 0.5
    left=$(for e in /proc/[0-9]*/environ; do
        tr '\0' '\n' <"$e" 2>/dev/null | grep -qxF "SLURM_CONF=$SLURM_CONF" &&
            { p=${e#/proc/}; p=${p%/environ}; [ "$p" != $$ ] && cat "/proc/$p/comm"; }
    done 2>/dev/null | grep -Ev '^(selftest.sh|bash|tr|grep|cat)$' || true)
    pgrep -f "$DIR" >/dev/null && left="$left $(pgrep -af "$DIR")"
    [ -z "$left" ] || { echo "FAIL: left running: $left" >&2; exit 1; }
    rm -rf "$DIR"
done
echo "selftest OK ($ROUNDS rounds)"
