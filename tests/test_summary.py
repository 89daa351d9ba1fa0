"""summary.py on synthetic telemetry: switches, time onboard, onset delay, tracking after the lead-in."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from experiments.compare import row_from_summary, to_markdown
from experiments.summary import (
    LOOP_STALL_S,
    extract_switches,
    format_telemetry,
    last_stats,
    loop_metrics,
    onset_delays,
    parse_telemetry,
    summarize,
    time_in_mode,
    tracking_metrics,
    windows_below,
)
from uavedge import missions
from uavedge.missions import by_name
from uavedge.params import E_TH_M, S_TH_DB

DT = 0.05


def synth_rows(
    duration=30.0,
    dips=((12.0, 14.0),),
    switch_delay=0.2,
    back_delay=0.3,
    offset=0.02,
    onboard_offset=0.1,
    lead_in_offset=0.0,
):
    """A circle flown with a constant radial ``offset`` (``onboard_offset`` while onboard); SINR 2 dB in each
    dip, onboard from dip start + switch_delay to dip end + back_delay."""
    mission = missions.by_name("circle")
    rows = []
    n = round(duration / DT) + 1
    for i in range(n):
        t = i * DT
        ref = mission.reference(t).p
        sinr = 20.0
        mode, reason = "edge", "ok"
        for a, b in dips:
            if a <= t < b:
                sinr = 2.0
            if a + switch_delay <= t < b + back_delay:
                mode, reason = "onboard", "sinr"
        d = onboard_offset if mode == "onboard" else offset
        if t < mission.lead_in_s:
            d += lead_in_offset
        p = ref + np.array([0.0, 0.0, d])
        rows.append(
            {
                "t": round(t, 4),
                "unix_t": 1e9 + t,
                "px": p[0],
                "py": p[1],
                "pz": p[2],
                "ref_x": ref[0],
                "ref_y": ref[1],
                "ref_z": ref[2],
                "vx": 0.0,
                "vy": 0.5,
                "vz": 0.0,
                "mode": mode,
                "reason": reason,
                "thrust": 9.81,
                "roll": 0.0,
                "pitch": 0.0,
                "l_c": 0.05,
                "l_d": 0.010 if mode == "edge" else None,
                "l_loop": 0.02,
                "k": 0,
                "e_c": 0.025,
                "e_d": 0.005,
                "e": 0.015,
                "e_window": 0.2 if mode == "onboard" else 0.015,
                "sinr_db": sinr,
                "error_m": d,
                "target_x": ref[0],
                "target_y": ref[1],
                "target_z": ref[2],
            }
        )
    return rows


def test_parse_roundtrip_with_empty_cells():
    tel = parse_telemetry(format_telemetry(synth_rows(duration=20.0)))
    assert len(tel) == 401
    assert np.isnan(tel["l_d"]).sum() > 0  # the empty cells of the onboard phase
    assert tel["mode"][0] == "edge"
    assert tel.has("sinr_db") and not tel.has("no_such_column")
    assert np.isnan(tel["no_such_column"]).all()


def test_parse_tolerates_garbage_and_empty():
    tel = parse_telemetry("t,px,mode\n0.0,1.0,edge\nbad,2.0,edge\n0.1,x,onboard\n\n")
    assert list(tel["t"]) == [0.0, 0.1]
    assert math.isnan(tel["px"][1])
    assert len(parse_telemetry("")) == 0


def test_extract_switches():
    t = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    mode = np.array(["edge", "edge", "onboard", "", "onboard", "edge"], dtype=object)
    reason = np.array(["", "", "sinr", "", "", "recovered"], dtype=object)
    assert extract_switches(t, mode, reason) == [
        {"t": 0.2, "to": "onboard", "reason": "sinr"},
        {"t": 0.5, "to": "edge", "reason": "recovered"},
    ]
    assert extract_switches(t, np.array(["edge"] * 6, dtype=object), reason) == []


def test_time_in_mode_and_windows():
    t = np.arange(0, 10.0001, 0.5)
    mode = np.where((t >= 2) & (t < 5), "onboard", "edge")
    assert time_in_mode(t, mode, "onboard", 10.0) == pytest.approx(3.0)
    sinr = np.where((t >= 1) & (t < 3), 2.0, 20.0)
    assert windows_below(t, sinr, S_TH_DB) == [(1.0, 3.0)]
    assert windows_below(t, np.full(len(t), np.nan), S_TH_DB) == []


def test_onset_delays():
    t = np.arange(0, 20.0001, 0.05)
    mode = np.where((t >= 10.2) & (t < 14.0), "onboard", "edge")
    sw = extract_switches(t, mode, np.array(["x"] * len(t), dtype=object))
    rows = onset_delays(
        [
            {"t_start": 10.0, "t_end": 13.0, "kind": "link"},
            {"t_start": 12.0, "t_end": 13.0, "kind": "sinr"},
            {"t_start": 16.0, "t_end": 17.0, "kind": "sinr"},
        ],
        sw,
        t,
        mode,
    )
    assert rows[0]["delay_s"] == pytest.approx(0.2, abs=1e-6) and rows[0]["switch_t"] == pytest.approx(10.2)
    assert rows[1]["delay_s"] == 0.0 and rows[1]["reason"] == "already onboard"
    assert rows[2]["delay_s"] is None


def test_tracking_after_lead_in():
    t = np.arange(0, 10, 0.05)
    err = np.where(t < 6.0, 5.0, 0.03)
    m = tracking_metrics(t, err, 6.0)
    assert m["rmse_m"] == pytest.approx(0.03) and m["max_error_m"] == pytest.approx(0.03)
    assert tracking_metrics(t, err, 0.0)["max_error_m"] == pytest.approx(5.0)
    assert tracking_metrics(t, err, 100.0)["rmse_m"] is None


def test_summarize_synthetic_run():
    rows = synth_rows(duration=30.0, dips=((10.0, 12.0), (20.0, 22.0)), lead_in_offset=3.0)
    tel = parse_telemetry(format_telemetry(rows))
    s = summarize(
        tel,
        profile="paper-sinr",
        policy="resilient",
        mission=by_name("circle"),
        mission_name="circle",
        duration_s=30.0,
        seed=1,
        counters={"edge": {"event": "stats", "solve_ms_p50": 4.0, "solve_ms_p99": 9.0}},
    )
    json.dumps(s)  # serialisable
    assert s["switches_to_onboard"] == 2 and s["switches_to_edge"] == 2
    assert [sw["to"] for sw in s["switches"]] == ["onboard", "edge", "onboard", "edge"]
    assert s["switches"][0]["t"] == pytest.approx(10.2) and s["switches"][0]["reason"] == "sinr"
    assert s["time_onboard_s"] == pytest.approx(2 * 2.1, abs=0.06)
    # the lead-in's 3 m offset is excluded; after it: 0.02 m on edge, 0.1 m onboard
    assert s["tracking"]["max_error_m"] == pytest.approx(0.1, abs=1e-6)
    assert 0.02 < s["tracking"]["rmse_m"] < 0.1
    # the SINR dips come from the telemetry when no profile windows are given
    assert [(d["t_start"], d["delay_s"]) for d in s["impairments"]] == [
        (10.0, pytest.approx(0.2)),
        (20.0, pytest.approx(0.2)),
    ]
    assert s["mpc"] == {"solve_ms_p50": 4.0, "solve_ms_p99": 9.0, "solve_ms_max": None}
    assert s["latency"]["l_d_p50_ms"] == pytest.approx(10.0)
    assert s["error_estimate"]["first_cross_t"] == pytest.approx(10.2) and E_TH_M == 0.15
    assert s["ok"] is True and s["profile"] == "paper-sinr" and s["seed"] == 1
    assert s["loop"]["stalls"] == 0 and s["loop"]["tick_gap_max_s"] < LOOP_STALL_S  # a regular loop


def test_a_stalled_control_loop_is_recorded_and_named_in_the_compare_table():
    rows = synth_rows(duration=20.0, dips=())
    kept = [r for r in rows if not (8.0 < r["t"] < 8.4) and not (15.0 < r["t"] < 15.15)]  # two gaps in the ticks
    s = summarize(parse_telemetry(format_telemetry(kept)), profile="nominal", policy="plan", seed=2, duration_s=20.0)
    assert s["loop"]["stalls"] == 2 and s["loop"]["tick_gap_max_s"] == pytest.approx(0.4, abs=0.01)
    assert s["loop"]["stalled_s"] == pytest.approx(0.4 + 0.15, abs=0.01)
    text = to_markdown([row_from_summary(s)])
    assert "nominal / plan / seed 2: 2 gaps over 0.1 s between control ticks" in text and "stalled" in text
    assert "stalled" not in to_markdown([row_from_summary({**s, "loop": loop_metrics(np.arange(0, 20, 0.02))})])
    # a loop flown at 8 Hz ticks every 125 ms: that is its period, not a stall
    assert loop_metrics(np.arange(0, 20, 0.125))["stalls"] == 0


def test_summarize_uses_mission_reference_not_logged_ref():
    rows = synth_rows(duration=12.0, dips=())
    for r in rows:  # a wrong logged reference must not fool the metric
        r["ref_x"] = 99.0
    s = summarize(parse_telemetry(format_telemetry(rows)), mission=by_name("circle"), duration_s=12.0)
    assert s["tracking"]["max_error_m"] == pytest.approx(0.02, abs=1e-6)
    s2 = summarize(parse_telemetry(format_telemetry(rows)), mission=None, duration_s=12.0)
    assert s2["tracking"]["max_error_m"] > 90


def test_summarize_drops_rows_outside_mission():
    rows = synth_rows(duration=12.0, dips=())
    rows.insert(0, dict(rows[0], t=-1.0, mode="onboard"))
    s = summarize(parse_telemetry(format_telemetry(rows)), mission=by_name("circle"), duration_s=10.0)
    assert s["switches"] == [] and s["initial_mode"] == "edge"
    assert s["rows"] == 201


def test_last_stats():
    log = "\n".join(
        [
            "starting",
            '{"event": "ready", "bind": "127.0.0.1:1"}',
            '{"event": "stats", "n": 1}',
            '{"event": "stats", "n": 2',
            '{"event": "stats", "n": 3}',
            "bye",
        ]
    )
    assert last_stats(log) == {"event": "stats", "n": 3}
    assert last_stats("nothing here\n{not json") is None
