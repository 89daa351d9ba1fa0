"""Telemetry that survives a crash (issue 20, finding 2): the agent flushes its logs by time (at least every
0.5 s, not every 50 rows: at 8 Hz of control that was 6 s), the MCAP writer closes a chunk at each flush (mcap >= 1.5,
pinned), and a CSV row cut by the kill is dropped by the reader, never padded. ``uavedge report`` and mcap's own
reader read both files of a SIGKILLed flight."""

from __future__ import annotations

import asyncio
import math
import re
import signal
import socket
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
from test_summary import synth_rows
from waiting import json_event

from experiments.summary import format_telemetry, parse_telemetry, read_telemetry
from uavedge.keys import write_key

ROOT = Path(__file__).resolve().parents[1]
UAVEDGE = str(Path(sys.executable).with_name("uavedge"))


def test_a_row_cut_by_a_kill_is_dropped_not_padded():
    rows = synth_rows(duration=2.0)
    text = format_telemetry(rows)
    last = text.rstrip("\n").rsplit("\n", 1)[1]
    k = last.index(",") + 4  # inside the second cell (px), three characters of its number written
    cut = text[: len(text) - len(last) - 1] + "\n" + last[:k]
    tel = parse_telemetry(cut)
    whole = parse_telemetry(text)
    assert len(tel) == len(whole) - 1 and tel.dropped_rows == 1
    assert np.array_equal(tel["px"], whole["px"][:-1])
    # a cut exactly at a cell boundary, or a row of the wrong width in the middle, is dropped too
    assert len(parse_telemetry(text[: len(text) - len(last) - 1] + "\n" + last[: last.index(",")])) == len(tel)
    lines = text.split("\n")
    lines[3] = lines[3].rsplit(",", 5)[0]
    short = parse_telemetry("\n".join(lines))
    assert len(short) == len(whole) - 1 and short.dropped_rows == 1
    assert len(parse_telemetry(text)) == len(whole) and whole.dropped_rows == 0  # a whole file: nothing dropped
    assert len(parse_telemetry(text.split("\n")[0][:10])) == 0  # the header itself cut


def test_pyproject_asks_for_an_mcap_with_a_public_flush():
    pytest.importorskip("mcap")
    from mcap.writer import Writer

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    (req,) = [r for r in extras["mcap"] if r.startswith("mcap")]
    low = re.search(r">=\s*([0-9.]+)", req)
    assert low is not None and tuple(int(x) for x in low.group(1).split(".")) >= (1, 5), req
    assert callable(getattr(Writer, "flush", None))


def _mcap_own_reader(path: Path) -> list[int]:
    """The /pose log times (ns) that mcap's own streaming reader gets from a file cut short, up to where it is cut."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader

    times: list[int] = []
    with open(path, "rb") as fh:
        try:
            for _, channel, msg in NonSeekingReader(fh).iter_messages(log_time_order=False):
                if channel.topic == "/pose":
                    times.append(msg.log_time)
        except McapError:  # EndOfFile: the end cut by the kill, with no footer; what came before it stands
            pass
    return times


@pytest.mark.slow
@pytest.mark.parametrize("control_rate", [50, 8])
async def test_a_flight_sigkilled_after_10_s_leaves_at_least_9_s_in_both_logs(tmp_path, control_rate):
    pytest.importorskip("mcap")
    key = write_key(tmp_path / "key")
    edge = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a silent edge: the UAV flies onboard
    edge.bind(("127.0.0.1", 0))
    csv_path, mcap_path = tmp_path / "run.csv", tmp_path / "run.mcap"
    proc = await asyncio.create_subprocess_exec(
        UAVEDGE, "uav", "fly", "--edge", f"127.0.0.1:{edge.getsockname()[1]}", "--key-file", str(key),
        "--mission", "circle", "--duration", "60", "--control-rate", str(control_rate), "--rebind-after", "0",
        "--log", str(mcap_path), "--log", str(csv_path),
        stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        assert proc.stderr is not None
        await json_event(proc.stderr, "ready", timeout=60)  # mission t = 0 is now
        started = time.monotonic()
        await asyncio.sleep(10.0 - (time.monotonic() - started))  # the 10 s of flight the test is about
        proc.send_signal(signal.SIGKILL)
        assert await asyncio.wait_for(proc.wait(), 10) == -signal.SIGKILL
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
        edge.close()
    for path in (csv_path, mcap_path):
        tel = read_telemetry(path)
        t = tel["t"]
        assert len(tel) and t[0] < 0.5 and t[-1] - t[0] >= 9.0, (path.name, len(tel), t[:1], t[-1:])
        assert len(tel) >= 9.0 * control_rate * 0.9, (path.name, len(tel))
        if control_rate != 50:
            continue  # the report reads a killed log the same whatever its rate: drawn once, from the 50 Hz flight
        r = subprocess.run([UAVEDGE, "report", str(path)], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr[-2000:]
        m = re.search(r"telemetry .*: (\d+) rows, t = ([-0-9.]+) \.\. ([-0-9.]+) s", r.stdout)
        assert m is not None and int(m.group(1)) == len(tel), r.stdout
        assert float(m.group(3)) - float(m.group(2)) >= 9.0
        assert any(line.endswith("fig3_xyz.png") for line in r.stdout.splitlines())
    poses = _mcap_own_reader(mcap_path)
    assert poses and (poses[-1] - poses[0]) / 1e9 >= 9.0 and len(poses) == len(read_telemetry(mcap_path))
    assert not math.isnan(read_telemetry(csv_path)["px"][-1])
