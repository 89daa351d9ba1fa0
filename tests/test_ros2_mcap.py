"""The ROS 2 profile of the MCAP log (`uav fly --log run.mcap --mcap-profile ros2`): every channel a ROS 2 message
type whose definition is in the file, read back by ROS-independent readers (rosbags from the file's definitions
alone; mcap-ros2-support's decoder in `read_mcap`) with the CSV's values; the edge's plan as a nav_msgs/Path; a
real 10 s flight written in both formats at once."""

from __future__ import annotations

import asyncio
import io
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

from rosbags.highlevel import AnyReader
from test_mcap import _assert_same, agent_rows
from typer.testing import CliRunner

from experiments.mcap_telemetry import read_mcap
from experiments.summary import read_telemetry
from uav_agent.mcap_log import CHANNELS, FRAME_ID, log_time_ns
from uav_agent.plan import Plan
from uav_agent.ros2_log import PATH, PATH_TOPIC, Ros2McapLog, datatype
from uav_agent.telemetry import CsvLog
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
TYPES = {
    "/pose": "geometry_msgs/msg/PoseStamped",
    "/reference": "geometry_msgs/msg/PoseStamped",
    "/target": "geometry_msgs/msg/PoseStamped",
    "/velocity": "geometry_msgs/msg/TwistStamped",
    "/input": "uavedge_msgs/msg/Input",
    "/mode": "uavedge_msgs/msg/Mode",
    "/kpi": "uavedge_msgs/msg/Kpi",
    "/plan": "uavedge_msgs/msg/Plan",
    "/sinr": "uavedge_msgs/msg/Sinr",
    "/tracking": "uavedge_msgs/msg/Tracking",
    "/disturbance": "uavedge_msgs/msg/Disturbance",
}


def write_both(tmp_path, rows, plans=None):
    csv_path, mcap_path = tmp_path / "telemetry.csv", tmp_path / "telemetry.mcap"
    with open(csv_path, "w", newline="") as fc, open(mcap_path, "wb") as fm:
        csv, ros = CsvLog(fc), Ros2McapLog(fm)
        if plans is not None:
            ros.watch(plans)
        for r in rows:
            csv.write(r)
            ros.write(r)
        ros.close()
    return csv_path, mcap_path


def read_ros(path):
    """Every message as rosbags reads it with no typestore of its own: the types come from the file alone."""
    with AnyReader([Path(path)]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        defs = {c.topic: c.msgdef for c in reader.connections}
        out = [(c.topic, ts, reader.deserialize(raw, c.msgtype)) for c, ts, raw in reader.messages()]
    return types, defs, out


def test_every_channel_is_a_typed_ros2_message_with_its_definition_in_the_file(tmp_path):
    assert {spec.topic: datatype(spec) for spec in CHANNELS} == TYPES
    rows = agent_rows()
    _, mcap_path = write_both(tmp_path, rows)
    with open(mcap_path, "rb") as fh:
        from mcap.reader import make_reader

        reader = make_reader(fh)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    types, defs, messages = read_ros(mcap_path)
    assert types == TYPES
    assert all(d.data and "MSG: std_msgs/Header" in d.data for d in defs.values())  # the dependencies are in it
    by_topic: dict[str, list] = {}
    for topic, ts, msg in messages:
        by_topic.setdefault(topic, []).append((ts, msg))
    assert {t: len(v) for t, v in by_topic.items()} == dict.fromkeys(TYPES, len(rows))
    for row, (ts, pose), (_, mode), (_, vel), (_, kpi) in zip(
        rows, by_topic["/pose"], by_topic["/mode"], by_topic["/velocity"], by_topic["/kpi"]
    ):
        ns = log_time_ns(row["unix_t"])
        assert ts == ns == pose.header.stamp.sec * 10**9 + pose.header.stamp.nanosec
        assert pose.header.frame_id == FRAME_ID
        p = pose.pose.position
        assert (p.x, p.y, p.z) == (row["px"], row["py"], row["pz"])  # float64: exactly the row's
        assert (pose.pose.orientation.w, pose.pose.orientation.x) == (1.0, 0.0)
        assert (mode.mode, mode.reason, mode.u_source) == (row["mode"], row["reason"], row["u_source"])
        assert mode.verdict == (row["verdict"] or "")  # '' is unknown
        assert vel.twist.linear.x == row["vx"] and math.isnan(vel.twist.angular.z)
        assert kpi.t == row["t"] and (math.isnan(kpi.l_c) if row["l_c"] is None else True)
    assert {m.mode for _, m in by_topic["/mode"]} == {"edge", "onboard"}


def test_read_mcap_gives_the_columns_of_the_csv_from_a_ros2_file(tmp_path):
    rows = agent_rows()
    csv_path, mcap_path = write_both(tmp_path, rows)
    from_csv, from_mcap = read_telemetry(csv_path), read_telemetry(mcap_path)
    _assert_same(from_csv, from_mcap)
    assert math.isnan(from_mcap["e_window"][5]) and math.isnan(from_mcap["l_c"][6])
    assert from_mcap["offset"][7] == pytest.approx(0.125)


def test_report_draws_a_run_whose_log_is_a_ros2_mcap(tmp_path):
    pytest.importorskip("matplotlib")
    from experiments.report import PLOTS, report_run

    run = tmp_path / "run"
    run.mkdir()
    with open(run / "telemetry.mcap", "wb") as fm:
        log = Ros2McapLog(fm)
        for r in agent_rows():
            log.write(r)
        log.close()
    paths = report_run(run)
    assert sorted(p.name for p in paths) == sorted(PLOTS) and all(p.stat().st_size > 1000 for p in paths)


def test_a_ros2_file_cut_short_is_read_as_far_as_it_was_flushed(tmp_path):
    rows = agent_rows()
    buf = io.BytesIO()
    log = Ros2McapLog(buf)
    for r in rows[:40]:
        log.write(r)
    log.flush()
    for r in rows[40:]:
        log.write(r)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(buf.getvalue()[:-7])
    tel = read_mcap(cut)
    assert len(tel) == 40 and tel["t"][-1] == pytest.approx(rows[39]["t"])


def test_the_edges_plan_is_a_nav_msgs_path_stamped_in_unix_time(tmp_path):
    rows = agent_rows()[:12]
    climb = np.array(CRAZYFLIE.u_hover) + [1.0, 0.0, 0.02]
    plan = Plan(rows[0]["t"] + 0.05, 0.05, np.tile(climb, (40, 1)), 7, x_start=hover_state((0.0, 0.0, 1.0)))
    left = len(plan.inputs)
    _, mcap_path = write_both(tmp_path, rows, plans=lambda: plan)
    types, _, messages = read_ros(mcap_path)
    assert types[PATH_TOPIC] == PATH
    paths = [(ts, m) for topic, ts, m in messages if topic == PATH_TOPIC]
    assert len(paths) == 1  # one message per plan, once its whole horizon is predicted (5 inputs a row)
    ts, path = paths[0]
    times, positions = plan.predicted()
    assert len(path.poses) == len(times) == len(plan.inputs) + 1
    row = rows[math.ceil(left / 5) - 1]  # the row that completed it
    assert ts == log_time_ns(row["unix_t"])
    for tau, p, pose in zip(times, positions, path.poses):
        q = pose.pose.position
        np.testing.assert_allclose([q.x, q.y, q.z], p, rtol=0, atol=1e-12)
        stamp = pose.header.stamp.sec + pose.header.stamp.nanosec * 1e-9
        assert stamp == pytest.approx(row["unix_t"] + tau - row["t"], abs=2e-6)


def test_the_profile_flag_is_checked(tmp_path):
    from experiments.cli import app
    from uavedge.keys import write_key

    key = tmp_path / "key"
    write_key(key)
    fly = ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(key), "--mcap-profile"]
    bad = CliRunner().invoke(app, [*fly, "ros3"])
    assert bad.exit_code == 2 and "--mcap-profile" in bad.output and "ros2" in bad.output
    csv_only = CliRunner().invoke(app, [*fly, "ros2", "--log", str(tmp_path / "a.csv")])
    assert csv_only.exit_code == 2 and "--mcap-profile" in csv_only.output and "FILE.mcap" in csv_only.output
    assert not (tmp_path / "a.csv").exists()  # refused before anything is opened


@pytest.mark.slow
async def test_a_10_s_flight_in_the_ros2_profile_reads_back_as_its_csv(tmp_path):
    pytest.importorskip("casadi")
    from test_uav_udp import Edge

    from uavedge.keys import load_key, write_key

    kf = tmp_path / "key"
    write_key(kf)
    csv_path, mcap_path = tmp_path / "fly.csv", tmp_path / "fly.mcap"
    edge = await Edge(key=load_key(kf)).start()
    try:
        await asyncio.wait_for(edge.server.warm_up(), 300)  # the NMPC built (compiled if the cache is cold) first
        proc = await asyncio.create_subprocess_exec(
            UAVEDGE, "uav", "fly", "--edge", f"127.0.0.1:{edge.port}", "--key-file", str(kf), "--mission", "circle",
            "--duration", "10", "--log", str(mcap_path), "--mcap-profile", "ros2", "--log", str(csv_path),
            stderr=subprocess.PIPE,
        )  # fmt: skip
        _, err_bytes = await asyncio.wait_for(proc.communicate(), 90)
    finally:
        await edge.stop()
    err = err_bytes.decode()
    assert proc.returncode == 0, err
    stats = json.loads([line for line in err.splitlines() if '"stats"' in line][-1])
    types, _, messages = read_ros(mcap_path)
    assert types == {**TYPES, PATH_TOPIC: PATH}, json.dumps(stats)  # every channel typed, the plan's path too
    from_csv = read_telemetry(csv_path)
    assert len(from_csv) == stats["rows"] > 250
    poses = np.array(
        [[m.pose.position.x, m.pose.position.y, m.pose.position.z] for t, _, m in messages if t == "/pose"]
    )
    csv_poses = np.column_stack([from_csv["px"], from_csv["py"], from_csv["pz"]])
    np.testing.assert_allclose(poses, csv_poses, rtol=0, atol=5e-7)  # the CSV's 6 decimals
    modes = [m.mode for t, _, m in messages if t == "/mode"]
    assert modes == list(from_csv["mode"]) and "edge" in modes
    assert sum(t == PATH_TOPIC for t, _, _ in messages) > 10  # the edge's plan, several times a second
    _assert_same(from_csv, read_telemetry(mcap_path))
