"""`edge serve --workers W`: W processes on one UDP port (SO_REUSEPORT) under a supervisor: one ready line, one
stats line summed over the workers, replies from the port the UAVs sent to, each UAV on one worker, a killed
worker restarted and its UAV back on the edge; per-UAV keys end to end; the new flags checked by name."""

import asyncio
import contextlib
import gc
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner
from waiting import until

from edge_service.server import EdgeConfig
from edge_service.supervisor import Liveness, Supervisor, aggregate, available_cpus, bind_group
from experiments.cli import app
from uavedge.keys import load_key, load_keyring, write_fleet_secret, write_key, write_uav_key
from uavedge.missions import by_name
from uavedge.params import P_HOME
from uavedge.wire import EDGE_TO_UAV, Opener, Rejected, Sealer, pack_state

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 60.0


def _env():
    return {k: v for k, v in os.environ.items() if k != "UAVEDGE_KEY"}


class Edge:
    """`uavedge edge serve` as a subprocess; every JSON line of its stderr kept by event."""

    def __init__(self, *args):
        self.args, self.lines = args, []

    async def __aenter__(self):
        self.proc = await asyncio.create_subprocess_exec(
            UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", *self.args, stderr=asyncio.subprocess.PIPE, env=_env()
        )
        self.reader = asyncio.ensure_future(self._read())
        await until(lambda: self.events("ready") or self.proc.returncode is not None, TIMEOUT, "the ready line")
        [self.ready] = self.events("ready")
        self.port = int(self.ready["bind"].rsplit(":", 1)[1])
        return self

    async def _read(self):
        while line := await self.proc.stderr.readline():
            with contextlib.suppress(ValueError):
                self.lines.append(json.loads(line))

    def events(self, name):
        return [e for e in self.lines if isinstance(e, dict) and e.get("event") == name]

    async def stop(self):
        if self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(self.proc.wait(), TIMEOUT)
        await asyncio.wait_for(self.reader, TIMEOUT)
        return rc

    async def __aexit__(self, *exc):
        if self.proc.returncode is None:
            await self.stop()


class Probe(asyncio.DatagramProtocol):
    def __init__(self, key, uav_id):
        self.sealer, self.opener, self.inbox = Sealer(key, uav_id), Opener(key, EDGE_TO_UAV), asyncio.Queue()

    def connection_made(self, transport):
        self.transport = transport

    def datagram_received(self, data, addr):
        with contextlib.suppress(Rejected):
            self.inbox.put_nowait((self.opener.open(data), addr))

    def send(self, mtype, body):
        self.transport.sendto(self.sealer.seal(mtype, body, time.time()))

    async def expect(self, mtype):
        async def get():
            while (m := await self.inbox.get())[0].type != mtype:
                pass
            return m

        return await asyncio.wait_for(get(), TIMEOUT)


async def _probe(key, uav_id, port, host="127.0.0.1"):
    """A UAV's socket, from ``host`` (a loopback address of its own, as each UAV has its own address)."""
    _, p = await asyncio.get_running_loop().create_datagram_endpoint(
        lambda: Probe(key, uav_id), local_addr=(host, 0), remote_addr=("127.0.0.1", port)
    )
    return p


def _children(pid):
    try:
        return sorted(int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split())
    except OSError:
        return []


async def test_two_workers_one_port_one_ready_and_one_stats_line(tmp_path):
    pytest.importorskip("casadi")
    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    async with Edge("--key-file", str(key_file), "--workers", "2", "--horizon", "20") as edge:
        assert edge.ready["workers"] == 2 and len(set(edge.ready["pids"])) == 2
        assert _children(edge.proc.pid) == sorted(edge.ready["pids"])
        probes = [await _probe(key, f"uav-{i:02d}", edge.port, f"127.0.0.{10 + i}") for i in range(24)]  # 24 UAVs
        for p in probes:
            p.send("hello", {"mission": by_name("hover").spec()})
        for p in probes:
            _, addr = await p.expect("welcome")
            assert addr == ("127.0.0.1", edge.port)  # the reply leaves from the port the UAV sent to
        for p in probes:
            p.send("state", {"x": pack_state([*P_HOME, 0, 0, 0, 0, 0]), "t_capture": time.time(), "t_mission": 0.0})
        for p in probes:
            cmd, addr = await p.expect("command")
            assert cmd.body["status"] in ("ok", "overrun") and addr == ("127.0.0.1", edge.port)
        assert await edge.stop() == 0
    [stats] = edge.events("stats")
    assert len(edge.events("ready")) == 1
    assert stats["service"] == "edge" and stats["workers"] == 2 and stats["worker_restarts"] == 0
    assert stats["sessions_opened"] == 24 and stats["hello_rx"] == 24 and stats["commands_tx"] >= 24
    assert stats["accepted"] == stats["datagrams_rx"] == 48 and stats["bye_tx"] == 24
    assert stats["max_sessions"] == 64 and stats["cpu_s"] > 0
    per = stats["per_worker"]
    assert sum(w["sessions"] for w in per) == 24 and all(w["sessions"] > 0 for w in per)  # each UAV on one


@pytest.mark.slow
async def test_a_killed_worker_is_restarted_and_its_uav_flies_on_the_edge_again(tmp_path):
    pytest.importorskip("casadi")
    from uav_agent.client import run_agent
    from uav_agent.config import AgentConfig
    from uavedge.missions import Hover

    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    async with Edge("--key-file", str(key_file), "--workers", "2") as edge:
        stop, cores = asyncio.Event(), []
        cfg = AgentConfig(mission=Hover(), duration=60.0, seed=1)
        agent = asyncio.ensure_future(
            run_agent(
                cfg, key, ("127.0.0.1", edge.port), bind=("127.0.0.1", 0), install_signals=False, stop=stop,
                on_core=cores.append,
            )
        )  # fmt: skip
        await until(lambda: cores and cores[0].stats["commands_applied"] >= 20, 30, "20 commands applied")
        old = edge.ready["pids"]
        for pid in old:  # whichever worker has the UAV dies
            os.kill(pid, signal.SIGKILL)
        await until(lambda: len(set(_children(edge.proc.pid)) - set(old)) == 2, 30, "two new workers")
        await until(lambda: cores[0].mode == "onboard" or cores[0].stats["edge_sessions"] >= 2, 10, "the loss")
        await until(lambda: cores[0].stats["edge_sessions"] == 2 and cores[0].mode == "edge", 30, "the return")
        applied = cores[0].stats["commands_applied"]
        await until(lambda: cores[0].stats["commands_applied"] >= applied + 20, 10, "commands again")
        stop.set()
        res = await asyncio.wait_for(agent, 10)
        assert await edge.stop() == 0
    [stats] = edge.events("stats")
    assert stats["worker_restarts"] == 2 and stats["workers_lost"] == 2
    assert res.core.stats["rejected_replay"] == 0 and res.core.stats["commands_out_of_order"] == 0
    assert stats["sessions_opened"] >= 1  # at least the new worker's (a killed one's last snapshot may be lost)


# Issue 20, finding 8: a worker whose event loop stops beating is killed and restarted. (On main at b8ae20a a
# SIGSTOPped worker kept its UAVs forever: the supervisor only restarted workers that exited.) A timing test:
# the 5 s back on the edge includes a fresh worker's start (CasADi, the NMPC), which a busy machine slows (6.4 s
# beside three other test workers on two cores), so it runs alone after the parallel part (scripts/test).
@pytest.mark.slow
@pytest.mark.timing
async def test_a_stopped_worker_is_killed_and_restarted_and_its_uav_returns_to_the_edge(tmp_path):
    pytest.importorskip("casadi")
    from edge_service.steering import worker_for
    from uav_agent.client import run_agent
    from uav_agent.config import AgentConfig
    from uavedge.missions import Hover

    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    async with Edge("--key-file", str(key_file), "--workers", "2") as edge:
        stop, cores = asyncio.Event(), []
        cfg = AgentConfig(uav_id="uav1", mission=Hover(), duration=60.0, seed=1)
        agent = asyncio.ensure_future(
            run_agent(
                cfg, key, ("127.0.0.1", edge.port), bind=("127.0.0.1", 0), install_signals=False, stop=stop,
                on_core=cores.append,
            )
        )  # fmt: skip
        await until(lambda: cores and cores[0].stats["commands_applied"] >= 40, 30, "40 commands applied")
        core = cores[0]
        hung = edge.ready["pids"][worker_for("uav1", 2)]  # the worker the UAV is steered to
        other = next(p for p in edge.ready["pids"] if p != hung)
        os.kill(hung, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            await until(lambda: hung not in _children(edge.proc.pid), 10, "the stopped worker killed")
            await until(lambda: len(_children(edge.proc.pid)) == 2, 10, "its replacement")
            t_restart = time.monotonic() - t_stop
            applied = core.stats["commands_applied"]
            await until(lambda: core.stats["edge_sessions"] == 2, 20, "the new worker's session")
            t_session = time.monotonic() - t_stop
            await until(
                lambda: core.stats["edge_sessions"] == 2 and core.mode == "edge"
                and core.stats["commands_applied"] >= applied + 5,
                20, "the UAV back on the edge",
            )  # fmt: skip
            t_back = time.monotonic() - t_stop
        finally:
            with contextlib.suppress(ProcessLookupError):
                os.kill(hung, signal.SIGCONT)
        print(
            f"worker killed and restarted {t_restart:.2f} s after its SIGSTOP; the new worker's session after "
            f"{t_session:.2f} s, the UAV in edge mode again (after its switch's return dwell) after {t_back:.2f} s"
        )
        assert other in _children(edge.proc.pid)  # the other worker untouched
        stop.set()
        res = await asyncio.wait_for(agent, 10)
        assert await edge.stop() == 0
    [stats] = edge.events("stats")
    assert t_restart <= 3.0 and t_back <= 5.0
    assert stats["workers_killed_silent"] == 1 and stats["worker_restarts"] == 1 and stats["workers_lost"] == 1
    assert res.core.stats["rejected_replay"] == 0


@pytest.mark.slow
async def test_a_long_solve_a_loaded_machine_and_a_stalled_supervisor_kill_no_worker(tmp_path):
    """The beats come from the workers' event loops, and silence is counted on the supervisor's clock: an ipopt
    build and cold start of 200 steps around keep-out zones (seconds, in a solver thread), two CPU hogs on the
    (2-core) machine and the supervisor itself stopped for 3 s must not look like a hung worker. (With silence
    counted as the plain time since the last beat, the stall alone had both workers killed.)"""
    pytest.importorskip("casadi")
    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    hogs: list[subprocess.Popen] = []
    args = ("--workers", "2", "--solver", "ipopt", "--horizon", "200", "--idle-timeout", "60")
    try:
        async with Edge("--key-file", str(key_file), *args) as edge:
            p = await _probe(key, "uav-zones", edge.port)
            # the hogs load the machine from the hello to the supervisor's checks after its stall (not for the
            # edge's start and stop: they would only slow the other tests beside this one)
            hogs += [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
            t_hello = time.monotonic()
            p.send("hello", {"mission": by_name("obstacles").spec()})
            await asyncio.sleep(0.5)  # let the setup start: the supervisor stops while it runs
            os.kill(edge.proc.pid, signal.SIGSTOP)
            try:
                await asyncio.sleep(3.0)  # what is tested is a stall of this length
            finally:
                os.kill(edge.proc.pid, signal.SIGCONT)
            await p.expect("welcome")
            setup_s = time.monotonic() - t_hello
            await asyncio.sleep(1.0)  # the supervisor's checks after it woke
            for h in hogs:
                h.kill()
            assert await edge.stop() == 0
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    [stats] = edge.events("stats")
    print(f"setup (build and cold start) {setup_s:.1f} s; killed {stats['workers_killed_silent']}")
    assert setup_s > 2.0  # longer than the liveness bound: a long job indeed
    assert stats["workers_killed_silent"] == 0 and stats["worker_restarts"] == 0 and stats["workers_lost"] == 0


@pytest.mark.slow
async def test_per_uav_keys_end_to_end(tmp_path):
    """A fleet secret at the edge, a derived key per UAV: `uav fly` flies with its own key; a datagram sealed
    with its key that claims another id is rejected as auth; the allow-list refuses another fleet member; the
    healthcheck derives a key for itself."""
    pytest.importorskip("casadi")
    fleet = write_fleet_secret(tmp_path / "fleet.key")
    uav1 = write_uav_key(fleet, "uav1", tmp_path / "uav1.key")
    uav2 = write_uav_key(fleet, "uav2", tmp_path / "uav2.key")
    (tmp_path / "allow.txt").write_text("# the fleet\nuav1\n\nhealthcheck-x  # not a probe's id\n")
    async with Edge("--key-file", str(fleet), "--workers", "2", "--allow", str(tmp_path / "allow.txt")) as edge:
        assert edge.ready["fleet_keys"] is True
        forged = await _probe(load_key(uav1), "uav2", edge.port)  # uav1's key, uav2's id
        forged.send("hello", {"mission": by_name("hover").spec()})
        outsider = await _probe(load_key(uav2), "uav2", edge.port)  # a fleet member not on the list
        outsider.send("hello", {"mission": by_name("hover").spec()})
        outsider.send("time_sync", {"t1": 1.0})
        assert (await outsider.expect("time_sync"))[0].body["t1"] == 1.0
        hc = await asyncio.create_subprocess_exec(
            sys.executable, str(ROOT / "docker" / "healthcheck.py"), f"127.0.0.1:{edge.port}", str(fleet),
            "--timeout", "5", stderr=asyncio.subprocess.PIPE,
        )  # fmt: skip
        _, hc_err = await asyncio.wait_for(hc.communicate(), TIMEOUT)
        assert hc.returncode == 0, hc_err
        fly = await asyncio.create_subprocess_exec(
            UAVEDGE, "uav", "fly", "--edge", f"127.0.0.1:{edge.port}", "--key-file", str(uav1), "--uav-id", "uav1",
            "--mission", "hover", "--duration", "3", stderr=asyncio.subprocess.PIPE, env=_env(),
        )  # fmt: skip
        _, err = await asyncio.wait_for(fly.communicate(), TIMEOUT)
        assert fly.returncode == 0, err.decode()[-2000:]
        assert await edge.stop() == 0
    uav_stats = [json.loads(line) for line in err.decode().splitlines() if line.startswith('{"event": "stats"')]
    assert uav_stats and uav_stats[-1]["welcomes_rx"] == 1 and uav_stats[-1]["commands_applied"] > 10
    [stats] = edge.events("stats")
    assert stats["rejected_auth"] == 1 and stats["hello_not_allowed"] == 1 and stats["sessions_opened"] == 1
    assert isinstance(load_keyring(fleet).key_for("uav1"), bytes)


def _serve(*args, tmp_path):
    key_file = write_key(tmp_path / "k.key", overwrite=True)
    return subprocess.run(
        [UAVEDGE, "edge", "serve", "--key-file", str(key_file), *args],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=TIMEOUT,
    )


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--workers", "-1"], "--workers"),
        (["--workers", "1000"], "--workers"),
        (["--threads", "65"], "--threads"),
        (["--solves", "threads"], "--solves"),
        (["--max-sessions", "0"], "--max-sessions"),
        (["--hello-rate", "0"], "--hello-rate"),
        (["--hello-burst", "0"], "--hello-burst"),
        (["--allow", "/nonexistent/allow.txt"], "--allow"),
        (["--worker-timeout", "0.1"], "--worker-timeout"),
        (["--hello-budget", "0"], "--hello-budget"),
        (["--max-sessions-per-address", "33"], "--max-sessions-per-address"),
        (["--max-sessions-per-address", "-1"], "--max-sessions-per-address"),
        (["--worker-timeout", "nan"], "--worker-timeout"),
    ],
)
def test_new_flags_are_checked_by_name(tmp_path, monkeypatch, args, flag):
    """In-process (typer's CliRunner, 0.03 s against 1 s of CPU for a process each): the refusal comes from the
    flags, before anything serves (serving is made to fail the test). The real entry point's refusals are the
    subprocess tests below and in test_edge_cli.py."""
    import edge_service.cli

    monkeypatch.setattr(edge_service.cli, "_serve", _must_not_serve)
    key_file = write_key(tmp_path / "k.key", overwrite=True)
    r = CliRunner().invoke(app, ["edge", "serve", "--key-file", str(key_file), *args])
    assert r.exit_code == 2 and flag in r.stderr, r.stderr


def _must_not_serve(*_args, **_kwargs):
    raise AssertionError("a refused flag reached serving")


def test_a_bad_allow_list_and_a_taken_port_are_refused_by_name(tmp_path):
    (tmp_path / "allow").write_text("uav1\nnot an id\n")
    r = _serve("--allow", str(tmp_path / "allow"), tmp_path=tmp_path)
    assert r.returncode == 2 and "--allow" in r.stderr and ":2" in r.stderr
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as held:
        held.bind(("127.0.0.1", 0))
        port = held.getsockname()[1]
        r = _serve("--bind", f"127.0.0.1:{port}", "--workers", "2", tmp_path=tmp_path)
    assert r.returncode == 2 and "--bind" in r.stderr


def _loop_errors() -> list[str]:
    """What the running loop's exception handler is given from now on (a future whose exception nobody read,
    among others), with the garbage collector run so that such a future is seen now, not at exit."""
    errors: list[str] = []
    asyncio.get_running_loop().set_exception_handler(lambda _loop, ctx: errors.append(str(ctx.get("message"))))
    return errors


async def test_a_worker_that_never_gets_ready_stops_the_edge_with_an_error(tmp_path):
    errors = _loop_errors()
    cfg = EdgeConfig(host="127.0.0.1", port=0)
    sup = Supervisor(cfg, 2, str(write_key(tmp_path / "k")), python="/bin/false")
    stats = await asyncio.wait_for(sup.run(), TIMEOUT)
    assert "before it was ready" in stats["error"] and stats["worker_restarts"] == 0
    gc.collect()
    await asyncio.sleep(0)
    assert errors == []  # the wait for every worker's readiness, cancelled, is read (it was logged as never read)


async def test_an_edge_stopped_before_its_workers_are_ready_stops_cleanly(tmp_path):
    errors = _loop_errors()
    cfg = EdgeConfig(host="127.0.0.1", port=0)
    sup = Supervisor(cfg, 2, str(write_key(tmp_path / "k")), python=sys.executable)
    asyncio.get_running_loop().call_later(0.05, sup.stop)  # SIGTERM's handler calls stop()
    stats = await asyncio.wait_for(sup.run(), TIMEOUT)
    assert stats.get("error") is None and stats["worker_restarts"] == 0
    gc.collect()
    await asyncio.sleep(0)
    assert errors == []


def test_liveness_counts_silence_on_the_supervisors_clock():
    live = Liveness(timeout_s=2.0, check_s=0.25)  # binary fractions: the sums below are exact
    assert live.check(0.0) == []
    live.watch(0)
    live.watch(1)
    t = 0.0
    for _ in range(8):  # 2.0 s: worker 0 beats, worker 1 is silent but not for more than its bound
        t += 0.25
        live.beat(0)
        assert live.check(t) == []
    t += 0.25
    assert live.check(t) == [1] and 1 not in live.silent  # reported once
    live.watch(1)  # its replacement, ready
    t += 10.0  # the supervisor was not scheduled for 10 s: at most two check periods count
    assert live.check(t) == [] and live.silent == {0: 1.0, 1: 0.5}
    live.beat(1)
    live.forget(0)
    live.beat(0)  # a beat of a slot not watched (not ready yet, or gone) is ignored
    assert live.silent == {1: 0.0}


def test_the_socket_group_shares_an_ephemeral_port_and_sums_add_up():
    socks = bind_group("127.0.0.1", 0, 3)
    try:
        ports = {s.getsockname()[1] for s in socks}
        assert len(ports) == 1 and ports.pop() > 0
    finally:
        for s in socks:
            s.close()
    parts = [
        {"event": "stats", "commands_tx": 10, "sessions": 2, "cpu_window_s": 0.03, "cpu_window_commands": 10,
         "solve_ms_p99": 2.0, "solve_ms_p50": 1.0, "solver": "rti", "horizon": 40, "cpu_s": 0.5},
        {"event": "stats", "commands_tx": 30, "sessions": 1, "cpu_window_s": 0.06, "cpu_window_commands": 30,
         "solve_ms_p99": 3.0, "solve_ms_p50": 2.0, "solver": "rti", "horizon": 40, "cpu_s": 0.25},
    ]  # fmt: skip
    a = aggregate(parts)
    assert a["commands_tx"] == 40 and a["sessions"] == 3 and a["horizon"] == 40 and a["solver"] == "rti"
    assert a["cpu_ms_per_command"] == pytest.approx(2.25) and a["solve_ms_p99"] == 3.0 and a["cpu_s"] == 0.75
    assert a["solve_ms_p50"] == pytest.approx(1.75)
    assert 1 <= available_cpus() <= (os.cpu_count() or 1)
