"""Container healthcheck: is the edge service answering on its UDP port?

    python3 /opt/uavedge/docker/healthcheck.py HOST:PORT KEY_FILE [--timeout S]

Sends one authenticated ``time_sync`` request (the edge answers every one at once, session or not) and
exits 0 when a valid reply arrives within the timeout, 1 otherwise. Through the relay it also proves the relay
forwards. KEY_FILE is the edge's: a shared key, or a fleet secret (the probe then derives the key of its own
uav_id, as a UAV's key is derived).

Each probe has a fresh uav_id ("healthcheck-" and 8 random hex digits), so it never touches a UAV's session
and two probes never collide: with one id for every probe, two in the same millisecond (readiness and
liveness) could give the second an epoch that looks older than the first's, and the edge would refuse it as a
replay. The edge's replay state for those ids is bounded (:class:`uavedge.wire.ReplayState`).
"""

from __future__ import annotations

import argparse
import secrets
import socket
import sys
import time

from uavedge import wire
from uavedge.keys import KeyError_, Keyring, as_keyring, load_keyring
from uavedge.netaddr import parse_hostport


def probe(addr: tuple[str, int], key: bytes | Keyring, timeout: float) -> bool:
    uav_id = f"healthcheck-{secrets.token_hex(4)}"
    own = as_keyring(key).key_for(uav_id)  # a fleet secret: this probe's derived key
    sealer = wire.Sealer(own, uav_id)
    opener = wire.Opener(own, accept=wire.EDGE_TO_UAV)
    t1 = time.time()
    family = socket.AF_INET6 if ":" in addr[0] else socket.AF_INET
    with socket.socket(family, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout)
        sock.sendto(sealer.seal(wire.TIME_SYNC, {"t1": t1}, ts=t1), addr)
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            sock.settimeout(left)
            try:
                data, _ = sock.recvfrom(wire.MAX_DATAGRAM)
            except TimeoutError:
                return False
            try:
                msg = opener.open(data)
            except wire.Rejected:
                continue
            if msg.type == wire.TIME_SYNC and msg.body.get("t1") == t1:
                return True
    return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("address", help="edge (or relay) HOST:PORT")
    ap.add_argument("key_file", help="the edge's key file (a shared key or a fleet secret)")
    ap.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for the reply (default 1)")
    args = ap.parse_args(argv)
    try:
        host, port = parse_hostport(args.address, field="address")
        key = load_keyring(args.key_file)
    except (ValueError, KeyError_) as exc:
        print(f"healthcheck: {exc}", file=sys.stderr)
        return 1
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    ok = probe((host, port), key, args.timeout)
    print("healthcheck: " + ("edge answered" if ok else "no answer"), file=sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
