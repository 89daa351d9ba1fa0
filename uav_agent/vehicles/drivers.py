"""Real vehicles behind :class:`~uav_agent.vehicles.interface.VehicleIO`: the ``--vehicle`` spec and the
asyncio drivers (the shell).

A real vehicle is two objects, as everywhere in this project:

* a sans-IO adapter that implements ``VehicleIO`` over two buffers, the newest odometry received and the
  setpoints to send (:class:`~uav_agent.vehicles.mavlink.MavlinkVehicle`,
  :class:`~uav_agent.vehicles.crazyflie.CrazyflieVehicle`); it is fed bytes or decoded log records with the
  time, and it is drained of what to send; it never touches a socket, a radio or a clock;
* a driver here that moves bytes between the socket or radio and that adapter (:class:`MavlinkDriver` over
  UDP, :class:`CrazyflieDriver` over cflib's radio link) and that the agent's shell
  (:func:`uav_agent.client.run_agent`) flushes after every step of the core.

The conventions shared by every adapter are defined once in :mod:`uav_agent.vehicles.conventions` (the
thrust mapping and the thrust axis of Eq. 1). The frame conversions of each vehicle live in its adapter
module (NED/FRD in :mod:`~uav_agent.vehicles.mavlink`, the Crazyflie's legacy angles in
:mod:`~uav_agent.vehicles.crazyflie`).
See ``docs/vehicles.md`` for the conventions and their sources.
"""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import logging
import math
import socket
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from uavedge.arrays import Vec

if TYPE_CHECKING:
    from uav_agent.vehicles.crazyflie import CrazyflieVehicle
    from uav_agent.vehicles.mavlink import Endpoint, MavlinkVehicle

log = logging.getLogger("uav_agent.vehicles.drivers")

VEHICLE_KINDS = ("sim", "mavlink", "crazyflie")
AUTOPILOTS = ("auto", "px4", "ardupilot")
EXTRAS = {"mavlink": ("pymavlink", "mavlink"), "crazyflie": ("cflib", "crazyflie")}
SPEC_HELP = "sim, mavlink:ENDPOINT (e.g. mavlink:udpin:0.0.0.0:14540) or crazyflie:URI (e.g. crazyflie:radio://0/80/2M)"


class VehicleError(RuntimeError):
    """A real vehicle cannot be reached or used (missing extra, link that does not come up); the message says
    what is missing and how to get it."""


@dataclass(frozen=True)
class VehicleSpec:
    """What ``--vehicle`` (and the vehicle flags next to it) asked for."""

    kind: str = "sim"  # one of VEHICLE_KINDS
    address: str = ""  # mavlink: the endpoint; crazyflie: the cflib URI
    autopilot: str = "auto"  # mavlink: whose conventions (auto: from the autopilot's HEARTBEAT)
    hover_thrust: float | None = None  # the vehicle's hover command (None: the vehicle's parameter / default)
    signing_key: bytes | None = None  # mavlink: the MAVLink 2 signing secret (32 bytes)

    def __str__(self) -> str:
        return f"{self.kind}:{self.address}" if self.address else self.kind

    @property
    def real(self) -> bool:
        return self.kind != "sim"


def parse_vehicle(text: str) -> VehicleSpec:
    """``sim``, ``mavlink:ENDPOINT`` or ``crazyflie:URI`` -> :class:`VehicleSpec`; ``ValueError`` with a message
    that says what was expected (the CLI names ``--vehicle``)."""
    text = text.strip()
    kind, sep, address = text.partition(":")
    if kind not in VEHICLE_KINDS:
        raise ValueError(f"unknown vehicle {kind!r}; expected {SPEC_HELP}")
    if kind == "sim":
        if sep:
            raise ValueError("the simulator takes no address: write just 'sim'")
        return VehicleSpec()
    if not address:
        raise ValueError(f"{kind} needs an address: expected {SPEC_HELP}")
    if kind == "mavlink":
        from uav_agent.vehicles.mavlink import parse_endpoint  # pure parsing: works without pymavlink

        parse_endpoint(address)  # raises ValueError naming the form
    elif "://" not in address:
        raise ValueError(f"crazyflie: expected a cflib URI such as radio://0/80/2M/E7E7E7E7E7, got {address!r}")
    return VehicleSpec(kind, address)


def missing_extra(kind: str) -> str | None:
    """None if ``kind``'s optional dependency is importable, else how to install it."""
    if kind not in EXTRAS:
        return None
    module, extra = EXTRAS[kind]
    if importlib.util.find_spec(module) is not None:
        return None
    return f"--vehicle {kind}:... needs {module}: pip install 'uavedge[{extra}]'"


# ------------------------------------------------------------------------------------------------
# The asyncio drivers (the shell)
# ------------------------------------------------------------------------------------------------


class Driver:
    """What :func:`uav_agent.client.run_agent` needs of a real vehicle's driver."""

    spec: VehicleSpec
    vehicle: Any  # the sans-IO adapter (a VehicleIO)

    async def start(self) -> None:
        raise NotImplementedError

    def flush(self, now: float) -> None:
        """Send what the adapter has to send (setpoints, heartbeats, requests) as of ``now``."""
        raise NotImplementedError

    def info(self) -> dict[str, Any]:
        """Keys for the agent's ready line."""
        return {"vehicle": str(self.spec)}

    def stats(self) -> dict[str, int]:
        raise NotImplementedError

    @property
    def setpoints_tx(self) -> int:
        return int(self.stats().get("setpoints_tx", 0))

    async def close(self) -> None:
        raise NotImplementedError


class _Datagrams(asyncio.DatagramProtocol):
    def __init__(self, link: UdpTransport) -> None:
        self.link = link

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.link._received(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable while the peer is down
        self.link.stats["send_errors"] += 1
        log.debug("mavlink socket error: %s", exc)


class UdpTransport:
    """MAVLink over UDP as pymavlink's mavutil understands an endpoint: ``udpin:HOST:PORT`` binds there and
    answers whoever sent the last datagram that ``on_datagram`` accepted (returned True for: a good message,
    so a stray or forged datagram cannot redirect the stream; nothing goes out before the peer has spoken);
    ``udpout:HOST:PORT`` sends to that address from an ephemeral port and takes replies from anywhere. Shared by
    the agent's :class:`MavlinkDriver` and the simulated autopilot."""

    def __init__(self, endpoint: Endpoint, on_datagram: Callable[[bytes], bool]) -> None:
        self.endpoint = endpoint
        self.on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None
        self.peer: Any = None
        self.stats: Counter[str] = Counter(datagrams_rx=0, datagrams_tx=0, send_dropped=0, send_errors=0)

    async def open(self) -> UdpTransport:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.mode == "udpin":
            transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), local_addr=(ep.host, ep.port))
        else:
            infos = await loop.getaddrinfo(ep.host, ep.port, type=socket.SOCK_DGRAM)
            family, _, _, _, addr = infos[0]
            self.peer = addr
            local = ("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0)
            transport, _ = await loop.create_datagram_endpoint(lambda: _Datagrams(self), local_addr=local)
        self.transport = transport
        return self

    @property
    def local(self) -> str:
        """The bound address as HOST:PORT (the real port when the endpoint asked for port 0)."""
        if self.transport is None:
            return ""
        host, port = self.transport.get_extra_info("sockname")[:2]
        return f"{host}:{port}"

    def _received(self, data: bytes, addr: Any) -> None:
        self.stats["datagrams_rx"] += 1
        try:
            accepted = self.on_datagram(data)
        except Exception:  # the adapters never raise on bad input; never let one datagram stop the loop
            log.exception("mavlink datagram handler failed")
            accepted = False
        if accepted and self.endpoint.mode == "udpin":
            self.peer = addr

    def send(self, data: bytes) -> bool:
        if self.transport is None or self.peer is None:
            self.stats["send_dropped"] += 1
            return False
        try:
            self.transport.sendto(data, self.peer)
        except OSError as exc:
            self.stats["send_errors"] += 1
            log.debug("mavlink send failed: %s", exc)
            return False
        self.stats["datagrams_tx"] += 1
        return True

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()
            self.transport = None


class MavlinkDriver(Driver):
    """``--vehicle mavlink:ENDPOINT``: a :class:`~uav_agent.vehicles.mavlink.MavlinkVehicle` behind a
    :class:`UdpTransport`."""

    def __init__(self, spec: VehicleSpec, now: Callable[[], float], x0: Vec, sensor_rate: float, clock_offset: float):
        from uav_agent.vehicles.mavlink import MavlinkVehicle, parse_endpoint

        self.spec = spec
        self.now = now
        self.vehicle: MavlinkVehicle = MavlinkVehicle(
            now(),
            x0=x0,
            autopilot=spec.autopilot,
            hover_thrust=spec.hover_thrust,
            signing_key=spec.signing_key,
            clock_offset=clock_offset,
            odometry_rate=sensor_rate,
        )
        self.link = UdpTransport(parse_endpoint(spec.address), lambda d: self.vehicle.receive(d, self.now()))
        self._blocked: str | None = ""
        self._synced = False
        self._sync_warn_at: float | None = None  # when to warn that TIMESYNC has not converged (from the first state)

    async def start(self) -> None:
        await self.link.open()

    def info(self) -> dict[str, Any]:
        return {"vehicle": str(self.spec), "vehicle_bind": self.link.local}

    def flush(self, now: float) -> None:
        for d in self.vehicle.outgoing(now):
            self.link.send(d)
        blocked = self.vehicle.blocked
        if blocked != self._blocked:  # say once why setpoints are held, and when they flow
            self._blocked = blocked
            if blocked is None:
                log.info("%s: setpoints flowing", self.spec)
            else:
                (log.error if self.vehicle.misconfigured else log.info)("%s: setpoints held: %s", self.spec, blocked)
        self._say_time_source(now)

    SYNC_WARN_AFTER_S = 5.0  # states flowing this long without TIMESYNC converging: say so

    def _say_time_source(self, now: float) -> None:
        """Say once what a state's measurement time is: the autopilot's stamp once TIMESYNC converges (info), the
        arrival time while it does not (a warning if states have flowed for SYNC_WARN_AFTER_S without it)."""
        veh = self.vehicle
        if veh.synced and not self._synced:
            self._synced = True
            log.info("%s: states stamped with %s", self.spec, veh.time_source)
        elif not veh.synced and veh.have_state:
            if self._sync_warn_at is None:
                self._sync_warn_at = now + self.SYNC_WARN_AFTER_S
            elif now >= self._sync_warn_at > -math.inf:
                self._sync_warn_at = -math.inf  # said once
                log.warning("%s: states stamped with %s", self.spec, veh.time_source)

    def stats(self) -> dict[str, int]:
        out = {**dict(self.vehicle.stats), **{f"link_{k}": v for k, v in self.link.stats.items()}}
        best = self.vehicle.sync.best()
        if best is not None:
            out["timesync_rtt_us"] = round(best.rtt * 1e6)  # the best round trip: the stamps' error is half of it
        return out

    async def close(self) -> None:
        self.link.close()


class CrazyflieDriver(Driver):
    """``--vehicle crazyflie:URI``: a :class:`~uav_agent.vehicles.crazyflie.CrazyflieVehicle` behind cflib.

    cflib is threaded: its log callbacks arrive on cflib's incoming-packet thread and are handed to the event
    loop (``call_soon_threadsafe``), so the adapter is only ever touched from the loop. Setpoints go out through
    ``cf.commander.send_setpoint`` (cflib queues them for its radio thread).
    """

    CONNECT_TIMEOUT_S = 15.0

    def __init__(self, spec: VehicleSpec, now: Callable[[], float], x0: Vec, sensor_rate: float) -> None:
        from uav_agent.vehicles.crazyflie import CrazyflieVehicle

        self.spec = spec
        self.now = now
        self.vehicle: CrazyflieVehicle = CrazyflieVehicle(
            now(), x0=x0, hover_thrust=spec.hover_thrust, log_rate=sensor_rate
        )
        self.cf: Any = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.stats_: Counter[str] = Counter(log_callbacks=0, log_configs=0)

    async def start(self) -> None:
        import cflib.crtp
        from cflib.crazyflie import Crazyflie

        self._loop = asyncio.get_running_loop()
        connected = asyncio.Event()
        failure: list[str] = []

        def on_connected(uri: str) -> None:
            assert self._loop is not None
            self._loop.call_soon_threadsafe(connected.set)

        def on_failed(uri: str, msg: str) -> None:
            assert self._loop is not None
            failure.append(msg)
            self._loop.call_soon_threadsafe(connected.set)

        cflib.crtp.init_drivers()
        cf = Crazyflie()  # no TOC cache: the agent keeps no state on disk it was not told to write
        cf.fully_connected.add_callback(on_connected)
        cf.connection_failed.add_callback(on_failed)
        cflib_log = logging.getLogger("cflib")
        level = cflib_log.level
        cflib_log.setLevel(max(level, logging.CRITICAL))  # a missing radio is reported once, below, not as a traceback
        try:
            await asyncio.get_running_loop().run_in_executor(None, cf.open_link, self.spec.address)
            try:
                await asyncio.wait_for(connected.wait(), self.CONNECT_TIMEOUT_S)
            except TimeoutError:
                failure.append(f"no answer within {self.CONNECT_TIMEOUT_S:g} s")
        finally:
            cflib_log.setLevel(level)
        if failure:
            cf.close_link()
            reason = failure[0].strip().splitlines()[0] if failure[0].strip() else "connection failed"
            raise VehicleError(f"--vehicle {self.spec}: cannot connect: {reason}")
        self.attach(cf)

    def attach(self, cf: Any) -> None:
        """Set up the log blocks of the adapter on a connected ``cf`` (a ``cflib.crazyflie.Crazyflie``) and
        route their records to the adapter. Separate from :meth:`start` so the tests can attach a Crazyflie
        whose link is a fake (cflib's own objects, no radio)."""
        from cflib.crazyflie.log import LogConfig

        self.cf = cf
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        for block in self.vehicle.log_blocks():
            conf = LogConfig(name=block.name, period_in_ms=block.period_ms)
            for var, ctype in block.variables:
                conf.add_variable(var, ctype)
            cf.log.add_config(conf)
            conf.data_received_cb.add_callback(self._on_log)
            conf.start()
            self.stats_["log_configs"] += 1

    def _on_log(self, timestamp: int, data: dict[str, float], conf: Any) -> None:
        # cflib's incoming thread: hand the record to the loop
        self.stats_["log_callbacks"] += 1
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._deliver, conf.name, timestamp, dict(data))

    def _deliver(self, name: str, timestamp: int, data: dict[str, float]) -> None:
        self.vehicle.on_log(name, timestamp, data, self.now())

    def flush(self, now: float) -> None:
        cf = self.cf
        if cf is None:
            return
        for roll, pitch, yawrate, thrust in self.vehicle.take_setpoints(now):
            cf.commander.send_setpoint(roll, pitch, yawrate, thrust)
        for pos, quat in self.vehicle.take_extpose():
            cf.extpos.send_extpose(*pos, *quat)

    def stats(self) -> dict[str, int]:
        return {**dict(self.vehicle.stats), **dict(self.stats_)}

    async def close(self) -> None:
        cf = self.cf
        if cf is None:
            return
        with contextlib.suppress(Exception):
            # hand over to lower-priority setpoints; the firmware's commander watchdog levels the vehicle after
            # 0.5 s and stops the motors after 2 s without any (land before stopping the agent)
            cf.commander.send_notify_setpoint_stop()
        with contextlib.suppress(Exception):
            cf.close_link()
        self.cf = None


def make_driver(
    spec: VehicleSpec, now: Callable[[], float], x0: Vec, sensor_rate: float, clock_offset: float = 0.0
) -> Driver | None:
    """The driver of ``spec`` (None for the simulator); :class:`VehicleError` if its extra is missing."""
    if not spec.real:
        return None
    missing = missing_extra(spec.kind)
    if missing:
        raise VehicleError(missing)
    if spec.kind == "mavlink":
        return MavlinkDriver(spec, now, np.asarray(x0, dtype=float), sensor_rate, clock_offset)
    return CrazyflieDriver(spec, now, np.asarray(x0, dtype=float), sensor_rate)


__all__ = [
    "AUTOPILOTS",
    "VEHICLE_KINDS",
    "CrazyflieDriver",
    "Driver",
    "MavlinkDriver",
    "UdpTransport",
    "VehicleError",
    "VehicleSpec",
    "make_driver",
    "missing_extra",
    "parse_vehicle",
]
