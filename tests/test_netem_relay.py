"""Real UDP through the userspace relay on loopback, with plain datagrams.

The engines are seeded, and their random draws do not depend on arrival times when the profile has no rate
limit, so the test replays the same engine in virtual time to know exactly which datagrams must be lost:
it then waits for exactly the expected arrivals (with a timeout, no sleeps) and compares delays and loss.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import signal
import socket
import struct
import sys
import time
from statistics import fmean

import pytest

from netem_profiles import ImpairmentEngine, load_profile, run_relay
from uavedge.modem_feed import decode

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
    st = profile.at(100)
    up = ImpairmentEngine(st.uplink, seed=f"{seed}/0/uplink")
    down = ImpairmentEngine(st.downlink, seed=f"{seed}/0/downlink")
    size = HDR.size + 20
    up_ok = [bool(up.submit(0.0, size).departures) for _ in range(n)]
    expected_up = sum(up_ok)
    expected_down = sum(bool(down.submit(0.0, size).departures) for _ in range(expected_up))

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
    assert set(arrived) == {k for k in range(n) if up_ok[k]}  # exactly the datagrams the engine keeps
    d_up = [arrived[k] - sent[k] for k in arrived]
    loss = 1 - len(arrived) / n
    assert 0.06 < loss < 0.14  # profile: 10 %; SE = 1.2 % with 600 datagrams
    assert 0.0395 < fmean(d_up) < 0.046  # profile: 40 ms mean; + loopback/scheduling overhead of ~1 ms
    assert min(d_up) >= 0.035 - 1e-3 and max(d_up) < 0.045 + 0.010  # uniform jitter +-5 ms
    rtt = [t - HDR.unpack_from(d)[1] for d, t, _ in uav.got]
    assert 0.0595 < fmean(rtt) < 0.068  # 40 ms up + 20 ms down
    assert stats["datagrams_rx"] == n + expected_up and stats["dropped_loss"] == n - expected_up
    assert stats["forwarded"] == expected_up + expected_down and stats["uavs"] == 1


async def test_before_origin_uses_default_and_kpi_feed(profile):
    kpi_tr, kpi = await endpoint(Collector(6), local_addr=("127.0.0.1", 0))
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
    assert len(d) == 20 and all(0.005 <= x < 0.015 for x in d)  # default: 5 ms, no loss
    assert [decode(x) for x, _, _ in kpi.got] == [20.0] * len(kpi.got)
    times = [t for _, t, _ in kpi.got]
    gaps = [b - a for a, b in itertools.pairwise(times)]
    assert 0.2 < fmean(gaps) < 0.3  # about 4 per second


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
        for k in range(100):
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
    assert len(d) >= 5 and 0.100 < fmean(d) < 0.235 and max(d) < 0.240
    assert stats["dropped_limit"] > 0 and stats["uplink"]["bulk_sent"] > 0
