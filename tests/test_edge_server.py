"""The edge server over real UDP on 127.0.0.1 (in-process), plus datagram fuzzing through its counters."""

import asyncio
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from edge_service.server import EdgeConfig, EdgeServer
from uavedge.missions import by_name
from uavedge.params import CRAZYFLIE, P_HOME
from uavedge.stats import BASE_COUNTERS
from uavedge.wire import EDGE_TO_UAV, REJECT_REASONS, Opener, Rejected, Sealer

KEY = bytes(range(32, 64))
TIMEOUT = 20.0


class Client(asyncio.DatagramProtocol):
    """A minimal UAV: seals, sends, and queues what it opens."""

    def __init__(self, uav_id="uav-1", epoch=None):
        self.sealer = Sealer(KEY, uav_id, epoch)
        self.opener = Opener(KEY, EDGE_TO_UAV)
        self.inbox: asyncio.Queue = asyncio.Queue()
        self.rejected = 0
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        try:
            self.inbox.put_nowait(self.opener.open(data))
        except Rejected:
            self.rejected += 1

    def send(self, mtype, body):
        self.transport.sendto(self.sealer.seal(mtype, body, time.time()))

    def hello(self, mission="circle"):
        self.send("hello", {"mission": by_name(mission).spec()})

    def state(self, x=None, t_mission=0.0):
        x = list(x if x is not None else [*P_HOME, 0, 0, 0, 0, 0])
        self.send("state", {"x": x, "t_capture": time.time(), "t_mission": t_mission, "offset": 0.0})

    async def expect(self, mtype, timeout=TIMEOUT, where=None):
        async def _get():
            while True:
                m = await self.inbox.get()
                if m.type == mtype and (where is None or where(m)):
                    return m

        return await asyncio.wait_for(_get(), timeout)


async def connect(port, **kw):
    loop = asyncio.get_running_loop()
    _, c = await loop.create_datagram_endpoint(lambda: Client(**kw), remote_addr=("127.0.0.1", port))
    return c


class Running:
    def __init__(self, cfg=None, factory=None):
        self.server = EdgeServer(KEY, cfg or EdgeConfig(port=0, idle_timeout_s=30.0), controller_factory=factory)
        self.stop = asyncio.Event()

    async def __aenter__(self):
        _host, self.port = await self.server.start()
        self.task = asyncio.create_task(self.server.run(self.stop))
        return self

    async def __aexit__(self, *exc):
        self.stop.set()
        await asyncio.wait_for(self.task, TIMEOUT)


async def test_hello_welcome_states_commands():
    pytest.importorskip("casadi")
    async with Running() as r:
        c = await connect(r.port)
        c.hello()
        w = await c.expect("welcome")
        assert w.body["echo"] == c.sealer.epoch and w.body["solver"] == "rti" and w.body["rate_hz"] == 20.0
        c.send("time_sync", {"t1": 123.0})
        ts = await c.expect("time_sync")
        assert ts.body["t1"] == 123.0 and ts.body["t3"] >= ts.body["t2"]
        cmds = []
        for i in range(200):
            c.state(t_mission=0.02 * i)
            await asyncio.sleep(0.02)  # the sensor rate, not a wait for an event
            while not c.inbox.empty():
                m = c.inbox.get_nowait()
                if m.type == "command":
                    cmds.append(m)
            if len(cmds) >= 5:
                break
        assert len(cmds) >= 5
        seqs = [m.body["cmd_seq"] for m in cmds]
        assert seqs == sorted(seqs) and seqs[0] >= 1
        for m in cmds:
            assert m.body["echo"] == c.sealer.epoch and m.body["status"] in ("ok", "overrun")
            assert len(m.body["plan"]) == 40
            assert CRAZYFLIE.t_min <= m.body["u"][0] <= CRAZYFLIE.t_max
        c.send("bye", {})
        await asyncio.wait_for(_until(lambda: r.server.stats["sessions_closed"] == 1), TIMEOUT)
    st_ = r.server.stats
    assert st_["sessions_opened"] == 1 and st_["commands_tx"] >= 5 and st_["time_sync_replies"] == 1


async def _until(pred):
    while not pred():
        await asyncio.sleep(0.01)


class BlockingController:
    """Cold start returns at once; later solves block until ``release`` is set (in the worker thread)."""

    def __init__(self, release: threading.Event, started: threading.Event, period_s=0.05):
        self.release, self.started, self.calls = release, started, 0
        self.params = CRAZYFLIE
        self.period_s = period_s

    def solve(self, x0, u_prev, refs, now=None):
        self.calls += 1
        if self.calls > 1:
            self.started.set()
            self.release.wait(TIMEOUT)
        u = np.array(CRAZYFLIE.u_hover)
        return SimpleNamespace(u=u, plan=np.tile(u, (len(refs.x_d), 1)), status="ok", solve_ms=0.1, ok=True)


async def test_time_sync_and_other_sessions_served_while_a_solve_runs():
    pytest.importorskip("casadi")
    release, started = threading.Event(), threading.Event()
    made = []

    def factory(cfg, period_s):
        if not made:
            made.append(BlockingController(release, started))
            return made[0]
        from edge_service.mpc import Controller

        return Controller("rti", horizon=cfg.horizon)

    async with Running(factory=factory) as r:
        slow = await connect(r.port, uav_id="slow")
        slow.hello()
        await slow.expect("welcome")
        slow.state()
        loop = asyncio.get_running_loop()
        await asyncio.wait_for(loop.run_in_executor(None, started.wait, TIMEOUT), TIMEOUT)
        # the slow session's solve is blocked in its thread right now
        slow.send("time_sync", {"t1": 1.0})
        await slow.expect("time_sync")
        fast = await connect(r.port, uav_id="fast")
        fast.hello()
        await fast.expect("welcome")
        for i in range(100):
            fast.state(t_mission=0.02 * i)
            slow.state()
            try:
                await fast.expect("command", timeout=0.02)
                break
            except TimeoutError:
                pass
        else:
            pytest.fail("no command for the fast session while the slow one was solving")
        assert not release.is_set()
        assert r.server.stats["ticks_skipped_busy"] >= 1  # the slow session skipped, did not queue
        release.set()
        await slow.expect("command")
    assert made[0].calls >= 2


async def test_replaced_session_and_repeat_hello():
    pytest.importorskip("casadi")
    async with Running(EdgeConfig(port=0, horizon=10)) as r:
        a = await connect(r.port, uav_id="u", epoch=100)
        a.hello()
        await a.expect("welcome")
        a.hello()  # the UAV repeats hello until welcomed
        await a.expect("welcome")
        b = await connect(r.port, uav_id="u", epoch=200)
        b.hello()
        w = await b.expect("welcome")
        assert w.body["echo"] == 200
        s = r.server.stats
        assert s["sessions_opened"] == 1 and s["sessions_replaced"] == 1 and s["hello_repeat"] == 1


async def test_idle_session_expires():
    pytest.importorskip("casadi")
    async with Running(EdgeConfig(port=0, horizon=10, idle_timeout_s=0.3)) as r:
        c = await connect(r.port)
        c.hello()
        await c.expect("welcome")
        await asyncio.wait_for(_until(lambda: r.server.stats["sessions_expired"] == 1), TIMEOUT)
        assert len(r.server.table) == 0


async def test_state_without_session_and_bad_mission_are_counted():
    async with Running(factory=lambda cfg, p: None) as r:
        c = await connect(r.port)
        c.state()
        c.send("hello", {"mission": {"kind": "warp"}})
        c.send("time_sync", {"t1": 5.0})
        await c.expect("time_sync")
    s = r.server.stats
    assert s["states_no_session"] == 1 and s["hello_bad_mission"] == 1 and s["sessions_opened"] == 0


async def test_socket_garbage_counted_and_service_alive():
    async with Running(factory=lambda cfg, p: None) as r:
        c = await connect(r.port)
        for data in (b"", b"UE", b"UE\x01" + b"\x00" * 40, b"\xff" * 9000, bytes(100)):
            c.transport.sendto(data)
        wrong_key = Sealer(b"x" * 32, "evil")
        c.transport.sendto(wrong_key.seal("hello", {"mission": {"kind": "hover"}}, 0.0))
        c.send("time_sync", {"t1": 1.0})
        await c.expect("time_sync")
    s = r.server.stats
    # b"" may not even be sent by asyncio; b"UE", bytes(100): malformed; zero tag, wrong key: auth
    assert s["rejected_malformed"] >= 2 and s["rejected_auth"] == 2 and s["rejected_oversized"] == 1
    assert s["accepted"] == 1 and s["time_sync_replies"] == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8))
def test_fuzzed_datagrams_are_counted_never_crash(datagrams):
    srv = EdgeServer(KEY, EdgeConfig(), controller_factory=lambda c, p: None)
    good = Sealer(KEY, "u", epoch=1)
    replayed = good.seal("bye", {}, 0.0)
    for d in datagrams + [replayed, replayed]:
        srv.datagram_received(d, ("127.0.0.1", 9))
    s = srv.stats
    rejected = sum(s[f"rejected_{r}"] for r in REJECT_REASONS)
    assert s["datagrams_rx"] == len(datagrams) + 2
    assert s["accepted"] + rejected == s["datagrams_rx"]
    assert s["rejected_replay"] >= 1
    assert set(BASE_COUNTERS) <= set(s.counters)
    srv._pool.shutdown()


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 10_000), st.integers(0, 7))
def test_tampered_datagrams_rejected_and_counted(pos, bit):
    srv = EdgeServer(KEY, EdgeConfig(), controller_factory=lambda c, p: None)
    data = bytearray(Sealer(KEY, "u", epoch=1).seal("state", {"x": [0.0] * 8, "t_capture": 1.0, "t_mission": 0.0}, 0.0))
    data[pos % len(data)] ^= 1 << bit
    srv.datagram_received(bytes(data), ("127.0.0.1", 9))
    assert srv.stats["accepted"] == 0
    assert srv.stats["rejected_auth"] + srv.stats["rejected_malformed"] + srv.stats["rejected_version"] == 1
    srv._pool.shutdown()


async def test_shutdown_says_bye_to_every_session():
    pytest.importorskip("casadi")
    r = Running(EdgeConfig(port=0, horizon=10))
    async with r:
        c = await connect(r.port)
        c.hello()
        await c.expect("welcome")
    bye = await c.expect("bye")
    assert bye.uav_id == "uav-1" and r.server.stats["bye_tx"] == 1


async def test_time_sync_keeps_a_session_alive():
    pytest.importorskip("casadi")
    async with Running(EdgeConfig(port=0, horizon=10, idle_timeout_s=0.5)) as r:
        c = await connect(r.port)
        c.hello()
        await c.expect("welcome")
        for i in range(10):  # 1 s of time-sync only, every 0.1 s
            c.send("time_sync", {"t1": float(i)})
            await c.expect("time_sync")
            await asyncio.sleep(0.1)  # the request period, not a wait for an event
        assert r.server.stats["sessions_expired"] == 0
