"""Admission under a flood, end to end: 3,000 authenticated hellos with distinct uav_ids from one source against
`uavedge edge serve` (a subprocess, default workers), then a real UAV (the agent's UDP shell and core) says hello
and flies a 12 s circle. It must get its first command within 1 s of its hello and fly at least 95 % of the
flight on the edge; the edge counts what it refused. (Before admission control the same flood opened 1,334
sessions and the UAV waited 8.9 s for its first command, then flew 61 % of 15 s on the edge.)"""

import asyncio
import signal
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("casadi")

from waiting import json_event

from uav_agent.client import run_agent
from uav_agent.config import AgentConfig
from uavedge.keys import load_key, write_key
from uavedge.missions import by_name
from uavedge.wire import Sealer

UAVEDGE = str(Path(sys.executable).with_name("uavedge"))
FLOOD = 3000
FLIGHT_S = 12.0


class _Rows:
    """A telemetry sink: each row's mode and time."""

    def __init__(self):
        self.rows, self.modes = 0, []

    def write(self, row):
        self.rows += 1
        self.modes.append(row["mode"])

    def flush(self):
        pass


@pytest.mark.slow
async def test_a_real_uav_flies_on_the_edge_through_a_hello_flood(tmp_path):
    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    edge = await asyncio.create_subprocess_exec(
        UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key_file), stderr=asyncio.subprocess.PIPE
    )
    try:
        ready = await json_event(edge.stderr, "ready", 90.0)
        port = int(ready["bind"].rsplit(":", 1)[1])
        loop = asyncio.get_running_loop()
        flood, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port))
        good, bad = {"mission": by_name("circle").spec()}, {"mission": {"kind": "warp"}}
        for i in range(FLOOD):  # distinct uav_ids, each its own sender; 4 in 9 with a valid mission (1,334)
            body = good if i % 9 < 4 else bad
            flood.sendto(Sealer(key, f"flood-{i:04d}").seal("hello", body, time.time()))
            if i % 100 == 99:
                await asyncio.sleep(0.02)  # let the edge's socket drain (its buffer would drop the rest)

        sink, cores, hello_at = _Rows(), [], []
        cfg = AgentConfig(uav_id="real-uav", mission=by_name("circle"), duration=FLIGHT_S, seed=1)
        res = await asyncio.wait_for(
            run_agent(
                cfg,
                key,
                ("127.0.0.1", port),
                bind=("127.0.0.1", 0),
                install_signals=False,
                record_commands=True,
                on_core=cores.append,
                ready=lambda info: hello_at.append(time.time()),  # the first step (its hello) follows at once
                logs=[sink],
            ),
            FLIGHT_S + 30,
        )
        flood.close()
    finally:
        if edge.returncode is None:
            edge.send_signal(signal.SIGTERM)
    stats = await json_event(edge.stderr, "stats", 30)
    assert await asyncio.wait_for(edge.wait(), 30) == 0

    first = min(c.t_arrival for c in res.core.commands)
    on_edge = sink.modes.count("edge") / len(sink.modes)
    print(f"first command {1e3 * (first - hello_at[0]):.0f} ms after the hello; {100 * on_edge:.1f} % on the edge")
    print({k: stats[k] for k in ("hello_rx", "hello_rate_limited", "sessions_opened", "hello_rejected_cap")})
    assert first - hello_at[0] <= 1.0
    assert on_edge >= 0.95
    assert res.core.stats["welcomes_rx"] == 1
    # the flood, accounted for: the edge read every hello it was sent and let through only a source's burst
    assert stats["hello_rx"] == FLOOD + res.core.stats["hellos_tx"]
    assert stats["hello_rate_limited"] >= FLOOD - 50
    assert stats["sessions_opened"] <= 50 and stats["rejected_auth"] == 0
    refused = stats["hello_rate_limited"] + stats["hello_rejected_cap"] + stats["hello_bad_mission"]
    assert refused + stats["sessions_opened"] + stats["hello_repeat"] + stats["hello_ignored"] == stats["hello_rx"]
