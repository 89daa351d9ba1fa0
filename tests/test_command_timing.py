"""Issue 23: a command's plan is applied at the times the edge solved it for, not from its arrival, so a slower
loop (a slower machine: longer solves, slower hops) costs a little accuracy and no growing lag. The lag behind
the reference is the summary's own metric (experiments.summary.lag_metrics)."""

import numpy as np
import pytest

from experiments.summary import Telemetry, lag_metrics, reference_lag
from uav_agent.agent import AgentConfig, AgentCore
from uavedge import wire
from uavedge.missions import Circle, Figure8, Hover
from uavedge.params import MPC_DT_S

KEY = b"k" * 32


# -- the agent applies a late command's plan on the plan's own clock -------------------------------------------
def _core(policy):
    cfg = AgentConfig(policy=policy, pos_noise=0.0, vel_noise=0.0, att_noise=0.0, physics_hz=200)
    return AgentCore(cfg, KEY, now=0.0)


def _command(core, sealer, now, t_mission, plan, seq):
    body = {
        "u": list(plan[0]),
        "cmd_seq": seq,
        "t_gen": now,
        "state_seq": 1,
        "t_capture": core.t0 + t_mission - 0.01,
        "echo": core.sealer.epoch,
        "solve_ms": 2.0,
        "status": "ok",
        "t_mission": t_mission,
        "plan": wire.pack_plan(plan),
    }
    return sealer.seal(wire.COMMAND, body, now, uav_id=core.cfg.uav_id)


@pytest.mark.parametrize("policy", ["edge-only", "resilient", "paper"])
def test_a_late_command_plays_its_plan_at_the_times_it_was_solved_for(policy):
    """Each command arrives 35 ms after the mission time it was solved for (``t_mission``): its first input covers
    what is left of its own stage, then the plan's second input follows on the plan's clock, until the next
    command; played from the arrival instead, every input would land 35 ms late."""
    core = _core(policy)
    edge = wire.Sealer(KEY, "edge", None)
    core.on_datagram(edge.seal(wire.WELCOME, {"echo": core.sealer.epoch, "rate_hz": 20.0}, 0.01, uav_id="uav1"), 0.01)
    plan = [[9.81 + 0.1 * j, 0.0, 0.0] for j in range(40)]
    seq, rows, newest = 0, [], None
    for i in range(1, 241):  # 5 ms steps to 1.2 s; a command every 50 ms, at 35 ms past each stamp
        t = i * 0.005
        if i % 10 == 7 and t <= 1.1:
            seq += 1
            newest = round(t - 0.035, 6)
            core.on_datagram(_command(core, edge, t, newest, plan, seq), t)
        _, row = core.step(t)
        if row is not None and t >= 0.5:
            rows.append((row, newest))
    assert core.mode == "edge"
    for row, t_mission in rows:
        if row["t"] > 1.1 + 0.05:
            break
        j = int(np.floor((row["t"] - t_mission) / MPC_DT_S + 1e-9))
        assert row["thrust"] == pytest.approx(plan[j][0], abs=1e-3), (row["t"], t_mission)
    sources = {r["u_source"] for r, _ in rows if r["t"] <= 1.1}
    assert sources == {"mpc", "plan"}  # the second stage of each plan was played, on time
    assert core.stats["commands_applied"] == core.stats["commands_rx"]


# -- the lag metric ------------------------------------------------------------------------------------------
def _telemetry(mission, lag_of_t, duration=60.0, dt=0.02):
    t = np.arange(0.0, duration, dt)
    pos = mission.positions(t - lag_of_t(t))
    return Telemetry({"t": t, "px": pos[:, 0], "py": pos[:, 1], "pz": pos[:, 2]})


@pytest.mark.parametrize("mission", [Figure8(), Circle()])
def test_reference_lag_recovers_a_known_shift(mission):
    t = np.arange(10.0, 20.0, 0.02)
    assert reference_lag(t, mission.positions(t - 0.04), mission) == pytest.approx(0.04, abs=1e-4)
    assert reference_lag(t, mission.positions(t + 0.02), mission) == pytest.approx(-0.02, abs=1e-4)
    assert reference_lag(t, Hover().positions(t), Hover()) is None  # a reference that does not move: no timing


def test_lag_growth_is_end_minus_start():
    m = Figure8()
    steady = lag_metrics(_telemetry(m, lambda t: 0.025 + 0 * t), m)
    assert steady["lag_start_ms"] == pytest.approx(25.0, abs=0.1)
    assert steady["lag_growth_ms"] == pytest.approx(0.0, abs=0.1)
    growing = lag_metrics(_telemetry(m, lambda t: 0.02 + 0.001 * t), m)  # 1 ms more every second
    # the windows' middles are 11 s (after the 6 s lead-in) and 55 s
    assert growing["lag_growth_ms"] == pytest.approx(44.0, abs=1.0)
    short = lag_metrics(_telemetry(m, lambda t: 0.02 + 0 * t, duration=20.0), m)
    assert short["lag_growth_ms"] is None  # no room for two windows after the lead-in


# -- in the lab: a slower loop does not make the lag grow -----------------------------------------------------
SLOW_SOLVE_S = 0.016  # the edge's solve on a slow, shared machine (loop age ~34 ms, as measured in issue 23)


@pytest.mark.parametrize("policy", ["edge-only", "resilient"])
def test_a_slower_loop_costs_no_growing_lag_on_figure8(tmp_path, policy):
    """figure8 needs most of the tilt authority: a command applied late cannot be made up, so before the fix a
    16 ms solve made the lag ratchet up (+22 ms at 6-16 s, +89 ms at 20-30 s) and the RMSE nearly triple. The
    same seed flown with a fast loop sees the same gusts, so the difference of the two is the slow loop's own."""
    pytest.importorskip("casadi")
    from experiments.config import run_config
    from experiments.lab import run_virtual

    def fly(solve_s, name):
        cfg = run_config("nominal", policy=policy, mission="figure8", duration_s=30.0, seed=1, plots=False,
                         out_dir=tmp_path / name, solve_time=solve_s)  # fmt: skip
        return run_virtual(cfg, write=False)["tracking"]

    fast, slow = fly(0.00125, "fast"), fly(SLOW_SOLVE_S, "slow")
    assert abs(slow["lag_growth_ms"] - fast["lag_growth_ms"]) <= 10.0, (slow, fast)
    assert slow["rmse_m"] <= 1.15 * fast["rmse_m"], (slow, fast)


def test_wall_solve_time_charges_what_the_solves_took(tmp_path):
    """``solve_time="wall"`` charges each solve's wall time in the lab process (preempted by the machine's other
    load as the real edge is), ``"measured"`` its CPU time; the fixed default charges neither."""
    pytest.importorskip("casadi")
    from experiments.config import run_config
    from experiments.lab import run_virtual

    def edge(solve_time):
        cfg = run_config("nominal", policy="plan", mission="figure8", duration_s=3.0, seed=1, plots=False,
                         out_dir=tmp_path / str(solve_time), solve_time=solve_time)  # fmt: skip
        s = run_virtual(cfg, write=False)
        assert s["ok"] and s["solve_time"] == solve_time
        return s["counters"]["edge"]

    wall, fixed = edge("wall"), edge(0.00125)
    assert fixed["solve_ms_p50"] == pytest.approx(1.25) and fixed["solve_ms_max"] == pytest.approx(1.25)
    assert wall["solve_ms_max"] > wall["solve_ms_p50"] > 0 and wall["solve_ms_p50"] != pytest.approx(1.25)
