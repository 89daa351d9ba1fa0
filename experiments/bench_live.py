"""``uavedge bench live``: what the live view (``uav fly --live``) costs the agent's control loop.

One real edge (``edge serve --workers 1``) and, in each round, three real ``uav fly`` flights of the same mission
and seed, one after the other (the order rotates from round to round): **none** (no live view), **reader** (``--live``
and a Foxglove WebSocket client that subscribes to every channel, the 3D scene too, and reads everything) and
**stalled** (``--live`` and a client that subscribes to every channel, then never reads: a small receive buffer,
and the client library stops reading once one frame waits). Each client connects before the mission starts (the
flights start at ``--start-at`` a few seconds ahead), so every logged tick is flown with it connected.

The tick timing is the agent's own, from its CSV log: the mission time ``t`` of each control tick (the agent's clock
at the tick, to the microsecond). A tick's jitter is |interval - period|; the figures are the p50, p99 and max over
every tick of every round of a mode (pooled), the p99 of each round, and the late ticks (an interval over 1.5
periods). Beside them, sampled from /proc every 0.2 s: the agent's CPU seconds over the mission, its peak resident
memory and how much it grew during the mission, and the bytes the kernel held unsent to the client (a stalled
client's data waits there, in the socket's send buffer, bounded by ``tcp_wmem``; past it the SDK keeps at most
:data:`uav_agent.live.BACKLOG_MESSAGES` messages per client and drops the oldest); and the messages each client
read (a stalled one only what it drains once the flight ends). Ratios are against **none** of the same run.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments.bench import _edge_argv, _proc_cpu_s
from experiments.children import Child
from uavedge.arrays import ArrayLike
from uavedge.params import MPC_HORIZON
from uavedge.runtime import run as run_loop

MODES = ("none", "reader", "stalled")
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]  # foxglove-sdk speaks the first (the second's new name)
START_DELAY_S = 4.0  # from a flight's launch to its mission start: the client connects and subscribes meanwhile
STALLED_RCVBUF = 4096  # the stalled client's socket receive buffer (bytes)


def tick_jitter(t: ArrayLike, period: float) -> dict[str, Any]:
    """Jitter of control ticks at mission times ``t``: |interval - period| (ms) p50 / p99 / max, late ticks."""
    ts = np.asarray(t, dtype=float)
    dt = np.diff(ts)
    err = np.abs(dt - period) * 1e3
    if not len(err):
        return {"ticks": len(ts), "jitter_ms": [], "late_ticks": 0}
    return {
        "ticks": len(ts),
        "jitter_ms_p50": round(float(np.percentile(err, 50)), 3),
        "jitter_ms_p99": round(float(np.percentile(err, 99)), 3),
        "jitter_ms_max": round(float(err.max()), 3),
        "late_ticks": int(np.sum(dt > 1.5 * period)),
        "worst_at_s": round(float(ts[int(np.argmax(err)) + 1]), 3),  # the mission time of the worst tick
        "jitter_ms": err.tolist(),
    }


async def _client(port: int, stalled: bool) -> tuple[Any, dict[int, str]]:
    """A Foxglove WebSocket client subscribed to every channel; a stalled one with a small receive buffer that
    stops reading as soon as one frame waits (the client library's high-water mark of 1)."""
    import websockets
    from websockets.typing import Subprotocol

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if stalled:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, STALLED_RCVBUF)
    sock.setblocking(False)
    await asyncio.get_running_loop().sock_connect(sock, ("127.0.0.1", port))
    ws = await websockets.connect(
        f"ws://127.0.0.1:{port}",
        sock=sock,
        subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS],
        max_queue=1 if stalled else 1024,
    )
    channels: dict[int, str] = {}
    while len(channels) < 11:  # the log's ten channels and the scene
        msg = json.loads(await asyncio.wait_for(ws.recv(), 20))
        if msg.get("op") == "advertise":
            channels.update({c["id"]: c["topic"] for c in msg["channels"]})
    subs = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
    await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
    return ws, {i: channels[cid] for i, cid in enumerate(channels)}


async def _drain(ws: Any, topics: dict[int, str]) -> dict[str, Any]:
    """Read until the server closes: messages and bytes per topic."""
    import websockets

    counts: dict[str, int] = {}
    size = 0
    try:
        async for data in ws:
            if isinstance(data, bytes) and data[:1] == b"\x01":
                _, sub, _ = struct.unpack_from("<BIQ", data)
                topic = topics.get(sub, "?")
                counts[topic] = counts.get(topic, 0) + 1
                size += len(data)
    except websockets.ConnectionClosed:
        pass
    return {"messages": sum(counts.values()), "bytes": size, "by_topic": counts}


def _send_queue_bytes(port: int) -> int:
    """Bytes the kernel holds unsent on the established TCP connections from local ``port`` (/proc/net/tcp's
    tx_queue): where a stalled client's data waits before the server's own per-client backlog."""
    total = 0
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 4 and f[3] == "01" and int(f[1].rsplit(":", 1)[1], 16) == port:
                total += int(f[4].split(":")[0], 16)
    return total


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


async def _flight(mode: str, edge: str, key: Path, folder: Path, n: int, opts: dict[str, Any]) -> dict[str, Any]:
    """One ``uav fly`` in ``mode``: its tick jitter (from its CSV), CPU, peak memory and what its client got."""
    from experiments.summary import read_telemetry

    csv_path = folder / f"uav-{mode}-{n}.csv"
    t0 = time.time() + START_DELAY_S
    exe = str(Path(sys.executable).with_name("uavedge"))
    argv = [exe, "uav", "fly", "--edge", edge, "--key-file", str(key), "--mission", opts["mission"], "--seed", "1"]
    argv += ["--duration", repr(opts["seconds"]), "--control-rate", repr(opts["rate"]), "--sensor-rate"]
    argv += [repr(opts["rate"]), "--log", str(csv_path), "--start-at", f"{t0:.6f}"]
    argv += ["--live", "127.0.0.1:0"] if mode != "none" else []
    uav = await Child(f"uav-{mode}", argv, folder / f"uav-{mode}-{n}.log").start()
    ws, reader, port, subscribed = None, None, 0, None
    client: dict[str, Any] = {}
    rss: list[float] = []
    cpu: list[float] = []  # the agent's CPU seconds at each sample from the mission's start on
    queued = [0]  # the kernel's unsent bytes to the client
    try:
        if mode != "none":
            port = int((await uav.wait_event("live", 60))["port"])
            ws, topics = await _client(port, stalled=mode == "stalled")
            subscribed = round(time.time() - t0, 3)  # < 0: before the mission's first tick
            if mode == "reader":  # the stalled client does not read
                reader = asyncio.ensure_future(_drain(ws, topics))
        assert uav.proc is not None
        exited = asyncio.ensure_future(uav.proc.wait())
        while not exited.done():
            if time.time() >= t0:
                cpu.append(_proc_cpu_s([uav.pid]))
                rss.append(_rss_mb(uav.pid) or 0.0)
                queued.append(_send_queue_bytes(port) if port else 0)
            await asyncio.wait({exited}, timeout=0.2)
        if ws is not None:
            if reader is None:  # the stalled client, after the flight: it drains what it was sent
                client = await asyncio.wait_for(_drain(ws, topics), 60)
            else:
                client = await asyncio.wait_for(reader, 60)
    finally:
        await uav.stop(10)
    if uav.returncode != 0:
        raise RuntimeError(f"uav fly ({mode}) exited with {uav.returncode}: {uav.log_tail()}")
    tel = read_telemetry(csv_path)
    stats = uav.stats or {}
    out = tick_jitter(tel["t"], 1.0 / opts["rate"])
    cpu_s = round(cpu[-1] - cpu[0], 2) if len(cpu) > 1 else None  # over the mission (to the last 0.2 s)
    out.update(mode=mode, round=n, cpu_s=cpu_s, rss_mb_max=round(max(rss), 1) if rss else None)
    out.update(rows=stats.get("rows"), ticks_edge=stats.get("ticks_edge"), client=client)
    out.update(rss_mb_first=round(rss[0], 1) if rss else None, send_queue_kb_max=round(max(queued) / 1024, 1))
    out.update(subscribed_at_s=subscribed)
    return out


async def _bench(seconds: float, rounds: int, rate: float, mission: str, folder: Path) -> list[dict[str, Any]]:
    from uavedge.keys import write_key

    key = write_key(folder / "bench.key")
    edge = await Child("edge", _edge_argv("rti", MPC_HORIZON, 1, None, 8, key), folder / "edge.log").start()
    try:
        ready = await edge.wait_event("ready", 300)
        address = f"127.0.0.1:{str(ready['bind']).rsplit(':', 1)[1]}"
        opts = {"seconds": seconds, "rate": rate, "mission": mission}
        runs = []
        for n in range(rounds):
            for mode in MODES[n % 3 :] + MODES[: n % 3]:  # each mode first once every three rounds
                runs.append(await _flight(mode, address, key, folder, n, opts))
        return runs
    finally:
        await edge.stop(10)


def _pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    err = np.concatenate([np.asarray(r["jitter_ms"], dtype=float) for r in runs]) if runs else np.zeros(0)
    late = sum(r["late_ticks"] for r in runs)
    return {
        "ticks": int(sum(r["ticks"] for r in runs)),
        "jitter_ms_p50": round(float(np.percentile(err, 50)), 3) if len(err) else None,
        "jitter_ms_p99": round(float(np.percentile(err, 99)), 3) if len(err) else None,
        "jitter_ms_max": round(float(err.max()), 3) if len(err) else None,
        "jitter_ms_p99_by_round": [r.get("jitter_ms_p99") for r in runs],
        "late_ticks": late,
        "worst_at_s": [r.get("worst_at_s") for r in runs],
        "subscribed_at_s": [r.get("subscribed_at_s") for r in runs],
        "cpu_s": [r["cpu_s"] for r in runs],
        "rss_mb_max": max((r["rss_mb_max"] or 0.0) for r in runs) if runs else None,
        "rss_mb_growth": max((r["rss_mb_max"] or 0.0) - (r["rss_mb_first"] or 0.0) for r in runs) if runs else None,
        "send_queue_kb_max": max(r["send_queue_kb_max"] for r in runs) if runs else None,
        "client_messages": [r["client"].get("messages") for r in runs if r["client"]],
        "client_bytes": [r["client"].get("bytes") for r in runs if r["client"]],
        "rows": [r["rows"] for r in runs],
        "ticks_edge": [r["ticks_edge"] for r in runs],
    }


def bench_live(seconds: float = 10.0, rounds: int = 3, rate: float = 50.0, mission: str = "circle") -> dict[str, Any]:
    """The three modes side by side, ``rounds`` flights of ``seconds`` each, in one run (see the module doc)."""
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        runs = run_loop(_bench(seconds, rounds, rate, mission, Path(tmp)))
    modes = {m: _pooled([r for r in runs if r["mode"] == m]) for m in MODES}
    base = modes["none"]["jitter_ms_p99"]
    for m in ("reader", "stalled"):
        p99 = modes[m]["jitter_ms_p99"]
        modes[m]["p99_ratio_to_none"] = round(p99 / base, 2) if p99 is not None and base else None
    return {
        "seconds": seconds,
        "rounds": rounds,
        "control_rate_hz": rate,
        "mission": mission,
        "modes": modes,
        "load_avg_start": [round(x, 2) for x in load0],
        "load_avg_end": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
    }


def format_live(r: dict[str, Any]) -> str:
    """The side-by-side table of :func:`bench_live`."""

    def f(v: Any, fmt: str = ".3f") -> str:
        return "-" if v is None else format(v, fmt)

    lines = [
        f"bench live: {r['rounds']} rounds x {r['seconds']:g} s of {r['mission']} at {r['control_rate_hz']:g} Hz, "
        f"load {r['load_avg_start'][0]:.2f} -> {r['load_avg_end'][0]:.2f} on {r['cpus']} CPUs",
        f"{'mode':<8} {'ticks':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'late':>5} {'p99/none':>9} "
        f"{'cpu s':>16} {'rss MB':>7} {'+rss':>5} {'queued kB':>9}  client messages",
    ]
    for mode, m in r["modes"].items():
        cpu = "/".join(f(c, ".1f") for c in m["cpu_s"])
        lines.append(
            f"{mode:<8} {m['ticks']:>6} {f(m['jitter_ms_p50']):>8} {f(m['jitter_ms_p99']):>8} "
            f"{f(m['jitter_ms_max']):>8} {m['late_ticks']:>5} {f(m.get('p99_ratio_to_none'), '.2f'):>9} "
            f"{cpu:>16} {f(m['rss_mb_max'], '.1f'):>7} {f(m['rss_mb_growth'], '.1f'):>5} "
            f"{f(m['send_queue_kb_max'], '.0f'):>9}  {m['client_messages'] or '-'}"
        )
    lines.append("p99 by round: " + "; ".join(f"{k} {v['jitter_ms_p99_by_round']}" for k, v in r["modes"].items()))
    return "\n".join(lines)


__all__ = ["MODES", "bench_live", "format_live", "tick_jitter"]
