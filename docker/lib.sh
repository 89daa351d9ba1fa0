# Shared by the container wrappers (sourced, bash). The services coordinate through the shared volume:
#   $SHARED/uav.key        the key, written fresh by the keygen one-shot
#   $SHARED/start_at       unix time of mission t=0 (and of the profile origin), written by the uav wrapper
#   $SHARED/flight-done    written by the uav wrapper when `uav fly` has ended: the other services then stop
#   $SHARED/running/NAME   present while service NAME runs; $SHARED/exit/NAME holds its exit code
# Each service's stderr also goes to $RUN_DIR/NAME.log, so summary.json can quote every stats line.

: "${SHARED:=/shared}"
: "${PROFILE:=nominal}"
: "${RUN:=compose-$PROFILE}"
RUN_DIR=${RUNS_DIR:-/runs}/$RUN
KEY_FILE=${KEY_FILE:-$SHARED/uav.key}

say() { echo "$SERVICE: $*" >&2; }

# fail CODE LINE...: print the lines, leave them in $RUN_DIR/$SERVICE.log and the code in $SHARED/exit
# (so summary.json reports the failure), then exit CODE.
fail() {
    local code=$1 line
    shift
    mkdir -p "$RUN_DIR" "$SHARED/exit"
    : >"$RUN_DIR/$SERVICE.log"
    for line in "$@"; do say "$line"; echo "$SERVICE: $line" >>"$RUN_DIR/$SERVICE.log"; done
    echo "$code" >"$SHARED/exit/$SERVICE"
    exit "$code"
}

# The unix time of mission t=0, once the uav wrapper has written it (waits up to $1 seconds, default 120).
wait_start_at() {
    local limit=${1:-120} i=0
    while [ ! -s "$SHARED/start_at" ]; do
        i=$((i + 1))
        if [ $i -gt $((limit * 5)) ]; then say "no $SHARED/start_at after ${limit} s (is the uav service up?)"; return 1; fi
        sleep 0.2
    done
    cat "$SHARED/start_at"
}

# run_service CMD...: run CMD with stderr copied to $RUN_DIR/$SERVICE.log; forward SIGTERM/SIGINT to it;
# stop it (SIGTERM) when the flight is over if STOP_AFTER_FLIGHT=1; record its exit code; return it.
run_service() {
    mkdir -p "$RUN_DIR" "$SHARED/running" "$SHARED/exit"
    rm -f "$SHARED/exit/$SERVICE"
    touch "$SHARED/running/$SERVICE"
    local log=$RUN_DIR/$SERVICE.log
    "$@" 2>"$log" &
    local child=$! rc=0
    tail -n +1 -f --pid="$child" "$log" >&2 &   # the container's log shows it too
    local tailer=$!
    trap 'INTERRUPTED=1; kill -TERM "$child" 2>/dev/null' TERM INT
    if [ "${STOP_AFTER_FLIGHT:-0}" = 1 ]; then
        while kill -0 "$child" 2>/dev/null; do
            if [ -e "$SHARED/flight-done" ]; then
                say "flight over: stopping"
                kill -TERM "$child" 2>/dev/null || true
                break
            fi
            sleep 0.25
        done
    fi
    while :; do
        rc=0
        wait "$child" || rc=$?
        kill -0 "$child" 2>/dev/null || break   # a trapped signal interrupted wait: wait again
    done
    wait "$tailer" 2>/dev/null || true
    echo "$rc" >"$SHARED/exit/$SERVICE"
    rm -f "$SHARED/running/$SERVICE"
    return "$rc"
}
