"""The relay forgets idle sources (issue 20, finding 6): on b8ae20a its table held at most 256 sources and never
removed one, so after 256 UAV rebinds (a fresh source port after 2 s of silence) every new flow was dropped; 400
sources one after another: 257 forwarded, 143 rejected. Now a :class:`SourceTable` (bounded, least recently active
first, with expiry) forgets a source idle for longer than a bound and never one with a datagram still in flight."""

from __future__ import annotations

import asyncio
import math

import pytest
from test_netem_relay import Collector, endpoint, start_relay
from waiting import until

from netem_profiles import load_profile
from netem_profiles.sources import SourceTable

PROFILE = """
name = "plain"
description = "a short constant delay"
duration_s = 1000

[default]
uplink = "delay 1ms"
downlink = "delay 1ms"
"""


def test_the_table_forgets_idle_sources_least_recent_first():
    t = SourceTable(capacity=3, idle_s=10.0)
    idle = lambda v: -math.inf
    for k, now in (("a", 0.0), ("b", 1.0), ("c", 2.0)):
        assert t.add(k, lambda k=k: k.upper(), now, idle) == (k.upper(), [])
    assert t.get("a", 5.0) == "A"  # a is active again: b is now the least recent
    value, forgotten = t.add("d", lambda: "D", 5.0, idle)
    assert value is None and forgotten == [] and t.refused == 1  # nobody idle for 10 s yet: refused, none evicted
    value, forgotten = t.add("d", lambda: "D", 11.5, idle)
    assert value == "D" and forgotten == ["B"] and "b" not in t and "c" in t  # b idle 10.5 s, c 9.5 s
    assert t.expire(15.1, idle) == ["C", "A"] and len(t) == 1  # c last active at 2 s, a at 5 s
    assert (t.seen, t.forgotten, t.peak) == (4, 3, 3)


def test_a_source_with_a_datagram_in_flight_is_never_forgotten():
    t = SourceTable(capacity=2, idle_s=1.0)
    busy = {"a": 100.0, "b": -math.inf}
    t.add("a", lambda: "a", 0.0, busy.get)
    t.add("b", lambda: "b", 0.5, busy.get)
    assert t.expire(50.0, busy.get) == ["b"]  # a's link still holds a datagram due at 100 s
    assert t.expire(100.5, busy.get) == ["a"]
    with pytest.raises(ValueError):
        SourceTable(capacity=0)


@pytest.fixture
def profile(tmp_path):
    f = tmp_path / "plain.toml"
    f.write_text(PROFILE)
    return load_profile(f)


async def test_400_sources_one_after_another_are_all_forwarded(profile):
    """400 UAV sockets, one after another, each sending one datagram, getting the edge's echo, then idle (as a
    UAV's old port after a rebind): every datagram is forwarded both ways, none refused, and the table never holds
    more than its 256 (a source is forgotten 0.2 s after its last datagram)."""
    edge_tr, _ = await endpoint(Collector(None, echo=True), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(profile, edge_tr.get_extra_info("sockname"), seed=3, source_idle_s=0.2)
    socks = []
    try:
        for i in range(400):
            tr, uav = await endpoint(Collector(1), remote_addr=relay_addr)
            socks.append(tr)
            tr.sendto(f"uav-{i}".encode())
            await asyncio.wait_for(uav.done.wait(), 5)
            assert uav.got[0][0] == f"uav-{i}".encode()
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        for tr in socks:
            tr.close()
        edge_tr.close()
    assert stats["rejected_sources"] == 0 and stats["uavs"] == 400
    assert stats["uplink"]["forwarded"] == stats["downlink"]["forwarded"] == 400 and stats["forwarded"] == 800
    assert stats["sources_max"] <= 256 and stats["sources_forgotten"] >= 400 - 256
    assert stats["sources"] + stats["sources_forgotten"] == 400  # every source accounted for


async def test_a_forgotten_source_closes_its_upstream_socket_and_keeps_its_counts(profile, monkeypatch):
    import netem_profiles.relay as relay_mod

    relays = []
    original = relay_mod.Relay.__init__

    def spy(self, *a, **kw):
        original(self, *a, **kw)
        relays.append(self)

    monkeypatch.setattr(relay_mod.Relay, "__init__", spy)
    edge_tr, edge = await endpoint(Collector(None, echo=True), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(profile, edge_tr.get_extra_info("sockname"), seed=3, source_idle_s=0.3)
    relay = relays[0]
    tr, uav = await endpoint(Collector(5), remote_addr=relay_addr)
    try:
        for k in range(5):
            tr.sendto(b"x%d" % k)
        await asyncio.wait_for(uav.done.wait(), 5)
        (entry,) = list(relay.uavs.values())
        assert entry.transport is not None and not entry.transport.is_closing()
        await until(lambda: len(relay.uavs) == 0, 5, "the idle source to be forgotten")
        assert entry.transport.is_closing()
        tr.sendto(b"back")  # the same address again: a fresh link (a new index), forwarded
        await until(lambda: len(edge.got) == 6, 5, "the datagram of the returning source")
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        tr.close()
        edge_tr.close()
    assert stats["uplink"]["forwarded"] == 6 and stats["uavs"] == 2 and stats["sources_forgotten"] == 1
    assert stats["uplink"]["submitted"] == 6  # the forgotten link's counters are in the totals
