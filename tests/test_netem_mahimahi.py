"""Mahimahi traces: the trace parser, mm-link's delivery semantics against a literal port of ``link_queue.cc``,
hand-computed byte accounting, queues, mm-delay's placement, the profile table, import-trace, show, tc refusal.

All in virtual time on small synthetic traces; the relay over loopback is in ``tests/test_netem_relay.py``.
"""

from __future__ import annotations

import json
from collections import deque
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as hs
from typer.testing import CliRunner

from netem_profiles import ProfileError, ProfileLink, load_profile
from netem_profiles.cli import app
from netem_profiles.errors import TraceError
from netem_profiles.mahimahi import (
    PACKET_SIZE,
    MahimahiConfig,
    MahimahiLink,
    MahimahiTrace,
    QueueSpec,
    datagram_packets,
    parse_queue,
    parse_trace,
)

runner = CliRunner()
OVERHEAD = 8 + 20 + 4  # UDP + IPv4 + tun header: a payload of 1472 bytes fills one opportunity


def link(schedule, queue=None, delay_ms=0, delay_first=False) -> MahimahiLink:
    return MahimahiLink(MahimahiTrace("t", tuple(schedule)), queue, delay_ms, delay_first=delay_first)


# ---------------------------------------------------------------------- the trace format
@pytest.mark.parametrize(
    "text,schedule",
    [
        ("1\n", (1,)),
        ("1", (1,)),  # no newline at the end
        ("0\n1\n1\n5\n", (0, 1, 1, 5)),  # repeated values: several opportunities in that ms
        ("3\r\n7\r\n", (3, 7)),  # CRLF
    ],
)
def test_parse_trace(text, schedule):
    tr = parse_trace(text, "x.up")
    assert tr.schedule == schedule and tr.period_ms == schedule[-1]


def test_mean_rate_is_1500_bytes_per_opportunity():
    assert parse_trace("1\n").mean_rate_bps == 12e6  # man mm-link: one line per ms is 12 Mbit/s
    assert parse_trace("0\n4\n").mean_rate_bps == 2 * 1500 * 8 * 1000 / 4


@pytest.mark.parametrize(
    "text,line,words",
    [
        ("", None, "empty trace"),
        ("5\n3\n", 2, "before the previous value 5"),
        ("1\n2\n2\n1\n", 4, "must not decrease"),
        ("1\n\n2\n", 2, "empty line"),
        ("\n", 1, "empty line"),
        ("1\n2\n\n", 3, "empty line"),
        ("1\n2.5\n", 2, "integer"),
        ("x\n", 1, "integer"),
        ("-1\n", 1, "integer"),
        ("+1\n", 1, "integer"),
        ("1e3\n", 1, "integer"),
        ("0x10\n", 1, "integer"),
        ("1 2\n", 1, "integer"),
        ("\u0661\n", 1, "integer"),  # an Arabic-Indic digit: int() would take it, Mahimahi would not
        ("0\n0\n", 2, "nonzero time"),
        ("99999999999999999999\n", 1, "beyond"),
    ],
)
def test_malformed_traces_are_refused_with_the_file_and_line(text, line, words):
    with pytest.raises(TraceError) as ei:
        parse_trace(text, "cell.up")
    msg = str(ei.value)
    assert msg.startswith("cell.up: ") and words in msg, msg
    if line is not None:
        assert f"line {line}:" in msg, msg


# ---------------------------------------------------------------------- the semantics, against link_queue.cc
class RefLinkQueue:
    """A literal port of Mahimahi's ``LinkQueue::rationalize`` / ``read_packet`` with a droptail queue, on its
    whole-millisecond clock (written from link_queue.cc, independently of the engine's closed-form schedule)."""

    def __init__(self, schedule, packets=0, nbytes=0):
        self.schedule, self.next, self.base = list(schedule), 0, 0
        self.queue, self.queue_bytes = deque(), 0
        self.in_transit, self.in_transit_left = None, 0
        self.limits = (packets, nbytes)
        self.delivered: dict[int, int] = {}

    def next_delivery_time(self):
        return self.schedule[self.next] + self.base

    def use_a_delivery_opportunity(self):
        self.next = (self.next + 1) % len(self.schedule)
        if self.next == 0:
            self.base += self.schedule[-1]

    def rationalize(self, now):
        while self.next_delivery_time() <= now:
            this_delivery_time = self.next_delivery_time()
            left = PACKET_SIZE
            self.use_a_delivery_opportunity()
            while left > 0:
                if not self.in_transit_left:
                    if not self.queue:
                        break
                    self.in_transit = self.queue.popleft()
                    self.queue_bytes -= self.in_transit[1]
                    self.in_transit_left = self.in_transit[1]
                amount = min(left, self.in_transit_left)
                self.in_transit_left -= amount
                left -= amount
                if self.in_transit_left == 0:
                    self.delivered[self.in_transit[0]] = this_delivery_time

    def read_packet(self, now, pid, size) -> bool:
        self.rationalize(now)
        packets, nbytes = self.limits
        if (not nbytes or self.queue_bytes + size <= nbytes) and (not packets or len(self.queue) + 1 <= packets):
            self.queue.append((pid, size))
            self.queue_bytes += size
            return True
        return False


@settings(max_examples=300, deadline=None)
@given(
    hs.lists(hs.integers(0, 30), min_size=1, max_size=12).map(sorted).filter(lambda s: s[-1] > 0),
    hs.lists(hs.tuples(hs.sampled_from([0, 0, 0, 1, 2, 3, 9, 40]), hs.integers(1, PACKET_SIZE)), max_size=60),
    hs.sampled_from([(0, 0), (1, 0), (3, 0), (0, 2000), (4, 5000)]),
)
def test_engine_is_link_queue_cc(schedule, arrivals, limits):
    """Every packet's fate and delivery millisecond equal those of the literal port, for any trace and traffic."""
    packets, nbytes = limits
    eng = link(schedule, QueueSpec("droptail", packets, nbytes) if packets or nbytes else None)
    ref = RefLinkQueue(schedule, packets, nbytes)
    now, expected = 0, {}
    for pid, (gap, size) in enumerate(arrivals):
        now += gap
        got = eng._arrive(now, size)
        assert (got is not None) == ref.read_packet(now, pid, size)
        if got is not None:
            expected[pid] = got
    ref.rationalize(max(expected.values(), default=0))
    assert ref.delivered == expected


def test_several_small_packets_share_an_opportunity_and_a_big_one_spills_over():
    eng = link([1])  # one opportunity per ms
    deps = [eng.submit(0.0005, 500 - OVERHEAD).departures for _ in range(4)]  # 500 bytes each on the link
    # 3 x 500 = 1500 <= 1504 fit in the opportunity of 1 ms; the 4th gets the 4 bytes left and ends at 2 ms
    assert deps == [[0.001], [0.001], [0.001], [0.002]]


def test_a_packet_cannot_use_the_opportunity_of_its_own_millisecond():
    eng = link([5, 10])  # opportunities at 5, 10, 15, 20 ... ms
    assert eng.submit(0.0049, 100).departures == [0.005]
    assert eng.submit(0.005, 100).departures == [0.010]  # arrives in ms 5: the opportunity of ms 5 is gone


def test_unused_opportunities_are_wasted_not_banked():
    eng = link([1])
    assert eng.submit(0.0, 1472).departures == [0.001]
    assert eng.submit(0.010, 1472).departures == [0.011]
    assert eng.submit(0.010, 1472).departures == [0.012]  # no burst from the idle 9 ms


def test_large_datagrams_are_ipv4_fragments():
    assert datagram_packets(100) == [132]
    assert datagram_packets(1472) == [PACKET_SIZE]
    assert datagram_packets(1473) == [PACKET_SIZE, 1 + 20 + 4]
    assert datagram_packets(3000) == [PACKET_SIZE, PACKET_SIZE, 48 + 20 + 4]
    assert sum(datagram_packets(60000)) == 60000 + 8 + 41 * 24
    assert link([1]).submit(0.0, 3000).departures == [0.003]  # three packets, three opportunities
    # a fragment that meets a full queue loses the whole datagram
    eng = link([1000], QueueSpec("droptail", packets=2))
    v = eng.submit(0.0, 3000)
    assert v.departures == [] and v.reason == "limit" and eng.stats.dropped_limit == 1


def test_the_trace_repeats_with_the_period_of_its_last_value():
    eng = link([0, 3])  # 0 and 3 in each 3 ms period: opportunities at 0, 3, 3, 6, 6, ...
    assert [eng.opportunity_ms(k) for k in range(6)] == [0, 3, 3, 6, 6, 9]
    deps = [eng.submit(0.001, 1472).departures[0] for _ in range(5)]
    assert deps == [0.003, 0.003, 0.006, 0.006, 0.009]
    # and before the origin, as if mm-link had been started whole periods earlier
    assert link([1]).submit(-0.0005, 100).departures == [0.0]


def test_droptail_packet_and_byte_limits_count_waiting_packets_only():
    eng = link([1000], QueueSpec("droptail", packets=3))
    verdicts = [eng.submit(0.0, 100) for _ in range(5)]
    assert [v.reason for v in verdicts] == [None, None, None, "limit", "limit"]
    assert eng.stats.dropped_limit == 2 and eng.stats.forwarded == 3 and eng.stats.max_held == 3
    # after the opportunity of 1000 ms has taken them (its 1504 bytes carry all three) the queue is empty again
    assert eng.held(1.0) == 0 and eng.submit(1.0, 100).departures == [2.0]
    eng = link([1000], QueueSpec("droptail", bytes=300))  # 100 bytes each on the link: three fit
    assert [bool(eng.submit(0.0, 100 - OVERHEAD).departures) for _ in range(4)] == [True, True, True, False]


@pytest.mark.parametrize(
    "kind,args,words",
    [
        ("droptail", "", "needs packets=N"),
        ("infinite", "packets=3", "infinite queue"),
        ("drophead", "packets=3", "not supported"),
        ("codel", "", "not supported"),
        ("fifo", "", "expected a queue type"),
        ("droptail", "packets=0", "positive integer"),
        ("droptail", "packets=-3", "positive integer"),
        ("droptail", "packets=3, packets=4", "given twice"),
        ("droptail", "frames=3", "NAME=NUMBER"),
        ("droptail", "packets", "NAME=NUMBER"),
        ("droptail", 3, "expected a string"),
    ],
)
def test_bad_queues_are_refused(kind, args, words):
    with pytest.raises(ProfileError, match=words):
        parse_queue(kind, args, "where")


def test_queue_args_in_mm_links_words():
    q = parse_queue("droptail", "packets=100, bytes=150000", "w")
    assert (q.packets, q.bytes, q.args()) == (100, 150000, "packets=100, bytes=150000")
    assert parse_queue(None, None, "w") == QueueSpec()


def test_mm_delay_is_after_the_link_on_the_uplink_and_before_it_on_the_downlink():
    # mm-delay 3 mm-link: uplink = link then delay, downlink = delay then link. One opportunity every 10 ms.
    cfg = MahimahiConfig(MahimahiTrace("u", (10,)), MahimahiTrace("d", (10,)), delay_ms=3)
    up, down = cfg.engine("uplink"), cfg.engine("downlink")
    assert up.submit(0.008, 100).departures == [pytest.approx(0.013)]  # link at 10 ms, then 3 ms
    assert down.submit(0.008, 100).departures == [pytest.approx(0.020)]  # at the link at 11 ms: next one is 20


# ---------------------------------------------------------------------- what the issue asks to show
def mm_profile(tmp_path: Path, schedule, *, queue="infinite", args="", delay_ms=4) -> Path:
    text = "\n".join(str(x) for x in schedule) + "\n"
    (tmp_path / "cell.up").write_text(text)
    (tmp_path / "cell.down").write_text(text)
    qargs = f'uplink_queue_args = "{args}"\ndownlink_queue_args = "{args}"\n' if args else ""
    f = tmp_path / "mm.toml"
    f.write_text(
        'name = "mm"\ndescription = "mahimahi test"\nduration_s = 60\n[default]\nsinr_db = 20\n'
        f'[mahimahi]\nuplink = "cell.up"\ndownlink = "cell.down"\ndelay_ms = {delay_ms}\n'
        f'uplink_queue = "{queue}"\ndownlink_queue = "{queue}"\n{qargs}'
    )
    return f


def control_traffic(t0: float, t1: float):
    """The agent's traffic: 50 Hz states (150 B) up, 20 Hz commands (220 B) down, 1 Hz time sync both ways."""
    ev = [(k * 0.02 + 0.0003, "uplink", 150) for k in range(int(t0 / 0.02), int(t1 / 0.02))]
    ev += [(k * 0.05 + 0.0071, "downlink", 220) for k in range(int(t0 / 0.05), int(t1 / 0.05))]
    ev += [(k + 0.5, d, 60) for k in range(int(t0), int(t1)) for d in ("uplink", "downlink")]
    return sorted(ev)


def test_a_constant_trace_of_one_opportunity_per_ms_adds_no_loss_to_control_traffic(tmp_path):
    prof = load_profile(mm_profile(tmp_path, [1], queue="droptail", args="packets=5", delay_ms=4))
    lnk = ProfileLink(prof, 1)
    events = control_traffic(-2.0, 60.0)
    verdicts = [(t, getattr(lnk, d)(t, size)) for t, d, size in events]
    assert all(len(v.departures) == 1 for _, v in verdicts)  # nothing lost, even with a 5-packet queue
    delays = [v.departures[0] - t for t, v in verdicts]
    assert all(0.004 < d <= 0.005 + 1e-9 for d in delays)  # mm-delay 4 ms + the next millisecond's opportunity
    st = lnk.stats
    assert st.uplink.dropped_limit == st.downlink.dropped_limit == 0 and st.uplink.forwarded > 3000


@pytest.mark.parametrize("queue,args", [("infinite", ""), ("droptail", "packets=20")])
def test_a_2_s_gap_in_the_trace_makes_packets_wait_or_drop(tmp_path, queue, args):
    # one opportunity per ms, except none from 1000 ms to 3000 ms; period 4 s
    schedule = list(range(1, 1001)) + list(range(3000, 4001))
    prof = load_profile(mm_profile(tmp_path, schedule, queue=queue, args=args, delay_ms=0))
    lnk = ProfileLink(prof, 1)
    ups = [(k * 0.02 + 0.0003, lnk.uplink(k * 0.02 + 0.0003, 150)) for k in range(200)]  # 0 .. 4 s at 50 Hz
    in_gap = [(t, v) for t, v in ups if 1.0 <= t < 3.0]  # arrivals in ms 1000 .. 2999 find no opportunity
    outside = [(t, v) for t, v in ups if t < 1.0 or t >= 3.1]  # before the gap, after its backlog has gone
    assert len(in_gap) == 100
    assert all(v.departures and v.departures[0] - t <= 0.001 + 1e-9 for t, v in outside)  # no wait, no loss
    kept = [(t, v) for t, v in in_gap if v.departures]
    assert all(3.0 <= v.departures[0] <= 3.02 for _, v in kept)  # all wait for the end of the gap
    if queue == "infinite":
        assert len(kept) == 100
    else:  # the first 20 fill the queue, the other 80 are dropped on arrival
        assert [t for t, _ in kept] == [t for t, _ in in_gap[:20]]
        assert lnk.stats.uplink.dropped_limit == 80 and all(v.reason == "limit" for _, v in in_gap[20:])


def test_shipped_example_has_a_coverage_hole_from_4_to_6_s_every_10_s():
    prof = load_profile("mahimahi-outage")
    assert prof.trace_driven("uplink") and prof.trace_driven("downlink")
    mm = prof.mahimahi
    assert mm is not None and mm.delay_ms == 4 and mm.uplink is not None and mm.downlink is not None
    assert mm.uplink.gaps() == [(3996, 6000)] and mm.downlink.gaps() == [(3998, 6000)]
    lnk = ProfileLink(prof, 1)
    assert lnk.uplink(-3.0, 150).departures[0] < -3.0 + 0.008 + 1e-9  # healthy for 4 s before the origin
    assert lnk.uplink(3.0, 150).departures[0] < 3.0 + 0.004 + 0.004 + 1e-9  # next 4 ms opportunity + 4 ms
    held = lnk.uplink(4.5, 150).departures[0]
    assert 6.0 + 0.004 <= held < 6.1
    assert lnk.uplink(54.5, 150).departures[0] >= 56.0  # the trace repeats every 10 s
    assert lnk.sinr_db(5.0) == 20


def test_gaps_of_a_trace():
    assert parse_trace("1\n").gaps() == []
    assert parse_trace("10\n20\n500\n510\n").gaps(min_ms=100) == [(20, 500)]
    assert parse_trace("300\n310\n").gaps(min_ms=100) == [(0, 300)]  # across the wrap-around


# ---------------------------------------------------------------------- the profile table
GOOD = 'name = "mm"\ndescription = "mahimahi test"\nduration_s = 10\n'


@pytest.mark.parametrize(
    "body,words",
    [
        ('[mahimahi]\nuplink = "cell.up"\nspeed = 3\n', "field 'speed': unknown"),
        ("[mahimahi]\ndelay_ms = 3\n", "give an uplink and/or a downlink"),
        ('[mahimahi]\nuplink = "missing.up"\n', "field 'uplink'"),
        ('[mahimahi]\nuplink = "."\n', "not a readable file"),
        ('[mahimahi]\nuplink = "/dev/zero"\n', "not a readable file"),
        ("[mahimahi]\nuplink = 5\n", "expected a Mahimahi trace file name"),
        ('[mahimahi]\nuplink = "cell.up"\ndelay_ms = 2.5\n', "field 'delay_ms'"),
        ('[mahimahi]\nuplink = "cell.up"\ndelay_ms = -1\n', "field 'delay_ms'"),
        ('[mahimahi]\nuplink = "cell.up"\ndelay_ms = true\n', "field 'delay_ms'"),
        ('[mahimahi]\nuplink = "cell.up"\nuplink_queue = "droptail"\n', "field 'uplink_queue'"),
        ('[mahimahi]\nuplink = "cell.up"\ndownlink_queue = "droptail"\n', "the downlink has no trace"),
        ('[default]\nuplink = "delay 5ms"\n[mahimahi]\nuplink = "cell.up"\n', "[default]: field 'uplink'"),
        (
            '[mahimahi]\nuplink = "cell.up"\n[[phase]]\nname = "x"\nstart_s = 1\nend_s = 2\nuplink = "loss 5%"\n',
            "phase 1 ('x'): field 'uplink': this direction is driven by the Mahimahi trace",
        ),
        ('[mahimahi]\nuplink = "cell.up"\n[radio]\nbandwidth_mhz = 20\n', "[radio]: field 'links'"),
        ('[mahimahi]\nuplink = "bad.up"\n', "bad.up: line 3:"),
        ("mahimahi = 3\n", "field 'mahimahi'"),
    ],
)
def test_bad_mahimahi_tables_name_the_file_and_field(tmp_path, body, words):
    (tmp_path / "cell.up").write_text("1\n")
    (tmp_path / "bad.up").write_text("1\n2\n1\n")
    f = tmp_path / "p.toml"
    f.write_text(GOOD + body)
    with pytest.raises(ProfileError) as ei:
        load_profile(f)
    msg = str(ei.value)
    assert str(f) in msg and words in msg, msg


def test_trace_csv_may_not_give_netem_for_a_trace_direction(tmp_path):
    (tmp_path / "cell.up").write_text("1\n")
    (tmp_path / "t.csv").write_text("t_s,uplink,sinr_db\n0,,20\n2,delay 5ms,3\n")
    (tmp_path / "p.toml").write_text(GOOD + 'trace = "t.csv"\n[mahimahi]\nuplink = "cell.up"\n')
    with pytest.raises(ProfileError, match=r"t\.csv: row 3: field 'uplink'"):
        load_profile(tmp_path / "p.toml")


def test_radio_on_the_netem_links_and_sinr_phases_keep_working(tmp_path):
    (tmp_path / "cell.up").write_text("1\n")
    (tmp_path / "p.toml").write_text(
        GOOD + '[default]\ndownlink = "delay 4ms"\nsinr_db = 20\n[[phase]]\nstart_s = 2\nend_s = 4\nsinr_db = -10\n'
        '[radio]\nlinks = ["downlink"]\n[mahimahi]\nuplink = "cell.up"\n'
    )
    prof = load_profile(tmp_path / "p.toml")
    assert prof.at(3).downlink.loss == 1.0  # radio outage on the netem downlink
    lnk = ProfileLink(prof, 1)
    assert lnk.uplink(3.0, 100).departures == [pytest.approx(3.001)]  # the trace uplink is not the radio's
    assert lnk.downlink(3.0, 100).reason == "loss" and lnk.sinr_db(3.0) == -10


# ---------------------------------------------------------------------- import-trace, show
def test_import_trace_mahimahi_makes_a_profile_the_relay_flies(tmp_path):
    (tmp_path / "in.up").write_text("0\n2\n2\n4\n")
    (tmp_path / "in.down").write_text("1\n")
    out = tmp_path / "made" / "cell.toml"
    r = runner.invoke(
        app,
        [
            "import-trace",
            "--format",
            "mahimahi",
            str(tmp_path / "in.up"),
            str(tmp_path / "in.down"),
            "--out",
            str(out),
            "--delay-ms",
            "7",
            "--uplink-queue",
            "droptail",
            "--uplink-queue-args",
            "packets=30",
        ],
    )
    assert r.exit_code == 0, r.output
    assert "wrote" in r.output and "mm-delay 7 ms" in r.output
    prof = load_profile(out)
    mm = prof.mahimahi
    assert mm is not None and mm.uplink is not None and mm.downlink is not None
    assert mm.uplink.schedule == (0, 2, 2, 4) and mm.downlink.schedule == (1,) and mm.delay_ms == 7
    assert mm.uplink_queue == QueueSpec("droptail", 30) and mm.downlink_queue == QueueSpec()
    assert (out.parent / "cell.up").read_text() == "0\n2\n2\n4\n" and prof.duration_s == 60
    assert prof.at(5).sinr_db == 20  # the feed must report something, or the agent sees a silent modem
    assert ProfileLink(prof, 1).downlink(0.0, 100).departures == [pytest.approx(0.008)]  # delay 7, then ms 8
    r = runner.invoke(app, ["show", str(out)])
    assert r.exit_code == 0 and "uplink:   mahimahi trace" in r.output and "queue droptail packets=30" in r.output
    doc = json.loads(runner.invoke(app, ["show", str(out), "--json"]).output)
    assert doc["segments"][0]["downlink"].startswith("mahimahi trace")


@pytest.mark.parametrize(
    "args,words",
    [
        (["--format", "mahimahi", "A"], "two traces"),
        (["--format", "mahimahi", "A", "B", "--start", "3"], "--start"),
        (["--format", "mahimahi", "A", "B", "--uplink-queue", "droptail"], "needs packets=N"),
        (["--format", "mahimahi", "A", "BAD"], "bad.down: line 2:"),
        (["--format", "mahimahi", "A", "EMPTY"], "empty trace"),
        (["--format", "mahimahi", "A", "NOPE"], "no such file"),
        (["--format", "pcap", "A"], "--format"),
        (["CSV", "--delay-ms", "5"], "--delay-ms"),
        (["A", "B"], "one CSV"),
    ],
)
def test_import_trace_refuses_bad_input(tmp_path, args, words):
    (tmp_path / "a.up").write_text("1\n")
    (tmp_path / "bad.down").write_text("1\n1.5\n")
    (tmp_path / "empty.down").write_text("")
    names = {"A": "a.up", "B": "a.up", "BAD": "bad.down", "EMPTY": "empty.down", "NOPE": "nope", "CSV": "a.up"}
    argv = ["import-trace", *[str(tmp_path / names[a]) if a in names else a for a in args]]
    r = runner.invoke(app, [*argv, "--out", str(tmp_path / "o.toml")])
    assert r.exit_code == 2, r.output
    assert words in r.output, r.output
    assert not (tmp_path / "o.toml").exists()


def test_the_uccmisl_importer_is_still_the_default(tmp_path):
    data = Path(__file__).parent / "data" / "netem_uccmisl_small.csv"
    r = runner.invoke(app, ["import-trace", str(data), "--out", str(tmp_path / "u.toml")])
    assert r.exit_code == 0 and "rows" in r.output, r.output
    assert load_profile(tmp_path / "u.toml").mahimahi is None
