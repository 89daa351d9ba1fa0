"""The sans-IO agent core: what is applied, what is rejected, bumpless transfer, sessions, telemetry."""

import io

import numpy as np
import pytest

from uav_agent.agent import SLEW, AgentCore
from uav_agent.config import AgentConfig
from uav_agent.telemetry import ALL_COLUMNS, COLUMNS, CsvLog, read_csv
from uavedge import wire

KEY = b"k" * 32


class Edge:
    """Hand-driven edge: seals welcome/command datagrams for the agent."""

    def __init__(self, core, epoch=None):
        self.core = core
        self.s = wire.Sealer(KEY, "edge", epoch)
        self.seq = 0

    def welcome(self, now, echo=None, rate_hz=20.0):
        return self.s.seal(
            wire.WELCOME,
            {"echo": self.core.sealer.epoch if echo is None else echo, "rate_hz": rate_hz},
            now,
            uav_id=self.core.cfg.uav_id,
        )

    def command(self, now, u=(9.81, 0.0, 0.0), t_capture=None, echo=None, seq=None, status="ok", plan=None):
        self.seq = self.seq + 1 if seq is None else seq
        body = {
            "u": list(u),
            "cmd_seq": self.seq,
            "t_gen": now + 1000.0,
            "state_seq": 1,
            "t_capture": now - 0.02 if t_capture is None else t_capture,
            "echo": self.core.sealer.epoch if echo is None else echo,
            "solve_ms": 2.0,
            "status": status,
        }
        if plan is not None:
            body["plan"] = wire.pack_plan(plan)
        return self.s.seal(wire.COMMAND, body, now, uav_id=self.core.cfg.uav_id)


def make(**kw):
    cfg = AgentConfig(pos_noise=0.0, vel_noise=0.0, att_noise=0.0, physics_hz=200, **kw)
    return AgentCore(cfg, KEY, now=0.0)


def step_until(core, t_end, feed=None, dt=0.02):
    """Step the core every dt; ``feed(now)`` may return datagrams to deliver first. Returns the rows."""
    rows, t = [], core.t_sim
    while t < t_end - 1e-9:
        t = round(t + dt, 6)
        for d in feed(t) if feed else []:
            core.on_datagram(d, t)
        _, row = core.step(t)
        if row is not None:
            rows.append(row)
    return rows


def engaged_core(policy="resilient"):
    """A core flying on the edge with commands every 50 ms up to t = 1.0."""
    core = make(policy=policy)
    edge = Edge(core)
    core.on_datagram(edge.welcome(0.01), 0.01)
    nxt = [0.05]

    def feed(t):
        if t >= nxt[0] - 1e-9 and t <= 1.0:
            nxt[0] += 0.05
            return [edge.command(t)]
        return []

    rows = step_until(core, 1.0, feed)
    return core, edge, rows


def test_commands_applied_once_then_never_reapplied():
    core, _edge, rows = engaged_core()
    assert rows[-1]["mode"] == "edge" and core.stats["commands_applied"] >= 18
    later = step_until(core, 1.2)
    sources = [r["u_source"] for r in later]
    assert sources[0] == "mpc" and "pid_fill" in sources  # after 1.5 periods the command is over
    assert core.stats["commands_applied"] == core.stats["commands_rx"]


def test_wrong_echo_replay_forgery_and_garbage_rejected():
    core, edge, _ = engaged_core()
    n_applied = core.stats["commands_applied"]
    core.on_datagram(edge.command(1.0, echo=core.sealer.epoch + 1), 1.0)
    assert core.stats["commands_wrong_echo"] == 1
    d = edge.command(1.01)
    core.on_datagram(d, 1.01)
    core.on_datagram(d, 1.02)  # replayed datagram
    assert core.stats["rejected_replay"] == 1
    forged = wire.Sealer(b"x" * 32, "edge").seal(wire.COMMAND, {}, 1.0)
    core.on_datagram(forged, 1.03)
    for junk in (
        b"",
        b"UE" + bytes([wire.VERSION, 4]) + b"edge" + b"garbage" + b"\x00" * 16,
        b"\x00" * 9000,
        b"UE\x09" + b"\x00" * 20,
    ):
        core.on_datagram(junk, 1.03)
    s = core.stats
    assert s["rejected_auth"] == 2 and s["rejected_oversized"] == 1 and s["rejected_version"] == 1
    assert s["rejected_malformed"] == 1
    step_until(core, 1.1)
    assert core.stats["commands_applied"] == n_applied + 1


def test_stale_command_not_applied_but_feeds_kpis():
    core, edge, _ = engaged_core()
    core.on_datagram(edge.command(1.0, u=(15.0, 0.2, 0.2), t_capture=0.5), 1.0)  # state 0.5 s old
    rows = step_until(core, 1.04)
    assert core.stats["commands_stale"] == 1
    assert rows[0]["verdict"] == "stale" and rows[0]["l_loop"] == pytest.approx(0.5)
    assert rows[0]["e"] is not None
    assert all(r["thrust"] != 15.0 for r in rows)


def test_failed_solve_not_applied_and_counts_for_k():
    core, edge, _ = engaged_core()
    core.on_datagram(edge.command(1.0, u=(15.0, 0.2, 0.2), status="failed"), 1.0)
    step_until(core, 1.04)
    core.on_datagram(edge.command(1.05), 1.05)
    rows = step_until(core, 1.08)
    assert core.stats["commands_failed"] == 1
    assert rows[0]["k"] == 1
    assert all(r["thrust"] != 15.0 for r in rows)


def test_plan_bridges_missing_commands_until_stale_bound():
    core, edge, _ = engaged_core("paper")  # no new KPI sample, so paper stays in edge mode: see what it applies
    plan = [[9.81, 0.0, 0.01 * j] for j in range(20)]
    core.on_datagram(edge.command(1.0, u=plan[0], plan=plan, t_capture=0.98), 1.0)
    rows = step_until(core, 1.4)
    src = [r["u_source"] for r in rows]
    assert "plan" in src
    plan_rows = [r for r in rows if r["u_source"] == "plan"]
    assert all(r["t"] - (1.0 - core.t0) <= core.cfg.stale_bound + 0.03 for r in plan_rows)
    assert src[-1] == "pid_fill"


def test_edge_only_has_no_onboard_controller():
    """edge-only: plays the whole plan however old, applies late commands, then a level hover input."""
    core, edge, _ = engaged_core("edge-only")
    plan = [[9.81, 0.0, 0.01 * j] for j in range(10)]
    core.on_datagram(edge.command(1.0, u=plan[0], plan=plan, t_capture=0.98), 1.0)
    rows = step_until(core, 1.8)
    src = [r["u_source"] for r in rows]
    assert "pid_fill" not in src and "pid" not in src
    plan_rows = [r for r in rows if r["u_source"] == "plan"]
    assert max(r["t"] for r in plan_rows) - (1.0 - core.t0) > core.cfg.stale_bound  # beyond the stale bound
    assert src[-1] == "hover" and rows[-1]["thrust"] == pytest.approx(core.cfg.vehicle.g)
    applied = core.stats["commands_applied"]
    core.on_datagram(edge.command(1.8, u=(10.0, 0.0, 0.0), t_capture=1.0), 1.8)  # 0.8 s old: stale
    step_until(core, 1.85)
    assert core.stats["commands_applied"] == applied + 1


def test_bumpless_transfer_rate_limited_and_integrator_continuous():
    core, edge, _ = engaged_core()
    # a command far from what the PID would do, then silence: the resilient switch goes onboard
    core.on_datagram(edge.command(1.0, u=(12.0, 0.2, -0.2)), 1.0)
    rows = step_until(core, 1.6)
    modes = [r["mode"] for r in rows]
    assert "onboard" in modes
    u = np.array([[r["thrust"], r["roll"], r["pitch"]] for r in rows])
    du = np.abs(np.diff(u, axis=0))
    assert (du <= np.array(SLEW) * 0.02 + 1e-9).all()
    i = modes.index("onboard")
    assert rows[i]["reason"] == "deadline" and core.stats["switches_to_onboard"] == 1


def test_hello_repeats_until_welcome_and_reopens_after_silence():
    core = make()
    edge = Edge(core)
    hellos = []

    def count(t_end):
        t = core.t_sim
        while t < t_end - 1e-9:
            t = round(t + 0.02, 6)
            out, _ = core.step(t)
            for _, d in out:
                m = wire.Opener(KEY, wire.UAV_TO_EDGE).open(d)
                if m.type == wire.HELLO:
                    hellos.append(t)

    count(2.5)
    assert len(hellos) == 3 and hellos[1] - hellos[0] == pytest.approx(1.0, abs=0.03)
    core.on_datagram(edge.welcome(2.5), 2.5)
    core.on_datagram(edge.command(2.5), 2.5)
    count(3.4)
    assert len(hellos) == 3
    count(5.0)  # no commands for > reopen_after (1 s): the session is presumed lost
    assert len(hellos) >= 4


def test_restarted_edge_new_epoch_resets_k_and_old_epoch_rejected():
    core, edge, _ = engaged_core()
    old = Edge(core, epoch=edge.s.epoch - 5)
    core.on_datagram(old.command(1.0), 1.0)
    assert core.stats["rejected_replay"] == 1  # an older incarnation cannot come back
    new = Edge(core, epoch=edge.s.epoch + 1)  # restarted edge: cmd_seq starts at 1 again
    core.on_datagram(new.welcome(1.2), 1.2)
    core.on_datagram(new.command(1.25), 1.25)
    core.on_datagram(new.command(1.30), 1.30)
    assert core.stats["edge_sessions"] == 2
    assert core.kpi.last.k == 0 and core.kpi.last.cmd_seq == 2
    assert core.stats["commands_out_of_order"] == 0 and core.stats["commands_duplicate"] == 0


def test_start_at_hovers_at_the_start_point_and_rows_have_the_columns():
    core = make(start_at=2.0, mission=__import__("uavedge.missions").missions.Circle())
    rows = step_until(core, 3.0)
    assert rows[0]["t"] == pytest.approx(-1.98, abs=0.03)
    start = core.cfg.mission.reference(0.0).p
    assert np.allclose([rows[50]["px"], rows[50]["py"], rows[50]["pz"]], start, atol=1e-6)
    for c in COLUMNS:
        assert c in rows[-1]
    buf = io.StringIO()
    log = CsvLog(buf)
    for r in rows:
        log.write(r)
    lines = buf.getvalue().splitlines()
    assert lines[0].split(",") == list(ALL_COLUMNS)
    assert len(lines) == len(rows) + 1
    first = dict(zip(ALL_COLUMNS, lines[1].split(",")))
    assert first["l_c"] == "" and first["mode"] == "onboard" and first["reason"] == "no_session"


def test_csv_roundtrip(tmp_path):
    p = tmp_path / "t.csv"
    with open(p, "w", newline="") as fh:
        CsvLog(fh).write({"t": 0.5, "mode": "edge", "k": 2, "e": float("nan")})
    rows = read_csv(p)
    assert rows[0]["t"] == "0.500000" and rows[0]["k"] == "2" and rows[0]["e"] == ""


def test_clock_offset_is_invisible_to_kpis():
    """The agent's clock skewed by an hour: loop latency identical, unix_t is still true unix time."""
    results = []
    for off in (0.0, 3600.0):
        core = AgentCore(
            AgentConfig(clock_offset=off, pos_noise=0, vel_noise=0, att_noise=0, physics_hz=200), KEY, now=off
        )
        edge = Edge(core)
        core.on_datagram(edge.welcome(off), off)
        for i in range(1, 6):
            t = off + 0.05 * i
            core.on_datagram(edge.command(t, t_capture=t - 0.07), t)
        _, row = core.step(off + 0.3)
        results.append((core.kpi.last.l_loop, core.kpi.last.l_c, row["unix_t"] - 0.3))
    assert results[0][:2] == pytest.approx(results[1][:2])
    assert results[0][2] == pytest.approx(results[1][2]) == pytest.approx(0.0)


def test_uav_side_never_imports_casadi_or_the_edge():
    import subprocess
    import sys

    code = (
        "import sys, uav_agent.cli, uav_agent.client, uav_agent.agent; "
        "bad = [m for m in sys.modules if m.split('.')[0] in ('casadi', 'edge_service')]; "
        "assert not bad, bad"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr


def test_a_new_edge_incarnation_starts_the_clock_offset_over():
    """An edge restarted on another host has another clock: the old offset must not carry over."""
    core = make()
    old = Edge(core, epoch=1000 << 16)
    sync = lambda e, t, off: e.s.seal(
        wire.TIME_SYNC, {"t1": t - 0.01, "t2": t - 0.005 + off, "t3": t - 0.005 + off}, t, uav_id=core.cfg.uav_id
    )
    core.on_datagram(old.welcome(0.01), 0.01)
    core.on_datagram(sync(old, 0.1, 5.0), 0.1)
    assert core.offset == pytest.approx(5.0)
    new = Edge(core, epoch=2000 << 16)
    core.on_datagram(sync(new, 0.2, -3.0), 0.2)  # the new edge's first reply, much slower would not matter
    assert core.offset == pytest.approx(-3.0)
    core.on_datagram(sync(old, 0.3, 5.0), 0.3)  # a late reply from the old incarnation is ignored
    assert core.offset == pytest.approx(-3.0)


def test_states_say_what_was_held_and_rows_log_the_edges_disturbance():
    """Offset-free tracking: each state carries the input the vehicle held up to its capture (the edge's
    observer predicts with it), and the newest plan's disturbance estimate (the command's ``d``) is logged."""
    core = make(policy="edge-only")
    edge = Edge(core)
    opener = wire.Opener(KEY, wire.UAV_TO_EDGE)

    def states(out):
        return [m for m in (opener.open(d) for _, d in out) if m.type == wire.STATE]

    core.on_datagram(edge.welcome(0.01), 0.01)
    out, row = core.step(0.02)
    [first] = states(out)
    np.testing.assert_allclose(first.body["u"], core.cfg.vehicle.u_hover, rtol=1e-7)
    assert row is not None and all(row[c] is None for c in ("d_x", "d_y", "d_z", "d_phi", "d_theta"))
    d = [0.12, -0.05, 0.02, -0.07, -0.06]
    tilt = (10.0, 0.05, -0.04)
    cmd = edge.command(0.03, u=tilt, t_capture=0.02, plan=[tilt] * 40)
    body = wire.Opener(KEY, wire.EDGE_TO_UAV).open(cmd).body
    cmd = edge.s.seal(wire.COMMAND, {**body, "state_seq": first.seq, "plan": wire.pack_plan([tilt] * 40),
                                     "d": wire.pack_disturbance(d)}, 0.03, uav_id=core.cfg.uav_id)  # fmt: skip
    core.on_datagram(cmd, 0.035)
    out, row = core.step(0.04)
    np.testing.assert_allclose([row[c] for c in ("d_x", "d_y", "d_z", "d_phi", "d_theta")], d, rtol=1e-6)
    np.testing.assert_allclose(core.plans.plan.d, d, rtol=1e-6)  # the plan predicts with it
    held = core.u.copy()  # applied at this tick (slewing towards the command)
    out, _ = core.step(0.06)
    [later] = states(out)
    np.testing.assert_allclose(later.body["u"], held, rtol=1e-6)
