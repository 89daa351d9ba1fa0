#!/bin/bash
# netem mode: the tc sidecar, in the network namespace of the uav (LINK=uplink) or of the edge (downlink),
# applies the profile's phases with `tc qdisc replace dev $NETEM_DEV root netem ...` on that side's egress.
# The uplink sidecar also publishes the SINR feed to the agent's KPI port and the profile's bulk traffic.
#   netem-sidecar.sh uplink|downlink
set -euo pipefail
LINK=${1:?usage: netem-sidecar.sh uplink|downlink}
SERVICE=netem-$LINK
source "$(dirname "$(readlink -f "$0")")/lib.sh"
: "${NETEM_DEV:=eth0}" "${KPI_PORT:=7100}"

# Fail early and clearly where the kernel has no netem qdisc (or the container lacks NET_ADMIN).
if ! err=$(tc qdisc replace dev "$NETEM_DEV" root netem delay 0ms 2>&1); then
    case "$err" in
        *"qdisc kind is unknown"*|*"No such file"*|*"not supported"*)
            fail 3 "this host's kernel has no sch_netem (tc said: $err)." \
                "Use the relay mode instead, which works on any host:" \
                "  docker compose -f docker-compose.yml -f docker/compose.relay.yml up" ;;
        *"Operation not permitted"*)
            fail 4 "tc needs CAP_NET_ADMIN (cap_add: [NET_ADMIN] in docker-compose.yml); tc said: $err" ;;
        *)
            fail 5 "cannot put a netem qdisc on $NETEM_DEV: $err" ;;
    esac
fi
tc qdisc del dev "$NETEM_DEV" root 2>/dev/null || true

extra=()
if [ "$LINK" = uplink ]; then
    extra+=(--kpi-to "127.0.0.1:$KPI_PORT")
    if [ -n "${BULK_TO:-}" ]; then extra+=(--bulk-to "$BULK_TO"); fi
fi
start_at=$(wait_start_at)
say "profile $PROFILE on $NETEM_DEV ($LINK), origin at unix $start_at"
run_service uavedge netem apply --profile "$PROFILE" --dev "$NETEM_DEV" --link "$LINK" --start-at "$start_at" \
    "${extra[@]}"
