"""Bounds (netem_profiles/bounds.py): every number a profile, a trace or a netem string may hold is checked when it
is parsed, with the field named, and the bulk source and the queues do work proportional to the packets they carry.

Issue 20, finding 1: a profile with ``uplink_bulk_kbit = 1e12`` hung ``scenario run --virtual`` (the bulk source
stepped ``t += 11.2 / kbit`` seconds up to ``now``), and one with netem ``limit 1000000000000`` was flown."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from netem_profiles import ImpairmentEngine, ProfileError, SpecError, bounds, load_profile, parse_netem
from netem_profiles.mahimahi import MahimahiLink, QueueSpec, parse_queue, parse_trace
from netem_profiles.profile import parse_trace_csv
from netem_profiles.tc import BULK_BURST_S, BulkPacer

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
PROFILE = """name = "flood"
description = "a profile that asks for too much"
duration_s = 30

[default]
uplink = "delay 4ms 1ms"
downlink = "delay 4ms 1ms"

[[phase]]
name = "flood"
start_s = 5
end_s = 20
{phase}
"""


def _profile(tmp_path: Path, phase: str) -> Path:
    p = tmp_path / "flood.toml"
    p.write_text(PROFILE.format(phase=phase))
    return p


def _load_within(path: Path, seconds: float) -> BaseException | None:
    """load_profile in a thread that must finish within ``seconds``; the exception it raised (None: accepted)."""
    box: list[BaseException | None] = []

    def work() -> None:
        try:
            load_profile(path)
            box.append(None)
        except BaseException as exc:  # handed to the test
            box.append(exc)

    th = threading.Thread(target=work, daemon=True)
    th.start()
    th.join(seconds)
    assert not th.is_alive(), f"load_profile({path.name}) still running after {seconds} s"
    return box[0]


@pytest.mark.parametrize(
    ("phase", "words"),
    [
        ('uplink = "delay 50ms rate 2mbit"\nuplink_bulk_kbit = 1e12', ["phase 1 ('flood')", "'uplink_bulk_kbit'"]),
        ('uplink = "delay 50ms rate 2mbit limit 1000000000000"', ["phase 1 ('flood')", "'uplink'", "limit"]),
        ('uplink = "delay 7200s"', ["'uplink'", "delay"]),
        ('uplink = "rate 100tbit"', ["'uplink'", "rate"]),
        ("sinr_db = 1e300", ["'sinr_db'"]),
        ("uplink_bulk_kbit = " + "9" * 400, ["'uplink_bulk_kbit'"]),
    ],
)
def test_a_profile_beyond_the_bounds_is_refused_within_a_second_naming_the_field(tmp_path, phase, words):
    exc = _load_within(_profile(tmp_path, phase), 1.0)
    assert isinstance(exc, ProfileError), f"accepted (or {exc!r})"
    assert all(w in str(exc) for w in words), str(exc)
    assert "must be in" in str(exc)


def test_scenario_run_virtual_refuses_a_terabit_bulk_instead_of_hanging(tmp_path):
    p = _profile(tmp_path, 'uplink = "delay 50ms rate 2mbit"\nuplink_bulk_kbit = 1e12')
    env = {**os.environ, "UAVEDGE_NO_SETUP": "1"}
    r = subprocess.run(
        [UAVEDGE, "scenario", "run", str(p), "--virtual", "--out", str(tmp_path / "run")],
        capture_output=True,
        text=True,
        timeout=60,  # the process start; on b8ae20a this run never ended
        env=env,
    )
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "uplink_bulk_kbit" in r.stderr and "must be in [0, 1e+06] kbit/s" in r.stderr, r.stderr[-2000:]


def test_trace_csv_cells_are_bounded_too():
    text = "t_s,uplink,uplink_bulk_kbit\n0,delay 4ms,0\n10,,1e12\n"
    rows = parse_trace_csv(text, "trace.csv", 30.0)  # the cells are checked with the state fields: parse_profile
    assert rows[1][3]["uplink_bulk_kbit"] == 1e12
    from netem_profiles.profile import parse_profile

    with pytest.raises(ProfileError, match=r"trace.csv: row 3: field 'uplink_bulk_kbit': must be in"):
        import tempfile

        with tempfile.TemporaryDirectory() as d:
            Path(d, "trace.csv").write_text(text)
            parse_profile({"name": "t", "description": "t", "duration_s": 30, "trace": "trace.csv"}, "t", Path(d))


@pytest.mark.parametrize(
    ("text", "word"),
    [
        ("limit 1000001", "limit"),
        ("limit 0", "limit"),
        ("delay 3601s", "delay"),
        ("delay 10ms 3601s", "delay jitter"),
        ("rate 1.1tbit", "rate"),
        ("delay 1ms reorder 5% gap 4294967296", "gap"),
        ("rate 1mbit 10 4294967296", "rate cell size"),
        ("rate 1mbit 2147483648", "rate packet overhead"),
        ("limit " + "9" * 5000, "limit"),
    ],
)
def test_netem_numbers_are_bounded_by_the_table(text, word):
    with pytest.raises(SpecError) as info:
        parse_netem(text)
    assert str(info.value).startswith(word + ":") and "must be" in str(info.value), str(info.value)


def test_the_bounds_admit_what_the_shipped_profiles_and_iproute2_examples_use():
    s = parse_netem("delay 3600s 1s rate 1tbit limit 1000000 reorder 1% gap 4294967295")
    assert s.limit == bounds.LIMIT_PACKETS.hi and s.rate_bps == bounds.RATE_BPS.hi
    for name in ("paper-latency", "paper-sinr", "blackout", "bursty-loss", "mahimahi-outage"):
        load_profile(name)


def test_mahimahi_queue_args_and_traces_are_bounded():
    with pytest.raises(ProfileError, match=r"packets: must be in \[1, 1000000\] packets"):
        parse_queue("droptail", "packets=10000000", "q")
    with pytest.raises(ProfileError, match="bytes: must be in"):
        parse_queue("droptail", "bytes=" + "9" * 30, "q")
    assert parse_queue("droptail", f"bytes={bounds.INFINITE_QUEUE_BYTES}", "q").bytes == bounds.INFINITE_QUEUE_BYTES
    with pytest.raises(ValueError, match="beyond"):
        parse_trace(f"1\n{int(bounds.TRACE_MS.hi) + 1}\n")


# ---------------------------------------------------------------------- the work the bulk source does
def test_the_engines_refuse_a_bulk_rate_beyond_the_bound():
    eng = ImpairmentEngine(parse_netem("delay 4ms rate 2mbit"), seed=1)
    with pytest.raises(ValueError, match="uplink_bulk_kbit: must be in"):
        eng.set_bulk(1e12, 0.0)
    mm = MahimahiLink(parse_trace("1\n"))
    with pytest.raises(ValueError, match="uplink_bulk_kbit"):
        mm.set_bulk(math.inf, 0.0)


def test_a_full_netem_queue_drops_the_bulk_in_closed_form(monkeypatch):
    """1 Gbit/s of bulk into a 2 Mbit/s queue for 120 s of profile time: 10.7 million bulk arrivals, of which the
    queue can carry 1 in 500. The engine's work (its releases) follows what it carries, not the arrivals, and every
    arrival is counted, carried or dropped."""
    calls = [0]
    release = ImpairmentEngine._release

    def counted(self, now):
        calls[0] += 1
        release(self, now)

    monkeypatch.setattr(ImpairmentEngine, "_release", counted)
    eng = ImpairmentEngine(parse_netem("delay 20ms rate 2mbit limit 100"), seed=1)
    kbit, seconds = bounds.BULK_KBIT.hi, 120.0
    eng.set_bulk(kbit, 0.0)
    for k in range(1, 1201):  # a control packet every 0.1 s: they share the full queue
        eng.submit(k * 0.1, 200)
    eng.held(seconds)
    st = eng.stats
    interval = 1400 * 8 / (kbit * 1000)
    assert st.bulk_sent + st.bulk_dropped_limit == math.floor(seconds / interval) + 1
    assert st.bulk_sent == pytest.approx(seconds * 2e6 / (1400 * 8), rel=0.01)  # what the rate drains
    assert calls[0] <= 3 * (st.bulk_sent + st.submitted), (calls[0], st)
    assert st.dropped_limit > 0.9 * st.submitted  # control packets meet the full queue too


def test_a_mahimahi_infinite_queue_is_capped_and_its_drops_counted():
    """Bulk at 1 Gbit/s into a trace of 12 Mbit/s (1 opportunity per ms) and mm-link's default infinite queue:
    the queue stops at the byte cap, what it refuses is counted, and memory stays bounded."""
    link = MahimahiLink(parse_trace("1\n"), QueueSpec("infinite"))
    link.set_bulk(bounds.BULK_KBIT.hi, 0.0)
    for k in range(1, 121):
        link.submit(k * 0.5, 300)  # a control datagram every 0.5 s, 60 s
    link.held(60.0)
    st = link.stats
    arrivals = math.floor(60.0 / (1400 * 8 / 1e9)) + 1
    assert st.bulk_sent + st.bulk_dropped_limit == arrivals
    assert st.dropped_cap >= st.bulk_dropped_limit > 0.95 * arrivals  # refused at the cap, counted
    assert link._queued_bytes <= bounds.INFINITE_QUEUE_BYTES
    assert len(link._queued) <= bounds.INFINITE_QUEUE_BYTES // 1404 + st.submitted  # bulk packets, control ones
    # what the trace carried (1504 bytes a millisecond) and what the queue holds at the end
    assert st.bulk_sent == pytest.approx((60_000 * 1504 + bounds.INFINITE_QUEUE_BYTES) / 1404, rel=0.01)


def test_a_droptail_byte_limit_below_one_packet_drops_every_bulk_packet_at_once():
    link = MahimahiLink(parse_trace("1\n"), parse_queue("droptail", "bytes=1000", "q"))
    link.set_bulk(bounds.BULK_KBIT.hi, 0.0)
    link.held(100.0)
    st = link.stats
    assert st.bulk_sent == 0 and st.bulk_dropped_limit == math.floor(100.0 / (1400 * 8 / 1e9)) + 1
    assert st.dropped_cap == 0  # a limit given: not the cap


# ---------------------------------------------------------------------- the tc sidecar's real bulk sender
def test_the_sidecar_bulk_sender_is_paced_and_a_stall_never_bursts_the_backlog():
    pacer = BulkPacer(1400)
    kbit = 800.0
    rate = kbit * 1000 / (8 * 1400)  # 71.4 datagrams/s
    sent = sum(pacer.due(kbit, k * 0.01) for k in range(101))  # 1 s in 10 ms ticks
    assert abs(sent - (rate + 1)) <= 1
    burst = pacer.due(kbit, 11.0)  # the loop stalled for 10 s
    assert burst <= max(1, rate * BULK_BURST_S) and pacer.skipped >= rate * 9.9
    top = BulkPacer(1400)
    assert top.due(bounds.BULK_KBIT.hi, 0.0) == 1
    assert top.due(bounds.BULK_KBIT.hi, 3600.0) <= bounds.BULK_KBIT.hi * 1000 / (8 * 1400) * BULK_BURST_S
    with pytest.raises(ValueError, match="uplink_bulk_kbit"):
        top.due(1e12, 3601.0)
    assert pacer.due(0.0, 12.0) == 0
