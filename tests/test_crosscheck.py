"""The crosscheck's comparison and report (sans-IO: run metrics in, verdicts and tables out): the mission in every
row, the lag's growth as a metric of its own, with a bound on the real runs themselves."""

import pytest
from typer.testing import CliRunner

from experiments.cli import app
from experiments.crosscheck import (
    TABLE_HEADER,
    compare,
    regret_groups,
    regret_markdown,
    run_metrics,
    table_row,
    to_markdown,
)


def _run(seed, rmse, growth, start=20.0):
    return {
        "seed": seed,
        "ok": True,
        "rmse_m": rmse,
        "p95_error_m": rmse * 1.8,
        "max_error_m": rmse * 2.2,
        "onset_to_switch_s": None,
        "time_onboard_s": 0.0,
        "switches_to_onboard": 0,
        "switches_to_edge": 0,
        "flaps": 0,
        "lag_start_ms": start,
        "lag_end_ms": None if growth is None else start + growth,
        "lag_growth_ms": growth,
    }


def _result(real, virtual, mission="figure8", policy="edge-only"):
    return {"profile": "nominal", "policy": policy, "mission": mission, "seeds": len(real), "real": real,
            "virtual": virtual, "metrics": compare(real, virtual)}  # fmt: skip


def test_lag_growth_is_compared_and_bounded_in_real_time():
    real = [_run(1, 0.170, 88.7), _run(2, 0.160, 60.0), _run(3, 0.180, 70.0)]  # the drift of issue 23
    virtual = [_run(1, 0.050, 0.4), _run(2, 0.052, -1.0), _run(3, 0.049, 2.0)]
    rows = {r["metric"]: r for r in compare(real, virtual)}
    lag = rows["lag_growth_ms"]
    assert lag["real_median"] == pytest.approx(70.0) and lag["virtual_median"] == pytest.approx(0.4)
    assert lag["within"] is False and lag["real_within"] is False and lag["real_max_abs"] == pytest.approx(88.7)
    assert lag["paired_max_abs"] == pytest.approx(88.3)
    assert rows["rmse_m"]["within"] is False
    assert "within" not in rows["onset_to_switch_s"]  # no impairment on either side: not judged (not a miss)
    fixed = [_run(1, 0.052, 0.9), _run(2, 0.051, -3.0), _run(3, 0.050, 14.5)]  # one run's gusts: +-10 ms or more
    rows = {r["metric"]: r for r in compare(fixed, virtual)}
    assert rows["lag_growth_ms"]["within"] and rows["lag_growth_ms"]["real_within"] and rows["rmse_m"]["within"]
    assert rows["lag_growth_ms"]["real_max_abs"] == pytest.approx(14.5)
    assert rows["lag_growth_ms"]["paired_max_abs"] == pytest.approx(12.5)
    shrinking = [_run(1, 0.052, -12.0), _run(2, 0.051, -11.0), _run(3, 0.050, -30.0)]  # shrinking counts too
    assert not {r["metric"]: r for r in compare(shrinking, virtual)}["lag_growth_ms"]["real_within"]
    unknown = [_run(1, 0.052, None), _run(2, 0.051, None)]  # no run with the metric: not within
    assert not {r["metric"]: r for r in compare(unknown, virtual)}["lag_growth_ms"]["real_within"]


def test_the_report_names_the_mission_in_every_row_and_the_table_row():
    res = _result([_run(1, 0.052, 0.9), _run(2, 0.051, -3.0)], [_run(1, 0.050, 0.4), _run(2, 0.049, 1.0)], "obstacles")
    md = to_markdown(res)
    metric_rows = [line for line in md.splitlines() if line.startswith("| obstacles |")]
    assert len(metric_rows) == len(res["metrics"]) and any("lag growth (ms)" in r for r in metric_rows)
    assert "| 2 | 0.051 / 0.049 | +20.0 / +20.0 | +17.0 / +21.0 | -3.0 / +1.0 |" in md
    assert "Lag growth in real time: median -1.1 ms (real median within 10 ms: yes); largest of one run 3.0 ms; " in md
    assert "largest real - virtual of one seed 4.0 ms." in md
    assert "stalled" not in md  # no loop record said so
    res["real"][1]["loop"] = {"tick_gap_max_s": 0.66, "stall_over_s": 0.1, "stalls": 3, "stalled_s": 1.2}
    md = to_markdown(res)
    assert "control loop stalled" in md and "- seed 2: 3 gaps over 0.1 s between control ticks, 1.2 s in all" in md
    assert "- seed 1:" not in md
    row = table_row(res)
    assert row.startswith("| nominal | obstacles | edge-only | 2 | 0.051 / 0.050 (-3.9 %) | 0.113 / 0.109 |")
    assert row.endswith("| -1.1 / +0.7 | 4.0 |")
    assert TABLE_HEADER.splitlines()[0].count("|") == row.count("|")


def test_run_metrics_reads_the_summarys_lag():
    s = {"tracking": {"rmse_m": 0.05, "lag_start_ms": 21.5, "lag_end_ms": 22.4, "lag_growth_ms": 0.9}}
    m = run_metrics(s)
    assert m["rmse_m"] == 0.05 and m["lag_growth_ms"] == 0.9 and m["lag_start_ms"] == 21.5


@pytest.mark.parametrize(
    "args, flag",
    [
        (["--mission", "figure8", "--mission", "figure8"], "--mission"),
        (["--mission", "no-such-mission"], "--mission"),
        (["--policy", "timeout", "--policy", "timeout"], "--policy"),
        (["--policy", "no-such-policy"], "--policy"),
    ],
)
def test_crosscheck_refuses_bad_missions_by_name(args, flag):
    r = CliRunner().invoke(app, ["scenario", "crosscheck", "nominal", *args])
    assert r.exit_code == 2 and flag in r.output


def test_several_policies_get_their_regret_in_real_time_beside_the_lab():
    """Two policies' crosschecks: each policy's regret among them, per side, from that side's runs alone (here the
    lab ranks them the other way round, so the tables must differ)."""
    fast = [_run(s, 0.010 + 0.001 * s, 0.0) for s in (1, 2, 3)]
    slow = [_run(s, 0.020 + 0.001 * s, 0.0) for s in (1, 2, 3)]
    results = [_result(fast, slow, policy="bridge"), _result(slow, fast, policy="timeout")]
    real = {g["policy"]: g["regret"] for g in regret_groups(results, "real")}
    virtual = {g["policy"]: g["regret"] for g in regret_groups(results, "virtual")}
    assert real["bridge"]["rmse_m"]["ratio"] == pytest.approx(1.0)
    assert real["timeout"]["rmse_m"]["ratio"] == pytest.approx(0.022 / 0.012, abs=1e-4)
    assert virtual["bridge"]["rmse_m"]["ratio"] == pytest.approx(0.022 / 0.012, abs=1e-4)
    assert virtual["timeout"]["rmse_m"]["ratio"] == pytest.approx(1.0)
    text = regret_markdown(results)
    real_part, virtual_part = text.split("## Virtual time")
    assert "| figure8 | nominal | 1.00x / 1.00x | **1.83x** / **1.83x** |" in real_part
    assert "| figure8 | nominal | **1.83x** / **1.83x** | 1.00x / 1.00x |" in virtual_part
