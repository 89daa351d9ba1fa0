"""Redundant edges (uav fly --edge A --edge B): the core keeps a session, epoch, anti-replay window, KPIs and
clock offset per edge, applies the freshest valid command of any edge, and goes onboard only when no edge is
good; the lab flies it with the real NMPC and kills edges; the UDP shell rebinds a silent edge's socket."""

import asyncio
import contextlib
import json
import math

import numpy as np
import pytest
from waiting import json_event

from uav_agent.agent import AgentCore
from uav_agent.config import AgentConfig
from uav_agent.switch import PolicySpec
from uavedge import wire

KEY = b"k" * 32


class FakeEdge:
    """One hand-driven edge incarnation: seals welcome, command and time-sync replies for the agent."""

    def __init__(self, core, epoch):
        self.core = core
        self.s = wire.Sealer(KEY, "edge", epoch)
        self.seq = 0

    def welcome(self, now, horizon_s=None):
        body = {"echo": self.core.sealer.epoch, "rate_hz": 20.0}
        if horizon_s is not None:
            body["horizon_s"] = horizon_s
        return self.s.seal(wire.WELCOME, body, now, uav_id="uav1")

    def command(self, now, t_capture, u=(9.81, 0.0, 0.0), state_seq=1, **extra):
        self.seq += 1
        body = {
            "u": list(u),
            "cmd_seq": self.seq,
            "t_gen": now,
            "state_seq": state_seq,
            "t_capture": t_capture,
            "echo": self.core.sealer.epoch,
            "solve_ms": 2.0,
            "status": "ok",
            **extra,
        }
        return self.s.seal(wire.COMMAND, body, now, uav_id="uav1")

    def sync_reply(self, t1, now, edge_clock):
        return self.s.seal(wire.TIME_SYNC, {"t1": t1, "t2": edge_clock, "t3": edge_clock}, now, uav_id="uav1")


def make(edges=2, **kw):
    cfg = AgentConfig(pos_noise=0.0, vel_noise=0.0, att_noise=0.0, physics_hz=200, edges=edges, **kw)
    return AgentCore(cfg, KEY, now=0.0)


def test_each_state_goes_to_every_edge_with_its_own_offset():
    core = make()
    a, b = FakeEdge(core, 10), FakeEdge(core, 20)
    out, _ = core.step(0.02)
    assert sorted({i for i, _ in out}) == [0, 1]  # hello, state and time sync to both
    # edge 0's clock is 100 s ahead, edge 1's 50 s behind: each offset is measured on its own link
    core.on_datagram(a.sync_reply(0.02, 0.03, 100.025), 0.03, edge=0)
    core.on_datagram(b.sync_reply(0.02, 0.03, -49.975), 0.03, edge=1)
    assert core.peers[0].offset == pytest.approx(100.0) and core.peers[1].offset == pytest.approx(-50.0)
    out, _ = core.step(0.04)
    states = {i: wire.Opener(KEY, wire.UAV_TO_EDGE).open(d) for i, d in out if d[3:]}
    offsets = {i: m.body.get("offset") for i, m in states.items() if m.type == wire.STATE}
    assert offsets[0] == pytest.approx(100.0) and offsets[1] == pytest.approx(-50.0)


def test_freshest_command_of_any_edge_is_applied_and_rows_name_the_edge():
    core = make(policy="resilient")
    a, b = FakeEdge(core, 10), FakeEdge(core, 20)
    for e, i in ((a, 0), (b, 1)):
        core.on_datagram(e.welcome(0.01), 0.01, edge=i)
    assert [lk.epoch for lk in core.peers] == [10, 20]  # one session per edge, each with its own epoch
    # both edges send cmd_seq 1 (their own counters): neither is a duplicate of the other
    core.on_datagram(a.command(0.03, t_capture=0.02), 0.03, edge=0)
    core.on_datagram(b.command(0.035, t_capture=0.025), 0.035, edge=1)
    assert core.stats["commands_duplicate"] == 0 and core.cmd.edge == 1
    # edge 0's next command answers an older state than edge 1's: not applied
    core.on_datagram(a.command(0.04, t_capture=0.022), 0.04, edge=0)
    assert core.cmd.edge == 1 and core.stats["commands_not_freshest"] == 1
    _, row = core.step(0.04)
    assert row["mode"] == "edge" and row["edge"] == 1 and row["u_source"] == "mpc"
    # edge 0 answers a newer state: it drives
    core.on_datagram(a.command(0.06, t_capture=0.05), 0.06, edge=0)
    _, row = core.step(0.06)
    assert row["edge"] == 0 and core.peers[0].counters["ticks_driven"] == 1
    assert core.peers[1].counters["ticks_driven"] == 1
    s = core.summary()["edges"]
    assert [e["commands_adopted"] for e in s] == [2, 1]


def test_a_datagram_for_an_unknown_edge_is_counted_not_raised():
    core = make()
    a = FakeEdge(core, 10)
    core.on_datagram(a.welcome(0.01), 0.01, edge=5)
    assert core.stats["rejected_unknown_edge"] == 1 and not core.session_open


def test_one_silent_edge_is_no_reason_to_go_onboard():
    core = make(policy="resilient")
    a, b = FakeEdge(core, 10), FakeEdge(core, 20)
    core.on_datagram(a.welcome(0.0), 0.0, edge=0)
    core.on_datagram(b.welcome(0.0), 0.0, edge=1)
    modes = []
    t = 0.0
    while t < 3.0:
        t = round(t + 0.02, 6)
        if abs(t / 0.1 - round(t / 0.1)) < 1e-6:  # 10 Hz commands
            core.on_datagram(b.command(t, t_capture=t - 0.01), t, edge=1)
            if t < 1.0:  # edge 0 dies at 1 s
                core.on_datagram(a.command(t, t_capture=t - 0.01), t, edge=0)
        _, row = core.step(t)
        if row is not None and t > 0.2:
            modes.append((row["mode"], row["edge"]))
    assert {m for m, _ in modes} == {"edge"}
    assert {e for _, e in modes[-50:] if e is not None} == {1}  # (None: the PID filled a gap between commands)
    assert core.silent_for(0, 3.0) == pytest.approx(2.1, abs=0.03) and core.silent_for(1, 3.0) < 0.11


def test_each_edges_welcome_is_checked_against_the_plan_margin_before_the_flight():
    core = make(policy=PolicySpec("plan"))  # plan_margin 0.5 s + return_reserve 1 s
    a, b = FakeEdge(core, 10), FakeEdge(core, 20)
    core.on_datagram(a.welcome(0.01, horizon_s=2.0), 0.01, edge=0)
    assert core.refused is None and core.peers[0].session_open
    core.on_datagram(b.welcome(0.01, horizon_s=1.0), 0.01, edge=1)  # the second edge serves a 1 s horizon
    assert core.refused is not None and core.refused.startswith("edge 1: plan_margin 0.5 s + return_reserve 1 s")
    assert "the edge's horizon 1 s" in core.refused and core.done(0.02)
    assert core.stats["sessions_refused"] == 1 and core.peers[1].counters["sessions_refused"] == 1
    assert not core.peers[1].session_open
    old = FakeEdge(make(policy=PolicySpec("plan")), 5)  # an edge that does not say its horizon is not checked
    core2 = old.core
    core2.on_datagram(old.welcome(0.01), 0.01, edge=0)
    assert core2.refused is None and core2.peers[0].session_open


def test_an_edge_restarted_mid_flight_with_a_short_horizon_is_refused_alone():
    core = make(policy=PolicySpec("plan"))
    a, b = FakeEdge(core, 10), FakeEdge(core, 20)
    core.on_datagram(a.welcome(0.0, horizon_s=2.0), 0.0, edge=0)
    core.on_datagram(b.welcome(0.0, horizon_s=2.0), 0.0, edge=1)
    opener = wire.Opener(KEY, wire.UAV_TO_EDGE)
    hover = [list(core.cfg.vehicle.u_hover)] * 40
    sent: dict[int, list[str]] = {0: [], 1: []}
    t = 0.0

    def fly(until, answer_b=False):
        nonlocal t
        while t < until - 1e-9:
            t = round(t + 0.02, 6)
            out, row = core.step(t)
            for i, d in out:
                m = opener.open(d)
                sent[i].append(m.type)
                if m.type == wire.STATE and (i == 0 or answer_b):  # each state answered with a 2 s hover plan
                    edge = a if i == 0 else b
                    body = {"state_seq": m.seq, "plan": wire.pack_plan(hover), "t_mission": m.body["t_mission"]}
                    core.on_datagram(edge.command(t, m.body["t_capture"], **body), t, edge=i)
        return row

    assert fly(1.0)["mode"] == "edge" and core.policy.engaged
    b = FakeEdge(core, 30)  # edge 1 restarts, now with a 1 s horizon
    core.on_datagram(b.welcome(t, horizon_s=1.0), t, edge=1)
    assert core.refused is None and core.peers[1].refused is not None  # the flight goes on with edge 0
    assert core.stats["sessions_refused"] == 1 and not core.done(t)
    sent[1].clear()
    row = fly(2.0, answer_b=True)
    assert row["mode"] == "edge" and row["edge"] == 0
    assert wire.STATE not in sent[1] and wire.HELLO not in sent[1]  # nothing but time sync goes to it
    late = b.command(t, t - 0.01)
    core.on_datagram(late, t, edge=1)
    assert core.stats["commands_refused"] == 1
    b = FakeEdge(core, 40)  # restarted again, with the default horizon: its next datagram lifts the refusal
    core.on_datagram(b.sync_reply(t - 0.01, t, t), t, edge=1)
    assert core.peers[1].refused is None
    fly(t + 0.04)
    assert wire.HELLO in sent[1] and wire.STATE in sent[1]


def test_scenario_flags_for_edges_are_checked():
    from typer.testing import CliRunner

    from experiments.cli import app

    runner = CliRunner()
    for args, flag in (
        (["run", "nominal", "--virtual", "--edges", "0"], "--edges"),
        (["run", "nominal", "--virtual", "--edges", "2", "--kill-edge", "2@5"], "--kill-edge"),
        (["run", "nominal", "--virtual", "--kill-edge", "0@-1"], "--kill-edge"),
        (["run", "nominal", "--virtual", "--kill-edge", "zero"], "--kill-edge"),
        (["run", "nominal", "--edges", "2"], "--edges"),  # real time: start the edges yourself
        (["sweep", "--profile", "nominal", "--edges", "9"], "--edges"),
    ):
        r = runner.invoke(app, ["scenario", *args])
        assert r.exit_code == 2 and flag in r.output, (args, r.output)


def test_virtual_run_with_a_killed_edge_is_checked_on_redundancy(tmp_path):
    pytest.importorskip("casadi")
    from experiments.config import run_config
    from experiments.lab import run_virtual

    cfg = run_config("nominal", policy="resilient", duration_s=12.0, edges=2, kill_edges=((0, 4.0), (1, 8.0)))
    s = run_virtual(cfg, write=False)
    assert s["edges"] == 2 and set(s["ticks_by_edge"]) == {"0", "1"}
    (down,) = [w for w in s["impairments"] if w["kind"] == "edge"]
    assert down["t_start"] == 8.0 and 0 < down["delay_s"] <= 0.2
    assert [c["name"] for c in s["checks"]] == [
        "ok",
        "no switch while an edge is alive",
        "onboard within 0.2 s once every edge is down",
    ]
    assert all(c["passed"] for c in s["checks"])


# ----------------------------------------------------------------------------------------------------------
# The lab: two edges with the real NMPC, the realistic plant; edge 0 dies, then both
# ----------------------------------------------------------------------------------------------------------


def _fly(policy, edges_down, seed=3, duration=12.0):
    pytest.importorskip("casadi")
    import links as L

    from edge_service.builds import controller_factory
    from experiments import lab
    from experiments.config import run_config

    cfg = run_config("nominal", policy=policy, duration_s=duration, seed=seed, edges=2).agent
    links = [L.nominal(), L.nominal(seed=1)]
    return lab.simulate(
        cfg,
        links=links,
        controller=controller_factory("rti"),
        solve_s=0.00125,
        warmup=2.0,
        edges_down=edges_down,
    )


def _max_err(res, after):
    return max(r["error_m"] for r in res.rows if r["t"] >= after)


@pytest.mark.parametrize("policy", ["plan", "resilient"])
def test_lab_killing_one_of_two_edges_changes_nothing(policy):
    calm = _fly(policy, {})
    killed = _fly(policy, {0: (5.0, math.inf)})
    assert killed.switch_times() == [] and killed.agent.mode == "edge"
    drivers = [r["edge"] for r in killed.rows if r["t"] > 5.5 and r["edge"] is not None]
    assert set(drivers) == {1}
    assert abs(_max_err(killed, 4.0) - _max_err(calm, 4.0)) <= 0.01
    both = _fly(policy, {0: (5.0, math.inf), 1: (8.0, math.inf)})
    (t_on,) = both.switch_times()
    limit = 0.2 if policy == "resilient" else 2.0  # the deadline; the plan's horizon
    assert 8.0 < t_on <= 8.0 + limit


# ----------------------------------------------------------------------------------------------------------
# The UDP shell: sockets per edge, rebinding a silent edge
# ----------------------------------------------------------------------------------------------------------


async def test_shell_rebinds_the_socket_of_a_silent_edge(tmp_path):
    """A 'black hole' edge that never answers, next to a real one: the agent flies on the real one and moves
    the silent edge's socket to fresh source ports, announcing each move."""
    pytest.importorskip("casadi")
    from edge_service.server import EdgeConfig, EdgeServer
    from uav_agent.client import run_agent
    from uavedge.missions import Hover

    server = EdgeServer(KEY, EdgeConfig(port=0))
    port = (await server.start())[1]
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))
    loop = asyncio.get_running_loop()
    seen = []

    class Hole(asyncio.DatagramProtocol):
        def datagram_received(self, data, addr):
            seen.append(addr[1])

    hole, _ = await loop.create_datagram_endpoint(Hole, local_addr=("127.0.0.1", 0))
    hole_addr = hole.get_extra_info("sockname")[:2]
    events = []
    try:
        cfg = AgentConfig(mission=Hover(), duration=3.5, seed=1)
        res = await asyncio.wait_for(
            run_agent(
                cfg,
                KEY,
                [("127.0.0.1", port), hole_addr],
                bind=("127.0.0.1", 0),
                install_signals=False,
                rebind_after=1.0,
                on_event=events.append,
            ),
            30,
        )
    finally:
        hole.close()
        stop.set()
        await asyncio.wait_for(task, 10)
    st = res.core.stats
    assert st["switches_to_onboard"] == 0 and res.core.mode == "edge"
    rebinds = [e for e in events if e["event"] == "rebind"]
    assert len(rebinds) >= 2 and {e["edge"] for e in rebinds} == {f"{hole_addr[0]}:{hole_addr[1]}"}
    assert st["rebinds"] == len(rebinds) == res.core.peers[1].counters["rebinds"]
    assert res.core.peers[0].counters["rebinds"] == 0
    assert len(set(seen)) == len(rebinds) + 1  # each rebind: a fresh source port at the silent edge
    assert all(e["from"] != e["to"] for e in rebinds)
    assert json.loads(json.dumps(rebinds)) == rebinds  # the events are the JSON lines uav fly prints
    assert np.isfinite(res.max_error_m)


# ----------------------------------------------------------------------------------------------------------
# Real processes: two `edge serve`, one `uav fly --edge A --edge B`; SIGKILL one edge, then the other
# ----------------------------------------------------------------------------------------------------------


def _rows(path):
    """The log's complete rows so far: t, unix_t and edge as numbers (edge NaN when onboard control drove)."""
    from uav_agent.telemetry import read_csv
    from uavedge.telemetry import parse_number

    try:
        raw = read_csv(path)
    except OSError:
        return []
    out = []
    for r in raw:
        t, unix_t = parse_number(r.get("t") or ""), parse_number(r.get("unix_t") or "")
        if t == t and unix_t == unix_t and r.get("edge") is not None:  # a row cut by a flush is skipped
            out.append({"t": t, "unix_t": unix_t, "mode": r["mode"], "edge": parse_number(r["edge"])})
    return out


async def _until_row(path, cond, timeout):
    deadline = asyncio.get_running_loop().time() + timeout
    while asyncio.get_running_loop().time() < deadline:
        if any(cond(r) for r in _rows(path)):
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"no telemetry row as wanted within {timeout} s")


@pytest.mark.slow
async def test_sigkill_one_edge_then_both(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time
    from pathlib import Path

    from uavedge.keys import write_key

    pytest.importorskip("casadi")
    uavedge = str(Path(sys.executable).with_name("uavedge"))
    kf = tmp_path / "key"
    write_key(kf)
    edges = []
    agent = None
    try:
        for _ in range(2):
            p = await asyncio.create_subprocess_exec(
                uavedge, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(kf),
                stderr=subprocess.PIPE, start_new_session=True,
            )  # fmt: skip
            edges.append((p, await json_event(p.stderr, "ready", 60)))
        log = tmp_path / "t.csv"
        agent = await asyncio.create_subprocess_exec(
            uavedge, "uav", "fly", "--edge", edges[0][1]["bind"], "--edge", edges[1][1]["bind"],
            "--key-file", str(kf), "--policy", "resilient", "--duration", "14", "--seed", "2", "--log", str(log),
            stderr=subprocess.PIPE,
        )  # fmt: skip
        ready = await json_event(agent.stderr, "ready", 60)
        assert ready["edges"] == [edges[0][1]["bind"], edges[1][1]["bind"]]
        await _until_row(log, lambda r: r["t"] >= 3.0 and r["mode"] == "edge", 60)
        os.killpg(edges[0][0].pid, signal.SIGKILL)  # the edge and any worker it has
        kill_a = time.time()
        await _until_row(log, lambda r: r["unix_t"] >= kill_a + 3.0, 60)
        os.killpg(edges[1][0].pid, signal.SIGKILL)
        kill_b = time.time()
        stats = await json_event(agent.stderr, "stats", 60)
        assert await asyncio.wait_for(agent.wait(), 10) == 0
    finally:
        for p in [agent] + [e[0] for e in edges]:
            if p is not None and p.returncode is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL) if p is not agent else p.kill()
                await p.wait()
    rows = _rows(log)
    one_left = [r for r in rows if kill_a <= r["unix_t"] < kill_b]
    assert one_left and {r["mode"] for r in one_left} == {"edge"}  # no switch while one edge is alive
    assert {r["edge"] for r in one_left if r["unix_t"] > kill_a + 0.5 and r["edge"] == r["edge"]} == {1.0}
    assert {r["edge"] for r in rows if r["unix_t"] < kill_a and r["edge"] == r["edge"]} >= {0.0}
    onboard = [r for r in rows if r["unix_t"] >= kill_b and r["mode"] == "onboard"]
    assert onboard and onboard[0]["unix_t"] - kill_b <= 0.35  # the deadline (0.15 s) plus the host's slack
    assert stats["switches_to_onboard"] == 1 and [e["edge"] for e in stats["edges"]] == ready["edges"]
    assert stats["edges"][0]["ticks_driven"] > 0 and stats["edges"][1]["ticks_driven"] > 0
