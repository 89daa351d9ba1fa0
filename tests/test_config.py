"""One run description from flag to core: the agent's and the edge's configs, typed and checked once, their JSON
round trip, the policy as an object (options typed, unknown ones refused by name, policy files), and the same
flags giving the same config in real time and in the lab."""

import json

import pytest
from typer.testing import CliRunner

from experiments.cli import app
from experiments.config import VIRTUAL_REFUSES, run_config
from experiments.runner import write_configs
from uav_agent.cli import CONFIG_PARAMS
from uav_agent.config import AgentConfig, load_policy_file, policy_file_text
from uav_agent.switch import PolicyError, PolicySpec
from uavedge.configs import ConfigError

runner = CliRunner()


def _invoke(*args):
    return runner.invoke(app, list(args))


# ---------------------------------------------------------------------------------------------------------
# the agent's config
# ---------------------------------------------------------------------------------------------------------


def test_the_agent_config_round_trips_through_json_with_its_mission_and_policy():
    cfg = run_config("nominal", mission="obstacles", policy="resilient", wind="1,0,0", gust=0.5).agent
    data = json.loads(json.dumps(cfg.to_json()))
    back = AgentConfig.from_json(data)
    assert back == cfg and back.to_json() == data
    assert back.mission.zones and back.policy.name == "resilient" and back.wind.mean == (1.0, 0.0, 0.0)
    assert back.wind.gust_std == 0.5 and back.sinr_enabled and back.fallback_target == "continue"
    assert back.replace(safety_filter=False).fallback_target == "hold"


@pytest.mark.parametrize(
    "data, field",
    [
        ({"sensor_rate": "fast"}, "sensor_rate"),
        ({"sensor_rate": 5000}, "sensor_rate"),
        ({"wind": {"mean": [1, 2]}}, "wind.mean"),
        ({"wind": {"gust_std": -1.0}}, "wind.gust_std"),
        ({"bogus": 1}, "bogus"),
        ({"wind": {"speed": 1}}, "wind.speed"),
        ({"mission": {"kind": "loop"}}, "mission"),
        ({"policy": {"name": "plan", "options": {"dwel": 1}}}, "policy"),
        ({"policy": {"name": "nope"}}, "policy"),
        ({"uav_id": ""}, "uav_id"),
        ({"fallback": "away"}, "fallback"),
        ({"edges": 99}, "edges"),
    ],
)
def test_a_bad_agent_config_is_refused_naming_the_field(data, field):
    with pytest.raises(ConfigError) as err:
        AgentConfig.from_json(data)
    assert err.value.field == field, str(err.value)


def test_print_config_and_config_round_trip_through_uav_fly(tmp_path):
    r = _invoke(
        "uav", "fly", "--edge", "127.0.0.1:9", "--print-config", "--wind", "1,0,0", "--policy", "plan", "--dwell", "2"
    )
    assert r.exit_code == 0, r.output
    (tmp_path / "a.json").write_text(r.output)
    again = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--config", str(tmp_path / "a.json"), "--print-config")
    assert again.exit_code == 0 and json.loads(again.output) == json.loads(r.output)
    assert json.loads(r.output)["policy"]["options"]["dwell"] == 2.0


def test_a_config_flag_beside_config_is_refused_by_name(tmp_path):
    r = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--print-config")
    (tmp_path / "a.json").write_text(r.output)
    bad = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--config", str(tmp_path / "a.json"), "--seed", "3")
    assert bad.exit_code == 2 and "--seed" in bad.output and "--config" in bad.output


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--policy", "resilient", "--timeout", "2"], "--timeout"),  # resilient has no timeout: refused, not ignored
        (["--policy-opt", "dwel=1"], "--policy-opt"),
        (["--policy-opt", "dwell=soon"], "--policy-opt"),
        (["--plan-margin", "20"], "--plan-margin"),
        (["--sensor-rate", "0"], "--sensor-rate"),
        (["--uav-id", "x" * 65], "--uav-id"),
    ],
)
def test_uav_fly_refuses_bad_flags_by_name(args, flag):
    r = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--print-config", *args)
    assert r.exit_code == 2 and flag in r.output, r.output


# ---------------------------------------------------------------------------------------------------------
# the policy as an object
# ---------------------------------------------------------------------------------------------------------


def test_a_policy_knows_what_it_is():
    plan, edge_only, paper = PolicySpec("plan"), PolicySpec("edge-only"), PolicySpec("paper")
    assert plan.flies_plan and plan.has_onboard and plan.default_fallback() == "continue"
    assert not edge_only.has_onboard and not edge_only.flies_plan and edge_only.options == {}
    assert paper.default_fallback() == "home"
    assert PolicySpec("plan", {"dwell": 2}).options["dwell"] == 2.0  # an int is a float option's value
    with pytest.raises(PolicyError, match="'dwel'"):
        PolicySpec("plan", {"dwel": 2})
    with pytest.raises(PolicyError, match="dwell"):
        PolicySpec("plan", {"dwell": True})  # a bool is not a number
    with pytest.raises(PolicyError, match="dwell"):
        PolicySpec("plan", {"dwell": -1.0})


@pytest.mark.parametrize(
    "name, option, value",
    [
        ("timeout", "timeout", -1.0),  # was accepted: it flapped 119 times in 3 s
        ("timeout", "timeout", 0.0),
        ("bridge", "timeout", 0.0),
        ("rtt", "threshold", -1.0),
        ("paper", "e_th", -5.0),
        ("paper", "s_th", 1000.0),
        ("resilient", "max_dwell", 0.5),  # below its dwell (1 s)
        ("resilient", "flap_window", -1.0),
        ("resilient", "compute_deadline", 0.0),
        ("plan", "max_dwell", 0.5),
        ("plan", "return_reserve", -1.0),
        ("plan", "deadline", 0.0),
        ("adaptive", "flap_window", -3.0),
        ("adaptive", "return_reserve", -1.0),
    ],
)
def test_every_policys_numbers_are_checked_by_name(name, option, value):
    """A policy file or --policy-opt value that makes no sense is refused naming the option, whichever policy."""
    with pytest.raises(PolicyError, match=option) as err:
        PolicySpec(name, {option: value})
    assert err.value.option == option


def test_the_stale_bound_is_the_policys_unless_given():
    """bridge is tuned for a cellular link's round trip (0.2 s), the others keep the paper-era 0.15 s; the flag
    wins, and the config carries the resolved number (the same JSON in real time and in the lab)."""
    from uav_agent.kpi import STALE_BOUND_S

    assert AgentConfig(policy="bridge").stale_bound == 0.2
    assert AgentConfig(policy="resilient").stale_bound == STALE_BOUND_S
    assert AgentConfig(policy="bridge", stale_bound=0.1).stale_bound == 0.1
    assert AgentConfig(policy="bridge").to_json()["stale_bound"] == 0.2
    with pytest.raises(ConfigError, match="stale_bound"):
        AgentConfig(policy="bridge", stale_bound=0.0)


def test_a_policy_file_round_trips_and_bad_ones_are_refused_by_name(tmp_path):
    spec = PolicySpec("plan", {"dwell": 0.5, "plan_deviation": 0.08})
    path = tmp_path / "tuned.toml"
    path.write_text(policy_file_text(spec, about="tuned by a test"))
    assert load_policy_file(path) == spec
    cases = {
        'name = "plan"\n[parameters]\ndwel = 1\n': "dwel",
        "[parameters]\ndwell = 1\n": "name",
        'name = "plan"\ncolour = "red"\n': "colour",
        'name = "nope"\n': "nope",
        'name = "plan"\n[parameters]\ndwell = "x"\n': "dwell",
        "name = \n": "TOML",
    }
    for text, needle in cases.items():
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            load_policy_file(path)
        assert needle in str(err.value) and str(path) in str(err.value), (text, str(err.value))
    r = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--print-config", "--policy-file", str(path))
    assert r.exit_code == 2 and "--policy-file" in r.output


def test_scenario_run_names_a_bad_policy_files_field_once(tmp_path):
    """`scenario run --policy-file` with a value the switch refuses: a usage error that names the flag once and
    the option (it once said "Invalid value for --policy-file:" twice)."""
    path = tmp_path / "bad.toml"
    path.write_text('name = "timeout"\n[parameters]\ntimeout = -1.0\n')
    r = _invoke("scenario", "run", "nominal", "--virtual", "--policy-file", str(path), "--no-plots")
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and text.count("Invalid value for --policy-file") == 1 and "timeout must be > 0" in text


def test_uav_fly_flies_a_policy_file(tmp_path):
    path = tmp_path / "tuned.toml"
    path.write_text(policy_file_text(PolicySpec("resilient", {"dwell": 3.0})))
    r = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--print-config", "--policy-file", str(path))
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["policy"] == {
        "name": "resilient",
        "options": PolicySpec("resilient", {"dwell": 3.0}).options,
    }


# ---------------------------------------------------------------------------------------------------------
# one description in real time and in the lab
# ---------------------------------------------------------------------------------------------------------


def test_every_uav_fly_flag_is_config_or_placement_and_placement_is_refused_in_virtual_time():
    import typer

    from uav_agent.cli import app as uav_app

    fly = typer.main.get_command(uav_app).commands["fly"]
    names = {p.name for p in fly.params}
    placement = names - CONFIG_PARAMS - {"edge", "log_level", "print_config"}
    assert placement <= set(VIRTUAL_REFUSES), placement - set(VIRTUAL_REFUSES)
    assert names >= CONFIG_PARAMS


def test_the_same_flags_give_the_same_config_in_real_time_and_in_the_lab(tmp_path):
    pytest.importorskip("casadi")
    flags = (
        "--duration",
        "2",
        "--wind",
        "1,0,0",
        "--gust",
        "0.5",
        "--agent-arg",
        "--policy plan --dwell 2 --sensor-rate 40",
    )
    r = _invoke(
        "scenario", "run", "nominal", "--virtual", "--quiet", "--no-plots", "--out", str(tmp_path / "v"), *flags
    )
    assert r.exit_code == 0, r.output
    virtual = json.loads((tmp_path / "v" / "config.json").read_text())
    real = run_config(
        "nominal",
        duration_s=2.0,
        wind="1,0,0",
        gust=0.5,
        agent_args=("--policy", "plan", "--dwell", "2", "--sensor-rate", "40"),
    )
    (tmp_path / "r").mkdir()
    agent_json, _ = write_configs(real, tmp_path / "r")
    handed = json.loads(agent_json.read_text())  # what `uav fly --config` is handed in real time
    assert handed == virtual["agent"]
    assert handed["wind"] == {"mean": [1.0, 0.0, 0.0], "gust_std": 0.5, "gust_tau": 2.0}
    assert handed["sensor_rate"] == 40.0 and handed["policy"]["options"]["dwell"] == 2.0
    flown = _invoke("uav", "fly", "--edge", "127.0.0.1:9", "--config", str(agent_json), "--print-config")
    assert json.loads(flown.output) == handed  # and the agent process flies exactly that


@pytest.mark.parametrize(
    "agent_arg, refused",
    [
        ("--vehicle mavlink:udpin:0.0.0.0:14540", "--vehicle"),
        ("--log run.csv", "--log"),
        ("--bind 127.0.0.1:5", "--bind"),
    ],
)
def test_virtual_time_refuses_the_flags_it_has_no_meaning_for(agent_arg, refused):
    r = _invoke("scenario", "run", "nominal", "--virtual", "--duration", "1", "--agent-arg", agent_arg)
    assert r.exit_code == 2 and refused in r.output and "virtual time" in r.output, r.output


def test_edge_serve_config_round_trips(tmp_path):
    r = _invoke("edge", "serve", "--print-config", "--rate", "25", "--estimator", "taylor", "--no-offset-free")
    assert r.exit_code == 0, r.output
    assert json.loads(_invoke("edge", "serve", "--print-config").output)["offset_free"] is True  # the default
    (tmp_path / "e.json").write_text(r.output)
    again = _invoke("edge", "serve", "--config", str(tmp_path / "e.json"), "--print-config", "--bind", "127.0.0.1:7")
    data = json.loads(again.output)
    assert data["rate_hz"] == 25.0 and data["estimator"] == "taylor" and data["port"] == 7
    assert data["offset_free"] is False
    bad = _invoke("edge", "serve", "--config", str(tmp_path / "e.json"), "--rate", "10")
    assert bad.exit_code == 2 and "--rate" in bad.output
    bad = _invoke("edge", "serve", "--print-config", "--rate", "300")
    assert bad.exit_code == 2 and "--rate" in bad.output


def test_bridges_stale_cap_is_checked_by_name():
    from uav_agent.switch import PolicyError, PolicySpec

    assert PolicySpec("bridge").options["stale_cap"] == 0.45
    assert PolicySpec("bridge", {"stale_cap": 0}).build().stale_cap == 0  # 0: a fixed bound
    with pytest.raises(PolicyError, match="stale_cap"):
        PolicySpec("bridge", {"stale_cap": 0.15})  # below bridge's bound, 0.2 s
    with pytest.raises(ConfigError, match=r"stale_bound: 0\.5 s is above the policy.s stale_cap 0\.45 s"):
        AgentConfig(policy="bridge", stale_bound=0.5)
    assert AgentConfig(policy=PolicySpec("bridge", {"stale_cap": 0}), stale_bound=0.5).stale_bound == 0.5
