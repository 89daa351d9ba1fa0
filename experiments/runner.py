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
import json
import os
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from experiments.impairments import load_profile
from experiments.progress import Display, ProgressTracker
from experiments.results import write_run_summary
from netem_profiles.profile import Profile
from uav_agent.sim import DEFAULT_PLANT
from uav_agent.switch import DEFAULT_POLICY
from uavedge.keys import write_key
from uavedge.runtime import on_stop_signals
from uavedge.runtime import run as run_loop

CHILDREN = ("edge", "relay", "uav")


# ------------------------------------------------------------------------------------------------
# Command lines (pure)
# ------------------------------------------------------------------------------------------------


@dataclass
class RunConfig:
    profile: str
    policy: str = DEFAULT_POLICY
    mission: str = "circle"
    duration_s: float | None = None  # None: the profile's duration
    seed: int = 1
    out_dir: Path | None = None
    solver: str | None = None
    fallback: str | None = None
    start_delay_s: float = 5.0
    ready_timeout_s: float = 90.0
    stop_timeout_s: float = 10.0
    plots: bool = True
    python: str = field(default_factory=lambda: sys.executable)
    cli: tuple[str, ...] | None = None  # the command prefix; default ``python -m experiments.cli`` (tests fake it)
    plant: str = DEFAULT_PLANT  # the simulated vehicle (uav_agent.sim.PLANTS)
    agent_args: tuple[str, ...] = ()  # extra `uav fly` flags, e.g. ("--gust", "0.3"); they override the plant's
    edge_args: tuple[str, ...] = ()  # extra `edge serve` flags
    edges: int = 1  # redundant edges (virtual time only, for now): uav fly --edge A --edge B
    kill_edges: tuple[tuple[int, float], ...] = ()  # (edge index, mission second it dies for good); virtual


def default_out_dir(profile: str, policy: str, root: str | Path = "runs") -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path(root) / f"{stamp}-{Path(profile).stem}-{policy}"
    p, n = base, 1
    while p.exists():
        n += 1
        p = base.with_name(f"{base.name}-{n}")
    return p


def _cli(cfg: RunConfig) -> list[str]:
    return list(cfg.cli) if cfg.cli else [cfg.python, "-m", "experiments.cli"]


def edge_argv(cfg: RunConfig, bind: str, key: Path) -> list[str]:
    argv = _cli(cfg) + ["edge", "serve", "--bind", bind, "--key-file", str(key)]
    if cfg.solver:
        argv += ["--solver", cfg.solver]
    return argv + list(cfg.edge_args)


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


def uav_argv(cfg: RunConfig, edge: str, kpi_port: int, t0: float, duration: float, log: Path, key: Path) -> list[str]:
    argv = _cli(cfg) + [
        "uav",
        "fly",
        "--edge",
        edge,
        "--bind",
        "127.0.0.1:0",
        "--key-file",
        str(key),
        "--kpi-port",
        str(kpi_port),
        "--mission",
        cfg.mission,
        "--policy",
        cfg.policy,
        "--duration",
        f"{duration:g}",
        "--log",
        str(log),
        "--seed",
        str(cfg.seed),
        "--start-at",
        f"{t0:.6f}",
    ]
    if cfg.fallback:
        argv += ["--fallback", cfg.fallback]
    return argv + ["--plant", cfg.plant] + list(cfg.agent_args)


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Child:
    """One child process: its merged stdout/stderr copied line by line to ``log_path``, JSON events parsed."""

    def __init__(self, name: str, argv: list[str], log_path: Path, on_event=None) -> None:
        self.name, self.argv, self.log_path = name, argv, log_path
        self.on_event = on_event  # called with (name, event dict) for each JSON line
        self.proc: asyncio.subprocess.Process | None = None
        self.ready = asyncio.Event()
        self.ready_info: dict[str, Any] = {}
        self.stats: dict[str, Any] | None = None
        self.killed = False
        self.stopped_by_us = False
        self._pump: asyncio.Task | None = None

    async def start(self) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = await asyncio.create_subprocess_exec(
            *self.argv,
            stdin=asyncio.subprocess.DEVNULL,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
        self._pump = asyncio.create_task(self._copy(), name=f"pump-{self.name}")

    async def _copy(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        with open(self.log_path, "ab") as log:
            log.write(("# " + " ".join(self.argv) + "\n").encode())
            while True:
                try:
                    line = await self.proc.stdout.readline()
                except (ValueError, asyncio.LimitOverrunError):  # an over-long line: skip it
                    continue
                if not line:
                    break
                log.write(line)
                log.flush()
                self._event(line)

    def _event(self, raw: bytes) -> None:
        text = raw.decode(errors="replace").strip()
        if not text.startswith("{"):
            return
        try:
            obj = json.loads(text)
        except ValueError:
            return
        if not isinstance(obj, dict):
            return
        if self.on_event is not None:
            self.on_event(self.name, obj)
        if obj.get("event") in ("ready", "listening"):  # the relay says "listening"
            self.ready_info = obj
            self.ready.set()
        elif obj.get("event") == "stats":
            self.stats = obj

    @property
    def returncode(self) -> int | None:
        return None if self.proc is None else self.proc.returncode

    async def wait(self) -> int:
        assert self.proc is not None
        rc = await self.proc.wait()
        if self._pump is not None:
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.shield(self._pump), 5.0)
        return rc

    async def stop(self, timeout: float) -> int | None:
        """SIGTERM, wait ``timeout``, then SIGKILL. Returns the exit code."""
        if self.proc is None:
            return None
        if self.proc.returncode is None:
            self.stopped_by_us = True
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                await asyncio.wait_for(self.proc.wait(), timeout)
            except TimeoutError:
                self.killed = True
                with contextlib.suppress(ProcessLookupError):
                    self.proc.kill()
        return await self.wait()

    def log_tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return " | ".join(line.strip() for line in lines[-n:] if line.strip())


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
    cfg: RunConfig, *, progress: bool = True, stop_event: asyncio.Event | None = None, on_event=None
) -> dict[str, Any]:
    """Run one scenario through the three real processes; returns (and writes) the summary.

    Setting ``stop_event`` stops the run (as Ctrl-C does); ``on_event(child, event)`` sees every JSON line.
    """
    profile = load_profile(cfg.profile)  # raises ProfileError with a message for a bad name
    duration = float(cfg.duration_s if cfg.duration_s is not None else profile.duration_s)
    if duration <= 0:
        raise ValueError("--duration: must be > 0")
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
    return finish_run(run_dir, cfg, profile, duration, children, errors, display, interrupted=stop_event.is_set())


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
    try:
        edge_addr = f"127.0.0.1:{free_udp_port()}"
        relay_addr = f"127.0.0.1:{free_udp_port()}"
        kpi_port = free_udp_port()
        edge = children["edge"] = Child("edge", edge_argv(cfg, edge_addr, key), run_dir / "edge.log", on_event)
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
            "uav", uav_argv(cfg, relay_addr, kpi_port, t0, duration, tel_path, key), run_dir / "uav.log", on_event
        )
        await uav.start()
        display.note(f"relay on {relay_addr}, agent flying from T0 = {t0:.3f} (in {t0 - time.time():.1f} s)")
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
    profile: Profile,
    duration: float,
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
        profile=profile,
        profile_name=cfg.profile,
        policy=cfg.policy,
        mission=cfg.mission,
        duration=duration,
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
        ("mpc solve", f"p50 {f(mpc.get('solve_p50_ms'), '.1f')} ms, p99 {f(mpc.get('solve_p99_ms'), '.1f')} ms"),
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
