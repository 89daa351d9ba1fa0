"""MCAP telemetry: the channels, their JSON schemas and one message per row per channel; the reader gives the
CSV reader's columns back; `report` and `read_telemetry` take either format; `uav fly --log` writes both of
one run with the same rows."""

from __future__ import annotations

import asyncio
import io
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mcap")

from mcap.reader import make_reader
from test_uav_agent import engaged_core, step_until

from experiments.mcap_telemetry import read_mcap
from experiments.summary import TEXT_COLUMNS, read_telemetry
from uav_agent.mcap_log import CHANNELS, FRAME_ID, McapLog, covered_columns, log_time_ns
from uav_agent.telemetry import CsvLog
from uavedge.telemetry import ALL_COLUMNS

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))


def agent_rows():
    """Real rows of the agent core: on the edge (KPIs filled on command ticks), then onboard after the commands
    stop (reason deadline), with a SINR value and a few unknowns (None, NaN, inf) mixed in."""
    core, _, rows = engaged_core()
    rows = rows + step_until(core, 2.0)
    for i, r in enumerate(rows):
        r["sinr_db"] = 20.0 - 0.1 * i if i % 3 else None
    rows[5]["e_window"] = math.nan
    rows[6]["l_c"] = math.inf
    rows[7]["offset"] = np.float64(0.125)
    return [r for r in rows if r["t"] >= 0]


def write_both(tmp_path, rows):
    csv_path, mcap_path = tmp_path / "telemetry.csv", tmp_path / "telemetry.mcap"
    with open(csv_path, "w", newline="") as fc, open(mcap_path, "wb") as fm:
        csv, mcap = CsvLog(fc), McapLog(fm)
        for r in rows:
            csv.write(r)
            mcap.write(r)
        mcap.close()
    return csv_path, mcap_path


def test_every_column_is_on_exactly_one_channel():
    assert covered_columns() == set(ALL_COLUMNS)
    carried = [c for ch in CHANNELS for c in ch.columns if c != "t"]
    assert len(carried) == len(set(carried))  # t (the mission time) is on every plain channel; nothing else twice
    assert {ch.topic for ch in CHANNELS if ch.pose} == {"/pose", "/reference", "/target"}


def test_one_message_per_row_per_channel_with_json_schemas(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    rows = agent_rows()
    _, mcap_path = write_both(tmp_path, rows)
    with open(mcap_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items()}
        assert counts == {ch.topic: len(rows) for ch in CHANNELS}
        assert {s.name for s in summary.schemas.values()} >= {"foxglove.PoseInFrame", "uavedge.Kpi", "uavedge.Mode"}
        assert all(s.encoding == "jsonschema" for s in summary.schemas.values())
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        seen: dict[str, int] = {}
        for schema, channel, msg in reader.iter_messages(log_time_order=False):
            data = json.loads(msg.data)
            jsonschema.validate(data, json.loads(schema.data))
            row = rows[msg.sequence]
            assert msg.log_time == msg.publish_time == log_time_ns(row["unix_t"])
            if channel.topic == "/pose":
                assert data["frame_id"] == FRAME_ID
                assert data["pose"]["position"]["x"] == pytest.approx(row["px"])
                assert data["timestamp"]["sec"] * 10**9 + data["timestamp"]["nsec"] == msg.log_time
            if channel.topic == "/mode":
                assert (data["mode"], data["reason"]) == (row["mode"], row["reason"])
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
        assert seen == {ch.topic: len(rows) for ch in CHANNELS}
    metadata = list(make_reader(open(mcap_path, "rb")).iter_metadata())  # noqa: SIM115 - read once
    assert metadata and "x east" in metadata[0].metadata["frame"]


def _assert_same(a, b):
    assert len(a) == len(b) > 0
    for name in ALL_COLUMNS:
        x, y = a[name], b[name]
        if name in TEXT_COLUMNS:
            assert list(x) == list(y), name
        else:
            assert np.array_equal(np.isnan(x), np.isnan(y)), name
            # the CSV's cells: 6 decimals, 3 beyond 1e6; a value exactly halfway (a latency is a difference of unix
            # times, a multiple of their 2**-22 s spacing, and one in 2**15 is a multiple of 1/128 s, 0.0234375 s
            # say) is rounded by half a unit, which a float difference puts a hair over it
            atol = (5e-4 if name == "unix_t" else 5e-7) * (1 + 1e-9)
            assert np.allclose(x[~np.isnan(x)], y[~np.isnan(y)], atol=atol, rtol=0), name


def test_read_mcap_gives_the_columns_of_the_csv(tmp_path):
    rows = agent_rows()
    csv_path, mcap_path = write_both(tmp_path, rows)
    from_csv, from_mcap = read_telemetry(csv_path), read_telemetry(mcap_path)  # dispatch on the suffix
    _assert_same(from_csv, from_mcap)
    assert set(from_mcap["mode"]) == {"edge", "onboard"} and "deadline" in set(from_mcap["reason"])
    assert math.isnan(from_mcap["e_window"][5]) and math.isnan(from_mcap["l_c"][6])
    assert from_mcap["offset"][7] == pytest.approx(0.125)
    assert read_mcap(mcap_path).cols.keys() == from_csv.cols.keys()


def test_report_reads_mcap_when_there_is_no_csv(tmp_path):
    pytest.importorskip("matplotlib")
    from experiments.report import PLOTS, report_run

    run = tmp_path / "run"
    run.mkdir()
    with open(run / "telemetry.mcap", "wb") as fm:
        log = McapLog(fm)
        for r in agent_rows():
            log.write(r)
        log.close()
    paths = report_run(run)
    assert sorted(p.name for p in paths) == sorted(PLOTS) and all(p.stat().st_size > 1000 for p in paths)


def test_a_file_cut_short_is_read_as_far_as_it_was_flushed(tmp_path):
    rows = agent_rows()
    buf = io.BytesIO()
    log = McapLog(buf)
    for r in rows[:40]:
        log.write(r)
    log.flush()  # the agent flushes every 0.5 s
    for r in rows[40:]:
        log.write(r)  # ... then it is killed: no summary, the last chunk unwritten
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(buf.getvalue()[:-7])
    tel = read_mcap(cut)
    assert len(tel) == 40 and tel["t"][-1] == pytest.approx(rows[39]["t"])


async def test_the_cli_writes_csv_and_mcap_of_one_run(tmp_path):
    pytest.importorskip("casadi")
    from test_uav_udp import Edge

    from uavedge.keys import load_key, write_key

    kf = tmp_path / "key"
    write_key(kf)
    csv_path, mcap_path = tmp_path / "fly.csv", tmp_path / "fly.mcap"
    edge = await Edge(key=load_key(kf)).start()
    try:
        proc = await asyncio.create_subprocess_exec(
            UAVEDGE,
            "uav",
            "fly",
            "--edge",
            f"127.0.0.1:{edge.port}",
            "--key-file",
            str(kf),
            "--mission",
            "hover",
            "--duration",
            "2",
            "--log",
            str(mcap_path),
            "--log",
            str(csv_path),
            stderr=subprocess.PIPE,
        )
        _, err_bytes = await asyncio.wait_for(proc.communicate(), 60)
    finally:
        await edge.stop()
    err = err_bytes.decode()
    assert proc.returncode == 0, err
    stats = json.loads([line for line in err.splitlines() if '"stats"' in line][-1])
    from_csv, from_mcap = read_telemetry(csv_path), read_telemetry(mcap_path)
    _assert_same(from_csv, from_mcap)
    assert len(from_mcap) == stats["rows"] > 50
    assert stats["vehicle"] == "sim" and stats["setpoints_tx"] == stats["ticks"]
    with open(mcap_path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert set(summary.statistics.channel_message_counts.values()) == {stats["rows"]}
    assert abs(time.time() - from_mcap["unix_t"][-1]) < 60  # log times are unix time
