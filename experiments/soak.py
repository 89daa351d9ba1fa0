"""The soak (``scripts/soak --minutes M --uavs N``): a long flight of a fleet against one edge, watched for leaks.

Processes, on loopback: one ``uavedge edge serve`` (``--workers W``: the supervisor and its workers), one
``uavedge netem relay`` with a bursty profile (default ``bursty-loss``, its phases repeated over the whole soak;
each UAV has its own source address, so its own link), and one fleet process flying N real UAV agents
(``run_agent``, each on its own socket) for M minutes. Every ``--sample`` seconds it reads each process's
resident memory (VmRSS) and open file descriptors from /proc.

It fails (exit 1) when, after the warm-up,

* any process's RSS or fd count grew by more than 5 % (the median of the first samples after the warm-up
  against the median of the last ones),
* any process died (an edge worker restarted counts: ``worker_restarts``), or exited non-zero,
* a datagram went uncounted: every datagram the relay forwarded to the edge is counted by the edge
  (``datagrams_rx`` = relay uplink ``forwarded``, less the relay's send errors), each one by its fate
  (``accepted`` + every ``rejected_*`` = ``datagrams_rx``), every datagram the edge sent reached the relay
  (``datagrams_tx`` = relay downlink ``submitted``), and the fleet received what the relay forwarded to it
  within the in-flight margin at the end (3 per UAV and the relay's send errors: commands to a UAV that has
  just said bye; 30 per UAV whose bye was lost; and 25 per rebind, when a UAV moves to a fresh source port,
  ``uav fly --rebind-after``: what was on its way to the old one).

* the relay's table of UAV sources grew beyond the live UAVs: every ``{"event": "sources"}`` line the relay prints
  each second after the warm-up must hold at most one source per UAV plus one per rebind of the last
  ``source_idle + 2`` seconds (a rebound UAV's old port is forgotten ``SOURCE_IDLE_S`` after its last datagram), it
  must have seen exactly one source per UAV and per rebind, and refused none. The relay's open fds are judged less
  its sources (one upstream socket each), which come and go with the rebinds.

The UAVs rebind (``--rebind-after``, a fresh source port after that long without a datagram from the edge; the CI
soak takes 0.3 s so that bursty-loss's longer bursts make tens of rebinds in two minutes).

The shutdown is ordered so that the counts can be exact: the fleet lands (each UAV says bye), one second of quiet,
then the edge stops (its last byes reach the relay), then the relay. It writes ``soak.json`` (every sample and
every check) and prints a short table.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import statistics
import sys
import time
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer

from experiments.children import Child
from uavedge import atomic, flags
from uavedge.runtime import on_stop_signals

GROWTH_LIMIT = 0.05
READY_TIMEOUT_S = 120.0
SOURCE_IDLE_S = 5.0  # the relay's --source-idle in the soak
SOURCES_EVERY_S = 1.0  # the relay's --report-every

app = typer.Typer(add_completion=False, no_args_is_help=True, help="A leak-watching soak of edge, relay and fleet.")


# --------------------------------------------------------------------------------------------------
# /proc
# --------------------------------------------------------------------------------------------------
def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def fd_count(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


def children(pid: int) -> list[int]:
    try:
        return [int(x) for x in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except (OSError, ValueError):
        return []


def growth(values: list[int], window: int) -> tuple[float, float, float]:
    """(baseline, final, growth): the medians of the first and the last ``window`` values, and final/base - 1."""
    w = max(1, min(window, len(values) // 2 or 1))
    base, final = statistics.median(values[:w]), statistics.median(values[-w:])
    return base, final, (final / base - 1.0) if base else 0.0


# --------------------------------------------------------------------------------------------------
# the profile, repeated over the soak
# --------------------------------------------------------------------------------------------------
def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    raise ValueError(f"cannot repeat a profile with a value of type {type(v).__name__}")


def looped_profile(name: str, seconds: float, out: Path) -> Path:
    """``name``'s phases repeated every ``duration_s`` over ``seconds``, as a profile file in ``out``."""
    from netem_profiles.profile import load_profile, profiles_dir

    load_profile(name)  # ProfileError (a ValueError) names the file and the field
    src = Path(name) if Path(name).is_file() else profiles_dir() / f"{name}.toml"
    data = tomllib.loads(src.read_text(encoding="utf-8"))
    period = float(data.get("duration_s") or 0)
    phases = data.get("phase", [])
    if period <= 0 or not phases:
        raise ValueError(f"{name}: needs duration_s and phases to be repeated")
    lines = [f"name = {json.dumps(str(data.get('name', src.stem)) + '-soak')}"]
    lines.append(f"description = {json.dumps('soak: ' + str(data.get('description', '')))}")
    total = seconds + period
    lines.append(f"duration_s = {total:g}")
    for name_, v in data.items():
        if name_ in ("name", "description", "duration_s", "phase"):
            continue
        if isinstance(v, dict):
            lines.append(f"\n[{name_}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items()]
        else:
            lines.insert(3, f"{name_} = {_toml_value(v)}")
    k = 0
    while k * period < total:
        for ph in phases:
            if float(ph.get("end_s", ph.get("start_s", 0.0))) + k * period > total:
                continue
            lines.append("\n[[phase]]")
            for kk, vv in ph.items():
                if kk == "name":
                    vv = f"{vv}-{k}"
                elif kk in ("start_s", "end_s"):
                    vv = float(vv) + k * period
                lines.append(f"{kk} = {_toml_value(vv)}")
        k += 1
    path = out / f"{src.stem}-soak.toml"
    atomic.write_text(path, "\n".join(lines) + "\n")
    load_profile(path)
    return path


def _uavedge() -> list[str]:
    return [sys.executable, "-m", "experiments.cli"]


# --------------------------------------------------------------------------------------------------
# the soak
# --------------------------------------------------------------------------------------------------
async def soak(
    minutes: float,
    uavs: int,
    out: Path,
    *,
    profile: str = "bursty-loss",
    workers: int = 0,
    sample_s: float = 5.0,
    warmup_s: float | None = None,
    progress: bool = True,
    rebind_after: float | None = None,
) -> dict[str, Any]:
    from uavedge.keys import write_key

    out.mkdir(parents=True, exist_ok=True)
    seconds = 60.0 * minutes
    warmup = warmup_s if warmup_s is not None else max(30.0, 0.1 * seconds)
    key = write_key(out / "soak.key", overwrite=True)
    prof = looped_profile(profile, seconds + 30.0, out)
    t0 = time.time() + 4.0  # the profile's origin and the mission's t = 0 (the fleet waits for it)

    def say(message: str) -> None:
        if progress:
            print(message, file=sys.stderr, flush=True)

    kids: dict[str, Child] = {}
    report: dict[str, Any] = {"minutes": minutes, "uavs": uavs, "profile": profile, "warmup_s": warmup}
    report["rebind_after"] = rebind_after
    samples: list[dict[str, Any]] = []
    relay_sources: list[dict[str, Any]] = []  # every {"event": "sources"} line of the relay's
    try:
        worker_pids = await _start(kids, out, key, prof, uavs, workers, seconds, t0, rebind_after, relay_sources)
        say(f"soak: {uavs} UAVs for {minutes:g} min through {profile} (edge pid {kids['edge'].pid}, "
            f"workers {worker_pids or 'in-process'}); sampling every {sample_s:g} s; logs in {out}")  # fmt: skip
        roles = {"edge": kids["edge"].pid, "relay": kids["relay"].pid, "fleet": kids["fleet"].pid}
        roles.update({f"edge-worker-{i}": p for i, p in enumerate(worker_pids)})
        died = await _sample(kids, roles, worker_pids, relay_sources, samples, t0, sample_s, say if progress else None)
        rc_fleet = await kids["fleet"].stop(30.0)
        await asyncio.sleep(1.0)  # quiet: nothing in flight any more
        rc_edge = await kids["edge"].stop(30.0)
        await asyncio.sleep(0.5)  # the edge's last byes reach the relay
        rc_relay = await kids["relay"].stop(30.0)
    finally:
        for k in kids.values():
            if k.returncode is None:
                with contextlib.suppress(Exception):
                    await k.stop(10.0)
    rcs = {"edge": rc_edge, "relay": rc_relay, "fleet": rc_fleet}
    report.update(_checks(samples, roles, warmup, kids, died, rcs, relay_sources))
    report["relay_sources"] = relay_sources
    report["samples"] = samples
    atomic.write_json(out / "soak.json", report, indent=1)
    return report


async def _start(
    kids: dict[str, Child],
    out: Path,
    key: Path,
    prof: Path,
    uavs: int,
    workers: int,
    seconds: float,
    t0: float,
    rebind_after: float | None,
    relay_sources: list[dict[str, Any]],
) -> list[int]:
    """The edge, the relay (its ``sources`` lines into ``relay_sources``) and the fleet, each once the one before
    is ready; the edge's worker pids."""
    edge_argv = _uavedge() + ["edge", "serve", "--bind", "127.0.0.1:0", "--key-file", str(key)]
    edge_argv += ["--workers", str(workers), "--max-sessions", str(uavs + 8)]
    edge_argv += ["--hello-burst", str(uavs + 8), "--max-sessions-per-address", str(uavs + 8)]  # one relay address
    kids["edge"] = await Child("edge", edge_argv, out / "edge.log").start()
    ready = await kids["edge"].wait_event("ready", READY_TIMEOUT_S)
    edge_port = int(ready["bind"].rsplit(":", 1)[1])
    relay_argv = _uavedge() + ["netem", "relay", "--profile", str(prof), "--listen", "127.0.0.1:0"]
    relay_argv += ["--edge", f"127.0.0.1:{edge_port}", "--seed", "1", "--start-at", f"{t0:.6f}"]
    relay_argv += ["--source-idle", f"{SOURCE_IDLE_S:g}", "--report-every", f"{SOURCES_EVERY_S:g}"]

    def on_relay_event(_: str, event: dict[str, Any]) -> None:
        if event["event"] == "sources":
            relay_sources.append(event)

    kids["relay"] = await Child("relay", relay_argv, out / "relay.log", on_relay_event).start()
    listening = await kids["relay"].wait_event("listening", READY_TIMEOUT_S)
    relay_port = int(listening["listen"].rsplit(":", 1)[1])
    fleet_argv = [sys.executable, "-m", "experiments.soak", "fleet", "--edge", f"127.0.0.1:{relay_port}"]
    fleet_argv += ["--uavs", str(uavs), "--seconds", f"{seconds:g}", "--key-file", str(key)]
    fleet_argv += ["--start-at", f"{t0:.6f}"]
    if rebind_after is not None:
        fleet_argv += ["--rebind-after", f"{rebind_after:g}"]
    kids["fleet"] = await Child("fleet", fleet_argv, out / "fleet.log").start()
    await kids["fleet"].wait_event("ready", READY_TIMEOUT_S)
    return [p for p in ready.get("pids", []) if p != kids["edge"].pid]


async def _sample(
    kids: dict[str, Child],
    roles: dict[str, int],
    worker_pids: list[int],
    relay_sources: list[dict[str, Any]],
    samples: list[dict[str, Any]],
    t0: float,
    sample_s: float,
    say: Callable[[str], None] | None,
) -> list[str]:
    """Every process's memory and open files every ``sample_s`` until the fleet exits; the roles that died."""
    died: list[str] = []
    next_t = time.time()
    last_say = 0.0
    while kids["fleet"].returncode is None:
        now = time.time()
        row: dict[str, Any] = {"t": round(now - t0, 2)}
        for role, pid in roles.items():
            row[role] = {"rss_kb": rss_kb(pid), "fds": fd_count(pid)}
        if relay_sources and row["relay"]["fds"] is not None:  # its sockets less its UAV sources'
            row["relay"]["sources"] = relay_sources[-1]["table"]
            row["relay"]["fds_less_sources"] = row["relay"]["fds"] - row["relay"]["sources"]
        for role in ("edge", "relay"):
            if kids[role].returncode is not None and role not in died:
                died.append(role)
        workers_now = sorted(children(kids["edge"].pid)) if worker_pids else []
        if workers_now != sorted(worker_pids) and "edge-worker" not in died:
            died.append("edge-worker")
        samples.append(row)
        if say is not None and now - last_say >= max(60.0, sample_s):
            last_say = now
            say("soak: t = {:.0f} s, RSS MB: {}".format(
                now - t0, ", ".join(f"{r} {(row[r]['rss_kb'] or 0) / 1024:.1f}" for r in roles)))  # fmt: skip
        next_t += sample_s
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(kids["fleet"].wait(), max(0.0, next_t - time.time()))
    return died


def _growth_checks(
    samples: list[dict[str, Any]], roles: dict[str, int], warmup: float, failures: list[str]
) -> dict[str, Any]:
    """Each process's memory and open files after the warm-up: their growth (a failure above GROWTH_LIMIT)."""
    after = [s for s in samples if s["t"] >= warmup]
    window = max(3, len(after) // 10)
    procs: dict[str, Any] = {}
    for role in roles:
        entry: dict[str, Any] = {"pid": roles[role]}
        # the relay opens a socket per UAV source and closes it when the source is forgotten: its fds are judged less
        # its sources (which _sources_check judges)
        for metric in ("rss_kb", "fds_less_sources" if role == "relay" else "fds"):
            vals = [s[role][metric] for s in after if s.get(role, {}).get(metric) is not None]
            if len(vals) < 2:
                failures.append(f"{role}: too few {metric} samples after the warm-up ({len(vals)})")
                continue
            base, final, g = growth(vals, window)
            entry[metric] = {"baseline": base, "final": final, "growth": round(g, 4), "max": max(vals)}
            if g > GROWTH_LIMIT:
                failures.append(f"{role}: {metric} grew {100 * g:.1f} % after the warm-up ({base:g} -> {final:g})")
        procs[role] = entry
    return procs


def _checks(
    samples: list[dict[str, Any]],
    roles: dict[str, int],
    warmup: float,
    kids: dict[str, Child],
    died: list[str],
    rcs: dict[str, int | None],
    relay_sources: list[dict[str, Any]],
) -> dict[str, Any]:
    failures: list[str] = []
    procs = _growth_checks(samples, roles, warmup, failures)
    for role in died:
        failures.append(f"{role}: died during the soak")
    for role, rc in rcs.items():
        if rc != 0:
            failures.append(f"{role}: exited with code {rc}")
    edge = kids["edge"].events.get("stats", {})
    relay = kids["relay"].events.get("stats", {})
    fleet = kids["fleet"].events.get("stats", {})
    up, down = relay.get("uplink", {}), relay.get("downlink", {})
    err = relay.get("send_errors", 0)
    acct: dict[str, Any] = {
        "relay_uplink_forwarded": up.get("forwarded"),
        "edge_datagrams_rx": edge.get("datagrams_rx"),
        "edge_accepted_plus_rejected": edge.get("accepted", 0)
        + sum(v for k, v in edge.items() if k.startswith("rejected_") and isinstance(v, int)),
        "edge_datagrams_tx": edge.get("datagrams_tx"),
        "relay_downlink_submitted": down.get("submitted"),
        "relay_downlink_forwarded": down.get("forwarded"),
        "fleet_datagrams_rx": fleet.get("datagrams_rx"),
        "relay_send_errors": err,
        # in flight at the end: 3 per UAV, and 30 (a second of commands and time-sync replies, until its states
        # are too old) per UAV whose bye the bursts lost; per rebind, what the edge sent to the UAV's old port
        # before it heard from the new one
        "margin_end": 3 * len(fleet.get("per_uav", []))
        + 30 * max(0, len(fleet.get("per_uav", [])) - edge.get("bye_rx", 0))
        + 25 * fleet.get("rebinds", 0)
        + err,
        "edge_worker_restarts": edge.get("worker_restarts", 0),
    }
    sources = _sources_check(relay_sources, relay, fleet, warmup, failures)
    if not edge or not relay or not fleet:
        failures.append(f"missing stats lines: edge {bool(edge)}, relay {bool(relay)}, fleet {bool(fleet)}")
    else:
        if not 0 <= acct["relay_uplink_forwarded"] - acct["edge_datagrams_rx"] <= err:
            failures.append(
                f"uplink: the relay forwarded {acct['relay_uplink_forwarded']} datagrams to the edge, the edge "
                f"counted {acct['edge_datagrams_rx']} (relay send errors {err})"
            )
        if acct["edge_accepted_plus_rejected"] != acct["edge_datagrams_rx"]:
            failures.append(f"edge: accepted + rejected = {acct['edge_accepted_plus_rejected']} != datagrams_rx")
        if acct["edge_datagrams_tx"] != acct["relay_downlink_submitted"]:
            failures.append(
                f"downlink: the edge sent {acct['edge_datagrams_tx']}, the relay got {acct['relay_downlink_submitted']}"
            )
        if not 0 <= acct["relay_downlink_forwarded"] - acct["fleet_datagrams_rx"] <= acct["margin_end"]:
            failures.append(
                f"downlink: the relay forwarded {acct['relay_downlink_forwarded']} to the fleet, which counted "
                f"{acct['fleet_datagrams_rx']} (margin {acct['margin_end']})"
            )
        if acct["edge_worker_restarts"]:
            failures.append(f"edge: {acct['edge_worker_restarts']} worker restarts")
    return {
        "ok": not failures,
        "failures": failures,
        "processes": procs,
        "datagrams": acct,
        "edge": {k: edge.get(k) for k in ("commands_tx", "sessions_opened", "workers", "cpu_ms_per_command")},
        "fleet": {k: fleet.get(k) for k in ("edge_share_min", "edge_share_mean", "commands_applied", "rebinds")},
        "relay": {
            k: relay.get(k) for k in ("uavs", "rejected_sources", "dropped_loss", "sources_max", "sources_forgotten")
        },
        "sources": sources,
        "samples_after_warmup": sum(1 for s in samples if s["t"] >= warmup),
    }


def format_report(r: dict[str, Any]) -> str:
    lines = [
        f"soak: {r['uavs']} UAVs, {r['minutes']:g} min, {r['profile']}, warm-up {r['warmup_s']:g} s "
        f"({r['samples_after_warmup']} samples after it)",
        f"{'process':<15} {'pid':>7} {'RSS MB start':>13} {'RSS MB end':>11} {'growth':>8} {'fds':>9} {'growth':>8}",
    ]
    for role, e in r["processes"].items():
        rss, fds = e.get("rss_kb"), e.get("fds") or e.get("fds_less_sources")  # the relay's: less its sources
        if not rss or not fds:
            lines.append(f"{role:<15} {e['pid']:>7} (no samples)")
            continue
        fd_span = f"{fds['baseline']:g}->{fds['final']:g}"
        lines.append(
            f"{role:<15} {e['pid']:>7} {rss['baseline'] / 1024:>13.1f} {rss['final'] / 1024:>11.1f} "
            f"{100 * rss['growth']:>7.2f}% {fd_span:>9} {100 * fds['growth']:>7.2f}%"
            + (" (fds less its UAV sources)" if "fds_less_sources" in e else "")
        )
    d = r["datagrams"]
    lines.append(
        f"uplink: relay forwarded {d['relay_uplink_forwarded']}, edge counted {d['edge_datagrams_rx']} "
        f"(accepted + rejected {d['edge_accepted_plus_rejected']}); downlink: edge sent {d['edge_datagrams_tx']}, "
        f"relay got {d['relay_downlink_submitted']}, forwarded {d['relay_downlink_forwarded']}, fleet counted "
        f"{d['fleet_datagrams_rx']} (end margin {d['margin_end']})"
    )
    f = r["fleet"]
    if f.get("edge_share_mean") is not None:
        lines.append(
            f"fleet: on the edge {100 * f['edge_share_mean']:.1f} % of the time on average (least: "
            f"{100 * f['edge_share_min']:.1f} %), {f['commands_applied']} commands applied; edge: "
            f"{r['edge']['commands_tx']} commands, {r['edge']['workers']} worker(s), "
            f"{r['edge']['cpu_ms_per_command']} ms CPU per command"
        )
    rl = r.get("relay") or {}
    src = r.get("sources") or {}
    lines.append(
        f"relay: {rl.get('uavs')} source addresses (UAV sockets) seen, {rl.get('sources_forgotten')} forgotten, "
        f"{rl.get('rejected_sources')} datagrams from sources beyond its table refused; the UAVs rebound their sockets "
        f"{f.get('rebinds')} times; after the warm-up the table held at most {src.get('table_max')} sources "
        f"(allowed at that moment: {src.get('allowed_at_max')}, the live UAVs and the rebinds of the last "
        f"{SOURCE_IDLE_S + 2 * SOURCES_EVERY_S:g} s)"
    )
    lines.append("OK" if r["ok"] else "FAILED: " + "; ".join(r["failures"]))
    return "\n".join(lines)


def _sources_check(
    events: list[dict[str, Any]], relay: dict[str, Any], fleet: dict[str, Any], warmup: float, failures: list[str]
) -> dict[str, Any]:
    """The relay's source table against the live UAVs: after the warm-up, each sample holds at most one source per UAV
    and one per rebind of the last ``SOURCE_IDLE_S + 2 * SOURCES_EVERY_S`` seconds; one source seen per UAV and per
    rebind; none refused. Appends to ``failures``; returns the figures."""
    uavs = len(fleet.get("per_uav", []))
    rebind_t = sorted(fleet.get("rebind_t", []))
    window = SOURCE_IDLE_S + 2 * SOURCES_EVERY_S
    worst: dict[str, Any] = {"table_max": None, "allowed_at_max": None, "t": None}
    over = []
    for ev in events:
        if ev.get("t", -1.0) < warmup:
            continue
        t = float(ev["t"])
        recent = sum(1 for r in rebind_t if t - window < r <= t)
        allowed = uavs + recent
        if worst["table_max"] is None or ev["table"] > worst["table_max"]:
            worst = {"table_max": ev["table"], "allowed_at_max": allowed, "t": t}
        if ev["table"] > allowed:
            over.append(f"t = {t:g} s: {ev['table']} > {allowed}")
    if relay and fleet:
        if not events:
            failures.append("relay: no sources lines (--report-every)")
        if over:
            failures.append(f"relay: its source table held more than the live UAVs and recent rebinds: {over[:3]}")
        expected = uavs + int(fleet.get("rebinds", 0))
        if relay.get("uavs") != expected:
            failures.append(
                f"relay: saw {relay.get('uavs')} sources, expected {expected} ({uavs} UAVs + {fleet.get('rebinds')} "
                "rebinds): a live source was forgotten, or a rebind not seen"
            )
        if relay.get("rejected_sources"):
            failures.append(f"relay: refused {relay['rejected_sources']} datagrams of sources beyond its table")
    return {**worst, "window_s": window, "rebinds": len(rebind_t), "samples": sum(ev["t"] >= warmup for ev in events)}


# --------------------------------------------------------------------------------------------------
# the fleet process
# --------------------------------------------------------------------------------------------------
class _ModeCount:
    """A telemetry sink that only counts the rows flown on the edge."""

    def __init__(self) -> None:
        self.rows = 0
        self.edge = 0

    def write(self, row: Any) -> None:
        self.rows += 1
        self.edge += row.get("mode") == "edge"

    def flush(self) -> None:
        pass


async def fly_fleet(
    edge: tuple[str, int], uavs: int, seconds: float, key: bytes, start_at: float, rebind_after: float | None = None
) -> dict[str, Any]:
    from uav_agent.client import run_agent
    from uav_agent.config import AgentConfig
    from uavedge.missions import by_name

    stop = asyncio.Event()
    sinks = [_ModeCount() for _ in range(uavs)]
    # the real agent at its real rates (states at 50 Hz), with coarse physics (one RK4 step per tick, as bench edge
    # does), so that 20 of them in one process leave the edge its cores on a 2-core machine (at 400 Hz physics
    # the fleet could not keep up: it ticked at 13 % of its rate in a 30 min soak and its sockets overflowed)
    cfgs = [
        AgentConfig(
            uav_id=f"soak-{i:03d}",
            mission=by_name("circle"),
            duration=seconds,
            start_at=start_at,
            seed=i + 1,
            physics_hz=AgentConfig.sensor_rate,
        )
        for i in range(uavs)
    ]
    print(json.dumps({"event": "ready", "service": "fleet", "uavs": uavs}), file=sys.stderr, flush=True)
    extra: dict[str, Any] = {} if rebind_after is None else {"rebind_after": rebind_after}
    rebind_t: list[float] = []  # mission time of every rebind (the relay's sources are judged against them)

    def on_event(event: dict[str, Any]) -> None:
        if event.get("event") == "rebind":
            rebind_t.append(round(time.time() - start_at, 3))

    with on_stop_signals(stop.set):
        results = await asyncio.gather(
            *(
                run_agent(
                    c, key, edge, bind=("127.0.0.1", 0), install_signals=False, stop=stop, logs=[s],
                    on_event=on_event, **extra,
                )
                for c, s in zip(cfgs, sinks)
            )
        )  # fmt: skip
    total: dict[str, Any] = {"event": "stats", "service": "fleet", "per_uav": []}
    for res, sink in zip(results, sinks):
        st = dict(res.core.stats.counters)
        for k, v in st.items():
            total[k] = total.get(k, 0) + v
        total["per_uav"].append({"uav_id": res.core.cfg.uav_id, "edge_share": sink.edge / max(1, sink.rows)})
    shares = [u["edge_share"] for u in total["per_uav"]]
    total.update(edge_share_min=round(min(shares), 4), edge_share_mean=round(sum(shares) / len(shares), 4))
    total["rebind_t"] = sorted(rebind_t)
    return total


# --------------------------------------------------------------------------------------------------
# commands
# --------------------------------------------------------------------------------------------------
@app.command("run")
def run_command(
    minutes: float = typer.Option(2.0, "--minutes", help="How long the fleet flies."),
    uavs: int = typer.Option(5, "--uavs", help="UAVs in the fleet (one process, one socket each)."),
    profile: str = typer.Option("bursty-loss", "--profile", help="The relay's profile, repeated over the soak."),
    workers: int = typer.Option(0, "--workers", help="`edge serve --workers` (0: one per CPU)."),
    sample: float = typer.Option(5.0, "--sample", help="Seconds between samples of RSS and open fds."),
    warmup: float | None = typer.Option(None, "--warmup", help="Seconds not judged (default: 10 %, at least 30)."),
    out: Path | None = typer.Option(None, "--out", help="Where soak.json and the logs go (default runs/soak-TIME)."),
    rebind_after: float | None = typer.Option(
        None, "--rebind-after", help="The UAVs' `uav fly --rebind-after` (0: never; default: the agent's)."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON instead of a table."),
) -> None:
    """Fly N UAVs against one edge through the relay for M minutes; fail on growth, death or uncounted datagrams."""
    from uavedge.runtime import run

    flags.in_range(minutes, "--minutes", 0.5, 24 * 60.0, "min")
    flags.in_range(uavs, "--uavs", 1, 200)
    flags.in_range(workers, "--workers", 0, 64)
    flags.in_range(sample, "--sample", 0.2, 600.0, "s")
    if warmup is not None:
        flags.in_range(warmup, "--warmup", 0.0, 60.0 * minutes * 0.8, "s")
    if rebind_after is not None:
        flags.positive(rebind_after, "--rebind-after", allow_zero=True)
    if 60.0 * minutes - (warmup if warmup is not None else max(30.0, 6.0 * minutes)) < 6 * sample:
        flags.fail("--minutes", f"leaves fewer than 6 samples of {sample:g} s after the warm-up")
    from netem_profiles.profile import load_profile

    try:
        load_profile(profile)
    except ValueError as exc:
        flags.fail("--profile", str(exc))
    out = out or Path("runs") / time.strftime("soak-%Y%m%d-%H%M%S")
    try:
        report = run(
            soak(
                minutes, uavs, out, profile=profile, workers=workers, sample_s=sample, warmup_s=warmup,
                rebind_after=rebind_after,
            )
        )  # fmt: skip
    except ValueError as exc:
        flags.fail("--profile", str(exc))
    typer.echo(json.dumps({k: v for k, v in report.items() if k != "samples"}) if as_json else format_report(report))
    if not report["ok"]:
        raise typer.Exit(1)


@app.command("fleet", hidden=True)
def fleet_command(
    edge: str = typer.Option(..., "--edge", help="HOST:PORT of the relay (or the edge)."),
    uavs: int = typer.Option(..., "--uavs", help="UAVs."),
    seconds: float = typer.Option(..., "--seconds", help="Mission seconds."),
    key_file: str = typer.Option(..., "--key-file", help="The shared key."),
    start_at: float = typer.Option(..., "--start-at", help="Unix time of mission t = 0."),
    rebind_after: float | None = typer.Option(None, "--rebind-after", help="As `uav fly --rebind-after`."),
) -> None:
    """(internal) The soak's fleet: N agents in this process; a stats line with their summed counters on exit."""
    from uavedge.keys import KeyError_, load_key
    from uavedge.runtime import run

    addr = flags.hostport_flag(edge, "--edge")
    assert addr is not None
    flags.in_range(uavs, "--uavs", 1, 500)
    flags.positive(seconds, "--seconds")
    flags.positive(start_at, "--start-at")
    if rebind_after is not None:
        flags.positive(rebind_after, "--rebind-after", allow_zero=True)
    try:
        key = load_key(key_file)
    except KeyError_ as exc:
        flags.fail("--key-file", str(exc))
    stats = run(fly_fleet(addr, uavs, seconds, key, start_at, rebind_after))
    print(json.dumps(stats), file=sys.stderr, flush=True)


if __name__ == "__main__":
    app()
