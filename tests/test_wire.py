"""Wire protocol: round trips, tampering, replay, garbage (property-based)."""

import math

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavedge import keys, wire
from uavedge.wire import EDGE_TO_UAV, MAX_DATAGRAM, REJECT_REASONS, TAG_BYTES, UAV_TO_EDGE, Opener, Rejected, Sealer

KEY = bytes(range(32))
OTHER = bytes(32)

BODIES = {
    "hello": {"mission": {"kind": "circle"}, "rate_hz": 20.0},
    "state": {
        "x": wire.pack_state([0.0, 4.0, 0.8, 0, 0, 0, 0, 0]),
        "t_capture": 12.5,
        "t_mission": 1.0,
        "offset": -0.25,
    },
    "time_sync": {"t1": 1.0},
    "bye": {},
    "welcome": {"echo": 77, "rate_hz": 20.0, "solver": "rti"},
    "command": {
        "u": [9.81, 0.0, 0.0],
        "cmd_seq": 1,
        "t_gen": 3.0,
        "state_seq": 5,
        "t_capture": 2.9,
        "echo": 77,
        "solve_ms": 1.2,
        "status": "ok",
        "plan": wire.pack_plan([[9.81, 0.0, 0.0]] * 40),
        "t_mission": 0.5,
    },
}


def roundtrip(mtype, body, accept):
    s = Sealer(KEY, "uav-1", epoch=1000)
    m = Opener(KEY, accept).open(s.seal(mtype, body, 5.0))
    return m


DECODED = {  # what the schema check makes of the compact fields
    "state": {**BODIES["state"], "x": [0.0, 4.0, 0.800000011920929, 0, 0, 0, 0, 0]},
    "command": {
        **BODIES["command"],
        "plan": [[9.81 + e, 0.0, 0.0] for e in [wire._plan(wire.pack_plan([[9.81, 0, 0]]))[0][0] - 9.81] * 40],
    },
}


@pytest.mark.parametrize("mtype", ["hello", "state", "time_sync", "bye"])
def test_uplink_round_trip(mtype):
    m = roundtrip(mtype, BODIES[mtype], UAV_TO_EDGE)
    assert (m.type, m.uav_id, m.epoch, m.seq, m.ts) == (mtype, "uav-1", 1000, 1, 5.0)
    assert m.body == DECODED.get(mtype, BODIES[mtype])


@pytest.mark.parametrize("mtype", ["welcome", "command", "time_sync", "bye"])
def test_downlink_round_trip(mtype):
    assert roundtrip(mtype, BODIES[mtype], EDGE_TO_UAV).body == DECODED.get(mtype, BODIES[mtype])


def test_the_plan_travels_compactly_within_its_error_bound():
    rng = __import__("numpy").random.default_rng(0)
    import numpy as np

    rows = np.column_stack([rng.uniform(0.3 * 9.81, 1.9 * 9.81, 200), rng.uniform(-0.3, 0.3, (200, 2))])
    back = np.array(wire._plan(wire.pack_plan(rows)))
    assert np.all(np.abs(back - rows) <= wire.PLAN_STEP / 2 + 1e-12)
    body = {
        **BODIES["command"],
        "u": [12.3456789, -0.1234, 0.2345],
        "plan": wire.pack_plan(rows[:40]),
        "t_gen": 1.7e9,
        "t_capture": 1.7e9,
        "t_mission": 123.456,
    }
    data = Sealer(KEY, "edge", epoch=2**62).seal("command", body, 1.7e9, uav_id="uav-1234567890")
    assert len(data) <= 600, len(data)  # a command with its whole plan (N = 40)
    with_d = {**body, "d": wire.pack_disturbance([0.1, -0.2, 0.3, -0.07, 0.05])}
    assert len(Sealer(KEY, "edge", epoch=2**62).seal("command", with_d, 1.7e9, uav_id="uav-1")) - len(data) <= 24
    state = {**BODIES["state"], "t_capture": 1.7e9, "offset": 0.0123}
    assert len(Sealer(KEY, "uav-1234567890", epoch=2**62).seal("state", state, 1.7e9)) <= 160  # was 180 (float64)
    state["u"] = wire.pack_input([12.3, 0.1, -0.1])  # the input it was flown with: 16 bytes more
    assert len(Sealer(KEY, "uav-1234567890", epoch=2**62).seal("state", state, 1.7e9)) <= 176
    x = rng.uniform(-1e4, 1e4, 8)
    np.testing.assert_allclose(wire._state_vec(wire.pack_state(x)), x, rtol=6e-8)


def test_the_offset_free_fields_travel_as_float32_and_are_checked():
    """The state's ``u`` (the input the vehicle held) and the command's ``d`` (the edge's disturbance estimate):
    float32 bins, optional; a wrong size, a non-finite value or a d beyond its physical bounds is malformed."""
    import numpy as np

    u, d = [12.3456789, -0.1234, 0.2345], [0.1, -0.2, 0.3, -0.07, 0.05]
    m = roundtrip("state", {**BODIES["state"], "u": wire.pack_input(u)}, UAV_TO_EDGE)
    np.testing.assert_allclose(m.body["u"], u, rtol=6e-8)
    m = roundtrip("command", {**BODIES["command"], "d": wire.pack_disturbance(d)}, EDGE_TO_UAV)
    np.testing.assert_allclose(m.body["d"], d, rtol=6e-8)
    assert "d" not in roundtrip("command", BODIES["command"], EDGE_TO_UAV).body
    bad = [
        ("state", "u", bytes(8)),
        ("state", "u", wire.pack_input([float("inf"), 0, 0])),
        ("state", "u", [9.81, 0.0, 0.0]),
        ("command", "d", bytes(16)),
        ("command", "d", wire.pack_disturbance([float("nan"), 0, 0, 0, 0])),
        ("command", "d", wire.pack_disturbance([wire.D_BOUNDS[0] * 1.01, 0, 0, 0, 0])),
        ("command", "d", wire.pack_disturbance([0, 0, 0, 0, -0.6])),
    ]
    for mtype, name, value in bad:
        with pytest.raises(Rejected, match=f"{mtype}.{name}") as e:
            accept = UAV_TO_EDGE if mtype == "state" else EDGE_TO_UAV
            roundtrip(mtype, {**BODIES[mtype], name: value}, accept)
        assert e.value.reason == "malformed"


def test_edge_sealer_sets_uav_id_per_message():
    s = Sealer(KEY, "edge")
    m = Opener(KEY, EDGE_TO_UAV).open(s.seal("command", BODIES["command"], 1.0, uav_id="uav-9"))
    assert m.uav_id == "uav-9"


def test_wrong_direction_is_a_type_reject():
    data = Sealer(KEY, "u").seal("command", BODIES["command"], 1.0)
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(data)
    assert e.value.reason == "type"


def test_wrong_key_is_an_auth_reject():
    data = Sealer(OTHER, "u").seal("state", BODIES["state"], 1.0)
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(data)
    assert e.value.reason == "auth"


def test_replay_rejected_and_reordering_allowed():
    s, o = Sealer(KEY, "u", epoch=5), Opener(KEY, UAV_TO_EDGE)
    d1, d2, d3 = (s.seal("state", BODIES["state"], float(i)) for i in range(3))
    o.open(d1)
    o.open(d3)
    o.open(d2)  # late but unseen: fine
    for d in (d1, d2, d3):
        with pytest.raises(Rejected) as e:
            o.open(d)
        assert e.value.reason == "replay"


def test_far_too_old_sequence_rejected():
    s, o = Sealer(KEY, "u", epoch=5), Opener(KEY, UAV_TO_EDGE)
    old = s.seal("bye", {}, 0.0)
    for _ in range(wire.REPLAY_WINDOW + 1):
        last = s.seal("bye", {}, 0.0)
    o.open(last)
    with pytest.raises(Rejected) as e:
        o.open(old)
    assert e.value.reason == "replay"


def test_epochs_must_grow():
    o = Opener(KEY, UAV_TO_EDGE)
    old = Sealer(KEY, "u", epoch=10).seal("bye", {}, 0.0)
    o.open(Sealer(KEY, "u", epoch=20).seal("bye", {}, 0.0))
    with pytest.raises(Rejected) as e:
        o.open(old)
    assert e.value.reason == "replay"
    o.open(Sealer(KEY, "u", epoch=30).seal("bye", {}, 0.0))  # a restart is accepted
    o.open(Sealer(KEY, "other", epoch=1).seal("bye", {}, 0.0))  # per uav_id


def test_new_epoch_is_increasing():
    a = wire.new_epoch()
    b = wire.new_epoch()
    assert b >> 16 >= a >> 16


def test_version_and_magic():
    data = bytearray(Sealer(KEY, "u").seal("bye", {}, 0.0))
    data[2] = 9
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(bytes(data))
    assert e.value.reason == "version"
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(b"XX" + bytes(data[2:]))
    assert e.value.reason == "malformed"


def test_oversized_rejected():
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(b"UE\x01" + bytes(MAX_DATAGRAM))
    assert e.value.reason == "oversized"
    with pytest.raises(ValueError):
        Sealer(KEY, "u").seal("command", {**BODIES["command"], "plan": [[1.0, 2.0, 3.0]] * 400}, 0.0)


def _signed(uav_id, payload_obj, key=KEY, version=wire.VERSION) -> bytes:
    """A correctly tagged datagram around any payload (msgpack of ``payload_obj``, or raw bytes)."""
    import hashlib
    import hmac

    raw = uav_id.encode() if isinstance(uav_id, str) else uav_id
    payload = payload_obj if isinstance(payload_obj, bytes) else msgpack.packb(payload_obj, use_bin_type=True)
    head = b"UE" + bytes([version, len(raw)]) + raw + payload
    return head + hmac.new(key, head, hashlib.sha256).digest()[:TAG_BYTES]


@pytest.mark.parametrize(
    "body",
    [
        {"x": bytes(28), "t_capture": 1.0, "t_mission": 0.0},
        {"x": wire.pack_state([0.0] * 8), "t_capture": float("nan"), "t_mission": 0.0},
        {"x": wire.pack_state([0.0] * 8), "t_capture": True, "t_mission": 0.0},
        {"x": [0.0] * 8, "t_capture": 1.0, "t_mission": 0.0},
        {"x": wire.pack_state([float("nan")] * 8), "t_capture": 1.0, "t_mission": 0.0},
        {"x": wire.pack_state([0.0] * 8), "t_mission": 0.0},
        [1, 2, 3],
    ],
)
def test_signed_but_invalid_state_is_malformed(body):
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(_signed("u", ["state", 1, 1, 0.0, body]))
    assert e.value.reason == "malformed"


@pytest.mark.parametrize(
    "uav_id, payload",
    [
        ("u", ["state", -1, 1, 0.0]),
        ("u", ["state", 1, 1.5, 0.0]),
        ("u", ["state", 1, 1, "t"]),
        ("u", ["state", 1, 1]),  # 4 elements with the body
        ("u", ["state", "u", 1, 1, 0.0]),  # version 2's array, uav_id inside
        (b"", ["state", 1, 1, 0.0]),  # no uav_id
        (b"u" * (wire.MAX_UAV_ID_LEN + 1), ["state", 1, 1, 0.0]),  # too long
        (b"\xff\xfe", ["state", 1, 1, 0.0]),  # not UTF-8
    ],
)
def test_signed_bad_header_is_malformed(uav_id, payload):
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(_signed(uav_id, [*payload, BODIES["state"]]))
    assert e.value.reason == "malformed"


def test_the_uav_id_travels_in_the_header_and_is_bounded_in_bytes():
    data = Sealer(KEY, "drone-ünï", epoch=1).seal("bye", {}, 0.0)
    assert data[:5] == b"UE" + bytes([wire.VERSION, 11]) + b"d" and wire.claimed_uav_id(data) == "drone-ünï"
    longest = "é" * (wire.MAX_UAV_ID_LEN // 2)  # 64 bytes of UTF-8
    assert Opener(KEY, UAV_TO_EDGE).open(Sealer(KEY, longest).seal("bye", {}, 0.0)).uav_id == longest
    for bad in ("", longest + "x", "\udc80"):
        assert wire.uav_id_problem(bad) is not None
        with pytest.raises(ValueError, match="uav_id"):
            Sealer(KEY, bad).seal("bye", {}, 0.0)
    assert wire.uav_id_problem("uav1") is None
    assert [wire.claimed_uav_id(d) for d in (b"", b"UE", data[:6], b"XX" + data[2:])] == [None] * 4


def test_invalid_datagram_does_not_burn_its_sequence_number():
    o = Opener(KEY, UAV_TO_EDGE)
    with pytest.raises(Rejected):
        o.open(_signed("u", ["state", 1, 1, 0.0, {"x": [0.0]}]))
    assert o.open(_signed("u", ["state", 1, 1, 0.0, BODIES["state"]])).seq == 1


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_garbage_is_rejected_with_a_known_reason(data):
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(data)
    assert e.value.reason in REJECT_REASONS


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_any_bit_flip_is_rejected(pos, bit):
    data = bytearray(Sealer(KEY, "u", epoch=3).seal("state", BODIES["state"], 1.0))
    pos %= len(data)
    data[pos] ^= 1 << bit
    with pytest.raises(Rejected) as e:
        Opener(KEY, UAV_TO_EDGE).open(bytes(data))
    assert e.value.reason in ("auth", "malformed", "version")


json_like = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda c: st.lists(c, max_size=5) | st.dictionaries(st.text(max_size=6), c, max_size=5),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(wire.TYPES) + ["nope", ""]), json_like, json_like, json_like)
def test_signed_random_structures_never_crash(mtype, epoch, seq, body):
    """Correctly signed but arbitrary content: accepted only if it fits the schema, else a known reject."""
    try:
        m = Opener(KEY, UAV_TO_EDGE).open(_signed("u", [mtype, epoch, seq, 0.0, body]))
    except Rejected as e:
        assert e.reason in REJECT_REASONS
    else:
        assert m.type in UAV_TO_EDGE and isinstance(m.body, dict)
        for v in m.body.values():
            if isinstance(v, float):
                assert math.isfinite(v)


# --------------------------------------------------------------------------------------------------
# per-UAV keys (a fleet secret) and the bounded replay state
# --------------------------------------------------------------------------------------------------
FLEET = keys.FleetKeys(bytes(range(100, 132)))


def test_a_uav_key_speaks_for_its_own_id_only():
    edge_in, edge_out = Opener(FLEET, UAV_TO_EDGE), Sealer(FLEET, "edge", epoch=9)
    key_a = FLEET.key_for("uav-a")
    assert edge_in.open(Sealer(key_a, "uav-a", epoch=1).seal("state", BODIES["state"], 1.0)).uav_id == "uav-a"
    forged = Sealer(key_a, "uav-b", epoch=1).seal("state", BODIES["state"], 1.0)  # A's key, B's id
    with pytest.raises(Rejected) as e:
        edge_in.open(forged)
    assert e.value.reason == "auth"
    # the edge seals what it sends B with B's key: B opens it, A cannot
    cmd = edge_out.seal("command", BODIES["command"], 2.0, uav_id="uav-b")
    assert Opener(FLEET.key_for("uav-b"), EDGE_TO_UAV).open(cmd).uav_id == "uav-b"
    with pytest.raises(Rejected) as e:
        Opener(key_a, EDGE_TO_UAV).open(cmd)
    assert e.value.reason == "auth"
    with pytest.raises(Rejected) as e:  # a shared-key datagram at a fleet edge
        edge_in.open(Sealer(KEY, "uav-a", epoch=2).seal("bye", {}, 0.0))
    assert e.value.reason == "auth"


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_fleet_mode_rejects_every_bit_flip(pos, bit):
    data = bytearray(Sealer(FLEET.key_for("u1"), "u1", epoch=1).seal("state", BODIES["state"], 0.0))
    data[pos % len(data)] ^= 1 << bit
    with pytest.raises(Rejected) as e:
        Opener(FLEET, UAV_TO_EDGE).open(bytes(data))
    assert e.value.reason in ("auth", "malformed", "version")


# Issue 20, finding 4: with a fleet secret, nothing but the fixed header is read before the tag is checked, and
# only ids that authenticated are cached. (On main at b8ae20a the whole msgpack payload was decoded first, and
# every claimed id's key derived and cached: forged datagrams were `malformed` and flushed the cache.)
def _forged(rng, size):
    uav_id = rng.randbytes(rng.randint(1, wire.MAX_UAV_ID_LEN)).hex()[: wire.MAX_UAV_ID_LEN]
    raw = uav_id.encode()
    head = b"UE" + bytes([wire.VERSION, len(raw)]) + raw
    return head + rng.randbytes(max(1, size - len(head) - TAG_BYTES)) + rng.randbytes(TAG_BYTES)


def test_a_forged_datagram_is_refused_before_msgpack_sees_a_byte(monkeypatch):
    import random

    calls = []
    real = wire.msgpack.unpackb
    monkeypatch.setattr(wire.msgpack, "unpackb", lambda *a, **k: calls.append(1) or real(*a, **k))
    ring = keys.FleetKeys(bytes(range(100, 132)))
    edge_in, rng = Opener(ring, UAV_TO_EDGE), random.Random(4)
    for size in (40, 160, 1500, MAX_DATAGRAM):
        for _ in range(50):
            with pytest.raises(Rejected) as e:
                edge_in.open(_forged(rng, size))
            assert e.value.reason == "auth"
    assert calls == [] and len(ring) == 0  # never decoded, nothing kept
    assert edge_in.open(Sealer(ring.key_for("uav-a"), "uav-a").seal("bye", {}, 0.0)).uav_id == "uav-a"
    assert calls == [1] and len(ring) == 1


def test_random_ids_never_push_the_fleet_keys_out_of_the_cache():
    import random

    ring = keys.FleetKeys(bytes(range(100, 132)), cache=8)
    edge_in, rng = Opener(ring, UAV_TO_EDGE), random.Random(5)
    fleet = {f"uav-{i}": Sealer(ring.key_for(f"uav-{i}"), f"uav-{i}", epoch=1) for i in range(4)}
    for s in fleet.values():
        edge_in.open(s.seal("bye", {}, 0.0))
    derived = ring.derived
    for _ in range(10_000):  # a flood of forged datagrams, each claiming a fresh id
        with pytest.raises(Rejected):
            edge_in.open(_forged(rng, 120))
    assert len(ring) == 4 and ring.derived == derived + 10_000  # one derivation each, none kept
    for s in fleet.values():  # the fleet's keys are still cached: no derivation for them
        edge_in.open(s.seal("bye", {}, 1.0))
    assert ring.derived == derived + 10_000


@pytest.mark.parametrize("version", [1, 2])
def test_old_wire_versions_are_refused_as_version(version):
    """A datagram as versions 1 and 2 built it (the uav_id inside the msgpack array), correctly tagged."""
    import hashlib
    import hmac

    payload = msgpack.packb(["state", "u", 1, 1, 0.0, BODIES["state"]], use_bin_type=True)
    head = b"UE" + bytes([version]) + payload
    old = head + hmac.new(KEY, head, hashlib.sha256).digest()[:TAG_BYTES]
    for ring in (KEY, keys.FleetKeys(bytes(range(100, 132)))):
        with pytest.raises(Rejected) as e:
            Opener(ring, UAV_TO_EDGE).open(old)
        assert e.value.reason == "version"


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=600))
def test_fleet_mode_garbage_is_rejected_with_a_known_reason(data):
    with pytest.raises(Rejected) as e:
        Opener(FLEET, UAV_TO_EDGE).open(data)
    assert e.value.reason in REJECT_REASONS


@settings(max_examples=300, deadline=None)
@given(
    st.text(min_size=1, max_size=wire.MAX_UAV_ID_LEN).filter(lambda u: wire.uav_id_problem(u) is None),
    st.sampled_from(sorted(wire.TYPES) + ["nope", ""]),
    json_like,
    json_like,
    json_like | st.binary(max_size=40),
)
def test_fleet_mode_signed_random_structures_never_crash(uav_id, mtype, epoch, seq, body):
    """Tagged with the claimed id's own derived key, arbitrary content: accepted only if it fits the schema."""
    payload = body if isinstance(body, bytes) else [mtype, epoch, seq, 0.0, body]
    try:
        m = Opener(FLEET, UAV_TO_EDGE).open(_signed(uav_id, payload, key=FLEET.key_for(uav_id)))
    except Rejected as e:
        assert e.reason in REJECT_REASONS and e.reason != "auth"
    else:
        assert m.uav_id == uav_id and m.type in UAV_TO_EDGE and isinstance(m.body, dict)


def _bye(uav_id, epoch, seq):
    s = Sealer(KEY, uav_id, epoch=epoch)
    s.seq = seq - 1
    return s.seal("bye", {}, 0.0)


def test_replay_state_is_bounded_and_forgetting_never_revives_old_datagrams():
    o = Opener(KEY, UAV_TO_EDGE, wire.ReplayState(max_peers=4, max_tombstones=8, floor_buckets=64))
    recorded = [_bye(f"u{i}", 100 + i, 1) for i in range(40)]
    for d in recorded:
        o.open(d)
    assert len(o.replay) == 4 and o.replay.tombstones == 8 and o.replay.evicted == 36 and o.replay.forgotten == 28
    for d in recorded:  # windows (the newest 4), tombstones (8) or floors (28): every one is still a replay
        with pytest.raises(Rejected) as e:
            o.open(d)
        assert e.value.reason == "replay"
    o.open(_bye("u30", 130, 2))  # a tombstoned id carries on with its next sequence number ...
    o.open(_bye("u0", 1000, 1))  # ... and a forgotten one with a newer epoch (a restart)
    o.open(_bye("never-seen", 1000, 1))  # a new id: any epoch above its slot's floor


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(st.integers(0, 11), st.integers(1, 4), st.integers(1, 6)), min_size=1, max_size=120
    )  # (uav, epoch, seq)
)
def test_bounded_replay_state_never_accepts_what_it_accepted_before(events):
    """Against an unbounded record of every accepted (uav_id, epoch, seq): the bounded state, however much it
    forgets, never accepts one twice."""
    o = Opener(KEY, UAV_TO_EDGE, wire.ReplayState(max_peers=2, max_tombstones=2, floor_buckets=4))
    accepted = set()
    for uav, epoch, seq in events:
        who = (f"u{uav}", epoch, seq)
        try:
            o.open(_bye(*who))
        except Rejected as e:
            assert e.reason == "replay"
            continue
        assert who not in accepted, f"{who} accepted twice"
        accepted.add(who)
