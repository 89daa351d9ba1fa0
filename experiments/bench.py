"""Benchmark drivers: ``bench mpc`` (solver paths on one closed loop) and ``bench edge`` (M UAVs against one edge).

``bench mpc``: each solver flies the same closed-loop circle without a network (the plant is
:func:`uavedge.model.integrate`), in the same process, one after the other. Solve times exclude the first
(cold-start) solve; they include everything ``Controller.solve`` does (warm-start shift, linearisation, QP),
timed here around the call.

``bench edge``: starts ``uavedge edge serve --workers W`` as a subprocess on 127.0.0.1:0 and drives M real UAV agents
(:class:`~uav_agent.agent.AgentCore`, each with its own simulated vehicle, coarse physics to keep the load
generator light) from this process over loopback UDP, at 20 Hz control and state rates. After a warm-up, it
counts for each UAV the 50 ms command slots: a deadline is missed when a gap between consecutive usable
commands (status ok, not overrun or failed) spans more than one period (a gap of g periods misses
round(g) - 1 slots; the window's edges count too), on arrival and again on the edge's send times (``t_gen``
on the agent's clock: a slot missed only on arrival was lost to the downlink or to this load generator, one
process running every agent on the edge's cores). It reports commands/s, the shares of missed deadlines, the
edge's solve p99 (from the commands' solve_ms), the state-to-command latency and the time-sync RTT, and the CPU
every edge process spent per command in the window (from /proc) with the UAVs per core that implies
(``--compare-workers 1,2`` runs the same fleet against each W in one invocation).
"""

from __future__ import annotations

import asyncio
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from uavedge.arrays import ArrayLike
from uavedge.params import MPC_DT_S
from uavedge.runtime import run as run_loop

if TYPE_CHECKING:
    from edge_service.control import Controller
    from uavedge.missions import Mission

UDP_IP_HEADER_BYTES = 28
DEADLINE_TARGET = 0.01  # < 1% missed deadlines


# --------------------------------------------------------------------------------------------------
# bench mpc
# --------------------------------------------------------------------------------------------------
def closed_loop(
    controller: Controller,
    mission: Mission,
    duration: float,
    x0: ArrayLike | None = None,
    sim_step: float = 0.005,
    profile: bool = False,
) -> dict[str, Any]:
    """Fly ``mission`` for ``duration`` s with ``controller`` and no network (plant: :func:`uavedge.model.integrate`,
    exactly the model), one solve per dt, each timed here (wall clock, and the thread's CPU time). Returns times,
    states, references, solve times (ms) and whether each solve was usable; used by ``bench mpc`` and the tests.
    ``profile``: hand the controller this clock so that it splits each solve into QP data and QP solve (``split_ms``,
    N x 2; NaN where it could not)."""
    from edge_service.control import horizon_refs
    from uavedge.model import hover_state, integrate

    p = controller.params
    dt = MPC_DT_S
    x = np.array(x0, float) if x0 is not None else hover_state(mission.reference(0.0).p)
    u_prev = np.array(p.u_hover)
    n = round(duration / dt)
    if profile:
        controller.profile_clock = time.perf_counter  # type: ignore[attr-defined]
    ts, xs, refs_p, solve_ms, cpu_ms, split, oks = [], [], [], [], [], [], []
    for i in range(n):
        t = i * dt
        refs = horizon_refs(mission, t, controller.horizon, dt, p)
        c0, t0 = time.thread_time(), time.perf_counter()
        sol = controller.solve(x, u_prev, refs)
        t1, c1 = time.perf_counter(), time.thread_time()
        solve_ms.append((t1 - t0) * 1e3)
        cpu_ms.append((c1 - c0) * 1e3)
        if profile:
            got = getattr(controller, "last_split", None)
            split.append(got if got is not None else (np.nan, np.nan))
        u = sol.u if sol.ok else u_prev
        ts.append(t)
        xs.append(x.copy())
        refs_p.append(mission.reference(t).p)
        oks.append(sol.ok)
        x = integrate(x, u, dt, sim_step, p)
        u_prev = u
    if profile:
        controller.profile_clock = None  # type: ignore[attr-defined]
    return {
        "t": np.array(ts),
        "x": np.array(xs),
        "ref": np.array(refs_p),
        "solve_ms": np.array(solve_ms),
        "cpu_ms": np.array(cpu_ms),
        "split_ms": np.array(split) if profile else None,
        "ok": np.array(oks),
    }


def tracking_rmse(run: dict[str, Any], after: float = 0.0) -> float:
    """RMSE of |p - p_ref| (m) over the samples of a :func:`closed_loop` run with t >= ``after``."""
    m = run["t"] >= after
    err = np.linalg.norm(run["x"][m, :3] - run["ref"][m], axis=1)
    return float(np.sqrt(np.mean(err**2)))


BENCH_SECONDS = {"circle": 30.0, "figure8": 30.0, "obstacles": 55.0}  # obstacles: the whole route (52.5 s)


def bench_mpc(solvers: list[str], horizon: int, seconds: float | None, mission_name: str = "circle") -> dict[str, Any]:
    """Each solver flies the same closed loop, one after the other in this process. Per solver: wall-clock solve
    times (median, p99, max) and the thread's CPU time per solve (less disturbed by other load on the machine),
    where the time goes (QP data, QP solve, the rest: Python around them), tracking RMSE, keep-out depth, and the
    backend that ran (``compiled`` or ``sx``). Then the p99 ratios of every solver against ``rti-sx`` (the baseline)
    and ``ipopt`` (the reference), and the RMSE differences against ipopt's, all from this one run."""
    from edge_service.builds import controller_factory
    from edge_service.control import BASELINE, FAST, REFERENCE
    from uavedge.mission_file import load_mission
    from uavedge.missions import keepout_depth

    mission = load_mission(mission_name)
    seconds = seconds if seconds is not None else BENCH_SECONDS.get(mission_name, 30.0)
    out: dict[str, Any] = {
        "solvers": {},
        "fast": FAST,
        "reference": REFERENCE,
        "baseline": BASELINE,
        "horizon": horizon,
        "seconds": seconds,
        "mission": mission_name,
        "zones": len(mission.zones),
        "cpus": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
    }

    def ms(v: np.ndarray, q: float) -> float | None:
        v = v[np.isfinite(v)]
        return round(float(np.percentile(v, q)), 4) if len(v) else None

    for name in solvers:
        c = controller_factory(name, horizon)(MPC_DT_S, 1 if mission.zones else 0)
        run = closed_loop(c, mission, seconds, profile=True)
        t = run["solve_ms"][1:]
        cpu = run["cpu_ms"][1:]
        split = run["split_ms"][1:]
        depth = keepout_depth(mission.zones, run["x"][:, :3])
        entry: dict[str, Any] = {
            "backend": getattr(c, "backend", None),
            "hpipm": getattr(getattr(c, "compiled", None), "hpipm", None),  # the compiled step's HPIPM/BLASFEO
            "keepout_max_depth_m": round(max(0.0, float(depth.max())), 4) if mission.zones else None,
            "median_ms": round(float(np.median(t)), 3),
            "p99_ms": round(float(np.percentile(t, 99)), 3),
            "max_ms": round(float(t.max()), 3),
            "cpu_median_ms": round(float(np.median(cpu)), 3),
            "cpu_p99_ms": round(float(np.percentile(cpu, 99)), 3),
            "rmse_m": round(tracking_rmse(run, mission.lead_in_s), 6),
            "cold_ms": round(float(run["solve_ms"][0]), 3),
            "solves": len(t),
            "failed": int((~run["ok"]).sum()),
            "overrun": int((t > MPC_DT_S * 1e3).sum()),
        }
        if name != REFERENCE:  # where an RTI step's time goes (wall clock, per solve): median and p99 of each part
            other = t - split[:, 0] - split[:, 1]
            entry["split_ms"] = {
                "qp_data": {"median": ms(split[:, 0], 50), "p99": ms(split[:, 0], 99)},
                "qp_solve": {"median": ms(split[:, 1], 50), "p99": ms(split[:, 1], 99)},
                "other": {"median": ms(other, 50), "p99": ms(other, 99)},
            }
        out["solvers"][name] = entry
    s = out["solvers"]
    if FAST in s and REFERENCE in s:
        out["p99_speedup"] = round(s[REFERENCE]["p99_ms"] / max(s[FAST]["p99_ms"], 1e-9), 2)
        ref = max(s[REFERENCE]["rmse_m"], 1e-12)
        out["rmse_rel_diff"] = round(abs(s[FAST]["rmse_m"] - s[REFERENCE]["rmse_m"]) / ref, 4)
    for name, e in s.items():  # ratios of this run's p99s (wall and CPU): < 1 is faster than the other path
        for other in (BASELINE, REFERENCE):
            if other in s and other != name:
                e[f"p99_ratio_vs_{other}"] = round(e["p99_ms"] / max(s[other]["p99_ms"], 1e-9), 3)
                e[f"cpu_p99_ratio_vs_{other}"] = round(e["cpu_p99_ms"] / max(s[other]["cpu_p99_ms"], 1e-9), 3)
        if REFERENCE in s and name != REFERENCE:
            e["rmse_rel_diff_vs_ipopt"] = round(
                abs(e["rmse_m"] - s[REFERENCE]["rmse_m"]) / max(s[REFERENCE]["rmse_m"], 1e-12), 4
            )
    return out


def format_mpc(r: dict[str, Any]) -> str:
    lines = [
        f"closed-loop {r['mission']}, N = {r['horizon']}, {r['seconds']:.0f} s, load avg {r['load_avg'][0]:.2f} "
        f"on {r['cpus']} CPUs (times exclude the cold start; CPU = the solving thread's CPU time)",
        f"{'solver':<11} {'backend':<9} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'CPU p50':>8} {'CPU p99':>8} "
        f"{'cold ms':>8} {'RMSE m':>10} {'overrun':>8} {'failed':>7}",
    ]
    for name, s in r["solvers"].items():
        lines.append(
            f"{name:<11} {s.get('backend', '-'):<9} {s['median_ms']:>10.3f} {s['p99_ms']:>8.3f} {s['max_ms']:>8.3f} "
            f"{s.get('cpu_median_ms', 0):>8.3f} {s.get('cpu_p99_ms', 0):>8.3f} "
            f"{s['cold_ms']:>8.2f} {s['rmse_m']:>10.6f} {s['overrun']:>8d} {s['failed']:>7d}"
        )
    libs = {n: s["hpipm"] for n, s in r["solvers"].items() if s.get("hpipm")}
    if libs:  # the compiled step's HPIPM/BLASFEO (edge_service/hpipm.py; `edge build-cache --hpipm` imports one)
        lines.append("HPIPM/BLASFEO of the compiled step: " + ", ".join(f"{n} {lib}" for n, lib in libs.items()))
    split = {n: s["split_ms"] for n, s in r["solvers"].items() if s.get("split_ms")}
    if split:
        lines.append("where a solve's time goes (median / p99 ms): QP data, QP solve, the rest (Python around them)")
        for name, sp in split.items():

            def f(part: dict[str, Any]) -> str:
                med, p99 = part["median"], part["p99"]
                return "-" if med is None else f"{med:.3f} / {p99:.3f}"

            lines.append(f"  {name:<11} {f(sp['qp_data']):>17} {f(sp['qp_solve']):>17} {f(sp['other']):>17}")
    for name, sv in r["solvers"].items():
        if sv.get("keepout_max_depth_m") is not None:
            lines.append(f"{name}: deepest keep-out penetration {sv['keepout_max_depth_m']:.4f} m ({r['zones']} zones)")
    base, ref = r.get("baseline", "rti-sx"), r["reference"]
    for name, sv in r["solvers"].items():
        parts = []
        for other in (base, ref):
            if f"p99_ratio_vs_{other}" in sv:
                parts.append(
                    f"p99 {sv[f'p99_ratio_vs_{other}']:.3f}x {other}'s (CPU {sv[f'cpu_p99_ratio_vs_{other}']:.3f}x)"
                )
        if "rmse_rel_diff_vs_ipopt" in sv:
            parts.append(f"RMSE {100 * sv['rmse_rel_diff_vs_ipopt']:.2f}% from ipopt's")
        if parts:
            lines.append(f"{name}: " + "; ".join(parts))
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# bench edge
# --------------------------------------------------------------------------------------------------
def _missed_slots(times: list[float], t0: float, t1: float, period: float) -> tuple[int, int]:
    """(missed, expected) 50 ms slots in [t0, t1] given the arrival times of usable commands."""
    expected = round((t1 - t0) / period)
    pts = [t0] + [t for t in times if t0 <= t <= t1] + [t1]
    missed = 0
    for a, b in itertools.pairwise(pts):
        missed += max(0, round((b - a) / period) - 1)
    return min(missed, expected), expected


# the bench's agents fly a switch that does not depend on the edge's horizon: the plan policy refuses an edge whose
# horizon is below its margin + reserve (1.5 s), and `bench edge --horizon` measures short ones too
BENCH_POLICY = "resilient"


async def _drive(
    port: int, key: bytes, uavs: int, seconds: float, warmup: float, pids: list[int] | None = None
) -> dict[str, Any]:
    """M real agents (the agent's own UDP shell and core) against the edge on 127.0.0.1:``port``; with ``pids``,
    the CPU those processes spend in the measurement window too."""
    from uav_agent.client import run_agent
    from uav_agent.config import AgentConfig
    from uav_agent.switch import PolicySpec
    from uavedge.missions import by_name

    rate = 1.0 / MPC_DT_S
    start = time.time() + 1.0  # hello, welcome and the cold starts before the flight
    total = warmup + seconds
    cfgs = [
        AgentConfig(
            uav_id=f"bench-{i:03d}",
            mission=by_name("circle"),
            duration=total,
            start_at=start,
            sensor_rate=rate,
            control_rate=rate,
            physics_hz=rate,
            pos_noise=0.0,
            vel_noise=0.0,
            att_noise=0.0,
            policy=PolicySpec(BENCH_POLICY),
        )
        for i in range(uavs)
    ]
    t0, t1 = start + warmup, start + total
    cpu: list[float] = []  # the edge's processes' CPU seconds at t0 and t1
    own: list[float] = []  # this process's (the clients': every agent runs here)

    async def sample_cpu() -> None:
        for t in (t0, t1):
            await asyncio.sleep(max(0.0, t - time.time()))
            cpu.append(_proc_cpu_s(pids or []))
            own.append(time.process_time())

    sampler = asyncio.ensure_future(sample_cpu())
    results = await asyncio.gather(
        *(run_agent(c, key, ("127.0.0.1", port), install_signals=False, record_commands=True) for c in cfgs)
    )
    await asyncio.wait_for(sampler, 10)
    out = _fleet_figures(results, t0, t1, seconds)
    n_cmds = out.pop("_commands")
    out["edge_cpu_ms_per_command"] = round(1e3 * (cpu[1] - cpu[0]) / n_cmds, 3) if pids and n_cmds else None
    # how much of the machine each side took over the window (cores busy on average): the clients share the
    # edge's cores, so an edge is judged at a load of edge + clients against the cores there are
    out["edge_cpu_cores"] = round((cpu[1] - cpu[0]) / seconds, 3) if pids else None
    out["clients_cpu_cores"] = round((own[1] - own[0]) / seconds, 3)
    return {"uavs": uavs, "seconds": seconds, **out}


def _fleet_figures(results: list[Any], t0: float, t1: float, seconds: float) -> dict[str, Any]:
    """The fleet's figures over the window [t0, t1]: commands and missed deadlines, solve times, latencies, time
    sync, bytes per datagram and per UAV."""
    rate, period = 1.0 / MPC_DT_S, MPC_DT_S
    missed = expected = missed_edge = 0
    late: list[float] = []
    solve: list[float] = []
    lat: list[float] = []
    rtt: list[float] = []
    n_cmds = n_bad = 0
    state_b = state_n = cmd_b = cmd_n = 0
    for res in results:
        st = res.core.stats
        state_b, state_n = state_b + st["state_bytes_tx"], state_n + st["states_tx"]
        cmd_b, cmd_n = cmd_b + st["command_bytes_rx"], cmd_n + st["commands_rx"]
        cmds = res.core.commands or []
        window = [c for c in cmds if t0 <= c.t_arrival <= t1]
        good = [c.t_arrival for c in window if c.status == "ok"]
        m, e = _missed_slots(good, t0, t1, period)
        missed, expected = missed + m, expected + e
        # the same slots as the edge sent them: a gap here is the edge's; one only on arrival is the downlink's or
        # this load generator's, whose one process runs every agent and shares the cores with the edge
        missed_edge += _missed_slots(sorted(c.t_gen for c in cmds if c.status == "ok"), t0, t1, period)[0]
        late += [c.t_arrival - c.t_gen for c in window]
        n_cmds += len(window)
        n_bad += sum(1 for c in window if c.status != "ok")
        solve += [c.solve_ms for c in window]
        lat += [c.l_loop for c in window]
        rtt += [r for t, r in res.core.sync_rtts if t0 <= t <= t1]

    def pct(xs: list[float], q: float, scale: float = 1.0, nd: int = 3) -> float | None:
        return round(scale * float(np.percentile(xs, q)), nd) if xs else None

    state_bytes = state_b / state_n if state_n else None
    cmd_bytes = cmd_b / cmd_n if cmd_n else None

    def kbit_s(size: float | None, hz: float) -> float | None:  # with the UDP and IPv4 headers (28 bytes)
        return None if size is None else round((size + UDP_IP_HEADER_BYTES) * 8 * hz / 1e3, 1)

    return {
        "_commands": n_cmds,
        "commands_per_s": round(n_cmds / seconds, 1),
        "missed_deadline_share": round(missed / max(expected, 1), 5),
        "missed": missed,
        "expected": expected,
        "missed_at_edge_share": round(missed_edge / max(expected, 1), 5),  # the same slots, counted on send
        "arrival_after_send_ms_p50": pct(late, 50, 1e3, 2),
        "arrival_after_send_ms_p99": pct(late, 99, 1e3, 2),
        "overrun_or_failed": n_bad,
        "solve_ms_p50": pct(solve, 50),
        "solve_ms_p99": pct(solve, 99),
        "latency_ms_p50": pct(lat, 50, 1e3, 2),
        "latency_ms_p99": pct(lat, 99, 1e3, 2),
        "time_sync_rtt_ms_p50": pct(rtt, 50, 1e3),
        "time_sync_rtt_ms_p99": pct(rtt, 99, 1e3),
        "state_bytes": None if state_bytes is None else round(state_bytes, 1),
        "command_bytes": None if cmd_bytes is None else round(cmd_bytes, 1),
        "state_kbit_s_per_uav": kbit_s(state_bytes, rate),
        "command_kbit_s_per_uav": kbit_s(cmd_bytes, rate),
    }


def _proc_cpu_s(pids: list[int]) -> float:
    """User + system CPU seconds of ``pids`` so far (all their threads), from /proc (gone processes count 0)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime (fields 14 and 15 of stat)
    return total


def _edge_argv(
    solver: str,
    horizon: int,
    workers: int,
    threads: int | None,
    max_sessions: int,
    key_file: Path,
    solves: str | None = None,
) -> list[str]:
    exe = str(Path(sys.executable).with_name("uavedge"))
    argv = [exe, "edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key_file), "--solver", solver]
    argv += ["--horizon", str(horizon), "--workers", str(workers), "--max-sessions", str(max_sessions)]
    # the bench's fleet shares one loopback address, as a fleet behind one carrier NAT does: its per-address limits
    argv += ["--hello-burst", str(max_sessions), "--max-sessions-per-address", str(max_sessions)]
    argv += ["--solves", solves] if solves is not None else []
    return argv + (["--threads", str(threads)] if threads is not None else [])


EDGE_FIELDS = (
    "mpc_backend",
    "mpc_hpipm",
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
    "hello_rejected_cap",
    "hello_rate_limited",
    "workers",
    "worker_restarts",
    "threads",
)


def bench_edge(
    uavs: int,
    seconds: float,
    solver: str = "rti",
    horizon: int = 40,
    warmup: float = 2.0,
    workers: int = 1,
    threads: int | None = None,
    solves: str | None = None,
) -> dict[str, Any]:
    """One run: a fresh `uavedge edge serve --workers W` subprocess, M clients, ``seconds`` measured after
    ``warmup``. The edge's CPU per command is measured from /proc over the measurement window (every edge
    process: the supervisor and its workers, all threads) against the commands the clients received in it; the
    UAVs per core it implies is the 50 ms period over that."""
    from uavedge.keys import load_key, write_key

    with tempfile.TemporaryDirectory() as tmp:
        key_file = write_key(Path(tmp) / "bench.key")
        key = load_key(key_file)
        cmd = _edge_argv(solver, horizon, workers, threads, uavs + 8, key_file, solves)
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)
        try:
            port, pids = None, [proc.pid]
            deadline = time.time() + 120
            assert proc.stderr is not None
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
                    pids = sorted({proc.pid, *obj.get("pids", [])})
            if port is None:
                raise RuntimeError("the edge did not report ready")
            result = run_loop(_drive(port, key, uavs, seconds, warmup, pids))
        finally:
            proc.terminate()
            try:
                _, err = proc.communicate(timeout=60)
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
        cpu_ms = result.pop("edge_cpu_ms_per_command", None)
        result.update(
            solver=solver,
            horizon=horizon,
            workers=workers,
            load_avg=list(os.getloadavg()),
            cpus=os.cpu_count(),
            meets_target=result["missed_deadline_share"] < DEADLINE_TARGET,
            edge_cpu_ms_per_command=cpu_ms,
            uavs_per_core=round(1e3 * MPC_DT_S / cpu_ms, 1) if cpu_ms else None,
        )
        if stats:
            result["edge"] = {k: stats.get(k) for k in EDGE_FIELDS}
            result["mpc_backend"] = stats.get("mpc_backend")
            result["mpc_hpipm"] = stats.get("mpc_hpipm")  # which HPIPM/BLASFEO the figures were measured on
            result["solves"] = stats.get("solves")  # where its solves ran: edge serve --solves
            result["solves_on_loop"] = stats.get("solves_on_loop")
        return result


REPEATED = (
    "commands_per_s",
    "missed_deadline_share",
    "missed_at_edge_share",
    "arrival_after_send_ms_p99",
    "solve_ms_p50",
    "solve_ms_p99",
    "latency_ms_p50",
    "latency_ms_p99",
    "time_sync_rtt_ms_p99",
    "edge_cpu_ms_per_command",
    "uavs_per_core",
    "edge_cpu_cores",
    "clients_cpu_cores",
)


def repeat_edge(
    uavs: int,
    seconds: float,
    solver: str,
    horizon: int,
    repeat: int,
    workers: int = 1,
    threads: int | None = None,
) -> dict[str, Any]:
    """The same configuration ``repeat`` times (a fresh edge each time, one after the other): every run, and for
    each figure its median and spread (min, max) over the runs. The summary row is the medians (never the best
    run); it meets the target if the median missed-deadline share does."""
    runs = [bench_edge(uavs, seconds, solver, horizon, workers=workers, threads=threads) for _ in range(repeat)]
    return _summarise(runs)


def _summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from repeated runs of one configuration: the medians (never the best run), with every run and each
    figure's median, min and max under ``over_repeats``."""
    summary: dict[str, Any] = {}
    for k in REPEATED:
        vals = [r[k] for r in runs if r.get(k) is not None]
        if vals:
            summary[k] = {"median": round(float(np.median(vals)), 5), "min": min(vals), "max": max(vals)}
    row = {k: v for k, v in runs[-1].items() if k not in REPEATED and k != "edge"}
    row.update({k: v["median"] for k, v in summary.items()})
    row["meets_target"] = bool(row["missed_deadline_share"] < DEADLINE_TARGET)
    row["repeat"] = len(runs)
    for k in ("mpc_backend", "mpc_hpipm"):
        row[k] = (runs[-1].get("edge") or {}).get(k)
    return {**row, "runs": runs, "over_repeats": summary}


def compare_solvers(
    uavs: int,
    seconds: float,
    solvers: list[str],
    horizon: int,
    repeat: int = 1,
    workers: int = 1,
    threads: int | None = None,
) -> dict[str, Any]:
    """The same fleet against each solver's edge, ``repeat`` times, interleaved (run 1 of every solver, then run 2,
    ...) so that every solver sees the same spells of machine load; per solver the medians over its runs, and each
    solver's median edge CPU per command against the last solver's (the baseline, e.g. rti-sx), from this one run."""
    per: dict[str, list[dict[str, Any]]] = {s: [] for s in solvers}
    for _ in range(repeat):
        for label in solvers:
            solver, _, solves = label.partition(":")  # "rti:pool": the solver with edge serve --solves pool
            run = bench_edge(uavs, seconds, solver, horizon, workers=workers, threads=threads, solves=solves or None)
            per[label].append({**run, "label": label})
    rows = [_summarise(per[s]) for s in solvers]
    out: dict[str, Any] = {"uavs": uavs, "compare_solvers": solvers, "repeat": repeat, "runs": rows}
    base = rows[-1].get("edge_cpu_ms_per_command")
    if base:
        out["edge_cpu_ratio_vs_" + solvers[-1]] = {
            r["label"]: round(r["edge_cpu_ms_per_command"] / base, 3) for r in rows if r.get("edge_cpu_ms_per_command")
        }
    return out


def compare_workers(
    uavs: int,
    seconds: float,
    solver: str,
    horizon: int,
    workers: list[int],
    threads: int | None = None,
    repeat: int = 1,
) -> dict[str, Any]:
    """The same fleet against ``edge serve --workers W`` for each W, one after the other, in this invocation
    (each ``repeat`` times: then each W's row is the medians, :func:`repeat_edge`)."""
    if repeat > 1:
        rows = [repeat_edge(uavs, seconds, solver, horizon, repeat, workers=w, threads=threads) for w in workers]
    else:
        rows = [bench_edge(uavs, seconds, solver, horizon, workers=w, threads=threads) for w in workers]
    return {"uavs": uavs, "compare_workers": workers, "runs": rows}


def find_max_uavs(
    seconds: float, solver: str, horizon: int, max_uavs: int, workers: int = 1, threads: int | None = None
) -> dict[str, Any]:
    """Largest M with < 1% missed deadlines: grow by doubling from 20 (or shrink), then bisect."""
    runs: dict[int, dict[str, Any]] = {}

    def ok(m: int) -> bool:
        if m not in runs:
            runs[m] = bench_edge(m, seconds, solver, horizon, workers=workers, threads=threads)
        return bool(runs[m]["meets_target"])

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
        "workers": workers,
        "target": f"missed deadlines < {100 * DEADLINE_TARGET:.0f}%",
        "runs": [runs[k] for k in sorted(runs)],
    }


def _solver_label(x: dict[str, Any]) -> str:
    """The row's solver, with where its solves ran (edge serve --solves) when the edge said."""
    name, where = str(x["solver"]), x.get("solves")
    if where is None:
        return name
    ran = "loop" if x.get("solves_on_loop") else "pool"
    return f"{name} ({ran})" if where == "auto" else f"{name} ({where})"


def format_edge(r: dict[str, Any]) -> str:
    if "over_repeats" in r:  # repeat_edge: every run, then the medians over them
        lines = [f"{r['repeat']} runs of the same configuration (a fresh edge each):", format_edge({"runs": r["runs"]})]
        lines.append(f"median over the {r['repeat']} runs (min - max):")
        for k, v in r["over_repeats"].items():
            lines.append(f"  {k:<26} {v['median']:>10g}   ({v['min']:g} - {v['max']:g})")
        lines.append(f"  meets the target (median missed deadlines < 1%): {'yes' if r['meets_target'] else 'no'}")
        return "\n".join(lines)
    runs = r.get("runs", [r])
    lines = [
        f"{'solver':<16} {'W':>3} {'UAVs':>5} {'cmd/s':>8} {'missed':>8} {'at edge':>8} {'solve p50':>10} "
        f"{'solve p99':>10} "
        f"{'lat p50':>8} {'lat p99':>8} {'sync RTT p99':>13} {'CPU ms/cmd':>11} {'UAVs/core':>10} {'ok':>4}"
    ]
    for x in runs:
        cpu = x.get("edge_cpu_ms_per_command")
        per_core = x.get("uavs_per_core")
        lines.append(
            f"{_solver_label(x):<16} {x.get('workers', 1):>3d} {x['uavs']:>5d} {x['commands_per_s']:>8.1f} "
            f"{100 * x['missed_deadline_share']:>7.2f}% {100 * x.get('missed_at_edge_share', 0):>7.2f}% "
            f"{x['solve_ms_p50'] or 0:>10.3f} {x['solve_ms_p99'] or 0:>10.3f} "
            f"{x['latency_ms_p50'] or 0:>8.2f} {x['latency_ms_p99'] or 0:>8.2f} "
            f"{x.get('time_sync_rtt_ms_p99') or 0:>13.3f} {cpu if cpu is not None else '-':>11} "
            f"{per_core if per_core is not None else '-':>10} {'yes' if x['meets_target'] else 'no':>4}"
        )
    for x in runs:
        if x.get("command_bytes"):
            lines.append(
                f"W = {x.get('workers', 1)}, M = {x['uavs']}: command {x['command_bytes']:.0f} B "
                f"({x['command_kbit_s_per_uav']} kbit/s per UAV), state {x['state_bytes']:.0f} B "
                f"({x['state_kbit_s_per_uav']} kbit/s per UAV), with UDP/IP headers"
            )
    for x in runs:
        per_core = x.get("uavs_per_core")
        if per_core:
            lines.append(
                f"W = {x.get('workers', 1)}, M = {x['uavs']}: the edge spent {x['edge_cpu_ms_per_command']:.2f} ms "
                f"of CPU per command (all its processes, /proc) -> {per_core:g} UAVs at 20 Hz per core, about "
                f"{int(per_core * x['cpus'])} on {x['cpus']} cores if the edge had them to itself"
            )
        if x.get("edge_cpu_cores") is not None and x.get("clients_cpu_cores") is not None:
            lines.append(
                f"W = {x.get('workers', 1)}, M = {x['uavs']}: busy cores, edge {x['edge_cpu_cores']:.2f} + clients "
                f"{x['clients_cpu_cores']:.2f} of {x['cpus']}"
            )
    if "max_uavs" in r:
        lines.append(f"largest M with {r['target']} (W = {r.get('workers', 1)}): {r['max_uavs']}")
    if "compare_solvers" in r:
        lines.append(f"each row: one solver, medians over {r['repeat']} interleaved runs")
        for k, v in r.items():
            if k.startswith("edge_cpu_ratio_vs_"):
                ratios = ", ".join(f"{s} {x:.3f}x" for s, x in v.items())
                lines.append(f"edge CPU per command against {k.removeprefix('edge_cpu_ratio_vs_')}'s: {ratios}")
    lines.append(
        f"(N = {runs[0]['horizon']}, load avg {runs[-1]['load_avg'][0]:.2f} "
        f"on {runs[-1]['cpus']} CPUs, the clients sharing them; W = edge worker processes; deadline = a 50 ms "
        f"slot without a usable command on arrival, 'at edge' as the edge sent them; times in ms)"
    )
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------------
# bench lab
# --------------------------------------------------------------------------------------------------
def bench_lab(
    profile: str = "paper-latency", policy: str = "resilient", sweep_runs: int = 4, jobs: tuple[int, ...] = (1, 2)
) -> dict[str, Any]:
    """The virtual-time lab's speed: one whole run (its wall time and CPU time against the mission's length,
    in this process, on one core), then the same small sweep at each ``jobs``, side by side."""
    from experiments.config import run_config
    from experiments.lab import run_virtual
    from experiments.sweep import run_sweep, specs_for

    cfg = run_config(profile, policy=policy, seed=1, plots=False)
    w0, c0 = time.perf_counter(), time.process_time()
    s = run_virtual(cfg, write=False)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    out: dict[str, Any] = {
        "run": {
            "profile": profile,
            "policy": policy,
            "mission_s": s["duration_s"],
            "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3),
            "faster_than_real_time": round(s["duration_s"] / wall, 1),
            "ok": s["ok"],
        },
        "sweep": [],
        "cpus": os.cpu_count(),
        "load_avg": list(os.getloadavg()),
    }
    specs = specs_for(["blackout"], ["resilient"], ["circle"], sweep_runs)
    for j in jobs:
        r = run_sweep(specs, jobs=j)
        out["sweep"].append({"jobs": j, "runs": len(specs), "wall_s": r["wall_s"], "runs_per_s": r["runs_per_s"]})
    return out


def format_lab(r: dict[str, Any]) -> str:
    run = r["run"]
    lines = [
        f"one virtual run, {run['profile']} / {run['policy']}, {run['mission_s']:g} s mission: {run['wall_s']:.2f} s "
        f"wall, {run['cpu_s']:.2f} s CPU ({run['faster_than_real_time']}x faster than real time)",
        f"{'jobs':>5} {'runs':>5} {'wall s':>8} {'runs/s':>8}",
    ]
    lines += [f"{x['jobs']:>5} {x['runs']:>5} {x['wall_s']:>8.2f} {x['runs_per_s']:>8.3f}" for x in r["sweep"]]
    lines.append(f"(blackout / resilient, 30 s missions; load avg {r['load_avg'][0]:.2f} on {r['cpus']} CPUs)")
    return "\n".join(lines)
