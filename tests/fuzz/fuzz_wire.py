"""A coverage-guided fuzzer (atheris, libFuzzer) for the wire decoder, run by ``scripts/fuzz``.

Each input is used two ways: as a raw datagram (what anyone on the network can send), and, after its first
byte, as a msgpack payload that is then correctly signed, so the fuzzer also reaches the header and schema
checks behind the HMAC. Any exception other than ``wire.Rejected`` is a crash; so is an accepted message with a
non-finite number or a type the receiver does not take.
"""

import hashlib
import hmac
import math
import sys

import atheris

with atheris.instrument_imports():
    import msgpack

    from uavedge import wire

KEY = b"fuzz" * 8
OPENERS = (wire.Opener(KEY, wire.UAV_TO_EDGE), wire.Opener(KEY, wire.EDGE_TO_UAV))


def _signed(payload: bytes) -> bytes:
    head = wire.MAGIC + bytes([wire.VERSION]) + payload
    return head + hmac.new(KEY, head, hashlib.sha256).digest()[: wire.TAG_BYTES]


def _check(opener: wire.Opener, data: bytes) -> None:
    try:
        m = opener.open(data)
    except wire.Rejected as rej:
        if rej.reason not in wire.REJECT_REASONS:
            raise AssertionError(f"unknown reject reason {rej.reason!r}") from None
        return
    if m.type not in wire.TYPES or not isinstance(m.body, dict):
        raise AssertionError(f"accepted a malformed message: {m!r}")
    for v in m.body.values():
        if isinstance(v, float) and not math.isfinite(v):
            raise AssertionError(f"accepted a non-finite number: {m!r}")


def test_one_input(data: bytes) -> None:
    opener = OPENERS[data[0] & 1] if data else OPENERS[0]
    _check(opener, data)
    _check(opener, _signed(data[1:]))
    # a structured variant: a header-shaped array around fuzzed fields, signed
    fdp = atheris.FuzzedDataProvider(data)
    fields = [
        fdp.PickValueInList(sorted(wire.TYPES) + ["x"]),
        fdp.ConsumeUnicodeNoSurrogates(8),
        fdp.ConsumeIntInRange(0, 2**64 - 1),
        fdp.ConsumeIntInRange(0, 2**64 - 1),
        fdp.ConsumeFloat(),
        {fdp.ConsumeUnicodeNoSurrogates(6): fdp.ConsumeFloat() for _ in range(fdp.ConsumeIntInRange(0, 6))},
    ]
    _check(opener, _signed(msgpack.packb(fields, use_bin_type=True)))


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
