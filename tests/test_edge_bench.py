"""The benchmarks' own logic (figures are printed by `uavedge bench`, not asserted here)."""

import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from experiments.bench import _fleet_figures, _missed_slots, format_edge, format_mpc
from uav_agent.agent import CommandRecord

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))


def test_missed_slots_counts_gaps():
    p = 0.05
    times = [0.05 * k for k in range(1, 21)]  # one command per slot over 1 s
    assert _missed_slots(times, 0.0, 1.0, p) == (0, 20)
    holes = [t for i, t in enumerate(times) if i not in (5, 6, 12)]
    assert _missed_slots(holes, 0.0, 1.0, p) == (3, 20)
    jitter = [t + (0.01 if i % 2 else -0.01) for i, t in enumerate(times)]
    assert _missed_slots(jitter, 0.0, 1.0, p)[0] == 0  # +-10 ms jitter is not a miss (gaps < 1.5 periods)


def test_a_slot_late_only_on_arrival_is_missed_on_arrival_not_at_the_edge():
    # the edge sent every 50 ms; the load generator took three of them 120 ms late (its loop was busy)
    sent = [0.05 * k for k in range(1, 41)]
    late = {10: 0.12, 11: 0.08, 25: 0.12}
    cmds = [CommandRecord(t + 0.001 + late.get(i, 0.0), "fresh", "ok", 1.0, 0.03, t) for i, t in enumerate(sent)]
    cmds.sort(key=lambda c: c.t_arrival)
    stats = {"state_bytes_tx": 0, "states_tx": 0, "command_bytes_rx": 0, "commands_rx": 0}
    res = SimpleNamespace(core=SimpleNamespace(stats=stats, commands=cmds, sync_rtts=[]))
    f = _fleet_figures([res], 0.0, 2.0, 2.0)
    assert f["missed"] > 0 and f["missed_at_edge_share"] == 0.0
    assert f["arrival_after_send_ms_p50"] == 1.0 and f["arrival_after_send_ms_p99"] > 100
    # a slot the edge itself skipped is missed on both
    skipped = [c for c in cmds if c.t_gen not in (sent[30], sent[31])]
    f = _fleet_figures(
        [SimpleNamespace(core=SimpleNamespace(stats=stats, commands=skipped, sync_rtts=[]))], 0.0, 2.0, 2.0
    )
    assert f["missed_at_edge_share"] == 2 / 40 and f["missed"] >= 2


def test_no_commands_misses_every_slot():
    missed, expected = _missed_slots([], 0.0, 1.0, 0.05)
    assert expected == 20 and missed == 19  # the window edges bound one 20-slot gap


def test_bench_mpc_json_shape():
    pytest.importorskip("casadi")
    r = subprocess.run(
        [UAVEDGE, "bench", "mpc", "--horizon", "10", "--seconds", "7", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["fast"] == "rti" and out["reference"] == "ipopt"
    for name in ("rti", "ipopt"):
        s = out["solvers"][name]
        assert {"median_ms", "p99_ms", "max_ms", "rmse_m"} <= set(s)
        assert s["failed"] == 0
    assert "p99_speedup" in out and "rti" in format_mpc(out)


def test_bench_mpc_with_keepout_zones():
    pytest.importorskip("casadi")
    r = subprocess.run(
        [UAVEDGE, "bench", "mpc", "--mission", "obstacles", "--horizon", "12", "--seconds", "5", "--json"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["mission"] == "obstacles" and out["zones"] == 3
    for s in out["solvers"].values():
        assert s["keepout_max_depth_m"] is not None and s["failed"] == 0
    bad = subprocess.run([UAVEDGE, "bench", "mpc", "--mission", "loop"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "--mission" in bad.stderr


def test_format_edge_table():
    run = {
        "uavs": 3,
        "commands_per_s": 60.0,
        "missed_deadline_share": 0.0,
        "solve_ms_p50": 1.0,
        "solve_ms_p99": 2.0,
        "latency_ms_p50": 3.0,
        "latency_ms_p99": 4.0,
        "meets_target": True,
        "solver": "rti",
        "horizon": 40,
        "load_avg": [0.1, 0.1, 0.1],
        "cpus": 2,
    }
    text = format_edge({"max_uavs": 3, "target": "missed deadlines < 1%", "runs": [run]})
    assert "largest M" in text and "yes" in text


def test_bench_flags_are_validated():
    r = subprocess.run([UAVEDGE, "bench", "edge", "--uavs", "0"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--uavs" in r.stderr


def test_format_edge_shows_workers_cpu_per_command_and_uavs_per_core():
    base = {
        "uavs": 4, "commands_per_s": 80.0, "missed_deadline_share": 0.0, "solve_ms_p50": 1.0, "solve_ms_p99": 2.0,
        "latency_ms_p50": 3.0, "latency_ms_p99": 4.0, "meets_target": True, "solver": "rti", "horizon": 40,
        "load_avg": [0.1, 0.1, 0.1], "cpus": 2,
    }  # fmt: skip
    runs = [
        {**base, "workers": 1, "edge_cpu_ms_per_command": 2.5, "uavs_per_core": 20.0},
        {**base, "workers": 2, "edge_cpu_ms_per_command": 2.6, "uavs_per_core": 19.2},
    ]
    text = format_edge({"uavs": 4, "compare_workers": [1, 2], "runs": runs})
    assert "UAVs/core" in text and "19.2 UAVs at 20 Hz per core" in text and "W = 2, M = 4" in text
    assert "busy cores" not in text  # not measured in these rows
    runs[1].update(edge_cpu_cores=0.21, clients_cpu_cores=0.35)
    assert "W = 2, M = 4: busy cores, edge 0.21 + clients 0.35 of 2" in format_edge({"runs": runs})


def _bench_edge_json(*args):
    """`uavedge bench edge ARGS --json`, which must succeed: its JSON."""
    r = subprocess.run([UAVEDGE, "bench", "edge", *args, "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


@pytest.mark.slow
def test_bench_edge_compares_worker_counts_side_by_side():
    pytest.importorskip("casadi")
    out = _bench_edge_json("--uavs", "3", "--seconds", "2", "--horizon", "10", "--compare-workers", "1,2")
    assert out["compare_workers"] == [1, 2] and [x["workers"] for x in out["runs"]] == [1, 2]
    for x in out["runs"]:
        assert x["edge"]["workers"] == x["workers"] and x["commands_per_s"] > 0
        assert x["edge_cpu_ms_per_command"] > 0 and x["uavs_per_core"] > 0
        assert 0.0 <= x["missed_deadline_share"] <= 1.0
        # the load each side put on the machine: busy cores, at most the machine's (the clients' is this bench's)
        assert 0 < x["edge_cpu_cores"] <= x["cpus"] and 0 < x["clients_cpu_cores"] <= x["cpus"]
        # the CPU per command and the edge's busy cores are one measurement: cores = ms/cmd x commands/s
        assert x["edge_cpu_cores"] == pytest.approx(x["edge_cpu_ms_per_command"] * x["commands_per_s"] / 1e3, rel=0.05)


@pytest.mark.slow
def test_bench_edge_compares_where_the_solves_run_side_by_side():
    """`--compare-solvers rti,rti:pool`: the same solver with its solves on the edge's event loop (auto, for the
    compiled step) and in its solver threads, interleaved; each row says where its solves ran."""
    pytest.importorskip("casadi")
    from edge_service import codegen

    out = _bench_edge_json("--uavs", "2", "--seconds", "1", "--horizon", "10", "--compare-solvers", "rti,rti:pool")
    auto, pool = out["runs"]
    assert [auto["label"], pool["label"]] == ["rti", "rti:pool"] and auto["solver"] == pool["solver"] == "rti"
    assert auto["solves"] == "auto" and pool["solves"] == "pool"
    assert pool["runs"][0]["solves_on_loop"] == 0 and set(out["edge_cpu_ratio_vs_rti:pool"]) == {"rti", "rti:pool"}
    text = format_edge(out)
    assert "rti (pool)" in text  # the forced row
    if codegen.find_compiler() is not None:  # the compiled step: on the loop, and the auto row says so
        assert auto["runs"][0]["solves_on_loop"] > 0 and "rti (loop)" in text


def test_bench_edge_worker_flags_are_validated():
    for args, flag in (
        (["--compare-solvers", "rti:threads,rti-sx"], "--compare-solvers"),
        (["--compare-solvers", "rti,rti"], "--compare-solvers"),
        (["--compare-workers", "one,two"], "--compare-workers"),
        (["--compare-workers", "1,2", "--find-max"], "--compare-workers"),
        (["--workers", "0"], "--workers"),
    ):
        r = subprocess.run([UAVEDGE, "bench", "edge", *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and flag in r.stderr, (args, r.stderr)


def test_the_labs_solve_time_is_the_committed_bench_median(tmp_path):
    """The lab's default solve time is read from one committed `bench mpc --json` result (the default solver's
    median), or is 'measured' with the reason where that file is absent or unreadable."""
    from experiments import solve_time

    good = tmp_path / "mpc.json"
    good.write_text(json.dumps({"fast": "rti", "solvers": {"rti": {"median_ms": 0.4}, "ipopt": {"median_ms": 5.0}}}))
    assert solve_time.bench_solve_time(good)[0] == pytest.approx(0.0004)
    assert solve_time.bench_solve_time(tmp_path / "absent.json")[0] == "measured"
    bad = tmp_path / "bad.json"
    bad.write_text("")
    value, why = solve_time.bench_solve_time(bad)
    assert value == "measured" and "bad.json" in why
    committed = json.loads(solve_time.BENCH_FILE.read_text())
    default_s = solve_time.DEFAULT_SOLVE_S
    assert default_s == pytest.approx(committed["solvers"][committed["fast"]]["median_ms"] / 1e3)
