#!/bin/bash
# Relay mode: the userspace relay applies $PROFILE between the UAV (it listens on $RELAY_LISTEN) and the
# edge ($EDGE_ADDR), and publishes the profile's SINR to the agent's KPI port ($KPI_TO).
set -euo pipefail
SERVICE=relay
source "$(dirname "$(readlink -f "$0")")/lib.sh"
: "${RELAY_LISTEN:=127.0.0.1:7001}" "${EDGE_ADDR:=edge:7000}" "${KPI_TO:=127.0.0.1:7100}" "${SEED:=1}"
start_at=$(wait_start_at)
say "profile $PROFILE, origin at unix $start_at"
run_service uavedge netem relay --profile "$PROFILE" --listen "$RELAY_LISTEN" --edge "$EDGE_ADDR" \
    --kpi-to "$KPI_TO" --seed "$SEED" --start-at "$start_at"
