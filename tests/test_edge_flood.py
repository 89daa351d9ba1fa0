"""Admission under a flood, end to end (issue 20, finding 5): 3,000 authenticated hellos with distinct uav_ids
against `uavedge edge serve` (a subprocess, default workers), either each from a fresh source port of one
address, or each from its own address in 127.0.0.0/8; then a real UAV (the agent's UDP shell and core, from an
address of its own) says hello and flies a 12 s circle. It must get its first command within 1 s of its hello
and fly at least 95 % of the flight on the edge; the edge counts what it refused, and every hello has one fate.

From fresh ports, the per-address bucket refuses all but each worker's burst (on main at b8ae20a the bucket was
per (host, port): every port had a fresh one, and only the session cap held the flood). From 3,000 addresses,
the per-process budget of hellos per second does (a hello whose uav_id has just sent states, as a real UAV's
has, is not charged). (Before admission control the port flood opened 1,334 sessions and the UAV waited 8.9 s
for its first command, then flew 61 % of 15 s on the edge.)"""

import asyncio
import signal
import socket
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
UAV_ADDR = "127.0.0.2"  # the real UAV's address: none of the flood's
FATES = ("hello_not_allowed", "hello_rate_limited", "hello_over_budget", "hello_rejected_address_cap",
         "hello_rejected_cap", "hello_bad_mission", "hello_ignored", "hello_repeat", "sessions_opened",
         "sessions_replaced")  # fmt: skip


class _Rows:
    """A telemetry sink: each row's mode and time."""

    def __init__(self):
        self.rows, self.modes = 0, []

    def write(self, row):
        self.rows += 1
        self.modes.append(row["mode"])

    def flush(self):
        pass


def _bound(kind, i, ports):
    """A socket bound to the flood's i-th source: a fresh port of 127.0.0.1 (one never used before in this flood:
    the kernel may hand out a closed socket's ephemeral port again), or its own address 127.1.x.y."""
    while True:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", next(ports)) if kind == "ports" else (f"127.1.{i // 250}.{1 + i % 250}", 0))
        except OSError:  # that port is someone else's: the next
            s.close()
            continue
        return s


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ports", "addresses"])
async def test_a_real_uav_flies_on_the_edge_through_a_hello_flood(tmp_path, kind):
    key_file = write_key(tmp_path / "k.key")
    key = load_key(key_file)
    edge = await asyncio.create_subprocess_exec(
        UAVEDGE, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key_file), stderr=asyncio.subprocess.PIPE
    )
    try:
        ready = await json_event(edge.stderr, "ready", 90.0)
        port = int(ready["bind"].rsplit(":", 1)[1])
        good, bad = {"mission": by_name("circle").spec()}, {"mission": {"kind": "warp"}}
        sources, ports = set(), iter(range(20000, 30000))
        for i in range(FLOOD):  # distinct uav_ids, each its own sender; 4 in 9 with a valid mission (1,334)
            body = good if i % 9 < 4 else bad
            with _bound(kind, i, ports) as s:
                sources.add(s.getsockname())
                s.sendto(Sealer(key, f"flood-{i:04d}").seal("hello", body, time.time()), ("127.0.0.1", port))
            if i % 100 == 99:
                await asyncio.sleep(0.02)  # let the edge's sockets drain (their buffers would drop the rest)
        assert len(sources) == FLOOD and len({h for h, _ in sources}) == (1 if kind == "ports" else FLOOD)

        sink, cores, hello_at = _Rows(), [], []
        cfg = AgentConfig(uav_id="real-uav", mission=by_name("circle"), duration=FLIGHT_S, seed=1)
        res = await asyncio.wait_for(
            run_agent(
                cfg,
                key,
                ("127.0.0.1", port),
                bind=(UAV_ADDR, 0),
                install_signals=False,
                record_commands=True,
                on_core=cores.append,
                ready=lambda info: hello_at.append(time.time()),  # the first step (its hello) follows at once
                logs=[sink],
            ),
            FLIGHT_S + 30,
        )
    finally:
        if edge.returncode is None:
            edge.send_signal(signal.SIGTERM)
    stats = await json_event(edge.stderr, "stats", 30)
    assert await asyncio.wait_for(edge.wait(), 30) == 0

    first = min(c.t_arrival for c in res.core.commands)
    on_edge = sink.modes.count("edge") / len(sink.modes)
    print(f"{kind}: first command {1e3 * (first - hello_at[0]):.0f} ms after the hello; {100 * on_edge:.1f} % on edge")
    print({k: stats[k] for k in ("hello_rx", *FATES, "sessions_preempted")})
    assert first - hello_at[0] <= 1.0
    assert on_edge >= 0.95
    assert res.core.stats["welcomes_rx"] == 1
    # the flood, accounted for: the edge read every hello it was sent, and each has one fate
    assert stats["hello_rx"] == FLOOD + res.core.stats["hellos_tx"] and stats["rejected_auth"] == 0
    assert sum(stats[k] for k in FATES) == stats["hello_rx"]
    if kind == "ports":  # one address: its bucket (burst 5, 2/s, per worker) refuses the rest, whatever the port
        assert stats["hello_rate_limited"] >= FLOOD - 50 and stats["hello_over_budget"] == 0
    else:  # 3,000 addresses, one hello each: no bucket refuses one; the budget (20/s per worker) does
        assert stats["hello_rate_limited"] == 0 and stats["hello_over_budget"] >= FLOOD - 200
    assert stats["sessions_opened"] <= 100 and stats["hello_rejected_cap"] == 0
