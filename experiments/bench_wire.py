"""``uavedge bench wire``: what a forged datagram costs an edge with a fleet secret, before and after wire
version 3 (issue 20, finding 4), measured side by side in one process.

*Before* is the order of main at b8ae20a (wire version 2), reproduced here as the baseline: the whole msgpack
payload decoded to read the claimed uav_id, that id's key derived **and cached**, then the tag checked.
*After* is :meth:`uavedge.wire.Opener.open` itself (version 3): the uav_id read at its fixed offset, its key
derived (not cached), the tag checked, nothing decoded. Both refuse every forged datagram; the figures are the
median time per refused datagram over interleaved rounds (before, after, before, ...), so both see the same load.

Two forgeries: a state-sized datagram (what a flood of replayed-looking traffic costs), and the worst case for
the old order, 8 KB of msgpack small integers (each one a Python object to build before the tag is checked).
And the collateral: how many of a genuine fleet's datagrams need a fresh key derivation while a flood of
random ids passes (before: the cache of 4,096 keys is flushed; after: never).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import random
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import msgpack

from uavedge import keys, wire

FLEET_SECRET = bytes(range(64, 96))


def open_v2_decode_first(ring: keys.FleetKeys, data: bytes) -> str:
    """The baseline: main's fleet path (b8ae20a ``Opener.open``, raising :class:`~uavedge.wire.Rejected` as it
    did) up to the tag check; returns the reject reason (or ``ok``). main's ``FleetKeys.key_for`` cached every
    id it derived, hence ``authenticated`` before the tag."""
    try:
        if len(data) > wire.MAX_DATAGRAM:
            raise wire.Rejected("oversized", f"{len(data)} bytes")
        if len(data) < 3 + wire.TAG_BYTES + 1 or data[:2] != wire.MAGIC:
            raise wire.Rejected("malformed", "not a uavedge datagram")
        if data[2] != 2:
            raise wire.Rejected("version", f"version {data[2]}, this build speaks 2")
        head, tag = data[: -wire.TAG_BYTES], data[-wire.TAG_BYTES :]
        try:
            obj = msgpack.unpackb(head[3:], raw=False, strict_map_key=True)
        except Exception as exc:
            raise wire.Rejected("malformed", f"msgpack: {type(exc).__name__}") from None
        claimed = obj[1] if isinstance(obj, list) and len(obj) == 6 else None
        if not isinstance(claimed, str) or not 0 < len(claimed) <= wire.MAX_UAV_ID_LEN:
            raise wire.Rejected("malformed", "uav_id")
        key = ring.key_for(claimed)
        ring.authenticated(claimed, key)  # main cached every claimed id's key
        if not hmac.compare_digest(hmac.new(key, head, hashlib.sha256).digest()[: wire.TAG_BYTES], tag):
            raise wire.Rejected("auth", "bad tag")
    except wire.Rejected as rej:
        return rej.reason
    return "ok"


def open_v3(opener: wire.Opener, data: bytes) -> str:
    try:
        opener.open(data)
    except wire.Rejected as rej:
        return rej.reason
    return "ok"


def _body(kind: str) -> dict[str, Any]:
    if kind == "state":
        return {"x": wire.pack_state([0.0] * 8), "t_capture": 1.7e9, "t_mission": 12.0, "offset": 0.01}
    return {"x": list(range(100)) * 75}  # ~7,700 bytes of msgpack fixints: 7,500 objects to build


def forgeries(kind: str, n: int, rng: random.Random) -> tuple[list[bytes], list[bytes]]:
    """``n`` forged datagrams, each claiming a fresh random uav_id with a random tag: (version 2, version 3)."""
    body = _body(kind)
    v2, v3 = [], []
    for _ in range(n):
        uav_id = f"uav-{rng.getrandbits(48):012x}"
        tail = os.urandom(wire.TAG_BYTES)
        v2.append(b"UE\x02" + msgpack.packb(["state", uav_id, 1, 1, 1.7e9, body], use_bin_type=True) + tail)
        v3.append(wire.header(uav_id) + msgpack.packb(["state", 1, 1, 1.7e9, body], use_bin_type=True) + tail)
    return v2, v3


def _time(fn: Callable[[bytes], str], datagrams: list[bytes]) -> tuple[float, set[str]]:
    reasons: set[str] = set()
    t0 = time.perf_counter()
    for d in datagrams:
        reasons.add(fn(d))
    return (time.perf_counter() - t0) / len(datagrams) * 1e6, reasons


def bench_forged(kind: str, n: int = 2000, rounds: int = 7, seed: int = 1) -> dict[str, Any]:
    rng = random.Random(seed)
    before_ring, after_ring = keys.FleetKeys(FLEET_SECRET), keys.FleetKeys(FLEET_SECRET)
    opener = wire.Opener(after_ring, wire.UAV_TO_EDGE)
    before, after, reasons_b, reasons_a = [], [], set(), set()
    for _ in range(rounds):
        v2, v3 = forgeries(kind, n, rng)  # fresh ids every round, as a flood's are
        us, r = _time(lambda d: open_v2_decode_first(before_ring, d), v2)
        before.append(us)
        reasons_b |= r
        us, r = _time(lambda d: open_v3(opener, d), v3)
        after.append(us)
        reasons_a |= r
    b, a = statistics.median(before), statistics.median(after)
    return {
        "forgery": kind,
        "bytes_v2": len(v2[0]),
        "bytes_v3": len(v3[0]),
        "datagrams_per_round": n,
        "rounds": rounds,
        "before_us": round(b, 2),
        "after_us": round(a, 2),
        "before_us_rounds": [round(x, 2) for x in before],
        "after_us_rounds": [round(x, 2) for x in after],
        "before_over_after": round(b / a, 2),
        "refused_as_before": sorted(reasons_b),
        "refused_as_after": sorted(reasons_a),
        "keys_cached_before": len(before_ring),
        "keys_cached_after": len(after_ring),
    }


def _seal_v2(key: bytes, uav_id: str, seq: int) -> bytes:
    """A genuine datagram as main's wire version 2 built it (for the baseline's fleet)."""
    head: bytes = b"UE\x02" + msgpack.packb(["bye", uav_id, 1, seq, 1.0, {}], use_bin_type=True)
    return head + hmac.new(key, head, hashlib.sha256).digest()[: wire.TAG_BYTES]


def bench_collateral(fleet: int = 100, per_genuine: int = 50, flood: int = 50_000, seed: int = 2) -> dict[str, Any]:
    """A genuine fleet's datagrams among a flood of random ids (``per_genuine`` forged per genuine one: a fleet of
    100 at 50 Hz under 250,000 forged datagrams/s): how many genuine datagrams needed a key derivation, before
    and after."""
    v2, v3 = forgeries("state", flood, random.Random(seed))
    ids = [f"fleet-{i:03d}" for i in range(fleet)]
    own = {u: keys.FleetKeys(FLEET_SECRET).key_for(u) for u in ids}
    out: dict[str, Any] = {"fleet": fleet, "forged": flood, "forged_per_genuine": per_genuine}
    for name, forged in (("before", v2), ("after", v3)):
        ring = keys.FleetKeys(FLEET_SECRET)
        opener = wire.Opener(ring, wire.UAV_TO_EDGE)
        sealers = {u: wire.Sealer(own[u], u, epoch=1) for u in ids}
        genuine = derived = 0
        for i, d in enumerate(forged):
            if name == "before":
                open_v2_decode_first(ring, d)
            else:
                open_v3(opener, d)
            if i % per_genuine == 0:
                u = ids[(i // per_genuine) % fleet]
                n0 = ring.derived
                if name == "before":
                    ok = open_v2_decode_first(ring, _seal_v2(own[u], u, genuine + 1))
                else:
                    ok = open_v3(opener, sealers[u].seal("bye", {}, 1.0))
                assert ok == "ok", ok
                genuine += 1
                derived += ring.derived - n0
        out[f"genuine_{name}"] = genuine
        out[f"genuine_derivations_{name}"] = derived
    return out


def bench_wire(n: int = 2000, rounds: int = 7) -> dict[str, Any]:
    return {
        "bench": "wire",
        "forged": [bench_forged("state", n, rounds), bench_forged("8k-ints", max(50, n // 10), rounds)],
        "collateral": bench_collateral(),
        "python": sys.version.split()[0],
        "loadavg": list(os.getloadavg()),
    }


def format_wire(r: dict[str, Any]) -> str:
    lines = [
        "cost of one forged datagram at an edge with a fleet secret (median of interleaved rounds, same process)",
        "| forgery | bytes (v2 / v3) | before: decode, derive+cache, tag (us) | after: tag first (us) | before/after |",
        "|---|---|---|---|---|",
    ]
    for f in r["forged"]:
        lines.append(
            f"| {f['forgery']} | {f['bytes_v2']} / {f['bytes_v3']} | {f['before_us']} | {f['after_us']} "
            f"| {f['before_over_after']}x |"
        )
    c = r["collateral"]
    lines.append(
        f"keys cached after the flood: before {r['forged'][0]['keys_cached_before']}, after "
        f"{r['forged'][0]['keys_cached_after']}; a fleet of {c['fleet']} among {c['forged']} forged datagrams: "
        f"{c['genuine_derivations_before']} of {c['genuine_before']} genuine datagrams needed a key derivation "
        f"before, {c['genuine_derivations_after']} of {c['genuine_after']} after"
    )
    lines.append(f"load average {r['loadavg'][0]:.2f}")
    return "\n".join(lines)


__all__ = ["bench_wire", "format_wire", "open_v2_decode_first"]
