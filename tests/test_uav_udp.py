"""The agent's UDP shell over real loopback sockets, against the real edge service: in this process (its
asyncio shell and core, with the real NMPC) and, in the slow test, as a separate `uavedge edge serve` process.
Nothing here sleeps to shape a scenario: each step waits for the condition it needs, with a timeout."""

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("casadi")

from waiting import json_event, until

from edge_service.server import EdgeConfig, EdgeServer
from uav_agent.client import run_agent
from uav_agent.config import AgentConfig
from uav_agent.telemetry import COLUMNS, read_csv
from uavedge import modem_feed
from uavedge.keys import write_key
from uavedge.missions import Hover

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
KEY = b"u" * 32


class Edge:
    """The real edge service (shell + core + NMPC) in this process, on 127.0.0.1."""

    def __init__(self, key=KEY, port=0):
        self.server = EdgeServer(key, EdgeConfig(port=port))
        self.stop_event = asyncio.Event()
        self.task = None

    async def start(self):
        self.port = (await self.server.start())[1]
        await self.server.warm_up()  # as `edge serve` does before its ready line: the NMPC is built (compiled) first
        self.task = asyncio.create_task(self.server.run(self.stop_event))
        return self

    @property
    def stats(self):
        return self.server.stats

    async def stop(self):
        self.stop_event.set()
        await asyncio.wait_for(self.task, 10)


async def test_agent_flies_against_the_edge(tmp_path):
    edge = await Edge().start()
    log = tmp_path / "t.csv"
    cfg = AgentConfig(mission=Hover(), duration=2.0, seed=1)
    with open(log, "w", newline="") as fh:
        res = await asyncio.wait_for(
            run_agent(cfg, KEY, ("127.0.0.1", edge.port), bind=("127.0.0.1", 0), log_stream=fh, install_signals=False),
            30,
        )
    await until(lambda: edge.stats["bye_rx"] == 1, 5, "the agent's bye")
    await edge.stop()
    st = res.core.stats
    assert st["welcomes_rx"] == 1 and st["commands_applied"] > 10 and st["time_sync_rx"] > 2
    assert st["switches_to_onboard"] == 0 and res.core.mode == "edge"
    rows = read_csv(log)
    assert list(rows[0].keys())[: len(COLUMNS)] == list(COLUMNS)
    assert len(rows) >= 50 and rows[-1]["mode"] == "edge"
    assert res.max_error_m is None or res.max_error_m < 0.05
    assert edge.stats["sessions_closed"] == 1  # the bye closed the session


async def test_agent_survives_edge_restart():
    edge = await Edge().start()
    port = edge.port
    cfg = AgentConfig(mission=Hover(), duration=30.0, seed=1)
    stop = asyncio.Event()
    cores = []
    agent = asyncio.create_task(
        run_agent(
            cfg, KEY, ("127.0.0.1", port), bind=("127.0.0.1", 0), install_signals=False, stop=stop, on_core=cores.append
        )
    )
    await until(lambda: cores and cores[0].stats["commands_applied"] >= 20, 15, "20 commands applied")
    await edge.stop()  # the edge goes away ...
    await until(lambda: cores[0].mode == "onboard", 5, "the switch to onboard")
    edge2 = await Edge(port=port).start()  # ... and comes back as a new process (new epoch)
    await until(lambda: cores[0].stats["edge_sessions"] == 2 and cores[0].mode == "edge", 15, "the return to the edge")
    stop.set()
    res = await asyncio.wait_for(agent, 10)
    await edge2.stop()
    st = res.core.stats
    assert st["switches_to_onboard"] >= 1 and st["switches_to_edge"] >= 1
    assert st["edge_sessions"] == 2 and st["hellos_tx"] >= 2
    assert res.core.mode == "edge"
    assert st["commands_out_of_order"] == 0 and st["rejected_replay"] == 0


def _key_file(tmp_path):
    p = tmp_path / "key"
    write_key(p)
    return p


async def test_cli_fly_sinr_feed_and_sigterm(tmp_path):
    kf = _key_file(tmp_path)
    from uavedge.keys import load_key

    edge = await Edge(key=load_key(kf)).start()
    log = tmp_path / "fly.csv"
    proc = await asyncio.create_subprocess_exec(
        UAVEDGE,
        "uav",
        "fly",
        "--edge",
        f"127.0.0.1:{edge.port}",
        "--key-file",
        str(kf),
        "--bind",
        "127.0.0.1:0",
        "--kpi-port",
        "0",
        "--mission",
        "hover",
        "--policy",
        "plan",
        "--duration",
        "30",
        "--log",
        str(log),
        "--clock-offset",
        "-3600",
        stderr=subprocess.PIPE,
    )
    try:
        ready = await json_event(proc.stderr, "ready")
        kpi_port = int(ready["kpi"].rsplit(":", 1)[1])
        loop = asyncio.get_running_loop()
        tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", kpi_port))
        tr.sendto(b"\xff not json")
        for v in (None, "x"):
            tr.sendto(json.dumps({"sinr_db": v}).encode())
        sinr = [15.0]

        async def feeder():
            while True:
                tr.sendto(modem_feed.encode(sinr[0], 0.0))
                await asyncio.sleep(0.25)

        feed = asyncio.create_task(feeder())
        await until(lambda: edge.stats["commands_tx"] >= 20, 20, "the agent to fly on the edge")
        sinr[0] = 2.0  # the SINR dips below s_th = 6 dB
        await until(lambda: log.is_file() and ",sinr," in log.read_text(), 10, "a row whose reason is sinr")
        feed.cancel()
        tr.close()
        proc.send_signal(signal.SIGTERM)
        stats = await json_event(proc.stderr, "stats")
        assert await asyncio.wait_for(proc.wait(), 10) == 0
    finally:
        if proc.returncode is None:
            proc.kill()
        await edge.stop()
    assert stats["service"] == "uav" and stats["signal"] is True
    assert stats["sinr_rx"] >= 6 and stats["sinr_malformed"] == 1 and stats["sinr_empty"] == 2
    assert stats["switches_to_onboard"] >= 1  # SINR 2 dB < s_th
    for c in ("commands_rx", "commands_applied", "commands_stale", "switches_to_edge"):
        assert c in stats
    rows = read_csv(log)
    assert rows and "sinr" in {r["reason"] for r in rows}
    # unix_t is true unix time although the agent's clock is an hour behind
    assert abs(float(rows[-1]["unix_t"]) - time.time()) < 60


class _ShortHover:
    """A stub controller with a 1 s horizon (20 x 50 ms): a level hover."""

    def __init__(self, horizon=20):
        from uavedge.params import CRAZYFLIE

        self.params, self.horizon = CRAZYFLIE, horizon

    def solve(self, x0, u_prev, refs):
        import numpy as np

        from edge_service.control import Solution

        u = np.array(self.params.u_hover)
        return Solution(u, np.tile(u, (self.horizon, 1)), ok=True)


async def test_cli_fly_refuses_a_plan_margin_the_edges_horizon_cannot_cover(tmp_path):
    """`uav fly --plan-margin 0.9` (+ the plan policy's 1 s return reserve) against an edge with a 1 s horizon: the
    agent stops when the welcome arrives, before mission t = 0, exit code 1, the message naming both values."""
    from uavedge.keys import load_key

    kf = _key_file(tmp_path)
    server = EdgeServer(load_key(kf), EdgeConfig(port=0, horizon=20), controller_factory=lambda dt, z: _ShortHover())
    port = (await server.start())[1]
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    log = tmp_path / "fly.csv"
    try:
        proc = await asyncio.create_subprocess_exec(
            UAVEDGE, "uav", "fly", "--edge", f"127.0.0.1:{port}", "--key-file", str(kf), "--mission", "hover",
            "--policy", "plan", "--plan-margin", "0.9", "--duration", "10", "--start-at", f"{time.time() + 30:.3f}",
            "--log", str(log),
            stderr=subprocess.PIPE,
        )  # fmt: skip
        _, err = await asyncio.wait_for(proc.communicate(), 30)
    finally:
        stop.set()
        await asyncio.wait_for(task, 10)
    text = err.decode()
    assert proc.returncode == 1, text
    assert "error: refused to fly: edge 127.0.0.1:" in text
    assert "plan_margin 0.9 s + return_reserve 1 s = 1.9 s is not less than the edge's horizon 1 s" in text
    stats = json.loads(next(line for line in text.splitlines() if '"event": "stats"' in line))
    assert stats["sessions_refused"] == 1 and stats["ticks_edge"] == 0 and "horizon 1 s" in stats["refused"]
    assert read_csv(log) == []  # nothing flown: mission t = 0 was 30 s away
    assert server.stats["bye_rx"] == 1  # it said bye: the edge's session ends with it


def test_cli_rejects_bad_flags(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from experiments.cli import app

    kf = _key_file(tmp_path)
    runner = CliRunner()
    for args, flag in (
        (["--edge", "nope"], "--edge"),
        (["--edge", "1.2.3.4:1", "--policy", "x"], "--policy"),
        (["--edge", "1.2.3.4:1", "--fallback", "x"], "--fallback"),
        (["--edge", "1.2.3.4:1", "--duration", "-1"], "--duration"),
        (["--edge", "1.2.3.4:1", "--mission", "loop"], "--mission"),
        (["--edge", "1.2.3.4:1", "--sensor-rate", "0"], "--sensor-rate"),
        (["--edge", "1.2.3.4:1", "--latency", "rtt"], "--latency"),
        (["--edge", "1.2.3.4:1", "--kpi-port", "70000"], "--kpi-port"),
        (["--edge", "1.2.3.4:1", "--wind", "1,2"], "--wind"),
        (["--edge", "1.2.3.4:1", "--edge", "1.2.3.4:1"], "--edge"),
        (["--edge", "1.2.3.4:1", "--edge", "bad"], "--edge"),
        (["--edge", "1.2.3.4:1", "--rebind-after", "-1"], "--rebind-after"),
        ([a for i in range(9) for a in ("--edge", f"1.2.3.4:{i + 1}")], "--edge"),
    ):
        r = runner.invoke(app, ["uav", "fly", *args, "--key-file", str(kf)])
        assert r.exit_code == 2 and flag in r.output, (args, r.output)
    monkeypatch.delenv("UAVEDGE_KEY", raising=False)
    r = runner.invoke(app, ["uav", "fly", "--edge", "127.0.0.1:9"])
    assert r.exit_code == 2 and "uavedge keygen" in r.output


def _edge_can_serve() -> bool:
    r = subprocess.run([UAVEDGE, "edge", "serve", "--help"], capture_output=True, text=True, timeout=60)
    return r.returncode == 0


@pytest.mark.slow
async def test_closed_loop_against_real_edge(tmp_path):
    if not _edge_can_serve():
        pytest.skip("edge_service cannot serve yet (`uavedge edge serve` missing)")
    kf = _key_file(tmp_path)
    edge = await asyncio.create_subprocess_exec(
        UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(kf), stderr=subprocess.PIPE
    )
    try:
        ready = await json_event(edge.stderr, "ready", timeout=60)
        log = tmp_path / "cl.csv"
        agent = await asyncio.create_subprocess_exec(
            UAVEDGE,
            "uav",
            "fly",
            "--edge",
            ready["bind"],
            "--key-file",
            str(kf),
            "--mission",
            "circle",
            "--duration",
            "12",
            "--log",
            str(log),
            "--clock-offset",
            "250",
            "--seed",
            "3",
            stderr=subprocess.PIPE,
        )
        stats = await json_event(agent.stderr, "stats", timeout=90)
        assert await asyncio.wait_for(agent.wait(), 10) == 0
    finally:
        for p in (locals().get("agent"), edge):
            if p is not None and p.returncode is None:
                p.send_signal(signal.SIGTERM)
                try:
                    await asyncio.wait_for(p.wait(), 10)
                except TimeoutError:
                    p.kill()
    assert stats["welcomes_rx"] >= 1 and stats["commands_applied"] > 100
    rows = read_csv(log)
    edge_rows = [r for r in rows if r["mode"] == "edge"]
    assert len(edge_rows) > 0.8 * len(rows)
    late = [float(r["error_m"]) for r in rows if float(r["t"]) > 7.0]
    assert max(late) < 0.3
    assert stats["rmse_m"] is not None and stats["rmse_m"] < 0.15
