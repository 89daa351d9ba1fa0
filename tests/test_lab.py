"""The virtual-time lab on the real parts: reproducible runs, the sweep's statistics and outputs, Dask, and bad
input refused by name. (Its speed is a benchmark: `uavedge bench lab`.)"""

import json
import math

import pytest

pytest.importorskip("casadi")

from typer.testing import CliRunner

from experiments.cli import app
from experiments.config import run_config
from experiments.lab import run_virtual
from experiments.sweep import (
    bootstrap_ci,
    flaps,
    run_one,
    run_sweep,
    specs_for,
    summarize_group,
    to_markdown,
    write_outputs,
)

DURATION = 12.0  # blackout's outage is 10-13 s: a short run still sees its onset


def _cfg(tmp_path, name, **kw):
    base = {"policy": "resilient", "duration_s": DURATION, "seed": 3, "plots": False}
    return run_config("blackout", out_dir=tmp_path / name, **{**base, **kw})


def _broken(seed):
    """A run that fails in its worker (a solve time that is no number: RunConfig refuses it there)."""
    cfg = specs_for(["blackout"], ["timeout"], ["circle"], 1, duration_s=2.0)[0].replace(seed=seed)
    cfg.solve_time = "soon"
    return cfg


def test_same_seed_same_flags_byte_identical_telemetry(tmp_path):
    a = run_virtual(_cfg(tmp_path, "a"))
    b = run_virtual(_cfg(tmp_path, "b"))
    assert (tmp_path / "a" / "telemetry.csv").read_bytes() == (tmp_path / "b" / "telemetry.csv").read_bytes()
    for s in (a, b):
        s.pop("run_dir")
    assert a == b and a["clock"] == "virtual" and a["ok"], a["errors"]
    other = run_virtual(_cfg(tmp_path, "c", seed=4))
    assert (tmp_path / "c" / "telemetry.csv").read_bytes() != (tmp_path / "a" / "telemetry.csv").read_bytes()
    assert other["ok"]


def test_the_virtual_run_is_the_scenario_run(tmp_path):
    s = run_virtual(_cfg(tmp_path, "r"))
    on_disk = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert on_disk["switches"] == s["switches"] and on_disk["clock"] == "virtual"
    (loss,) = s["impairments"]
    assert loss["t_start"] == 10 and loss["delay_s"] is not None and loss["delay_s"] <= 0.3
    assert {c["name"]: c["passed"] for c in s["checks"]}["ok"]
    assert set(s["counters"]) == {"edge", "relay", "uav"}
    assert s["counters"]["relay"]["uplink"]["dropped_loss"] > 0  # the profile's real engine dropped the outage
    assert s["counters"]["edge"]["commands_tx"] > 150


def test_measured_solve_time_charges_the_solves(tmp_path):
    s = run_virtual(_cfg(tmp_path, "m", duration_s=4.0, solve_time="measured"))
    assert s["ok"] and s["solve_time"] == "measured"
    assert s["counters"]["edge"]["solve_ms_p50"] != pytest.approx(1.25)  # not the fixed default


def test_flaps_count_returns_undone_within_a_second():
    sw = [
        {"t": 1.0, "to": "onboard"},
        {"t": 2.0, "to": "edge"},
        {"t": 2.5, "to": "onboard"},
        {"t": 5.0, "to": "edge"},
        {"t": 6.5, "to": "onboard"},
    ]
    assert flaps(sw) == 1


def test_bootstrap_ci_brackets_the_mean_and_is_reproducible():
    vals = [0.1 * k for k in range(20)]
    lo, hi = bootstrap_ci(vals)
    assert lo < sum(vals) / len(vals) < hi and bootstrap_ci(vals) == (lo, hi)
    assert bootstrap_ci([]) is None and bootstrap_ci([2.0]) == (2.0, 2.0)
    assert bootstrap_ci([1.0, None, math.nan, 3.0]) is not None


def test_a_failed_run_is_reported_with_its_seed():
    r = run_one(_broken(9))
    assert r["seed"] == 9 and r["error"] and "solve_time" in r["error"] and r["rmse_m"] is None


def _run(mission, **metrics):
    base = dict.fromkeys(("rmse_m", "p95_error_m", "max_error_m", "onset_to_switch_s", "time_onboard_s"), 0.02)
    base.update(switches_to_onboard=0, switches_to_edge=0, flaps=0)
    return {"profile": "nominal", "policy": "edge-only", "mission": mission, "seed": 1, "error": None,
            "passed": True, **base, **metrics}  # fmt: skip


def test_zone_and_route_metrics_are_summarized_where_the_mission_has_them():
    inside = _run("obstacles", keepout_violation_s=0.4, keepout_max_depth_m=0.1, route_progress=0.8)
    zones = summarize_group(
        [_run("obstacles", keepout_violation_s=0.0, keepout_max_depth_m=0.0, route_progress=1.0), inside]
    )
    circle = summarize_group([_run("circle", keepout_violation_s=None, keepout_max_depth_m=None, route_progress=None)])
    assert zones["metrics"]["keepout_violation_s"]["mean"] == pytest.approx(0.2)
    assert zones["metrics"]["route_progress"]["mean"] == pytest.approx(0.9)
    assert "keepout_violation_s" not in circle["metrics"] and "route_progress" not in circle["metrics"]
    md = to_markdown({"groups": [zones, circle], "runs": [], "runs_per_s": 1.0})
    assert "in a zone (s)" in md and "route flown" in md


def test_sweep_groups_and_outputs(tmp_path):
    specs = specs_for(["blackout"], ["resilient", "timeout"], ["circle"], 2, duration_s=DURATION)
    specs.append(_broken(5))
    seen = []
    result = run_sweep(specs, jobs=2, on_run=lambda r, done, total: seen.append((done, total)))
    assert seen[-1] == (5, 5) and result["runs_per_s"] > 0
    groups = {(g["policy"], g["mission"]): g for g in result["groups"]}
    g = groups[("resilient", "circle")]
    assert g["n"] == 2 and g["pass_rate"] == 1.0 and not g["failed"]
    for name in (
        "rmse_m",
        "p95_error_m",
        "max_error_m",
        "onset_to_switch_s",
        "time_onboard_s",
        "switches_to_onboard",
        "switches_to_edge",
        "flaps",
    ):
        m = g["metrics"][name]
        assert set(m) >= {"mean", "ci95", "median"} and m["ci95"][0] <= m["mean"] <= m["ci95"][1]
    assert groups[("timeout", "circle")]["failed"][0]["seed"] == 5
    # resilient goes onboard within 0.3 s, the 1 s timeout near 1 s
    assert (
        g["metrics"]["onset_to_switch_s"]["ci95"][1]
        < groups[("timeout", "circle")]["metrics"]["onset_to_switch_s"]["ci95"][0]
    )
    paths = write_outputs(result, tmp_path, plots=True)
    data = json.loads(paths["json"].read_text())
    assert set(data) >= {"runs", "groups", "runs_per_s"} and len(data["runs"]) == 5
    assert "| blackout | resilient | circle | 2 |" in paths["md"].read_text()
    assert paths["csv"].read_text().count("\n") == 6
    assert (tmp_path / "plots" / "onset_to_switch_s.png").is_file()


def test_sweep_on_a_dask_cluster():
    distributed = pytest.importorskip("distributed")
    specs = specs_for(["blackout"], ["resilient"], ["circle"], 2, duration_s=3.0)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as c:
        result = run_sweep(specs, scheduler=c.scheduler_address)
    assert len(result["runs"]) == 2 and all(r["error"] is None for r in result["runs"])
    assert result["scheduler"] == c.scheduler_address


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--profile", "no-such", "--policy", "resilient"], "--profile"),
        (["--profile", "blackout", "--policy", "bogus"], "--policy"),
        (["--profile", "blackout", "--policy", "resilient", "--mission", "loop"], "--mission"),
        (["--profile", "blackout", "--policy", "resilient", "--seeds", "0"], "--seeds"),
        (["--profile", "blackout", "--policy", "resilient", "--solve-time", "soon"], "--solve-time"),
        (["--profile", "blackout", "--policy", "resilient", "--scheduler", "nowhere"], "--scheduler"),
    ],
)
def test_sweep_refuses_bad_input_by_name(args, flag):
    r = CliRunner().invoke(app, ["scenario", "sweep", *args])
    assert r.exit_code == 2 and flag in r.output, r.output


def test_run_virtual_from_the_cli(tmp_path):
    r = CliRunner().invoke(
        app,
        [
            "scenario",
            "run",
            "blackout",
            "--virtual",
            "--duration",
            "4",
            "--quiet",
            "--no-plots",
            "--out",
            str(tmp_path / "v"),
        ],
    )
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "v" / "summary.json").read_text())["clock"] == "virtual"
