"""ProfileLink, one UAV's link under a profile in virtual time: determinism, exact phase boundaries with no traffic,
the relay's seeds and engines, the SINR feed value, and a Mahimahi direction with the bulk source.

Its equivalence with the real relay over loopback is in ``tests/test_netem_relay.py``.
"""

from __future__ import annotations

import random
from pathlib import Path

import pytest

from netem_profiles import ImpairmentEngine, ProfileLink, load_profile, parse_netem
from netem_profiles.profile import parse_profile

BULK = 1400 * 8 / 1e6  # one modelled 1400-byte bulk packet at 1 Mbit/s, in seconds


def congestion_profile(**extra):
    """A small paper-latency: jitter and loss on both links, a rate-limited uplink with bulk from 10 s to 12 s."""
    data = {
        "name": "congestion",
        "description": "link test",
        "duration_s": 20,
        "default": {"uplink": "delay 4ms 1ms", "downlink": "delay 4ms 1ms loss 1%", "sinr_db": 20},
        "phase": [
            {
                "name": "bulk",
                "start_s": 10,
                "end_s": 12,
                "uplink": "rate 1mbit limit 1000",
                "uplink_bulk_kbit": 2000,
                "downlink": "delay 30ms 10ms distribution normal loss 5%",
                "sinr_db": 3,
            },
        ],
    }
    data.update(extra)
    return parse_profile(data, "congestion.toml")


def traffic(seed: int, t0: float = -1.0, t1: float = 16.0):
    """Control-like traffic: (time, direction, size), irregular so that nothing lines up with a boundary."""
    rng = random.Random(seed)
    out, t = [], t0
    while t < t1:
        t += rng.uniform(0.001, 0.03)
        out.append((t, rng.choice(("uplink", "uplink", "downlink")), rng.randrange(20, 400)))
    return out


def run(link: ProfileLink, packets, advance_at=()):
    """Feed ``packets`` (sorted by time); ``advance_at`` adds advance() calls (timers firing) in between."""
    extra = sorted(advance_at)
    out = []
    for t, direction, size in packets:
        while extra and extra[0] <= t:
            link.advance(extra.pop(0))
        out.append(getattr(link, direction)(t, size))
    return out


def test_same_seed_and_arrivals_give_the_same_departures_whatever_the_timers_do():
    prof = congestion_profile()
    pkts = traffic(1)
    a = run(ProfileLink(prof, 7), pkts)
    # timers firing at arbitrary moments (or at the boundaries, late or early) change nothing
    timers = [random.Random(2).uniform(-1, 16) for _ in range(200)] + [10.0, 10.0001, 11.9999, 12.0]
    b = run(ProfileLink(prof, 7), pkts, advance_at=timers)
    assert [v.departures for v in a] == [v.departures for v in b]
    assert [v.reason for v in a] == [v.reason for v in b]
    c = run(ProfileLink(prof, 8), pkts)
    assert [v.departures for v in a] != [v.departures for v in c]  # the seed matters
    assert any(not v.departures for v in a) and any(len(v.departures) == 1 for v in a)


def test_bulk_starts_exactly_at_its_phase_start_with_no_traffic():
    prof = congestion_profile()
    link = ProfileLink(prof, 1)
    link.uplink(0.0, 100)  # the link comes up at 0; nothing arrives until well into the bulk phase
    # the phase's bulk (2 Mbit/s into 1 Mbit/s, no delay) started at 10.0: arrivals 10 + k * 5.6 ms, each held
    # 11.2 ms of transmission; by 10.5 s the 90th (k = 89) is queued and leaves at 10 + 90 * 11.2 ms
    v = link.uplink(10.5, 100)
    assert v.departures == [pytest.approx(10.0 + 90 * BULK + 100 * 8 / 1e6)]
    # had the bulk started only when this packet arrived (a lazy relay with no timer), it would leave at once
    assert v.departures[0] - 10.5 > 0.4


def test_a_control_packet_right_after_the_boundary_queues_behind_bulk():
    link = ProfileLink(congestion_profile(), 1)
    link.uplink(9.0, 100)
    v = link.uplink(10.0 + 1e-4, 100)
    assert v.departures == [pytest.approx(10.0 + BULK + 100 * 8 / 1e6)]  # behind the bulk packet of 10.0


def test_bulk_stops_exactly_at_its_phase_end():
    link = ProfileLink(congestion_profile(), 1)
    link.uplink(0.0, 100)
    link.advance(15.0)  # no traffic from 0 to 15 s
    # bulk arrivals 10 + k * 5.6 ms for k * 5.6 ms < 2 s: k = 0..357
    assert link.stats.uplink.bulk_sent == 358 and link.stats.uplink.bulk_dropped_limit == 0
    assert link.stats.downlink.submitted == 0


def test_the_link_comes_up_in_the_state_of_its_first_call():
    prof = congestion_profile()
    link = ProfileLink(prof, 1)
    assert not link.started and link.stats.uplink.submitted == 0
    v = link.uplink(11.0, 100)  # first call mid-phase: rate-limited with bulk from 11.0 on, as the relay does
    assert v.departures == [pytest.approx(11.0 + BULK + 100 * 8 / 1e6)]
    assert link.started and link.state(11.0).label == "phase 1 ('bulk')"
    with pytest.raises(ValueError, match="time went back"):
        link.downlink(10.9, 100)


def _by_hand(prof, seed, index, packets):
    """The relay's semantics written out with bare engines: the contract of ProfileLink's docstring."""
    up = down = None
    changes = prof.change_times()
    done = set()
    out = []
    for t, direction, size in packets:
        if up is None:
            st = prof.at(t)
            up = ImpairmentEngine(st.uplink, seed=f"{seed}/{index}/uplink")
            down = ImpairmentEngine(st.downlink, seed=f"{seed}/{index}/downlink")
            up.set_bulk(st.uplink_bulk_kbit, t)
            done = {c for c in changes if c <= t}
        for c in changes:
            if c <= t and c not in done:
                st = prof.at(c)
                up.set_spec(st.uplink, c)
                up.set_bulk(st.uplink_bulk_kbit, c)
                down.set_spec(st.downlink, c)
                done.add(c)
        out.append((up if direction == "uplink" else down).submit(t, size))
    return out


@pytest.mark.parametrize("index", [0, 3])
def test_link_is_the_relays_engines_with_the_relays_seeds(index):
    prof = congestion_profile()
    pkts = traffic(5, t0=4.0)
    got = run(ProfileLink(prof, 42, index), pkts)
    assert got == _by_hand(prof, 42, index, pkts)
    assert got != _by_hand(prof, 42, index + 1, pkts)


def test_sinr_feed_value_is_the_profiles():
    prof = load_profile("paper-sinr")
    link = ProfileLink(prof, 1)
    for t in (-5.0, 0.0, 9.99, 10.0, 13.99, 14.0, 59.99, 60.0, 100.0):
        assert link.sinr_db(t) == prof.at(t).sinr_db
    assert link.sinr_db(12.0) == 2 and link.sinr_db(-1) == 20 and link.sinr_db(61) == 20


def test_stats_count_both_directions():
    link = ProfileLink(congestion_profile(), 3)
    verdicts = run(link, traffic(9))
    s = link.stats
    assert s.uplink.submitted + s.downlink.submitted == len(verdicts)
    assert s.downlink.dropped_loss == sum(1 for v in verdicts if v.reason == "loss")  # only the downlink has loss
    assert s.as_dict()["uplink"]["bulk_sent"] == s.uplink.bulk_sent > 0


def test_shipped_profile_paper_latency_control_queues_behind_bulk_from_18_5_s():
    link = ProfileLink(load_profile("paper-latency"), 1)
    link.uplink(0.0, 120)
    before = link.uplink(18.49, 120).departures[0] - 18.49
    during = [link.uplink(18.5 + k * 0.02, 120) for k in range(1, 100)]
    delays = [v.departures[0] - (18.5 + k * 0.02) for k, v in enumerate(during, start=1) if v.departures]
    assert before < 0.006 and delays[-1] > 1.0  # the queue grows about 1 s per second, to ~1.4 s
    # never more than `limit` packets (250, none larger than 1400 B) ahead at 2 Mbit/s, plus the 5 ms delay
    assert max(delays) <= 250 * 1400 * 8 / 2e6 + 0.005 + 120 * 8 / 2e6


# ---------------------------------------------------------------------- a Mahimahi direction
def test_mahimahi_uplink_bulk_joins_the_trace_queue_at_the_phase_start(tmp_path: Path):
    (tmp_path / "c.up").write_text("1\n")  # one 1504-byte opportunity per ms: 12 Mbit/s
    prof = parse_profile(
        {
            "name": "mm",
            "description": "mahimahi uplink, netem downlink",
            "duration_s": 10,
            "default": {"downlink": "delay 5ms", "sinr_db": 20},
            "phase": [{"start_s": 1, "end_s": 3, "uplink_bulk_kbit": 24000, "downlink": "delay 9ms", "sinr_db": 4}],
            "mahimahi": {"uplink": "c.up", "delay_ms": 2},
        },
        "mm.toml",
        tmp_path,
    )
    link = ProfileLink(prof, 1)
    assert link.uplink(0.5, 100).departures == [pytest.approx(0.501 + 0.002)]  # next ms, then mm-delay 2
    # bulk (1400-byte IP packets + 4-byte tun header = 1404 B, every 1400 * 8 / 24e6 s) from 1.0 s: by 1.5 s,
    # 1072 of them = 1,505,088 B, sent by the opportunities of 1001..2001 ms, which leave 416 B for our 132 B
    v = link.uplink(1.5, 100)
    assert v.departures == [pytest.approx(2.001 + 0.002)]
    assert link.stats.uplink.bulk_sent == 1072
    assert link.downlink(1.5, 100).departures == [pytest.approx(1.509)]  # the downlink is netem, phases apply
    assert link.sinr_db(1.5) == 4
    assert parse_netem("delay 9ms") == link.state(1.5).downlink
