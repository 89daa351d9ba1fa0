"""The scenario runner's pure parts (targets, impairment windows, progress, command lines) and its process
orchestration against fake children (a script that plays edge, relay and agent)."""

from __future__ import annotations

import asyncio
import os
import stat
import sys
import textwrap

import pytest
from typer.testing import CliRunner

from experiments.catalog import SCENARIOS, check_targets
from experiments.cli import app
from experiments.compare import row_from_summary, to_csv, to_markdown, write_tables
from experiments.config import run_config
from experiments.impairments import load_profile, profile_impairments
from experiments.progress import ProgressTracker
from experiments.runner import relay_argv, run_scenario, summary_table, uav_argv
from experiments.summary import format_telemetry

# ------------------------------------------------------------------------------------------------
# pure parts
# ------------------------------------------------------------------------------------------------


def test_profile_impairments_of_the_shipped_profiles():
    sinr = profile_impairments(load_profile("paper-sinr"), 60.0)
    assert [(w["t_start"], w["t_end"], w["kind"]) for w in sinr] == [
        (10, 14, "sinr"),
        (24, 28, "sinr"),
        (38, 42, "sinr"),
    ]
    assert len(profile_impairments(load_profile("paper-sinr"), 30.0)) == 2  # a shortened run sees two dips
    lat = profile_impairments(load_profile("paper-latency"), 60.0)
    assert [(w["t_start"], w["t_end"], w["kind"]) for w in lat] == [(18.5, 38.5, "link")]
    bo = profile_impairments(load_profile("blackout"), 30.0)
    assert [(w["t_start"], w["t_end"]) for w in bo] == [(10, 13)]
    assert profile_impairments(load_profile("nominal"), 60.0) == []
    # a Mahimahi trace's coverage holes, from the last delivery opportunity before each (the uplink's, every
    # 4 ms, at 3.996 s) to the first after it, in each 10 s period
    mm = profile_impairments(load_profile("mahimahi-outage"), 25.0)
    assert [(round(w["t_start"], 3), round(w["t_end"], 3), w["kind"]) for w in mm] == [
        (3.996, 6, "link"),
        (13.996, 16, "link"),
        (23.996, 25, "link"),
    ]


def _summary(**kw):
    base = {
        "profile": "nominal",
        "policy": "resilient",
        "ok": True,
        "duration_s": 60.0,
        "errors": [],
        "tracking": {"rmse_m": 0.03, "max_error_m": 0.08},
        "switches": [],
        "switches_to_onboard": 0,
        "switches_to_edge": 0,
        "impairments": [],
        "error_estimate": {"first_cross_t": None},
    }
    base.update(kw)
    return base


def _passed(summary):
    return {c.name: c.passed for c in check_targets(summary)}


def test_targets_nominal():
    assert all(_passed(_summary()).values())
    assert not _passed(_summary(tracking={"rmse_m": 0.051}))["rmse <= 0.05 m"]
    assert not _passed(_summary(switches=[{"t": 3, "to": "onboard", "reason": "x"}]))["no switch"]
    assert not _passed(_summary(ok=False, errors=["relay died"]))["ok"]


def test_targets_paper_sinr():
    dips = [{"kind": "sinr", "t_start": a, "t_end": a + 4, "delay_s": d} for a, d in ((10, 0.3), (24, 0.2))]
    s = _summary(profile="paper-sinr", impairments=dips, switches_to_onboard=2, switches_to_edge=2)
    assert all(_passed(s).values())
    dips[1]["delay_s"] = 0.6
    assert not _passed(s)["each switch within 0.5 s of SINR < 6 dB"]
    s.update(switches_to_onboard=3)
    assert not _passed(s)["2 switches to onboard and back"]


def test_targets_paper_latency_and_blackout():
    imp = [{"kind": "link", "t_start": 18.5, "t_end": 38.5, "delay_s": 2.0}]
    sw = [{"t": 20.5, "to": "onboard", "reason": "error"}, {"t": 40.0, "to": "edge", "reason": "recovered"}]
    s = _summary(
        profile="paper-latency",
        policy="paper",
        impairments=imp,
        switches=sw,
        switches_to_onboard=1,
        switches_to_edge=1,
        error_estimate={"first_cross_t": 20.4},
    )
    assert all(_passed(s).values())
    s["policy"] = "resilient"
    assert not _passed(s)["onboard within 1 s of the congestion"]
    b = _summary(
        profile="blackout",
        impairments=[{"kind": "sinr", "t_start": 10, "t_end": 13, "delay_s": 0.1}],
        tracking={"max_error_m": 0.4},
    )
    assert all(_passed(b).values())
    b["tracking"] = {"max_error_m": 0.6}
    assert not _passed(b)["max error <= 0.5 m"]


def test_progress_tracker_follows_a_growing_file():
    text = format_telemetry(
        [
            {"t": -0.5, "mode": "onboard"},
            {"t": 0.0, "mode": "edge", "error_m": 0.01},
            {"t": 0.05, "mode": "onboard", "error_m": 0.2, "sinr_db": 2.0},
            {"t": 0.10, "mode": "edge", "error_m": 0.02},
        ]
    )
    tr = ProgressTracker(10.0)
    assert "waiting" in tr.line()
    cut = len(text) - 7  # a partial last line must wait for the rest
    tr.feed(text[:cut])
    assert tr.last["t"] == "0.05" and tr.switches == 1
    tr.feed(text[cut:])
    assert tr.last["t"] == "0.1" and tr.switches == 2
    assert "mode edge" in tr.line() and "switches 2" in tr.line()


def test_relay_and_agent_share_one_origin(tmp_path):
    cfg = run_config("paper-latency", policy="paper", seed=7)
    t0 = 1_700_000_000.123456
    r = relay_argv(cfg, "127.0.0.1:2", "127.0.0.1:1", "127.0.0.1:3", t0)
    u = uav_argv(cfg, "127.0.0.1:2", 3, t0, tmp_path / "t.csv", tmp_path / "k", tmp_path / "agent.json")
    assert r[r.index("--start-at") + 1] == u[u.index("--start-at") + 1] == "1700000000.123456"
    assert u[u.index("--edge") + 1] == r[r.index("--listen") + 1]
    assert r[r.index("--kpi-to") + 1].endswith(":" + u[u.index("--kpi-port") + 1])
    assert u[u.index("--config") + 1] == str(tmp_path / "agent.json") and r[r.index("--seed") + 1] == "7"
    assert cfg.agent.policy.name == "paper" and cfg.agent.seed == 7 and cfg.agent.sinr_enabled


def test_compare_tables(tmp_path):
    rows = []
    for pol, mx in (("resilient", 0.2), ("edge-only", 0.9)):
        s = _summary(
            profile="paper-latency",
            policy=pol,
            seed=1,
            tracking={"max_error_m": mx, "rmse_m": 0.1},
            impairments=[{"kind": "link", "t_start": 18.5, "t_end": 38.5, "delay_s": 0.4}],
            time_onboard_s=20.0,
        )
        s["checks"] = [c.as_dict() for c in check_targets(s)]
        rows.append(row_from_summary(s))
    # resilient under paper-latency has its targets; edge-only has none, only its clean exit: "-", not "all met"
    assert rows[0]["targets"].startswith("missed: ") and rows[1]["targets"] == "-"  # (this summary is synthetic)
    met = [{"name": "ok", "passed": True}, {"name": "max error <= 0.5 m", "passed": True}]
    assert row_from_summary({**s, "checks": met})["targets"] == "all met"
    assert row_from_summary({**s, "checks": [{"name": "ok", "passed": False}]})["targets"] == "missed: ok"
    md, cs = write_tables(rows, tmp_path)
    text = md.read_text()
    assert "| paper-latency | resilient | 1 | yes | 0.200 |" in text
    assert "edge-only 0.900 m / resilient 0.200 m = 4.50" in text
    assert "- paper-latency / edge-only / seed 1: ok:" not in text  # every run was ok
    rows[0]["checks"] = [{"name": "max error <= 0.5 m", "passed": False, "detail": "max error 0.7 m"}]
    assert "- paper-latency / resilient / seed 1: max error <= 0.5 m: max error 0.7 m" in to_markdown(rows)
    lines = cs.read_text().splitlines()
    assert lines[0].startswith("profile,policy,seed,ok,") and len(lines) == 3
    assert "0.40" in lines[1]
    assert to_csv([]).count("\n") == 1 and "profile" in to_markdown([])


def test_summary_table_mentions_missed_targets():
    s = _summary(tracking={"rmse_m": 0.2, "max_error_m": 0.5})
    s["checks"] = [c.as_dict() for c in check_targets(s)]
    text = summary_table(s)
    assert "MISSED" in text and "rmse 0.200 m" in text


def test_scenario_list_and_bad_flags():
    res = CliRunner().invoke(app, ["scenario", "list"])
    assert res.exit_code == 0
    for name in SCENARIOS:
        assert name in res.output
    res = CliRunner().invoke(app, ["scenario", "run", "no-such-profile"])
    assert res.exit_code == 2 and "no-such-profile" in res.output
    res = CliRunner().invoke(app, ["scenario", "run", "nominal", "--mission", "loop"])
    assert res.exit_code == 2 and "--mission" in res.output
    res = CliRunner().invoke(app, ["scenario", "run", "nominal", "--duration", "-1"])
    assert res.exit_code == 2 and "--duration" in res.output
    res = CliRunner().invoke(app, ["scenario", "compare", "--profile", "nominal", "--policy", "paper", "--seeds", "0"])
    assert res.exit_code == 2 and "--seeds" in res.output
    res = CliRunner().invoke(app, ["scenario", "compare", "--profile", "nominal", "--policy", "x"])
    assert res.exit_code == 2 and "--policy" in res.output
    # the plan policy's margin + reserve (1.5 s) against a 1 s horizon: refused before a run starts, as the agent
    # refuses it at the welcome
    res = CliRunner().invoke(
        app, ["scenario", "run", "nominal", "--virtual", "--policy", "plan", "--edge-arg=--horizon=20"]
    )
    assert res.exit_code == 2 and "--plan-margin" in res.output and "horizon 1 s" in res.output, res.output


# ------------------------------------------------------------------------------------------------
# orchestration, with a fake `uavedge` that plays the three services
# ------------------------------------------------------------------------------------------------

FAKE = textwrap.dedent("""
    import json, os, signal, sys, time
    args = sys.argv[1:]
    name = {"edge": "edge", "netem": "relay", "uav": "uav"}[args[0]]
    mode = os.environ.get("FAKE_MODE", "")
    def opt(flag):
        return args[args.index(flag) + 1]
    def stats(*_):
        print(json.dumps({"event": "stats", "service": name, "datagrams_rx": 5, "solve_ms_p50": 3.0}), flush=True)
        sys.exit(0)
    if name in ("edge", "relay"):
        if mode == f"{name}-fails":
            print("boom: cannot bind", flush=True)
            sys.exit(3)
        signal.signal(signal.SIGTERM, signal.SIG_IGN if mode == f"{name}-hangs" else stats)
        print(json.dumps({"event": "ready", "bind": opt("--bind") if name == "edge" else opt("--listen")}),
              flush=True)
        if mode == f"{name}-crashes":
            sys.exit(4)
        while True:
            time.sleep(0.05)
    # the agent: hover telemetry from the start time, written at once
    t0, dur = float(opt("--start-at")), json.load(open(opt("--config")))["duration"]
    while time.time() < t0:
        time.sleep(0.02)
    if mode == "uav-long":
        signal.signal(signal.SIGTERM, stats)
        print(json.dumps({"event": "ready", "service": "uav"}), flush=True)
        while True:
            time.sleep(0.05)
    cols = "t,unix_t,px,py,pz,ref_x,ref_y,ref_z,mode,reason,l_d,sinr_db"
    with open(opt("--log"), "w") as fh:
        fh.write(cols + "\\n")
        n = int(dur / 0.05) + 1
        for i in range(n):
            t = i * 0.05
            m = "onboard" if 1.0 <= t < 1.5 else "edge"
            fh.write(f"{t:.2f},{t0 + t},0.0,4.0,0.81,0.0,4.0,0.8,{m},test,0.004,20\\n")
    stats()
""")


@pytest.fixture()
def fake_cli(tmp_path):
    path = tmp_path / "fake_uavedge.py"
    path.write_text(FAKE)
    return (sys.executable, str(path))


def _cfg(tmp_path, fake_cli, **kw):
    base = {
        "policy": "resilient",
        "mission": "hover",
        "duration_s": 3.0,
        "out_dir": tmp_path / "run",
        "start_delay_s": 0.2,
        "ready_timeout_s": 20.0,
        "stop_timeout_s": 2.0,
        "plots": False,
        "cli": fake_cli,
    }
    base.update(kw)
    return run_config("nominal", **base)


async def _run(cfg, mode="", stop=None, on_event=None):
    old = os.environ.get("FAKE_MODE")
    os.environ["FAKE_MODE"] = mode
    try:
        return await asyncio.wait_for(run_scenario(cfg, progress=False, stop_event=stop, on_event=on_event), 40.0)
    finally:
        if old is None:
            os.environ.pop("FAKE_MODE", None)
        else:
            os.environ["FAKE_MODE"] = old


async def test_run_happy_path(tmp_path, fake_cli):
    cfg = _cfg(tmp_path, fake_cli, plots=True)
    s = await _run(cfg)
    run = tmp_path / "run"
    assert s["ok"] is True, s["errors"]
    assert set(s["counters"]) == {"edge", "relay", "uav"}
    assert s["counters"]["edge"]["datagrams_rx"] == 5 and s["mpc"]["solve_ms_p50"] == 3.0
    assert all(e == {"code": 0, "killed": False} for e in s["exits"].values())
    assert [sw["to"] for sw in s["switches"]] == ["onboard", "edge"]
    assert s["time_onboard_s"] == pytest.approx(0.5, abs=0.06)
    assert s["tracking"]["max_error_m"] == pytest.approx(0.01, abs=1e-6)
    assert (run / "summary.json").is_file() and (run / "telemetry.csv").is_file()
    assert (run / "plots" / "fig3_xyz.png").is_file()
    for name in ("edge", "relay", "uav"):
        assert (run / f"{name}.log").is_file()
    assert stat.S_IMODE((run / "key.hex").stat().st_mode) == 0o600
    relay_cmd = (run / "relay.log").read_text().splitlines()[0].split()
    uav_cmd = (run / "uav.log").read_text().splitlines()[0].split()
    assert relay_cmd[relay_cmd.index("--start-at") + 1] == uav_cmd[uav_cmd.index("--start-at") + 1]


async def test_run_relay_crash_is_reported(tmp_path, fake_cli):
    s = await _run(_cfg(tmp_path, fake_cli), "relay-crashes")
    assert s["ok"] is False
    assert any(e.startswith("relay died during the run (exit code 4)") for e in s["errors"]), s["errors"]
    assert s["exits"]["uav"]["code"] is not None  # the agent was stopped too


async def test_run_edge_failing_at_start(tmp_path, fake_cli):
    s = await _run(_cfg(tmp_path, fake_cli), "edge-fails")
    assert s["ok"] is False
    assert any("edge exited with code 3 before it was ready" in e and "cannot bind" in e for e in s["errors"])
    assert s["exits"]["relay"] is None and s["exits"]["uav"] is None


async def test_run_kills_a_child_that_ignores_sigterm(tmp_path, fake_cli):
    s = await _run(_cfg(tmp_path, fake_cli), "edge-hangs")
    assert s["ok"] is False and s["exits"]["edge"]["killed"] is True
    assert any("edge did not stop" in e for e in s["errors"])


async def test_run_interrupted_stops_every_child(tmp_path, fake_cli):
    stop = asyncio.Event()
    stop.set()  # as if Ctrl-C came right at the start
    s = await _run(_cfg(tmp_path, fake_cli, duration_s=60.0), "uav-long", stop)
    assert s["interrupted"] is True and s["ok"] is False
    # interrupted while waiting for the edge: it is stopped, the others never started
    assert s["exits"]["edge"]["code"] is not None and s["exits"]["relay"] is None and s["exits"]["uav"] is None


def test_compare_combinations_and_flags():
    from experiments.compare import combinations

    assert combinations(["a", "b"], ["x", "y"]) == [("a", "x"), ("a", "y"), ("b", "x"), ("b", "y")]
    combos = combinations(["paper-sinr"], ["paper"], ["paper-sinr", "blackout"])
    assert combos == [
        ("paper-sinr", "paper"),
        ("paper-sinr", "resilient"),
        ("paper-sinr", "plan"),
        ("blackout", "resilient"),
        ("blackout", "plan"),
        ("blackout", "timeout"),
    ]
    res = CliRunner().invoke(app, ["scenario", "compare", "--scenario", "nope"])
    assert res.exit_code == 2 and "--scenario" in res.output
    res = CliRunner().invoke(app, ["scenario", "compare", "--policy", "paper"])
    assert res.exit_code == 2 and "--policy" in res.output and "--profile" in res.output
    # --profile alone: both pure strategies against the three switches
    from experiments.cli_scenario import COMPARE_POLICIES

    assert set(COMPARE_POLICIES) == {"edge-only", "onboard-only", "paper", "resilient", "plan", "bridge"}
    res = CliRunner().invoke(app, ["scenario", "compare"])
    assert res.exit_code == 2 and "nothing to run" in res.output


async def test_run_interrupted_in_flight_stops_every_child(tmp_path, fake_cli):
    stop = asyncio.Event()

    def on_event(name, event):
        if name == "uav" and event.get("event") == "ready":
            stop.set()  # Ctrl-C while the agent flies

    s = await _run(_cfg(tmp_path, fake_cli, duration_s=60.0), "uav-long", stop, on_event)
    assert s["interrupted"] is True and s["ok"] is False
    assert all(e is not None and e["code"] == 0 for e in s["exits"].values()), s["exits"]
    assert set(s["counters"]) == {"edge", "relay", "uav"}  # each wrote its stats line on SIGTERM


def test_the_users_agent_flags_override_the_plants():
    realistic = run_config("nominal").agent
    assert realistic.wind is not None and realistic.wind.gust_std == 0.3 and realistic.plant is not None
    calm = run_config("nominal", agent_args=("--gust", "0")).agent  # the user's --gust comes last, so it wins
    assert calm.wind is None and calm.plant == realistic.plant
    ideal = run_config("nominal", plant="ideal").agent
    assert ideal.plant is None and ideal.wind is None
