"""The scenario runner: edge, relay and agent as three OS processes over loopback UDP, one time origin.

Order of a run (``run_dir`` gets everything)::

    key.hex (fresh, 0600)  ->  edge serve (wait for its ready line)  ->  T0 = now + start_delay
    ->  netem relay --start-at T0  ->  uav fly --start-at T0 --duration D --log telemetry.csv
    ->  wait for the agent to exit  ->  SIGTERM relay, edge (SIGKILL after a timeout)
    ->  summary.json + plots/

The profile's timeline and the mission clock share the origin T0, so a phase at 18.5 s starts 18.5 s into
the mission. Each child's stdout+stderr goes to ``<name>.log``; its last ``{"event": "stats"}`` line becomes
``summary.counters[<name>]``. A child that dies early, a hung agent or Ctrl-C stop every child, and the
summary records which child failed and its exit code.

The sans-IO parts (command lines, the progress tracker, the targets of the paper's experiments) are plain
functions and classes; :func:`run_scenario` is the thin asyncio shell.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from experiments.children import Child
from experiments.config import RunConfig, default_out_dir
from experiments.progress import Display, ProgressTracker
from experiments.results import write_run_summary
from uavedge import atomic
from uavedge.configs import to_json
from uavedge.keys import write_key
from uavedge.runtime import on_stop_signals
from uavedge.runtime import run as run_loop

CHILDREN = ("edge", "relay", "uav")


# ------------------------------------------------------------------------------------------------
# Command lines (pure)
# ------------------------------------------------------------------------------------------------


def _cli(cfg: RunConfig) -> list[str]:
    return list(cfg.cli) if cfg.cli else [cfg.python, "-m", "experiments.cli"]


def write_configs(cfg: RunConfig, run_dir: Path) -> tuple[Path, Path]:
    """The run's description in its folder: ``config.json`` (the whole run), ``agent.json`` and ``edge.json``
    (what ``uav fly --config`` and ``edge serve --config`` are handed)."""
    agent, edge = run_dir / "agent.json", run_dir / "edge.json"
    atomic.write_json(run_dir / "config.json", cfg.to_json(), indent=1)
    atomic.write_json(agent, cfg.agent.to_json(), indent=1)
    atomic.write_json(edge, to_json(cfg.edge), indent=1)
    return agent, edge


def edge_argv(cfg: RunConfig, bind: str, key: Path, config: Path) -> list[str]:
    return _cli(cfg) + ["edge", "serve", "--config", str(config), "--bind", bind, "--key-file", str(key)]


def relay_argv(cfg: RunConfig, listen: str, edge: str, kpi_to: str, t0: float) -> list[str]:
    return _cli(cfg) + [
        "netem",
        "relay",
        "--profile",
        cfg.profile,
        "--listen",
        listen,
        "--edge",
        edge,
        "--kpi-to",
        kpi_to,
        "--seed",
        str(cfg.seed),
        "--start-at",
        f"{t0:.6f}",
    ]


def uav_argv(cfg: RunConfig, edge: str, kpi_port: int, t0: float, log: Path, key: Path, config: Path) -> list[str]:
    """``uav fly`` with the run's agent config and where this run places it."""
    return _cli(cfg) + [
        "uav",
        "fly",
        "--config",
        str(config),
        "--edge",
        edge,
        "--bind",
        "127.0.0.1:0",
        "--key-file",
        str(key),
        "--kpi-port",
        str(kpi_port),
        "--log",
        str(log),
        "--start-at",
        f"{t0:.6f}",
        *(["--live", cfg.live] if cfg.live is not None else []),
    ]


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


class ChildFailed(Exception):
    pass


class Interrupted(Exception):
    pass


async def _wait_ready(child: Child, timeout: float, stop_event: asyncio.Event) -> bool:
    """Until ``child`` prints its ready line (True), exits (ChildFailed), ``stop_event`` is set (Interrupted)
    or ``timeout`` passes (False)."""
    assert child.proc is not None
    tasks = {
        asyncio.create_task(child.ready.wait()),
        asyncio.create_task(child.proc.wait()),
        asyncio.create_task(stop_event.wait()),
    }
    try:
        await asyncio.wait(tasks, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
    if stop_event.is_set():
        raise Interrupted()
    if child.ready.is_set():
        return True
    if child.proc.returncode is not None:
        await child.wait()
        raise ChildFailed(
            f"{child.name} exited with code {child.proc.returncode} before it was ready: {child.log_tail()}"
        )
    return False


async def run_scenario(
    cfg: RunConfig,
    *,
    progress: bool = True,
    stop_event: asyncio.Event | None = None,
    on_event: Callable[[str, dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Run one scenario through the three real processes; returns (and writes) the summary.

    Setting ``stop_event`` stops the run (as Ctrl-C does); ``on_event(child, event)`` sees every JSON line.
    """
    duration = cfg.duration_s
    run_dir = Path(cfg.out_dir) if cfg.out_dir else default_out_dir(cfg.profile, cfg.policy)
    run_dir.mkdir(parents=True, exist_ok=True)
    key = write_key(run_dir / "key.hex", overwrite=True)
    tel_path = run_dir / "telemetry.csv"
    with contextlib.suppress(FileNotFoundError):
        tel_path.unlink()
    display = Display(progress)
    stop_event = stop_event or asyncio.Event()
    errors: list[str] = []
    children: dict[str, Child] = {}
    tracker = ProgressTracker(duration)

    with on_stop_signals(stop_event.set):
        await _fly(cfg, run_dir, key, tel_path, duration, display, stop_event, errors, children, tracker, on_event)
    if stop_event.is_set():
        errors.append("interrupted (Ctrl-C or SIGTERM): every child stopped")
    return finish_run(run_dir, cfg, children, errors, display, interrupted=stop_event.is_set())


async def _fly(
    cfg: RunConfig,
    run_dir: Path,
    key: Path,
    tel_path: Path,
    duration: float,
    display: Display,
    stop_event: asyncio.Event,
    errors: list[str],
    children: dict[str, Child],
    tracker: ProgressTracker,
    on_event: Callable[[str, dict[str, Any]], None] | None,
) -> None:
    """Start the three children in order, supervise the flight, stop them (agent first, so it says bye)."""
    agent_json, edge_json = write_configs(cfg, run_dir)
    try:
        edge_addr = f"127.0.0.1:{free_udp_port()}"
        relay_addr = f"127.0.0.1:{free_udp_port()}"
        kpi_port = free_udp_port()
        edge = children["edge"] = Child(
            "edge", edge_argv(cfg, edge_addr, key, edge_json), run_dir / "edge.log", on_event
        )
        await edge.start()
        display.note(
            f"run {run_dir}: {cfg.profile} / {cfg.policy} / {cfg.mission}, {duration:g} s, "
            f"seed {cfg.seed}; starting the edge on {edge_addr}"
        )
        if not await _wait_ready(edge, cfg.ready_timeout_s, stop_event):
            errors.append(f"edge printed no ready line within {cfg.ready_timeout_s:g} s; going on")
        bind = edge.ready_info.get("bind")
        if isinstance(bind, str) and ":" in bind and not bind.endswith(":0"):
            edge_addr = bind.replace("0.0.0.0:", "127.0.0.1:")
        t0 = time.time() + cfg.start_delay_s
        relay = children["relay"] = Child(
            "relay",
            relay_argv(cfg, relay_addr, edge_addr, f"127.0.0.1:{kpi_port}", t0),
            run_dir / "relay.log",
            on_event,
        )
        await relay.start()
        await _wait_ready(relay, max(0.5, t0 - time.time() - 2.0), stop_event)  # the agent's hello retries
        uav = children["uav"] = Child(
            "uav", uav_argv(cfg, relay_addr, kpi_port, t0, tel_path, key, agent_json), run_dir / "uav.log", on_event
        )
        await uav.start()
        display.note(f"relay on {relay_addr}, agent flying from T0 = {t0:.3f} (in {t0 - time.time():.1f} s)")
        if cfg.live is not None:
            with contextlib.suppress(RuntimeError):  # an agent that cannot serve it exits: supervised below
                live = await uav.wait_event("live", cfg.ready_timeout_s)
                display.note(f"live view: in Foxglove, Open connection -> Foxglove WebSocket -> {live.get('url')}")
        await _supervise(children, stop_event, tracker, tel_path, display, t0 + duration + 30.0, errors)
    except ChildFailed as exc:
        errors.append(str(exc))
    except Interrupted:
        pass
    finally:
        display.done()
        # agent first (it sends bye), then the relay, then the edge
        for name in ("uav", "relay", "edge"):
            child = children.get(name)
            if child is not None and child.proc is not None:
                await child.stop(cfg.stop_timeout_s)


async def _supervise(
    children: dict[str, Child],
    stop_event: asyncio.Event,
    tracker: ProgressTracker,
    tel_path: Path,
    display: Display,
    deadline: float,
    errors: list[str],
) -> None:
    """Until the agent exits: show progress, notice a child that dies, a hung agent or Ctrl-C."""
    waits = {asyncio.create_task(c.proc.wait(), name=n): n for n, c in children.items()}  # type: ignore[union-attr]
    stopper = asyncio.create_task(stop_event.wait())
    offset = 0
    try:
        while True:
            done, _ = await asyncio.wait(set(waits) | {stopper}, timeout=0.5, return_when=asyncio.FIRST_COMPLETED)
            with contextlib.suppress(OSError), open(tel_path, "rb") as fh:
                fh.seek(offset)
                chunk = fh.read()
                offset += len(chunk)
                tracker.feed(chunk.decode(errors="replace"))
            display.show(tracker.line(), time.monotonic())
            if stopper in done:
                return
            for task in done - {stopper}:
                name = waits.pop(task)
                rc = task.result()
                if name == "uav":
                    if rc != 0:
                        errors.append(f"uav exited with code {rc}: {children['uav'].log_tail()}")
                    return
                errors.append(f"{name} died during the run (exit code {rc}): {children[name].log_tail()}")
                return
            if time.time() > deadline:
                errors.append("uav did not finish within its duration + 30 s; stopped it")
                return
    finally:
        stopper.cancel()
        for task in waits:
            task.cancel()


def finish_run(
    run_dir: Path,
    cfg: RunConfig,
    children: dict[str, Child],
    errors: list[str],
    display: Display | None = None,
    interrupted: bool = False,
) -> dict[str, Any]:
    """Write summary.json (and plots) from what the run left behind."""
    exits: dict[str, Any] = {}
    counters: dict[str, Any] = {}
    for name in CHILDREN:
        c = children.get(name)
        if c is None:
            exits[name] = None
            continue
        exits[name] = {"code": c.returncode, "killed": c.killed}
        if c.stats is not None:
            counters[name] = c.stats
        if c.killed:
            errors.append(f"{name} did not stop within {cfg.stop_timeout_s:g} s of SIGTERM; killed")
        elif c.returncode not in (0, None) and not any(e.startswith(name) for e in errors):
            errors.append(f"{name} exited with code {c.returncode}: {c.log_tail()}")
    extra = {
        "fallback": cfg.fallback,
        "plant": cfg.plant,
        "agent_args": list(cfg.agent_args),
        "edge_args": list(cfg.edge_args),
        "interrupted": interrupted,
    }
    return write_run_summary(
        run_dir,
        profile=cfg.loaded_profile,
        profile_name=cfg.profile,
        policy=cfg.policy,
        mission=cfg.mission,
        mission_obj=cfg.agent.mission,
        duration=cfg.duration_s,
        seed=cfg.seed,
        counters=counters,
        exits=exits,
        errors=errors,
        extra=extra,
        plots=cfg.plots,
    )


def summary_table(summary: dict[str, Any]) -> str:
    """The short table printed at the end of a run."""
    tr, lat, mpc = summary.get("tracking", {}), summary.get("latency", {}), summary.get("mpc", {})

    def f(v: Any, fmt: str = ".3f") -> str:
        return "-" if v is None else format(v, fmt) if isinstance(v, (int, float)) else str(v)

    delays = [d["delay_s"] for d in summary.get("impairments", [])]
    rows = [
        (
            "run",
            f"{summary.get('profile')} / {summary.get('policy')} / {summary.get('mission')}, "
            f"{f(summary.get('duration_s'), 'g')} s, seed {summary.get('seed')}",
        ),
        ("ok", "yes" if summary.get("ok") else "NO: " + "; ".join(summary.get("errors", []))),
        (
            "tracking",
            f"rmse {f(tr.get('rmse_m'))} m, p95 {f(tr.get('p95_error_m'))} m, "
            f"max {f(tr.get('max_error_m'))} m (after {f(tr.get('lead_in_s'), 'g')} s lead-in)",
        ),
        (
            "lag",
            f"{f(tr.get('lag_start_ms'), '.1f')} ms behind the reference at the start, "
            f"{f(tr.get('lag_end_ms'), '.1f')} ms at the end: growth {f(tr.get('lag_growth_ms'), '+.1f')} ms",
        ),
        (
            "switches",
            f"{summary.get('switches_to_onboard', 0)} to onboard, {summary.get('switches_to_edge', 0)} "
            f"to edge; {f(summary.get('time_onboard_s'), '.2f')} s onboard",
        ),
        ("onset -> switch", ", ".join(f(d, ".2f") + " s" for d in delays) if delays else "no impairment"),
        ("l_d", f"p50 {f(lat.get('l_d_p50_ms'), '.1f')} ms, p99 {f(lat.get('l_d_p99_ms'), '.1f')} ms"),
        ("mpc solve", f"p50 {f(mpc.get('solve_ms_p50'), '.1f')} ms, p99 {f(mpc.get('solve_ms_p99'), '.1f')} ms"),
    ]
    for c in summary.get("checks", []):
        rows.append(("target" if c["passed"] else "MISSED", f"{c['name']}: {c['detail']}"))
    if summary.get("run_dir"):
        rows.append(("folder", summary["run_dir"]))
        plots = Path(summary["run_dir"]) / "plots"
        if plots.is_dir() and any(plots.glob("*.png")):
            rows.append(("plots", f"{plots}/ (Fig. 3-7 and SINR; redraw with `uavedge report {summary['run_dir']}`)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


def run_sync(cfg: RunConfig, *, progress: bool = True) -> dict[str, Any]:
    """:func:`run_scenario` in a fresh event loop (uvloop when available)."""
    return run_loop(run_scenario(cfg, progress=progress))
