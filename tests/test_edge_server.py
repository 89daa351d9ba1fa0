"""The edge's asyncio shell over real UDP on 127.0.0.1 (in-process): what only the shell does. It moves
datagrams, fires the core's timer, runs solves in worker threads while it keeps answering, and says bye on
shutdown. The protocol itself is tested without sockets in test_edge_core.py."""

import asyncio
import contextlib
import threading
import time

import numpy as np
import pytest

from edge_service.control import Solution
from edge_service.server import EdgeConfig, EdgeServer
from uavedge.configs import ConfigError
from uavedge.missions import by_name
from uavedge.params import CRAZYFLIE, P_HOME
from uavedge.wire import EDGE_TO_UAV, VERSION, Opener, Rejected, Sealer, pack_state

KEY = bytes(range(32, 64))
TIMEOUT = 20.0


class Probe(asyncio.DatagramProtocol):
    """A socket that sends the datagrams a test spells out and queues what it can open (no protocol logic)."""

    def __init__(self, uav_id="uav-1"):
        self.sealer = Sealer(KEY, uav_id)
        self.opener = Opener(KEY, EDGE_TO_UAV)
        self.inbox: asyncio.Queue = asyncio.Queue()
        self.transport = None

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        with contextlib.suppress(Rejected):
            self.inbox.put_nowait(self.opener.open(data))

    def send(self, mtype, body):
        self.transport.sendto(self.sealer.seal(mtype, body, time.time()))

    async def expect(self, mtype, timeout=TIMEOUT):
        async def _get():
            while (m := await self.inbox.get()).type != mtype:
                pass
            return m

        return await asyncio.wait_for(_get(), timeout)


def hello():
    return {"mission": by_name("hover").spec()}


def state():
    return {"x": pack_state([*P_HOME, 0, 0, 0, 0, 0]), "t_capture": time.time(), "t_mission": 0.0, "offset": 0.0}


async def probe(port, uav_id="uav-1", host="127.0.0.1"):
    """A UAV's socket, from ``host`` (a loopback address of its own, as each UAV has its own address)."""
    _, p = await asyncio.get_running_loop().create_datagram_endpoint(
        lambda: Probe(uav_id), local_addr=(host, 0), remote_addr=("127.0.0.1", port)
    )
    return p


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


async def until(pred, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.01)


class Hover:
    """A controller that answers a level hover; with ``gate``, every solve after the cold start blocks (in its
    worker thread) until the gate opens."""

    def __init__(self, gate: threading.Event | None = None, started: threading.Event | None = None):
        self.params, self.horizon, self.gate, self.started, self.calls = CRAZYFLIE, 10, gate, started, 0

    def solve(self, x0, u_prev, refs):
        self.calls += 1
        if self.gate is not None and self.calls > 1:
            self.started.set()
            self.gate.wait(TIMEOUT)
        u = np.array(CRAZYFLIE.u_hover)
        return Solution(u, np.tile(u, (self.horizon, 1)), ok=True)


async def test_time_sync_and_other_sessions_served_while_a_solve_blocks_its_thread():
    gate, started = threading.Event(), threading.Event()
    made = []

    def factory(period_s, zones):
        made.append(Hover(gate, started) if not made else Hover())
        return made[-1]

    async with Running(factory=factory) as r:
        slow = await probe(r.port, "slow")
        slow.send("hello", hello())
        await slow.expect("welcome")
        slow.send("state", state())
        loop = asyncio.get_running_loop()
        assert await asyncio.wait_for(loop.run_in_executor(None, started.wait, TIMEOUT), TIMEOUT)
        # the slow session's solve is blocked in its worker thread right now
        slow.send("time_sync", {"t1": 1.0})
        reply = await slow.expect("time_sync")
        assert reply.body["t1"] == 1.0
        fast = await probe(r.port, "fast")
        fast.send("hello", hello())
        await fast.expect("welcome")
        fast.send("state", state())
        cmd = await fast.expect("command")
        assert cmd.body["status"] == "ok" and not gate.is_set()
        await until(lambda: r.server.stats["ticks_skipped_busy"] >= 1)  # the slow session skips, never queues
        gate.set()
        assert (await slow.expect("command")).body["cmd_seq"] == 1


class ShortHover(Hover):
    """A hover controller that says its solves are short (as the compiled RTI step does): the shell runs them on
    its event loop; it records on which thread each ran, and fails its solves once ``fail`` is set."""

    short_solves = True

    def __init__(self):
        super().__init__()
        self.threads, self.fail = [], False

    def solve(self, x0, u_prev, refs):
        self.threads.append(threading.current_thread() is threading.main_thread())
        if self.fail and self.calls:
            raise RuntimeError("a solver crash")
        return super().solve(x0, u_prev, refs)


@pytest.mark.parametrize("solves", ["auto", "loop", "pool"])
async def test_short_solves_run_on_the_event_loop_and_time_sync_is_answered_between_them(solves):
    """--solves auto runs a short-solving controller's steady solves on the event loop (its cold start in the pool),
    as --solves loop does; --solves pool keeps them in the solver threads. Either way: commands, time-sync replies
    among them, and a solve that raises on the loop is counted (solver_errors), never a stopped service."""
    made = []

    def factory(period_s, zones):
        made.append(ShortHover())
        return made[-1]

    async with Running(EdgeConfig(port=0, idle_timeout_s=30.0, solves=solves), factory=factory) as r:
        c = await probe(r.port)
        c.send("hello", hello())
        await c.expect("welcome")
        for i in range(5):
            c.send("state", state())
            c.send("time_sync", {"t1": float(i)})
            got = {}
            while len(got) < 2:  # in either order
                m = await asyncio.wait_for(c.inbox.get(), TIMEOUT)
                got.setdefault(m.type, m)
            assert got["command"].body["status"] == "ok" and got["time_sync"].body["t1"] == float(i)
        made[0].fail = True
        c.send("state", state())
        await until(lambda: r.server.stats["solver_errors"] >= 1)  # no command from a solve that raised
        made[0].fail = False
        c.send("state", state())
        assert (await c.expect("command")).body["status"] == "ok"  # the session and the service go on
        stats = dict(r.server.stats.counters)
    on_loop = made[0].threads[1:]  # the first call is the cold start, always in the pool
    assert made[0].threads[0] is False and len(on_loop) >= 6
    assert all(on_loop) if solves != "pool" else not any(on_loop)
    assert stats["solves_on_loop"] == (len(on_loop) if solves != "pool" else 0)
    assert stats["solver_errors"] >= 1 and r.server.stats_extra()["solves"] == solves


def test_the_compiled_rti_step_says_its_solves_are_short_and_the_sx_path_does_not():
    pytest.importorskip("casadi")
    from edge_service import codegen
    from edge_service.builds import controller_factory

    rti = controller_factory("rti", 10)(0.05, 0)
    assert rti.short_solves is (rti.backend == "compiled")  # the fallback without a compiler runs in the pool
    if codegen.find_compiler() is not None:
        assert rti.backend == "compiled" and rti.short_solves
    assert controller_factory("rti-sx", 10)(0.05, 0).short_solves is False
    assert controller_factory("ipopt", 10)(0.05, 0).short_solves is False


def test_solves_is_checked_by_name():
    with pytest.raises(ConfigError, match="solves"):
        EdgeConfig(solves="threads")


async def test_the_timer_expires_an_idle_session():
    async with Running(EdgeConfig(port=0, horizon=10, idle_timeout_s=0.3), factory=lambda p, z: Hover()) as r:
        c = await probe(r.port)
        c.send("hello", hello())
        await c.expect("welcome")
        await until(lambda: r.server.stats["sessions_expired"] == 1)
        assert len(r.server.core.table) == 0


async def test_socket_garbage_counted_and_service_alive():
    async with Running(factory=lambda p, z: Hover()) as r:
        c = await probe(r.port)
        v = bytes([VERSION])
        for data in (b"UE", b"UE" + v + b"\x01u" + bytes(40), b"\xff" * 9000, bytes(100), b"UE\x02" + bytes(40)):
            c.transport.sendto(data)
        c.transport.sendto(Sealer(b"x" * 32, "evil").seal("hello", hello(), 0.0))
        c.send("time_sync", {"t1": 1.0})
        await c.expect("time_sync")
    s = r.server.stats
    assert s["rejected_malformed"] >= 2 and s["rejected_auth"] == 2 and s["rejected_oversized"] == 1
    assert s["accepted"] == 1 and s["time_sync_replies"] == 1 and s["rejected_version"] == 1  # an old build's


async def test_shutdown_says_bye_to_every_session():
    r = Running(EdgeConfig(port=0, horizon=10), factory=lambda p, z: Hover())
    async with r:
        c = await probe(r.port)
        c.send("hello", hello())
        await c.expect("welcome")
    bye = await c.expect("bye")
    assert bye.uav_id == "uav-1" and r.server.stats["bye_tx"] == 1


async def test_real_nmpc_sessions_get_commands():
    pytest.importorskip("casadi")
    async with Running(EdgeConfig(port=0, horizon=20)) as r:
        c = await probe(r.port)
        c.send("hello", hello())
        await c.expect("welcome")
        c.send("state", state())
        cmd = await c.expect("command")
        assert cmd.body["status"] in ("ok", "overrun") and len(cmd.body["plan"]) == 20
        assert CRAZYFLIE.t_min <= cmd.body["u"][0] <= CRAZYFLIE.t_max


async def test_sessions_share_one_nmpc_build_and_its_lock_keeps_concurrent_solves_safe():
    """Six real NMPC sessions on four solver threads: one build, no crash (concurrent calls of one HPIPM build
    crash without the lock), every session commanded; the replies leave from the port the UAVs sent to."""
    pytest.importorskip("casadi")
    from edge_service import builds as srv

    async with Running(EdgeConfig(port=0, horizon=20, threads=4, solves="pool")) as r:
        await r.server.warm_up()
        builds = dict(srv._BUILDS)
        probes = [await probe(r.port, f"uav-{i}", f"127.0.0.{10 + i}") for i in range(6)]
        for p in probes:
            p.send("hello", hello())
        for p in probes:
            await p.expect("welcome")
        for _ in range(3):
            for p in probes:
                p.send("state", state())
            for p in probes:
                cmd = await p.expect("command")
                assert cmd.body["status"] in ("ok", "overrun")
        sessions = list(r.server.core.table.sessions.values())
        assert len({id(s.controller.compiled) for s in sessions}) == 1  # one build for all six
        assert builds == srv._BUILDS  # a session's setup built nothing
        assert r.server.stats["solver_errors"] == 0 and r.server.stats["datagrams_tx"] >= 6 + 18


def test_the_stats_line_carries_the_admission_and_replay_figures():
    s = EdgeServer(KEY, EdgeConfig(port=0, max_sessions=7), controller_factory=lambda p, z: Hover())
    extra = s.stats_extra()
    assert extra["max_sessions"] == 7 and extra["replay_ids"] == 0 and extra["threads"] == 2
    for name in ("hello_rate_limited", "hello_rejected_cap", "hello_not_allowed", "sessions_preempted"):
        assert s.stats[name] == 0


async def test_healthcheck_probes_at_the_same_moment_never_collide():
    """Readiness and liveness probes may run in the same millisecond: each has its own uav_id, so neither is
    refused as a replay of the other (with one shared id the later-started one could look older)."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("healthcheck", Path(__file__).parents[1] / "docker/healthcheck.py")
    hc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hc)
    async with Running(factory=lambda p, z: Hover()) as r:
        loop = asyncio.get_running_loop()
        for _ in range(5):
            results = await asyncio.gather(
                *(loop.run_in_executor(None, hc.probe, ("127.0.0.1", r.port), KEY, 5.0) for _ in range(4))
            )
            assert all(results)
    assert r.server.stats["rejected_replay"] == 0 and r.server.stats["time_sync_replies"] == 20
