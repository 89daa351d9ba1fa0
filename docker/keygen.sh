#!/bin/bash
# One-shot, and the only service compose runs as root (with no network): a fresh key for this run in the shared
# volume, given to the services' user (uavedge, uid 10001: the images' USER) with mode 0400; the shared volume
# and this run's folder in the runs mount handed to that user too (a bind mount keeps the host's owner); no
# state left from an earlier run. As another user (no root) it only writes the key, mode 0400, as that user's.
set -euo pipefail
SERVICE=keygen
source "$(dirname "$(readlink -f "$0")")/lib.sh"
: "${UAVEDGE_USER:=uavedge}"
rm -rf "$SHARED/start_at" "$SHARED/flight-done" "$SHARED/running" "$SHARED/exit" "$KEY_FILE"
uavedge keygen "$KEY_FILE"
if [ "$(id -u)" = 0 ]; then
    owner="$(id -u "$UAVEDGE_USER"):$(id -g "$UAVEDGE_USER")"
    mkdir -p "$RUN_DIR"
    chown "$owner" "$SHARED" "$KEY_FILE"
    chown -R "$owner" "$RUN_DIR"
fi
chmod 0400 "$KEY_FILE"
say "key $KEY_FILE for $(stat -c '%U (uid %u), mode %a' "$KEY_FILE"); run folder $RUN_DIR"
