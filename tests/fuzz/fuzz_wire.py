"""A coverage-guided fuzzer (atheris, libFuzzer) for the wire decoder, run by ``scripts/fuzz``.

Each input is used, on both key paths (a shared key, and a fleet secret with a key derived per claimed uav_id),
as a raw datagram (what anyone on the network can send); after its first two bytes, as a payload behind a
fuzzed uav_id header, correctly tagged with that id's key (so the fuzzer also reaches the payload and schema
checks behind the HMAC); and as a structured variant, a header-shaped array around fuzzed fields, tagged.
Any exception other than ``wire.Rejected`` is a crash; so is an accepted message with a non-finite number or a
type the receiver does not take, a fleet-path message accepted for an id other than the one claimed, a forged
datagram whose id the fleet's key cache kept, or one with a valid header refused for anything but its tag (its
payload was read before the tag was checked).
"""

import hashlib
import hmac
import math
import sys

import atheris

with atheris.instrument_imports():
    import msgpack

    from uavedge import keys, wire

KEY = b"fuzz" * 8
FLEET = keys.FleetKeys(b"fleet-fuzz" * 4)
OPENERS = {
    False: (wire.Opener(KEY, wire.UAV_TO_EDGE), wire.Opener(KEY, wire.EDGE_TO_UAV)),
    True: (wire.Opener(FLEET, wire.UAV_TO_EDGE), wire.Opener(FLEET, wire.EDGE_TO_UAV)),
}


def _signed(uav_id: bytes, payload: bytes, fleet: bool) -> bytes:
    head = wire.MAGIC + bytes([wire.VERSION, len(uav_id) & 0xFF]) + uav_id + payload
    try:
        key = FLEET.key_for(uav_id.decode("utf-8")) if fleet else KEY
    except UnicodeDecodeError:
        key = KEY  # not an id: any key, the decoder must refuse it before the tag
    return head + hmac.new(key, head, hashlib.sha256).digest()[: wire.TAG_BYTES]


def _check(opener: wire.Opener, data: bytes, fleet: bool, forged: bool = False) -> None:
    before = len(FLEET)
    try:
        m = opener.open(data)
    except wire.Rejected as rej:
        if rej.reason not in wire.REJECT_REASONS:
            raise AssertionError(f"unknown reject reason {rej.reason!r}") from None
        if fleet and rej.reason == "auth" and len(FLEET) != before:
            raise AssertionError("a datagram that failed its tag check grew the key cache") from None
        if forged and rej.reason != "auth" and len(data) <= wire.MAX_DATAGRAM and wire.claimed_uav_id(data):
            raise AssertionError(f"a forgery with a valid header refused as {rej.reason}: read first") from None
        return
    if forged:
        raise AssertionError(f"accepted a datagram nobody tagged: {data!r}")
    if m.type not in wire.TYPES or not isinstance(m.body, dict):
        raise AssertionError(f"accepted a malformed message: {m!r}")
    if fleet and m.uav_id != wire.claimed_uav_id(data):
        raise AssertionError(f"accepted for another id than the header's: {m!r}")
    for v in m.body.values():
        if isinstance(v, float) and not math.isfinite(v):
            raise AssertionError(f"accepted a non-finite number: {m!r}")


def test_one_input(data: bytes) -> None:
    for fleet, pair in OPENERS.items():  # the raw datagram, at every receiver
        for opener in pair:
            _check(opener, data, fleet, forged=True)
    fleet = bool(data[-1] & 2) if data else False
    opener = OPENERS[fleet][data[-1] & 1] if data else OPENERS[False][0]
    if len(data) >= 2:
        n = data[1] % (wire.MAX_UAV_ID_LEN + 2)  # 0 and MAX + 1 too: both refused
        signed = _signed(data[2 : 2 + n], data[2 + n :], fleet)
        _check(opener, signed, fleet)
        # the same with a wrong tag: a forgery that reaches the fleet path's tag check
        _check(OPENERS[True][0], signed[: -wire.TAG_BYTES] + bytes(wire.TAG_BYTES), True, forged=True)
    # a structured variant: a header-shaped array around fuzzed fields, tagged
    fdp = atheris.FuzzedDataProvider(data)
    uav_id = fdp.ConsumeUnicodeNoSurrogates(8).encode("utf-8") or b"u"
    fields = [
        fdp.PickValueInList(sorted(wire.TYPES) + ["x"]),
        fdp.ConsumeIntInRange(0, 2**64 - 1),
        fdp.ConsumeIntInRange(0, 2**64 - 1),
        fdp.ConsumeFloat(),
        {fdp.ConsumeUnicodeNoSurrogates(6): fdp.ConsumeFloat() for _ in range(fdp.ConsumeIntInRange(0, 6))},
    ]
    _check(opener, _signed(uav_id, msgpack.packb(fields, use_bin_type=True), fleet), fleet)


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
