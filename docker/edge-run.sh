#!/bin/bash
# The edge service: NMPC over UDP on $EDGE_BIND (default 0.0.0.0:7000), with the key from the shared volume.
# EDGE_ARGS adds flags (e.g. "--solver NAME --horizon 30"). Stops when the flight is over (STOP_AFTER_FLIGHT=1).
set -euo pipefail
SERVICE=edge
source "$(dirname "$(readlink -f "$0")")/lib.sh"
: "${EDGE_BIND:=0.0.0.0:7000}"
# shellcheck disable=SC2086
run_service uavedge edge serve --bind "$EDGE_BIND" --key-file "$KEY_FILE" ${EDGE_ARGS:-}
