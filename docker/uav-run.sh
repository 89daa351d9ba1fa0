#!/bin/bash
# The UAV: fly $MISSION against the edge ($EDGE_ADDR) for $DURATION s of mission time, log the telemetry to
# $RUN_DIR/telemetry.csv, then write $RUN_DIR/summary.json. Mission t=0 (and the profile origin, shared with
# the relay or the tc sidecars through $SHARED/start_at) is START_DELAY s after this container starts.
set -euo pipefail
SERVICE=uav
source "$(dirname "$(readlink -f "$0")")/lib.sh"
: "${EDGE_ADDR:=edge:7000}" "${KPI_PORT:=7100}" "${MISSION:=circle}" "${POLICY:=bridge}"
: "${SEED:=1}" "${START_DELAY:=5}"
extra=()   # FALLBACK unset: the agent's default for the policy (home for paper, continue otherwise)
if [ -n "${FALLBACK:-}" ]; then extra+=(--fallback "$FALLBACK"); fi
# The simulated vehicle, as `uavedge scenario run --plant` (default realistic: not exactly the MPC's model).
extra+=(--plant "${PLANT:-realistic}")
if [ -z "${DURATION:-}" ]; then   # default: the whole profile
    DURATION=$(python3 -c 'import sys, netem_profiles as n; print(n.load_profile(sys.argv[1]).duration_s)' "$PROFILE")
fi

mkdir -p "$RUN_DIR"
# summary.json is kept until `scenario summarize` replaces it atomically (uavedge/atomic.py): a stop leaves the
# old summary or the new one, never none or a cut one
rm -f "$RUN_DIR/telemetry.csv" "$RUN_DIR/uav.log" "$SHARED/flight-done"
start_at=$(python3 -c 'import sys, time; print(f"{time.time() + float(sys.argv[1]):.3f}")' "$START_DELAY")
echo "$start_at" >"$SHARED/start_at.tmp" && mv "$SHARED/start_at.tmp" "$SHARED/start_at"
say "profile $PROFILE, $MISSION for $DURATION s from unix $start_at, policy $POLICY; outputs in $RUN_DIR"

rc=0
run_service uavedge uav fly --edge "$EDGE_ADDR" --key-file "$KEY_FILE" --kpi-port "$KPI_PORT" \
    --mission "$MISSION" --policy "$POLICY" --duration "$DURATION" --seed "$SEED" \
    --start-at "$start_at" --log "$RUN_DIR/telemetry.csv" "${extra[@]}" || rc=$?
say "flight ended (exit $rc)"
touch "$SHARED/flight-done"

# Let the other services stop and write their stats lines, so the summary can quote them.
for _ in $(seq 1 50); do   # at most 10 s: inside the stop grace period
    [ -n "$(ls -A "$SHARED/running" 2>/dev/null)" ] || break
    sleep 0.2
done
flags=()   # stopped early (docker compose stop, Ctrl-C): say so in the summary
if [ -n "${INTERRUPTED:-}" ]; then flags+=(--interrupted); fi
uavedge scenario summarize "$RUN_DIR" --profile "$PROFILE" --policy "$POLICY" \
    --mission "$MISSION" --duration "$DURATION" --seed "$SEED" --exits "$SHARED/exit" "${flags[@]}" \
    || { [ "$rc" != 0 ] || rc=1; }
exit "$rc"
