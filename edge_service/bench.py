"""Benchmarks: ``bench mpc`` (solver paths on one closed loop) and ``bench edge`` (M UAVs against one edge).

``bench mpc``: each solver flies the same closed-loop circle without a network (the plant is
:func:`uavedge.model.integrate`), in the same process, one after the other. Solve times exclude the first
(cold-start) solve; they include everything ``Controller.solve`` does (warm-start shift, linearisation, QP).

``bench edge``: starts ``uavedge edge serve`` as a subprocess on 127.0.0.1:0 and drives M simulated UAV clients
from this process over loopback UDP: each sends hello, then its state at 20 Hz (its own vehicle, Eq. 1,
integrated with the commands it receives) and time-sync requests at 2 Hz (their RTT shows how long requests
wait while solves run). After a warm-up, it counts for each
UAV the 50 ms command slots: a deadline is missed when a gap between consecutive usable commands (status ok, not
overrun or failed) spans more than one period (a gap of g periods misses round(g) - 1 slots; the window's edges
count too). It reports commands/s, the share of missed deadlines, the edge's solve p99 (from the commands'
solve_ms) and the state-to-command latency.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from uavedge.params import MPC_DT_S

DEADLINE_TARGET = 0.01  # < 1% missed deadlines


# --------------------------------------------------------------------------------------------------
# bench mpc
# --------------------------------------------------------------------------------------------------
def bench_mpc(solvers: list[str], horizon: int, seconds: float) -> dict:
    from edge_service.mpc import FAST, REFERENCE, Controller, closed_loop, tracking_rmse
    from uavedge.missions import by_name

    mission = by_name("circle")
    out: dict = {
        "solvers": {},
        "fast": FAST,
        "reference": REFERENCE,
        "horizon": horizon,
        "seconds": seconds,
        "mission": "circle",
        "cpus": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
    }
    for name in solvers:
        c = Controller(name, horizon=horizon)
        run = closed_loop(c, mission, seconds)
        t = run["solve_ms"][1:]
        out["solvers"][name] = {
            "median_ms": round(float(np.median(t)), 3),
            "p99_ms": round(float(np.percentile(t, 99)), 3),
            "max_ms": round(float(t.max()), 3),
            "rmse_m": round(tracking_rmse(run, mission.lead_in_s), 6),
            "cold_ms": round(float(run["solve_ms"][0]), 3),
            "solves": len(t),
            "failed": int(sum(s == "failed" for s in run["status"])),
            "overrun": int(sum(s == "overrun" for s in run["status"])),
        }
    s = out["solvers"]
    if FAST in s and REFERENCE in s:
        out["p99_speedup"] = round(s[REFERENCE]["p99_ms"] / max(s[FAST]["p99_ms"], 1e-9), 2)
        ref = max(s[REFERENCE]["rmse_m"], 1e-12)
        out["rmse_rel_diff"] = round(abs(s[FAST]["rmse_m"] - s[REFERENCE]["rmse_m"]) / ref, 4)
    return out


def format_mpc(r: dict) -> str:
    lines = [
        f"closed-loop circle, N = {r['horizon']}, {r['seconds']:.0f} s, load avg {r['load_avg'][0]:.2f} "
        f"on {r['cpus']} CPUs (times exclude the cold start)",
        f"{'solver':<8} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'cold ms':>8} {'RMSE m':>10} "
        f"{'overrun':>8} {'failed':>7}",
    ]
    for name, s in r["solvers"].items():
        lines.append(
            f"{name:<8} {s['median_ms']:>10.3f} {s['p99_ms']:>8.3f} {s['max_ms']:>8.3f} "
            f"{s['cold_ms']:>8.2f} {s['rmse_m']:>10.6f} {s['overrun']:>8d} {s['failed']:>7d}"
        )
    if "p99_speedup" in r:
        lines.append(
            f"p99 speed-up {r['fast']} vs {r['reference']}: {r['p99_speedup']}x; "
            f"RMSE difference {100 * r['rmse_rel_diff']:.2f}%"
        )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# bench edge
# --------------------------------------------------------------------------------------------------
class _Uav(asyncio.DatagramProtocol):
    def __init__(self, key: bytes, uav_id: str, mission) -> None:
        from uavedge.params import CRAZYFLIE
        from uavedge.wire import EDGE_TO_UAV, Opener, Sealer

        self.sealer, self.opener = Sealer(key, uav_id), Opener(key, EDGE_TO_UAV)
        self.mission = mission
        self.x = np.zeros(8)
        self.x[:3] = mission.reference(0.0).p
        self.u = np.array(CRAZYFLIE.u_hover)
        self.welcomed = asyncio.Event()
        self.transport = None
        self.cmds: list[tuple[float, str, float, float]] = []  # (t_rx, status, solve_ms, latency)
        self.rejected = 0
        self.sync_rtt: list[float] = []

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        from uavedge.wire import Rejected

        t = time.time()
        try:
            m = self.opener.open(data)
        except Rejected:
            self.rejected += 1
            return
        if m.type == "welcome":
            self.welcomed.set()
        elif m.type == "time_sync" and "t2" in m.body:
            b = m.body
            self.sync_rtt.append((t - b["t1"]) - (b["t3"] - b["t2"]))
        elif m.type == "command" and m.body["echo"] == self.sealer.epoch:
            b = m.body
            self.cmds.append((t, b["status"], b["solve_ms"], t - b["t_capture"]))
            if b["status"] != "failed":
                self.u = np.array(b["u"])

    def send(self, mtype: str, body: dict) -> None:
        if self.transport is not None:
            self.transport.sendto(self.sealer.seal(mtype, body, time.time()))


def _missed_slots(times: list[float], t0: float, t1: float, period: float) -> tuple[int, int]:
    """(missed, expected) 50 ms slots in [t0, t1] given the arrival times of usable commands."""
    expected = round((t1 - t0) / period)
    pts = [t0] + [t for t in times if t0 <= t <= t1] + [t1]
    missed = 0
    for a, b in itertools.pairwise(pts):
        missed += max(0, round((b - a) / period) - 1)
    return min(missed, expected), expected


async def _drive(port: int, key: bytes, uavs: int, seconds: float, warmup: float) -> dict:
    from uavedge.missions import by_name
    from uavedge.model import integrate

    loop = asyncio.get_running_loop()
    mission = by_name("circle")
    clients: list[_Uav] = []
    for i in range(uavs):
        _, c = await loop.create_datagram_endpoint(
            lambda i=i: _Uav(key, f"bench-{i:03d}", mission), remote_addr=("127.0.0.1", port)
        )
        clients.append(c)

    async def hello_until_welcome(c: _Uav) -> None:
        while not c.welcomed.is_set():
            c.send("hello", {"mission": mission.spec()})
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(c.welcomed.wait(), 1.0)

    await asyncio.wait_for(asyncio.gather(*(hello_until_welcome(c) for c in clients)), 60.0)
    t_start = time.time()
    period = MPC_DT_S
    total = warmup + seconds
    k = 0
    while True:
        now = time.time()
        t = now - t_start
        if t >= total:
            break
        for c in clients:
            c.x = integrate(c.x, c.u, period, max_step=period)
            c.send("state", {"x": [float(v) for v in c.x], "t_capture": now, "t_mission": t, "offset": 0.0})
            if k % 10 == 0:
                c.send("time_sync", {"t1": now})
        k += 1
        await asyncio.sleep(max(0.0, t_start + k * period - time.time()))
    for c in clients:
        c.send("bye", {})
    t0, t1 = t_start + warmup, t_start + total
    missed = expected = 0
    solve, lat, rtt, n_cmds, n_bad = [], [], [], 0, 0
    for c in clients:
        window = [x for x in c.cmds if t0 <= x[0] <= t1]
        good = [x[0] for x in window if x[1] == "ok"]
        m, e = _missed_slots(good, t0, t1, period)
        missed, expected = missed + m, expected + e
        n_cmds += len(window)
        n_bad += sum(1 for x in window if x[1] != "ok")
        solve += [x[2] for x in window]
        lat += [x[3] for x in window]
        rtt += c.sync_rtt
        c.transport.close()
    return {
        "uavs": uavs,
        "seconds": seconds,
        "commands_per_s": round(n_cmds / seconds, 1),
        "missed_deadline_share": round(missed / max(expected, 1), 5),
        "missed": missed,
        "expected": expected,
        "overrun_or_failed": n_bad,
        "solve_ms_p50": round(float(np.median(solve)), 3) if solve else None,
        "solve_ms_p99": round(float(np.percentile(solve, 99)), 3) if solve else None,
        "latency_ms_p50": round(1e3 * float(np.median(lat)), 2) if lat else None,
        "latency_ms_p99": round(1e3 * float(np.percentile(lat, 99)), 2) if lat else None,
        "time_sync_rtt_ms_p50": round(1e3 * float(np.median(rtt)), 3) if rtt else None,
        "time_sync_rtt_ms_p99": round(1e3 * float(np.percentile(rtt, 99)), 3) if rtt else None,
    }


def bench_edge(uavs: int, seconds: float, solver: str = "rti", horizon: int = 40, warmup: float = 2.0) -> dict:
    """One run: a fresh `uavedge edge serve` subprocess, M clients, ``seconds`` measured after ``warmup``."""
    from uavedge.keys import load_key, write_key

    with tempfile.TemporaryDirectory() as tmp:
        key_file = write_key(Path(tmp) / "bench.key")
        key = load_key(key_file)
        exe = str(Path(sys.executable).with_name("uavedge"))
        cmd = [
            exe,
            "edge",
            "serve",
            "--bind",
            "127.0.0.1:0",
            "--key-file",
            str(key_file),
            "--solver",
            solver,
            "--horizon",
            str(horizon),
            "--no-plan",
        ]
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        try:
            port = None
            deadline = time.time() + 60
            while port is None and time.time() < deadline:
                line = proc.stderr.readline()
                if not line:
                    break
                try:
                    obj = json.loads(line)
                except ValueError:
                    continue
                if obj.get("event") == "ready":
                    port = int(obj["bind"].rsplit(":", 1)[1])
            if port is None:
                raise RuntimeError("the edge did not report ready")
            try:
                import uvloop

                result = uvloop.run(_drive(port, key, uavs, seconds, warmup))
            except ImportError:  # pragma: no cover
                result = asyncio.run(_drive(port, key, uavs, seconds, warmup))
        finally:
            proc.terminate()
            try:
                _, err = proc.communicate(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                _, err = proc.communicate()
        stats = None
        for line in err.splitlines():
            try:
                obj = json.loads(line)
            except ValueError:
                continue
            if obj.get("event") == "stats":
                stats = obj
        result.update(
            solver=solver,
            horizon=horizon,
            load_avg=list(os.getloadavg()),
            cpus=os.cpu_count(),
            meets_target=result["missed_deadline_share"] < DEADLINE_TARGET,
        )
        if stats:
            result["edge"] = {
                k: stats.get(k)
                for k in (
                    "ticks",
                    "ticks_skipped_busy",
                    "commands_tx",
                    "solves_overrun",
                    "solves_failed",
                    "solve_ms_p99",
                    "cpu_s",
                    "cpu_ms_per_command",
                    "rejected_replay",
                    "rejected_malformed",
                )
            }
        return result


def find_max_uavs(seconds: float, solver: str, horizon: int, max_uavs: int) -> dict:
    """Largest M with < 1% missed deadlines: grow by doubling from 20 (or shrink), then bisect."""
    runs: dict[int, dict] = {}

    def ok(m: int) -> bool:
        if m not in runs:
            runs[m] = bench_edge(m, seconds, solver, horizon)
        return runs[m]["meets_target"]

    lo, hi = 0, None
    m = min(20, max_uavs)
    while True:
        if ok(m):
            lo = m
            if m >= max_uavs:
                break
            m = min(2 * m, max_uavs)
        else:
            hi = m
            break
    if hi is None:
        best = lo
    else:
        while hi - lo > max(1, lo // 10):
            mid = (lo + hi) // 2
            if mid == lo:
                break
            if ok(mid):
                lo = mid
            else:
                hi = mid
        best = lo
    return {
        "max_uavs": best,
        "target": f"missed deadlines < {100 * DEADLINE_TARGET:.0f}%",
        "runs": [runs[k] for k in sorted(runs)],
    }


def format_edge(r: dict) -> str:
    runs = r.get("runs", [r])
    lines = [
        f"{'UAVs':>5} {'cmd/s':>8} {'missed':>8} {'solve p50':>10} {'solve p99':>10} {'lat p50':>8} "
        f"{'lat p99':>8} {'sync RTT p99':>13} {'ok':>4}"
    ]
    for x in runs:
        lines.append(
            f"{x['uavs']:>5d} {x['commands_per_s']:>8.1f} {100 * x['missed_deadline_share']:>7.2f}% "
            f"{x['solve_ms_p50'] or 0:>10.3f} {x['solve_ms_p99'] or 0:>10.3f} "
            f"{x['latency_ms_p50'] or 0:>8.2f} {x['latency_ms_p99'] or 0:>8.2f} "
            f"{x.get('time_sync_rtt_ms_p99') or 0:>13.3f} {'yes' if x['meets_target'] else 'no':>4}"
        )
    for x in runs:
        cpu = (x.get("edge") or {}).get("cpu_ms_per_command")
        if cpu:
            lines.append(
                f"M = {x['uavs']}: edge CPU {cpu:.2f} ms per command -> about "
                f"{int(x['cpus'] * 1e3 * MPC_DT_S / cpu)} UAVs at 20 Hz if the edge had all {x['cpus']} "
                f"CPUs to itself"
            )
    if "max_uavs" in r:
        lines.append(f"largest M with {r['target']}: {r['max_uavs']}")
    lines.append(
        f"(solver {runs[0]['solver']}, N = {runs[0]['horizon']}, load avg {runs[-1]['load_avg'][0]:.2f} "
        f"on {runs[-1]['cpus']} CPUs; deadline = a 50 ms slot without a usable command; times in ms)"
    )
    return "\n".join(lines)
