"""`uavedge bench live`: the tick jitter it reports, its table, and one short real run of its three modes (no
timing asserted: the figures are the benchmark's to print)."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from experiments.bench_live import MODES, format_live, tick_jitter


def test_tick_jitter_is_the_distance_of_each_interval_from_the_period():
    t = [0.0, 0.02, 0.041, 0.060, 0.095, 0.110]  # intervals 20, 21, 19, 35 (late), 15 ms
    j = tick_jitter(t, 0.02)
    assert j["ticks"] == 6 and j["late_ticks"] == 1
    assert j["jitter_ms"] == pytest.approx([0.0, 1.0, 1.0, 15.0, 5.0], abs=1e-9)
    assert j["jitter_ms_p50"] == pytest.approx(1.0) and j["jitter_ms_max"] == pytest.approx(15.0)
    assert tick_jitter([1.0], 0.02) == {"ticks": 1, "jitter_ms": [], "late_ticks": 0}


def test_the_table_puts_the_three_modes_side_by_side():
    mode = {
        "ticks": 1500, "jitter_ms_p50": 0.1, "jitter_ms_p99": 0.5, "jitter_ms_max": 2.0,
        "jitter_ms_p99_by_round": [0.5], "late_ticks": 0, "cpu_s": [1.0], "rss_mb_max": 60.0,
        "rss_mb_growth": 0.5, "send_queue_kb_max": 0.0, "client_messages": [], "client_bytes": [], "rows": [500],
        "ticks_edge": [490],
    }  # fmt: skip
    result = {
        "seconds": 10.0, "rounds": 3, "control_rate_hz": 50.0, "mission": "circle", "load_avg_start": [0.5, 0, 0],
        "load_avg_end": [0.6, 0, 0], "cpus": 2,
        "modes": {
            "none": mode, "reader": {**mode, "p99_ratio_to_none": 1.0}, "stalled": {**mode, "p99_ratio_to_none": 1.1}
        },
    }  # fmt: skip
    table = format_live(result)
    assert all(m in table for m in MODES) and "1.10" in table and "load 0.50 -> 0.60" in table


@pytest.mark.slow
def test_one_short_round_of_the_three_modes():
    pytest.importorskip("casadi")
    pytest.importorskip("foxglove")
    pytest.importorskip("websockets")
    from experiments.cli import app

    r = CliRunner().invoke(app, ["bench", "live", "--seconds", "2", "--rounds", "1", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.output)
    assert set(out["modes"]) == set(MODES)
    for name, m in out["modes"].items():
        assert m["ticks"] > 50 and m["jitter_ms_p99"] is not None, name  # every mode flew its 2 s at 50 Hz
    assert out["modes"]["reader"]["client_messages"][0] > 50 * 10  # the reader got every row's channels
    assert out["modes"]["none"]["client_messages"] == []
