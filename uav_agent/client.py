"""The asyncio shell around :class:`AgentCore`: one UDP socket per edge, an optional modem KPI feed socket
on 127.0.0.1, a fixed-rate ticker, the telemetry logs (CSV, MCAP), clean stop on SIGTERM/SIGINT, and with a
real vehicle (``vehicle=``, see :mod:`uav_agent.vehicles.drivers`) its driver, flushed after every step of the core. It
only moves datagrams and fires timers; every decision is the core's.

Conntrack-proof: an edge silent for ``rebind_after`` seconds gets a fresh socket (a new source port), so a
UDP flow that a stale conntrack entry black-holes after a pod or kube-proxy restart (kubernetes #122740) is
re-established; each rebind is announced as a ``{"event": "rebind", ...}`` line and counted (``rebinds``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TextIO

from uav_agent.agent import AgentCore, onboard_forecast
from uav_agent.config import AgentConfig
from uav_agent.peers import REBIND_AFTER_S
from uav_agent.telemetry import FLUSH_PERIOD_S, CsvLog
from uav_agent.vehicles.drivers import Driver, VehicleSpec, make_driver
from uavedge.model import hover_state
from uavedge.runtime import on_stop_signals
from uavedge.stats import RateLimitedLog

log = logging.getLogger("uav_agent")
# at most one line per kind every 5 s: a flood of bad datagrams must not become a flood of log lines
_limited = RateLimitedLog(log, 5.0)


class AgentClock:
    """The agent's wall clock, optionally skewed by ``offset`` seconds (``--clock-offset``) to prove that
    nothing depends on the two clocks agreeing."""

    def __init__(self, offset: float = 0.0) -> None:
        self.offset = float(offset)

    def now(self) -> float:
        return time.time() + self.offset


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, handler: Callable[[bytes], None]) -> None:
        self.handler = handler

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.handler(data)
        except Exception as exc:  # never let one datagram stop the agent (nor log a traceback for each)
            _limited.warning("handler", "datagram handler failed: %s: %s", type(exc).__name__, exc, exc_info=True)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable while the edge is down
        log.debug("socket error: %s", exc)


def _on_feed(core: AgentCore, datagram: bytes, now: float) -> None:
    """A modem feed datagram to the core, which counts a malformed one (``sinr_malformed``); logged rate-limited."""
    before = core.stats["sinr_malformed"]
    core.on_sinr(datagram, now)
    if core.stats["sinr_malformed"] > before:
        _limited.warning(
            "feed", "malformed modem feed datagram (%d so far): %r", core.stats["sinr_malformed"], datagram[:32]
        )


class TelemetrySink(Protocol):
    """A telemetry log: :class:`uav_agent.telemetry.CsvLog`, :class:`uav_agent.mcap_log.McapLog`."""

    rows: int

    def write(self, row: Mapping[str, Any]) -> None: ...

    def flush(self) -> None: ...


def _sync(sinks: Sequence[TelemetrySink]) -> None:
    """fsync every log that can (``sync``), in a worker thread: a disk's fsync must not stall the control loop."""
    for sink in sinks:
        sync = getattr(sink, "sync", None)
        if sync is not None:
            sync()


@dataclass
class RunResult:
    core: AgentCore
    rows: int
    stopped_by_signal: bool
    rmse_m: float | None
    max_error_m: float | None
    vehicle: str = "sim"
    setpoints_tx: int = 0  # setpoints handed to the vehicle (sent to a real one; applied by the simulator)
    vehicle_stats: dict[str, int] = field(default_factory=dict)  # a real vehicle's driver and adapter counters


class _Tracker:
    """Tracking error after the mission's lead-in, for the stats line."""

    def __init__(self, lead_in: float) -> None:
        self.lead_in = lead_in
        self.sq = 0.0
        self.n = 0
        self.max = 0.0

    def add(self, row: dict[str, Any]) -> None:
        if row["t"] >= self.lead_in:
            e = row["error_m"]
            self.sq += e * e
            self.n += 1
            self.max = max(self.max, e)

    def rmse(self) -> float | None:
        return math.sqrt(self.sq / self.n) if self.n else None


async def _resolve(host: str, port: int, stop: asyncio.Event) -> tuple[Any, int] | None:
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        try:
            infos = await loop.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            fam, _, _, _, addr = infos[0]
            return addr, fam
        except OSError as exc:
            log.warning("cannot resolve edge %s:%d (%s); retrying", host, port, exc)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 1.0)
    return None


Addr = tuple[str, int]


def _is_addr(edge: object) -> bool:
    return isinstance(edge, tuple) and len(edge) == 2 and isinstance(edge[0], str)


async def run_agent(
    cfg: AgentConfig,
    key: bytes,
    edge: Addr | Sequence[Addr],
    *,
    bind: tuple[str, int] | None = None,
    kpi_port: int | None = None,
    log_stream: TextIO | None = None,
    ready: Callable[[dict[str, Any]], None] | None = None,
    stop: asyncio.Event | None = None,
    install_signals: bool = True,
    record_commands: bool = False,
    on_core: Callable[[AgentCore], None] | None = None,
    logs: Sequence[TelemetrySink] = (),
    vehicle: VehicleSpec | None = None,
    rebind_after: float = REBIND_AFTER_S,
    on_event: Callable[[dict[str, Any]], None] | None = None,
) -> RunResult:
    """Fly one mission against the edge at ``edge`` (or the redundant edges of a list); returns when the
    mission's duration has elapsed or on SIGTERM/SIGINT (or when ``stop`` is set). ``on_core`` sees the agent
    core once it exists (tests and benches read its counters while it flies). Telemetry goes to ``log_stream``
    (CSV) and to every sink in ``logs``. ``vehicle`` (default: the simulator) selects a real vehicle; its driver
    is started before the core and closed on the way out (:class:`uav_agent.vehicles.drivers.VehicleError` if it cannot
    be reached). ``rebind_after``: seconds of silence from an edge before its socket moves to a fresh port (0:
    never); ``on_event`` sees each such event (default: logged)."""
    edges: list[Addr] = [edge] if _is_addr(edge) else list(edge)  # type: ignore[list-item,arg-type]
    if not edges:
        raise ValueError("at least one edge")
    if cfg.edges != len(edges):
        cfg = dataclasses.replace(cfg, edges=len(edges))
    stop = stop or asyncio.Event()
    by_signal = False

    def on_signal() -> None:
        nonlocal by_signal
        by_signal = True
        stop.set()

    with contextlib.ExitStack() as stack:
        if install_signals:
            stack.enter_context(on_stop_signals(on_signal))
        sinks: list[TelemetrySink] = [CsvLog(log_stream)] if log_stream is not None else []
        sinks += list(logs)
        shell = _Shell(edges, bind, kpi_port, sinks, ready, stop, rebind_after, on_event)
        result = await _fly(cfg, key, shell, record_commands, on_core, vehicle or VehicleSpec())
    result.stopped_by_signal = by_signal
    return result


@dataclass
class _Shell:
    """What the shell needs besides the core's config: where the edges are and where things go."""

    edges: list[Addr]
    bind: Addr | None
    kpi_port: int | None
    sinks: list[TelemetrySink]
    ready: Callable[[dict[str, Any]], None] | None
    stop: asyncio.Event
    rebind_after: float
    on_event: Callable[[dict[str, Any]], None] | None


async def _fly(
    cfg: AgentConfig,
    key: bytes,
    shell: _Shell,
    record_commands: bool,
    on_core: Callable[[AgentCore], None] | None,
    spec: VehicleSpec,
) -> RunResult:
    clock = AgentClock(cfg.clock_offset)
    if cfg.start_at is not None:  # unix time -> the agent's clock
        cfg = dataclasses.replace(cfg, start_at=cfg.start_at + cfg.clock_offset)
    resolved: list[tuple[Any, int]] = []
    for host, port in shell.edges:
        r = await _resolve(host, port, shell.stop)
        if r is None:
            break
        resolved.append(r)
    x0 = hover_state(cfg.mission.reference(0.0).p)  # what a real vehicle's adapter reports until it hears one
    driver = make_driver(spec, clock.now, x0, cfg.sensor_rate, cfg.clock_offset)
    complete = len(resolved) == len(shell.edges)
    if driver is not None and complete:
        await driver.start()
    try:
        return await _fly_with(cfg, key, shell, record_commands, on_core, spec, clock, resolved, driver)
    finally:
        if driver is not None:
            await driver.close()


class _Sockets:
    """One UDP socket per edge, each movable to a fresh source port (:meth:`rebind`)."""

    def __init__(self, core: AgentCore, clock: AgentClock, resolved: list[tuple[Any, int]], bind: Addr | None):
        self.core, self.clock = core, clock
        self.addrs = [addr for addr, _ in resolved]
        self.families = [fam for _, fam in resolved]
        self.bind = bind
        self.transports: list[asyncio.DatagramTransport | None] = [None] * len(resolved)

    def _local(self, i: int, first: bool) -> Addr:
        if self.bind is not None:
            return self.bind if (i == 0 and first) else (self.bind[0], 0)
        return ("::", 0) if self.families[i] == socket.AF_INET6 else ("0.0.0.0", 0)

    async def open(self, i: int, first: bool = False) -> None:
        loop = asyncio.get_running_loop()
        core, clock = self.core, self.clock
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Datagrams(lambda d: core.on_datagram(d, clock.now(), i)), local_addr=self._local(i, first)
        )
        self.transports[i] = transport

    def port(self, i: int) -> Any:
        t = self.transports[i]
        return None if t is None else t.get_extra_info("sockname")

    async def rebind(self, i: int) -> tuple[Any, Any]:
        old = self.port(i)
        t = self.transports[i]
        if t is not None:
            t.close()
        self.transports[i] = None
        await self.open(i)
        return old, self.port(i)

    def send(self, i: int, d: bytes) -> None:
        t = self.transports[i]
        if t is None:
            return
        try:
            t.sendto(d, self.addrs[i])
        except OSError as exc:
            log.debug("send failed: %s", exc)

    def close(self) -> None:
        for t in self.transports:
            if t is not None:
                t.close()


async def _fly_with(
    cfg: AgentConfig,
    key: bytes,
    shell: _Shell,
    record_commands: bool,
    on_core: Callable[[AgentCore], None] | None,
    spec: VehicleSpec,
    clock: AgentClock,
    resolved: list[tuple[Any, int]],
    driver: Driver | None,
) -> RunResult:
    onboard_forecast(cfg)  # memoised: computed before the clock that starts the mission is read
    core = AgentCore(
        cfg, key, clock.now(), vehicle=driver.vehicle if driver is not None else None, record_commands=record_commands
    )
    for peer, (host, port) in zip(core.peers, shell.edges, strict=True):
        peer.name = f"{host}:{port}"
    if on_core is not None:
        on_core(core)
    if len(resolved) != len(shell.edges):
        return RunResult(core, 0, False, None, None, vehicle=str(spec))
    flight = _Flight(cfg, core, shell, clock, _Sockets(core, clock, resolved, shell.bind), driver, spec)
    try:
        await flight.open()
        await flight.run()
    finally:
        await flight.close()
    return flight.result()


class _Flight:
    """One flight of the shell: the core stepped at the agent's rate, its datagrams sent, a silent edge's socket
    rebound, its rows logged (flushed by time, synced off the loop), until the mission ends or a stop."""

    def __init__(
        self,
        cfg: AgentConfig,
        core: AgentCore,
        shell: _Shell,
        clock: AgentClock,
        sockets: _Sockets,
        driver: Driver | None,
        spec: VehicleSpec,
    ) -> None:
        self.cfg, self.core, self.shell, self.clock, self.sockets = cfg, core, shell, clock, sockets
        self.driver, self.spec = driver, spec
        self.loop = asyncio.get_running_loop()
        self.tracker = _Tracker(cfg.mission.lead_in_s)
        self.feed: asyncio.DatagramTransport | None = None
        self.syncing: asyncio.Future[None] | None = None  # the fsync of the logs in progress, off the event loop
        self.rebound = [clock.now()] * len(sockets.addrs)  # when each socket was (re)bound
        self.n_rows = 0

    async def open(self) -> None:
        """The sockets (one per edge), the modem feed's, then the ready line."""
        core, clock, shell = self.core, self.clock, self.shell
        for i in range(len(self.sockets.addrs)):
            await self.sockets.open(i, first=True)
        if shell.kpi_port is not None:
            self.feed, _ = await self.loop.create_datagram_endpoint(
                lambda: _Datagrams(lambda d: _on_feed(core, d, clock.now())), local_addr=("127.0.0.1", shell.kpi_port)
            )
        local = self.sockets.port(0)
        names = [peer.name for peer in core.peers]
        info: dict[str, Any] = {
            "event": "ready",
            "service": "uav",
            "bind": f"{local[0]}:{local[1]}",
            "edge": names[0],
            "epoch": core.sealer.epoch,
            "policy": str(self.cfg.policy),
            **(self.driver.info() if self.driver is not None else {"vehicle": str(self.spec)}),
        }
        if len(names) > 1:
            info["edges"] = names
        if self.feed is not None:
            fl = self.feed.get_extra_info("sockname")
            info["kpi"] = f"{fl[0]}:{fl[1]}"
        if shell.ready:
            shell.ready(info)

    async def run(self) -> None:
        """Step until the mission is done or a stop; then say bye to every edge."""
        core, clock, loop = self.core, self.clock, self.loop
        period = 1.0 / max(self.cfg.sensor_rate, self.cfg.control_rate)
        next_t = loop.time()
        flushed = loop.time()  # the logs are flushed by time, so a crash loses at most FLUSH_PERIOD_S of rows
        while not self.shell.stop.is_set():
            now = clock.now()
            if core.done(now):
                break
            out, row = core.step(now)
            for i, d in out:
                self.sockets.send(i, d)
            if self.driver is not None:
                self.driver.flush(now)
            if self.shell.rebind_after > 0:
                await self._rebind_silent(now)
            if row is not None and row["t"] >= 0:
                self._log(row)
            if self.shell.sinks and loop.time() - flushed >= FLUSH_PERIOD_S:
                flushed = loop.time()
                self._flush()
            next_t += period
            delay = next_t - loop.time()
            if delay < -0.5:  # fell far behind (suspended?): do not burst to catch up
                next_t = loop.time()
                delay = 0.0
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(self.shell.stop.wait(), delay)
            else:
                await asyncio.sleep(0)
        for i in range(len(self.sockets.addrs)):
            self.sockets.send(i, core.bye(clock.now()))

    async def _rebind_silent(self, now: float) -> None:
        """A fresh source port for each edge silent for longer than ``rebind_after`` (announced, counted)."""
        core, after = self.core, self.shell.rebind_after
        for i in range(len(self.sockets.addrs)):
            silent = core.silent_for(i, now)
            if silent > after and now - self.rebound[i] > after:
                self.rebound[i] = now
                old, new = await self.sockets.rebind(i)
                core.stats.inc("rebinds")
                core.peers[i].counters["rebinds"] += 1
                event = {
                    "event": "rebind",
                    "service": "uav",
                    "edge": core.peers[i].name,
                    "silent_s": round(silent, 3),
                    "from": f"{old[0]}:{old[1]}" if old else None,
                    "to": f"{new[0]}:{new[1]}" if new else None,
                }
                if self.shell.on_event is not None:
                    self.shell.on_event(event)
                else:
                    log.warning("%s", event)

    def _log(self, row: dict[str, Any]) -> None:
        self.tracker.add(row)
        self.n_rows += 1
        for sink in self.shell.sinks:
            sink.write(row)

    def _flush(self) -> None:
        """Every log flushed now (a SIGKILL then loses nothing already written); synced off the loop."""
        for sink in self.shell.sinks:
            sink.flush()
        if self.syncing is None or self.syncing.done():
            self.syncing = self.loop.run_in_executor(None, _sync, self.shell.sinks)

    async def close(self) -> None:
        for sink in self.shell.sinks:
            sink.flush()
        if self.syncing is not None:
            with contextlib.suppress(Exception):
                await self.syncing
        _sync(self.shell.sinks)
        self.sockets.close()
        if self.feed is not None:
            self.feed.close()

    def result(self) -> RunResult:
        sinks, driver, core = self.shell.sinks, self.driver, self.core
        return RunResult(
            core,
            sinks[0].rows if sinks else self.n_rows,
            False,
            self.tracker.rmse(),
            self.tracker.max if self.tracker.n else None,
            vehicle=str(self.spec),
            setpoints_tx=driver.setpoints_tx if driver is not None else core.stats["ticks"],
            vehicle_stats=driver.stats() if driver is not None else {},
        )
