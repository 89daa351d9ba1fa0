"""Real UDP through the userspace relay on loopback, with plain datagrams.

The relay is a shell over :class:`ProfileLink`, seeded; with no rate limit its random draws do not depend on
arrival times, so the test replays a ``ProfileLink`` with the same seed in virtual time to know exactly which
datagrams must be lost and the delay each must get. It then waits for exactly the expected arrivals (with a
timeout, no sleeps). Wall-clock checks are of two kinds only: causal lower bounds per datagram (nothing can arrive
before the profile's delay for it has passed) and medians with a generous host allowance (``HOST_SLACK_S``), so a
loaded machine cannot make them fail while a relay that ignores or distorts the profile does.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import os
import signal
import socket
import struct
import sys
import time
from statistics import median, pvariance

import pytest

from netem_profiles import ProfileLink, load_profile, run_relay
from uavedge.modem_feed import FEED_PERIOD_S, decode

HOST_SLACK_S = 0.025  # how much later than the profile says a loaded host may deliver the *median* datagram
CAUSAL_EPS_S = 1e-4  # timer and clock granularity for the causal (per-datagram) lower bounds

HDR = struct.Struct("!Id")  # seq, send time (loop clock) — the relay never looks inside

PROFILE = """
name = "loopback-test"
description = "relay loopback test"
duration_s = 1000

[default]
uplink = "delay 5ms"
downlink = "delay 5ms"
sinr_db = 20

[[phase]]
name = "impaired"
start_s = 50
end_s = 1000
uplink = "delay 40ms 5ms loss 10%"
downlink = "delay 20ms"
sinr_db = 3
"""


class Collector(asyncio.DatagramProtocol):
    def __init__(self, expected: int | None = None, echo: bool = False) -> None:
        self.got: list[tuple[bytes, float, tuple]] = []
        self.expected = expected
        self.done = asyncio.Event()
        self.echo = echo
        self.transport = None
        self.closed = asyncio.Event()
        self.until = None

    def connection_lost(self, exc) -> None:
        self.closed.set()

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data, addr) -> None:
        self.got.append((data, asyncio.get_running_loop().time(), addr))
        if self.echo:
            self.transport.sendto(data, addr)
        if self.expected is not None and len(self.got) >= self.expected:
            self.done.set()
        if self.until is not None and self.until(self.got):
            self.done.set()


async def endpoint(proto, **kw):
    loop = asyncio.get_running_loop()
    tr, p = await loop.create_datagram_endpoint(lambda: proto, family=socket.AF_INET, **kw)
    return tr, p


async def start_relay(profile, edge_addr, **kw):
    bound = asyncio.get_running_loop().create_future()
    stop = asyncio.Event()
    task = asyncio.create_task(
        run_relay(profile, ("127.0.0.1", 0), edge_addr, stop_event=stop, quiet=True, on_ready=bound.set_result, **kw)
    )
    addr = await asyncio.wait_for(bound, 5)
    return task, stop, addr


@pytest.fixture
def profile(tmp_path):
    f = tmp_path / "loop.toml"
    f.write_text(PROFILE)
    return load_profile(f)


async def test_loopback_delay_and_loss_match_profile(profile):
    n, seed = 600, 42
    size = HDR.size + 20
    # the relay's link for its first UAV (index 0), replayed in virtual time at mission time 100 s ("impaired")
    twin = ProfileLink(profile, seed, 0)
    up_pred = [twin.uplink(100.0, size) for _ in range(n)]
    up_ok = [bool(v.departures) for v in up_pred]
    pred_delay = {k: v.departures[0] - 100.0 for k, v in enumerate(up_pred) if v.departures}
    expected_up = sum(up_ok)
    expected_down = sum(bool(twin.downlink(100.0, size).departures) for _ in range(expected_up))

    edge_tr, edge = await endpoint(Collector(expected_up, echo=True), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(
        profile, edge_tr.get_extra_info("sockname"), seed=seed, start_at=time.time() - 100
    )  # mission time 100 s: "impaired"
    uav_tr, uav = await endpoint(Collector(expected_down), remote_addr=relay_addr)
    loop = asyncio.get_running_loop()
    try:
        sent = {}
        for k in range(n):
            t = loop.time()
            sent[k] = t
            uav_tr.sendto(HDR.pack(k, t) + bytes(20))
            await asyncio.sleep(0.002)  # pacing the sender, not waiting for an event
        await asyncio.wait_for(edge.done.wait(), 10)
        await asyncio.wait_for(uav.done.wait(), 10)
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        uav_tr.close()
        edge_tr.close()

    arrived = {HDR.unpack_from(d)[0]: t for d, t, _ in edge.got}
    assert set(arrived) == {k for k in range(n) if up_ok[k]}  # exactly the datagrams the twin keeps
    d_up = {k: arrived[k] - sent[k] for k in arrived}
    # causal: no datagram arrives before the delay the profile drew for it (40 ms +- 5 ms uniform)
    assert all(d_up[k] >= pred_delay[k] - CAUSAL_EPS_S for k in d_up)
    assert median(d_up[k] - pred_delay[k] for k in d_up) < HOST_SLACK_S
    assert min(pred_delay.values()) >= 0.035 and max(pred_delay.values()) < 0.045  # the twin draws the profile's law
    rtt = {HDR.unpack_from(d)[0]: t - HDR.unpack_from(d)[1] for d, t, _ in uav.got}
    assert all(rtt[k] >= pred_delay[k] + 0.020 - CAUSAL_EPS_S for k in rtt)  # + 20 ms constant downlink
    assert median(rtt[k] - pred_delay[k] - 0.020 for k in rtt) < HOST_SLACK_S
    assert stats["datagrams_rx"] == n + expected_up and stats["dropped_loss"] == n - expected_up
    assert stats["forwarded"] == expected_up + expected_down and stats["uavs"] == 1
    assert stats["uplink"]["dropped_loss"] == n - expected_up and stats["downlink"]["submitted"] == expected_up


def test_loss_over_many_seeds_is_the_profiles_binomial(profile):
    # The loss rate of the impaired phase (10 %) in virtual time over 300 seeds of 600 datagrams each: the pooled
    # rate within 4 standard errors of 10 %, and the per-seed counts spread as Binomial(600, 0.1) (variance ratio
    # within about 3.7 standard errors of 1: SE = sqrt(2 / 299)), so seeds give independent streams.
    seeds, n, p = 300, 600, 0.10
    counts = []
    for seed in range(seeds):
        link = ProfileLink(profile, seed, 0)
        counts.append(sum(1 for _ in range(n) if not link.uplink(100.0, 40).departures))
    pooled = sum(counts) / (seeds * n)
    assert abs(pooled - p) < 4 * math.sqrt(p * (1 - p) / (seeds * n))
    ratio = pvariance(counts) / (n * p * (1 - p))
    assert 0.7 < ratio < 1.3, ratio


async def test_before_origin_uses_default_and_kpi_feed(profile):
    kpi_tr, kpi = await endpoint(Collector(7), local_addr=("127.0.0.1", 0))
    edge_tr, edge = await endpoint(Collector(20), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(
        profile,
        edge_tr.get_extra_info("sockname"),
        seed=1,
        kpi_to=kpi_tr.get_extra_info("sockname"),
        start_at=time.time() + 3600,
    )  # origin in the future: [default]
    uav_tr, _ = await endpoint(Collector(), remote_addr=relay_addr)
    loop = asyncio.get_running_loop()
    try:
        for k in range(20):
            uav_tr.sendto(HDR.pack(k, loop.time()))
        await asyncio.wait_for(edge.done.wait(), 5)
        await asyncio.wait_for(kpi.done.wait(), 5)
    finally:
        stop.set()
        await asyncio.wait_for(task, 5)
        for tr in (uav_tr, edge_tr, kpi_tr):
            tr.close()
    d = [t - HDR.unpack_from(x)[1] for x, t, _ in edge.got]
    assert len(d) == 20 and all(x >= 0.005 - CAUSAL_EPS_S for x in d)  # default: 5 ms, no loss
    assert median(d) < 0.005 + HOST_SLACK_S
    assert [decode(x) for x, _, _ in kpi.got] == [20.0] * len(kpi.got)
    times = [t for _, t, _ in kpi.got]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    # the feed runs on an absolute 0.25 s schedule: never faster than that (a late report is followed by a
    # shorter gap, so the span is the bound), and a typical gap is the period, not several
    assert times[-1] - times[0] >= FEED_PERIOD_S * len(gaps) - 0.01
    assert median(gaps) < 2 * FEED_PERIOD_S


async def test_several_uavs_each_get_their_own_replies_and_junk_is_harmless(profile):
    edge_tr, edge = await endpoint(Collector(None, echo=True), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(profile, edge_tr.get_extra_info("sockname"), seed=5)
    uavs = [await endpoint(Collector(30), remote_addr=relay_addr) for _ in range(3)]
    try:
        uavs[0][0].sendto(b"")  # empty
        uavs[0][0].sendto(os.urandom(60000))  # big junk
        for i, (tr, _) in enumerate(uavs):
            for k in range(30):
                tr.sendto(f"uav{i}-{k}".encode())
        await asyncio.wait_for(asyncio.gather(*(p.done.wait() for _, p in uavs)), 5)
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        edge_tr.close()
    for i, (tr, p) in enumerate(uavs):
        payloads = {d for d, _, _ in p.got}
        mine = {f"uav{i}-{k}".encode() for k in range(30)}
        assert mine <= payloads and all(not x.startswith(b"uav") or x in mine for x in payloads)
        tr.close()
    assert stats["uavs"] == 3
    assert len({addr for _, _, addr in edge.got}) == 3  # one upstream socket per UAV source


async def test_edge_down_does_not_crash_relay(profile):
    edge_tr, edge = await endpoint(Collector(1), local_addr=("127.0.0.1", 0))
    edge_addr = edge_tr.get_extra_info("sockname")
    task, stop, relay_addr = await start_relay(profile, edge_addr, seed=2)
    uav_tr, _ = await endpoint(Collector(), remote_addr=relay_addr)
    try:
        uav_tr.sendto(b"first")
        await asyncio.wait_for(edge.done.wait(), 5)
        edge_tr.close()  # the edge goes away: the upstream socket gets ICMP port unreachable
        await asyncio.wait_for(edge.closed.wait(), 5)
        for k in range(50):
            uav_tr.sendto(b"x" * k)
        edge_tr, edge = await endpoint(Collector(1), local_addr=edge_addr)  # and comes back on the same port
        marker = b"after-the-outage"
        while not edge.done.is_set():  # datagrams sent while the edge was down may be lost: retry the marker
            uav_tr.sendto(marker)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(edge.done.wait(), 0.1)
        assert edge.got[-1][0] in (marker, *(b"x" * k for k in range(50)))
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        uav_tr.close()
        edge_tr.close()
    assert stats["datagrams_rx"] >= 2 and stats["uavs"] == 1


async def test_cli_relay_process_sigterm_prints_stats(profile, tmp_path):
    edge_tr, edge = await endpoint(Collector(5), local_addr=("127.0.0.1", 0))
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    eh, ep = edge_tr.get_extra_info("sockname")
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "netem_profiles.cli",
        "relay",
        "--profile",
        profile.source,
        "--listen",
        f"127.0.0.1:{port}",
        "--edge",
        f"{eh}:{ep}",
        "--seed",
        "7",
        stderr=asyncio.subprocess.PIPE,
    )
    try:
        line = json.loads(await asyncio.wait_for(proc.stderr.readline(), 20))
        assert line["event"] == "listening" and line["seed"] == 7
        uav_tr, _ = await endpoint(Collector(), remote_addr=("127.0.0.1", port))
        for k in range(5):
            uav_tr.sendto(b"hello %d" % k)
        await asyncio.wait_for(edge.done.wait(), 5)
        proc.send_signal(signal.SIGTERM)
        rest = (await asyncio.wait_for(proc.stderr.read(), 10)).decode().strip().splitlines()
        rc = await asyncio.wait_for(proc.wait(), 5)
    finally:
        if proc.returncode is None:
            proc.kill()
        edge_tr.close()
    stats = json.loads(rest[-1])
    assert rc == 0 and stats["event"] == "stats" and stats["datagrams_rx"] == 5 and stats["forwarded"] == 5
    for key in ("dropped_loss", "dropped_limit", "duplicated"):
        assert key in stats


def test_cli_relay_rejects_bad_flags(profile):
    from typer.testing import CliRunner

    from netem_profiles.cli import app

    r = CliRunner().invoke(app, ["relay", "--profile", profile.source, "--listen", "nowhere", "--edge", "h:1"])
    assert r.exit_code != 0 and "--listen" in r.output
    r = CliRunner().invoke(
        app, ["relay", "--profile", "missing-profile", "--listen", "127.0.0.1:0", "--edge", "127.0.0.1:9"]
    )
    assert r.exit_code != 0 and "missing-profile" in r.output


async def test_loopback_bulk_traffic_queues_control_packets(tmp_path):
    # modelled bulk (2 Mbit/s into a 1 Mbit/s uplink, limit 20): the queue is full within ~0.25 s and holds
    # up to 20 x 1400 B = 224 ms of bulk (less when some of the 20 are small control datagrams: limit counts
    # packets), so control datagrams wait 100-224 ms and many meet a full queue (limit drops)
    f = tmp_path / "bulk.toml"
    f.write_text(
        'name="bulk"\ndescription="bulk over real UDP"\nduration_s=1000\n[default]\n'
        'uplink="delay 4ms rate 1mbit limit 20"\ndownlink="delay 4ms"\nuplink_bulk_kbit=2000\n'
    )
    prof = load_profile(f)
    edge_tr, edge = await endpoint(Collector(None), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(prof, edge_tr.get_extra_info("sockname"), seed=3)
    uav_tr, _ = await endpoint(Collector(), remote_addr=relay_addr)
    loop = asyncio.get_running_loop()
    try:
        # a control datagram gets in only in the short window after a departure before the next bulk packet
        # (whose phase the host's timing sets), so a few percent pass: send enough for a handful
        for k in range(200):
            uav_tr.sendto(HDR.pack(k, loop.time()))
            await asyncio.sleep(0.01)  # pacing the sender
        # the queue is FIFO (constant delay + rate): once a marker comes out, every earlier survivor has.
        # A marker may meet a full queue, so resend it until one arrives (bounded by the timeout).
        edge.until = lambda got: any(x[:6] == b"marker" for x, _, _ in got)

        async def markers():
            while True:
                uav_tr.sendto(b"marker")
                try:
                    await asyncio.wait_for(edge.done.wait(), 0.02)
                    return
                except TimeoutError:
                    pass

        await asyncio.wait_for(markers(), 10)
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        uav_tr.close()
        edge_tr.close()
    ctl = [(x, t) for x, t, _ in edge.got if len(x) == HDR.size]
    d = [t - HDR.unpack_from(x)[1] for x, t in ctl if HDR.unpack_from(x)[0] >= 20]
    # once the queue is full (k >= 20, after 0.2 s) an accepted control datagram finds up to 19 packets ahead, most
    # of them 1400-byte bulk (11.2 ms each at 1 Mbit/s): at least ~100 ms of queueing (a lower bound a slow host
    # cannot break: the modelled bulk keeps coming), and at most 20 x 11.2 ms + 4 ms by the limit (plus the host)
    assert len(d) >= 3 and median(d) > 0.100
    assert median(d) < 20 * 1400 * 8 / 1e6 + 0.004 + HOST_SLACK_S
    assert stats["dropped_limit"] > 0 and stats["uplink"]["bulk_sent"] > 0


async def test_loopback_mahimahi_constant_trace_adds_no_loss(tmp_path):
    # one 1500-byte delivery opportunity per ms both ways (12 Mbit/s), mm-delay 4 ms, 5-packet droptail queues
    (tmp_path / "c.trace").write_text("1\n")
    f = tmp_path / "mm.toml"
    f.write_text(
        'name="mm"\ndescription="mahimahi over real UDP"\nduration_s=1000\n[default]\nsinr_db=20\n'
        '[mahimahi]\nuplink="c.trace"\ndownlink="c.trace"\ndelay_ms=4\nuplink_queue="droptail"\n'
        'uplink_queue_args="packets=5"\ndownlink_queue="droptail"\ndownlink_queue_args="packets=5"\n'
    )
    n = 200
    edge_tr, edge = await endpoint(Collector(n, echo=True), local_addr=("127.0.0.1", 0))
    task, stop, relay_addr = await start_relay(load_profile(f), edge_tr.get_extra_info("sockname"), seed=1)
    uav_tr, uav = await endpoint(Collector(n), remote_addr=relay_addr)
    loop = asyncio.get_running_loop()
    try:
        for k in range(n):  # the agent's state rate, 50 Hz, sped up to 200 Hz
            uav_tr.sendto(HDR.pack(k, loop.time()) + bytes(120))
            await asyncio.sleep(0.005)  # pacing the sender
        await asyncio.wait_for(edge.done.wait(), 10)
        await asyncio.wait_for(uav.done.wait(), 10)
    finally:
        stop.set()
        stats = await asyncio.wait_for(task, 5)
        uav_tr.close()
        edge_tr.close()
    assert sorted(HDR.unpack_from(d)[0] for d, _, _ in edge.got) == list(range(n))  # every datagram, no loss
    d_up = [t - HDR.unpack_from(x)[1] for x, t, _ in edge.got]
    rtt = [t - HDR.unpack_from(x)[1] for x, t, _ in uav.got]
    assert (
        len(rtt) == n and all(x >= 0.004 - CAUSAL_EPS_S for x in d_up) and all(x >= 0.008 - CAUSAL_EPS_S for x in rtt)
    )
    assert median(d_up) < 0.005 + HOST_SLACK_S  # 4 ms + at most the next millisecond's opportunity
    assert stats["dropped_limit"] == 0 and stats["uplink"]["forwarded"] == n and stats["downlink"]["forwarded"] == n
