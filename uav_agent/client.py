"""The asyncio shell around :class:`AgentCore`: one UDP socket to the edge, an optional modem KPI feed socket
on 127.0.0.1, a fixed-rate ticker, the telemetry logs (CSV, MCAP), clean stop on SIGTERM/SIGINT, and with a
real vehicle (``vehicle=``, see :mod:`uav_agent.drivers`) its driver, flushed after every step of the core. It
only moves datagrams and fires timers; every decision is the core's.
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

from uav_agent.agent import AgentConfig, AgentCore
from uav_agent.drivers import Driver, VehicleSpec, make_driver
from uav_agent.telemetry import CsvLog
from uavedge.model import hover_state
from uavedge.runtime import on_stop_signals

log = logging.getLogger("uav_agent")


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
        except Exception:  # never let one datagram stop the agent
            log.exception("datagram handler failed")

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable while the edge is down
        log.debug("socket error: %s", exc)


class TelemetrySink(Protocol):
    """A telemetry log: :class:`uav_agent.telemetry.CsvLog`, :class:`uav_agent.mcap_log.McapLog`."""

    rows: int

    def write(self, row: Mapping[str, Any]) -> None: ...

    def flush(self) -> None: ...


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


async def run_agent(
    cfg: AgentConfig,
    key: bytes,
    edge: tuple[str, int],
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
) -> RunResult:
    """Fly one mission against the edge at ``edge``; returns when the mission's duration has elapsed or on
    SIGTERM/SIGINT (or when ``stop`` is set). ``on_core`` sees the agent core once it exists (tests and benches
    read its counters while it flies). Telemetry goes to ``log_stream`` (CSV) and to every sink in ``logs``.
    ``vehicle`` (default: the simulator) selects a real vehicle; its driver is started before the core and
    closed on the way out (:class:`uav_agent.drivers.VehicleError` if it cannot be reached)."""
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
        result = await _fly(
            cfg, key, edge, bind, kpi_port, sinks, ready, stop, record_commands, on_core, vehicle or VehicleSpec()
        )
    result.stopped_by_signal = by_signal
    return result


async def _fly(
    cfg: AgentConfig,
    key: bytes,
    edge: tuple[str, int],
    bind: tuple[str, int] | None,
    kpi_port: int | None,
    sinks: list[TelemetrySink],
    ready: Callable[[dict[str, Any]], None] | None,
    stop: asyncio.Event,
    record_commands: bool,
    on_core: Callable[[AgentCore], None] | None,
    spec: VehicleSpec,
) -> RunResult:
    loop = asyncio.get_running_loop()
    clock = AgentClock(cfg.clock_offset)
    if cfg.start_at is not None:  # unix time -> the agent's clock
        cfg = dataclasses.replace(cfg, start_at=cfg.start_at + cfg.clock_offset)
    resolved = await _resolve(edge[0], edge[1], stop)
    x0 = hover_state(cfg.mission.reference(0.0).p)  # what a real vehicle's adapter reports until it hears one
    driver = make_driver(spec, clock.now, x0, cfg.sensor_rate, cfg.clock_offset)
    if driver is not None and resolved is not None:
        await driver.start()
    try:
        return await _fly_with(
            cfg,
            key,
            edge,
            bind,
            kpi_port,
            sinks,
            ready,
            stop,
            record_commands,
            on_core,
            spec,
            loop,
            clock,
            resolved,
            driver,
        )
    finally:
        if driver is not None:
            await driver.close()


async def _fly_with(
    cfg: AgentConfig,
    key: bytes,
    edge: tuple[str, int],
    bind: tuple[str, int] | None,
    kpi_port: int | None,
    sinks: list[TelemetrySink],
    ready: Callable[[dict[str, Any]], None] | None,
    stop: asyncio.Event,
    record_commands: bool,
    on_core: Callable[[AgentCore], None] | None,
    spec: VehicleSpec,
    loop: asyncio.AbstractEventLoop,
    clock: AgentClock,
    resolved: tuple[Any, int] | None,
    driver: Driver | None,
) -> RunResult:
    core = AgentCore(
        cfg, key, clock.now(), vehicle=driver.vehicle if driver is not None else None, record_commands=record_commands
    )
    if on_core is not None:
        on_core(core)
    tracker = _Tracker(cfg.mission.lead_in_s)
    if resolved is None:
        return RunResult(core, 0, False, None, None, vehicle=str(spec))
    edge_addr, family = resolved
    if bind is None:
        bind = ("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0)
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _Datagrams(lambda d: core.on_datagram(d, clock.now())), local_addr=bind
    )
    feed_transport = None
    try:
        if kpi_port is not None:
            feed_transport, _ = await loop.create_datagram_endpoint(
                lambda: _Datagrams(lambda d: core.on_sinr(d, clock.now())), local_addr=("127.0.0.1", kpi_port)
            )
        local = transport.get_extra_info("sockname")
        info = {
            "event": "ready",
            "service": "uav",
            "bind": f"{local[0]}:{local[1]}",
            "edge": f"{edge[0]}:{edge[1]}",
            "epoch": core.sealer.epoch,
            "policy": cfg.policy,
            **(driver.info() if driver is not None else {"vehicle": str(spec)}),
        }
        if feed_transport is not None:
            fl = feed_transport.get_extra_info("sockname")
            info["kpi"] = f"{fl[0]}:{fl[1]}"
        if ready:
            ready(info)

        def send(d: bytes) -> None:
            try:
                transport.sendto(d, edge_addr)
            except OSError as exc:
                log.debug("send failed: %s", exc)

        period = 1.0 / max(cfg.sensor_rate, cfg.control_rate)
        next_t = loop.time()
        n_rows = 0
        while not stop.is_set():
            now = clock.now()
            if core.done(now):
                break
            out, row = core.step(now)
            for d in out:
                send(d)
            if driver is not None:
                driver.flush(now)
            if row is not None and row["t"] >= 0:
                tracker.add(row)
                n_rows += 1
                for sink in sinks:
                    sink.write(row)
                    if n_rows % 50 == 0:
                        sink.flush()
            next_t += period
            delay = next_t - loop.time()
            if delay < -0.5:  # fell far behind (suspended?): do not burst to catch up
                next_t = loop.time()
                delay = 0.0
            if delay > 0:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), delay)
            else:
                await asyncio.sleep(0)
        send(core.bye(clock.now()))
    finally:
        for sink in sinks:
            sink.flush()
        transport.close()
        if feed_transport is not None:
            feed_transport.close()
    return RunResult(
        core,
        sinks[0].rows if sinks else n_rows,
        False,
        tracker.rmse(),
        tracker.max if tracker.n else None,
        vehicle=str(spec),
        setpoints_tx=driver.setpoints_tx if driver is not None else core.stats["ticks"],
        vehicle_stats=driver.stats() if driver is not None else {},
    )
