#!/bin/bash
# One-shot: a fresh key for this run in the shared volume, and no state left from an earlier run.
set -euo pipefail
SERVICE=keygen
source "$(dirname "$(readlink -f "$0")")/lib.sh"
rm -rf "$SHARED/start_at" "$SHARED/flight-done" "$SHARED/running" "$SHARED/exit"
exec uavedge keygen --force "$KEY_FILE"
