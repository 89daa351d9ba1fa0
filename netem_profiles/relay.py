"""The userspace UDP relay: the loopback backend of a profile, same semantics as tc netem.

UAV -> relay ``listen`` -> (uplink) -> per-UAV upstream socket -> ``edge``;
edge -> that upstream socket -> (downlink) -> relay ``listen`` socket -> the UAV's source address.

Each UAV source address gets its own upstream socket and its own :class:`netem_profiles.link.ProfileLink` (each
UAV has its own radio link, so its own bulk traffic congests its own uplink), with ``index`` its rank by first
arrival. Payloads are opaque bytes. The sources live in a :class:`netem_profiles.sources.SourceTable`: at most
``MAX_UAVS``, and one idle for longer than ``source_idle_s`` (no datagram either way, none still scheduled) is
forgotten, its upstream socket closed and its counters kept in the totals, so a UAV that rebinds (a fresh source
port after a silence) costs an entry only until its old one expires (counted: ``sources_forgotten``;
``sources_max``, the table's peak; ``uavs``, the sources seen). ``report_every`` prints the table's size as a
``{"event": "sources", ...}`` line that often (the soak reads it).

This module is the thin asyncio shell: it moves datagrams and fires timers; every decision (phases, netem or Mahimahi
semantics, the bulk source, seeds, which source to forget) is the sans-IO ``ProfileLink``'s and ``SourceTable``'s,
whose docstrings are the contract.

Time: the profile's origin is ``start_at`` (unix time) or the launch time. At start the relay fixes one mapping from
profile time to its event loop's monotonic clock (``loop_time = profile_time + offset``), so every decision is in
profile time and a step of the wall clock does not move the phases. The profile's SINR goes to ``kpi_to`` every
``FEED_PERIOD_S`` (0.25 s) in the modem KPI feed format (:mod:`uavedge.modem_feed`).
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import math
import random
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from netem_profiles.engine import EngineStats, Verdict
from netem_profiles.link import ProfileLink, feed_sinr_db
from netem_profiles.profile import PhaseState, Profile, load_profile
from netem_profiles.sources import MAX_SOURCES, SOURCE_IDLE_S, SourceTable
from uavedge.modem_feed import FEED_PERIOD_S, encode
from uavedge.netaddr import parse_hostport

MAX_UAVS = MAX_SOURCES
MAX_DATAGRAM = 65535
Addr = tuple[Any, ...]


@dataclass
class RelayStats:
    datagrams_rx: int = 0
    forwarded: int = 0
    dropped_loss: int = 0
    dropped_limit: int = 0
    dropped_corrupt: int = 0
    duplicated: int = 0
    reordered: int = 0
    send_errors: int = 0
    rejected_sources: int = 0
    stray: int = 0
    kpi_sent: int = 0
    uavs: int = 0  # sources seen (entries created in the table)
    sources: int = 0  # in the table now
    sources_max: int = 0  # the table's peak
    sources_forgotten: int = 0  # idle sources forgotten

    def as_dict(self, engines: dict[str, list[EngineStats]] | None = None) -> dict[str, Any]:
        """The stats line; ``engines`` adds each direction's engine counters, summed over the UAVs
        (``max_held``: the largest of them)."""
        d: dict[str, Any] = {"event": "stats", **self.__dict__}
        for direction, stats in (engines or {}).items():
            total: dict[str, int] = {}
            for st in stats:
                for k, v in st.as_dict().items():
                    total[k] = max(total.get(k, 0), v) if k == "max_held" else total.get(k, 0) + v
            d[direction] = total
        return d


def _addr(value: str | tuple[str, int], field_name: str) -> tuple[str, int]:
    if isinstance(value, str):
        return parse_hostport(value, field=field_name)
    host, port = value
    return str(host), int(port)


class _ListenProto(asyncio.DatagramProtocol):
    def __init__(self, relay: Relay) -> None:
        self.relay = relay

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.relay.from_uav(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable from a gone UAV
        self.relay.stats.send_errors += 1


class _UpstreamProto(asyncio.DatagramProtocol):
    def __init__(self, relay: Relay, uav: _Uav) -> None:
        self.relay, self.uav = relay, uav

    def datagram_received(self, data: bytes, addr: Addr) -> None:
        self.relay.from_edge(self.uav, data, addr)

    def error_received(self, exc: Exception) -> None:  # edge not (yet) listening: a datagram is lost
        self.relay.stats.send_errors += 1


@dataclass
class _Uav:
    addr: Addr
    link: ProfileLink
    transport: asyncio.DatagramTransport | None = None
    pending: list[bytes] = field(default_factory=list)  # uplink datagrams that arrived before the socket opened
    busy_until: float = -math.inf  # loop time of the latest departure scheduled on its link
    forgotten: bool = False


def _busy_until(uav: _Uav) -> float:
    return uav.busy_until if uav.transport is not None or not uav.pending else math.inf


def _add_stats(total: EngineStats, st: EngineStats) -> None:
    for k, v in st.as_dict().items():
        setattr(total, k, max(getattr(total, k), v) if k == "max_held" else getattr(total, k) + v)


class Relay:
    """The asyncio shell around one :class:`ProfileLink` per UAV (one instance per ``run_relay``)."""

    def __init__(
        self,
        profile: Profile,
        edge: tuple[str, int],
        *,
        seed: int | None,
        origin: float,
        source_idle_s: float = SOURCE_IDLE_S,
        max_sources: int = MAX_UAVS,
    ) -> None:
        self.profile = profile
        self.edge = edge
        self.seed = seed if seed is not None else random.SystemRandom().randrange(2**32)
        self.origin = origin
        self.stats = RelayStats()
        self.uavs: SourceTable[Addr, _Uav] = SourceTable(max_sources, source_idle_s)
        self._next_index = 0  # a link's index: its source's rank by first arrival, never reused
        self._retired = {"uplink": EngineStats(), "downlink": EngineStats()}  # the forgotten links' counters
        self.loop = asyncio.get_running_loop()
        # profile time = loop time - loop_origin, fixed once (the loop clock is monotonic, the wall clock is not)
        self.loop_origin = self.loop.time() - (time.time() - origin)
        self.listen_transport: asyncio.DatagramTransport | None = None
        self._tasks: set[asyncio.Task[None]] = set()

    # -------------------------------------------------------------- profile time
    def mission_time(self) -> float:
        """Now, in profile time (seconds from the profile's origin)."""
        return self.loop.time() - self.loop_origin

    def state(self) -> PhaseState:
        return self.profile.at(self.mission_time())

    # -------------------------------------------------------------- datagrams
    def _uav(self, addr: Addr) -> _Uav | None:
        now = self.loop.time()
        uav = self.uavs.get(addr, now)
        if uav is not None:
            return uav

        def make() -> _Uav:
            self._next_index += 1
            return _Uav(addr, ProfileLink(self.profile, self.seed, self._next_index - 1))

        uav, forgotten = self.uavs.add(addr, make, now, _busy_until)
        self._retire(forgotten)
        if uav is None:
            self.stats.rejected_sources += 1
            return None
        self._count_sources()
        task = self.loop.create_task(self._open_upstream(uav))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
        return uav

    async def _open_upstream(self, uav: _Uav) -> None:
        family = socket.AF_INET6 if ":" in self.edge[0] else socket.AF_INET
        try:
            transport, _ = await self.loop.create_datagram_endpoint(
                lambda: _UpstreamProto(self, uav), remote_addr=self.edge, family=family
            )
        except OSError as exc:
            print(
                json.dumps({"event": "upstream_error", "uav": list(uav.addr[:2]), "error": str(exc)}), file=sys.stderr
            )
            self.stats.send_errors += len(uav.pending)
            uav.pending.clear()
            return
        uav.transport = transport
        if uav.forgotten:  # forgotten while its socket was opening
            transport.close()
            return
        for data in uav.pending:
            self._send_up(uav, data)
        uav.pending.clear()

    def _account(self, v: Verdict) -> None:
        s = self.stats
        if not v.departures:
            if v.reason == "loss":
                s.dropped_loss += 1
            elif v.reason == "limit":
                s.dropped_limit += 1
            elif v.reason == "corrupt":
                s.dropped_corrupt += 1
        s.forwarded += len(v.departures)
        if len(v.departures) > 1:
            s.duplicated += len(v.departures) - 1
        if v.reordered:
            s.reordered += 1

    def _schedule(self, uav: _Uav, departures: list[float], send: Callable[[bytes], None], data: bytes) -> None:
        now = self.loop.time()
        for dep in departures:
            when = dep + self.loop_origin  # profile time -> loop time
            if when <= now:
                send(data)
            else:
                uav.busy_until = max(uav.busy_until, when)
                self.loop.call_at(when, send, data)

    # -------------------------------------------------------------- the source table
    def _count_sources(self) -> None:
        s, table = self.stats, self.uavs
        s.uavs, s.sources, s.sources_max, s.sources_forgotten = table.seen, len(table), table.peak, table.forgotten

    def _retire(self, forgotten: list[_Uav]) -> None:
        """Close the forgotten sources' sockets; their counters (brought to now) join the totals."""
        if not forgotten:
            return
        t = self.mission_time()
        for uav in forgotten:
            uav.forgotten = True
            uav.link.advance(t)
            st = uav.link.stats
            _add_stats(self._retired["uplink"], st.uplink)
            _add_stats(self._retired["downlink"], st.downlink)
            if uav.transport is not None:
                uav.transport.close()
        self._count_sources()

    def expire_sources(self) -> int:
        """Forget the sources idle for longer than the bound (the relay calls it every second); how many."""
        forgotten = self.uavs.expire(self.loop.time(), _busy_until)
        self._retire(forgotten)
        self._count_sources()
        return len(forgotten)

    def sources_event(self) -> dict[str, Any]:
        s = self.stats
        return {
            "event": "sources",
            "t": round(self.mission_time(), 3),
            "table": s.sources,
            "seen": s.uavs,
            "forgotten": s.sources_forgotten,
            "rejected": s.rejected_sources,
        }

    def from_uav(self, data: bytes, addr: Addr) -> None:
        self.stats.datagrams_rx += 1
        uav = self._uav(addr)
        if uav is None:
            return
        v = uav.link.uplink(self.mission_time(), len(data))
        self._account(v)
        self._schedule(uav, v.departures, functools.partial(self._send_up, uav), data)

    def _send_up(self, uav: _Uav, data: bytes) -> None:
        if uav.transport is None:
            if len(uav.pending) < 1000:
                uav.pending.append(data)
            return
        if uav.transport.is_closing():  # shutting down: drop what is still scheduled
            return
        try:
            uav.transport.sendto(data)
        except OSError:
            self.stats.send_errors += 1

    def from_edge(self, uav: _Uav, data: bytes, addr: Addr) -> None:
        self.stats.datagrams_rx += 1
        self.uavs.get(uav.addr, self.loop.time())  # active both ways
        v = uav.link.downlink(self.mission_time(), len(data))
        self._account(v)
        self._schedule(uav, v.departures, functools.partial(self._send_down, uav), data)

    def _send_down(self, uav: _Uav, data: bytes) -> None:
        if self.listen_transport is None or self.listen_transport.is_closing():
            return
        try:
            self.listen_transport.sendto(data, uav.addr)
        except OSError:
            self.stats.send_errors += 1

    def engine_stats(self) -> dict[str, list[EngineStats]]:
        """Each direction's engine counters of every UAV, brought up to now (bulk source included)."""
        t = self.mission_time()
        for uav in self.uavs.values():
            uav.link.advance(t)
        links = [uav.link.stats for uav in self.uavs.values()]
        return {
            "uplink": [s.uplink for s in links] + [self._retired["uplink"]],
            "downlink": [s.downlink for s in links] + [self._retired["downlink"]],
        }

    def close(self) -> None:
        for uav in self.uavs.values():
            if uav.transport is not None:
                uav.transport.close()
        if self.listen_transport is not None:
            self.listen_transport.close()


async def _kpi_loop(relay: Relay, kpi_to: tuple[str, int], stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    family = socket.AF_INET6 if ":" in kpi_to[0] else socket.AF_INET
    transport, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=kpi_to, family=family)
    try:
        next_t = loop.time()
        while not stop.is_set():
            try:
                transport.sendto(encode(feed_sinr_db(relay.profile, relay.mission_time()), time.time(), "relay"))
                relay.stats.kpi_sent += 1
            except OSError:
                relay.stats.send_errors += 1
            next_t += FEED_PERIOD_S
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=max(0.0, next_t - loop.time()))
    finally:
        transport.close()


async def _sources_loop(relay: Relay, stop: asyncio.Event, report_every: float | None) -> None:
    """Forget idle sources every second (and every ``report_every`` s print the table's size)."""
    loop = asyncio.get_running_loop()
    period = min(1.0, relay.uavs.idle_s / 4, report_every or 1.0)
    next_t = loop.time() + period
    next_report = loop.time() + (report_every or math.inf)
    while not stop.is_set():
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(stop.wait(), timeout=max(0.0, next_t - loop.time()))
        next_t += period
        relay.expire_sources()
        if loop.time() >= next_report:
            next_report += report_every or math.inf
            print(json.dumps(relay.sources_event()), file=sys.stderr, flush=True)


async def run_relay(
    profile: Profile | str,
    listen: str | tuple[str, int],
    edge: str | tuple[str, int],
    kpi_to: str | tuple[str, int] | None = None,
    seed: int | None = None,
    start_at: float | None = None,
    stop_event: asyncio.Event | None = None,
    *,
    on_ready: Callable[[tuple[str, int]], object] | None = None,
    quiet: bool = False,
    source_idle_s: float = SOURCE_IDLE_S,
    max_sources: int = MAX_UAVS,
    report_every: float | None = None,
) -> dict[str, Any]:
    """Run the relay until ``stop_event`` is set (or the task is cancelled); returns the stats dict.

    ``listen``/``edge``/``kpi_to`` are ``"HOST:PORT"`` strings or ``(host, port)`` tuples. Once the listen
    socket is bound a JSON line ``{"event": "listening", "listen": "HOST:PORT", ...}`` goes to stderr and
    ``on_ready(bound_addr)`` (extra, optional) is called, so port 0 can be used. A source idle for longer than
    ``source_idle_s`` is forgotten (at most ``max_sources`` are held); ``report_every`` (seconds) prints the source
    table's size as a ``{"event": "sources", ...}`` line that often. On exit one JSON line
    ``{"event": "stats", ...}`` goes to
    stderr (unless ``quiet``) and the same dict is returned.
    """
    prof = load_profile(profile) if not isinstance(profile, Profile) else profile
    listen_addr = _addr(listen, "--listen")
    edge_addr = _addr(edge, "--edge")
    kpi_addr = _addr(kpi_to, "--kpi-to") if kpi_to is not None else None
    stop = stop_event or asyncio.Event()
    origin = float(start_at) if start_at is not None else time.time()
    relay = Relay(prof, edge_addr, seed=seed, origin=origin, source_idle_s=source_idle_s, max_sources=max_sources)
    loop = asyncio.get_running_loop()
    family = socket.AF_INET6 if ":" in listen_addr[0] else socket.AF_INET
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _ListenProto(relay), local_addr=listen_addr, family=family
    )
    relay.listen_transport = transport
    bound = transport.get_extra_info("sockname")
    if not quiet:
        print(
            json.dumps(
                {
                    "event": "listening",
                    "listen": f"{bound[0]}:{bound[1]}",
                    "edge": f"{edge_addr[0]}:{edge_addr[1]}",
                    "profile": prof.name,
                    "seed": relay.seed,
                    "origin": origin,
                }
            ),
            file=sys.stderr,
            flush=True,
        )
    if on_ready is not None:
        on_ready(bound[:2])
    try:
        async with asyncio.TaskGroup() as tg:
            if kpi_addr is not None:
                tg.create_task(_kpi_loop(relay, kpi_addr, stop))
            tg.create_task(_sources_loop(relay, stop, report_every))
            await stop.wait()
    finally:
        relay.close()
        stats = relay.stats.as_dict(relay.engine_stats())
        stats["profile"] = prof.name
        stats["seed"] = relay.seed
        if not quiet:
            print(json.dumps(stats), file=sys.stderr, flush=True)
    return stats
