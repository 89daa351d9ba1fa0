"""The kernel queue as the relay's referee: ``paper-latency``'s congestion through tbf and through the relay.

The congestion of the paper's latency experiment is the UAV's own bulk uplink traffic at twice the uplink's rate
(``uplink_bulk_kbit = 4000`` into ``rate 2mbit limit 250``) with the UAV's state datagrams in the same queue. One
flight (:func:`fly`) sends it into every path at once: each datagram, as it is sent, goes to each path's socket back
to back, so every queue gets the same arrivals and the same machine load at the same moment:

* ``kernel``: two network namespaces joined by a veth pair (:func:`netem_profiles.netns.veth_pair`), the phase's queue
  applied on the UAV end by the tbf backend's timeline runner (:func:`netem_profiles.tc.run_apply`, backend ``tbf``:
  a token bucket over ``pfifo limit 250``); the real bulk (:func:`netem_profiles.tc.send_bulk`, the tc sidecar's
  sender and its :class:`~netem_profiles.tc.BulkPacer`) and a probe stream standing in for the states (one probe the
  size of a state datagram every control period), both from one UDP socket.
* ``engine``: the relay's semantics (:class:`~netem_profiles.link.ProfileLink` over
  :class:`~netem_profiles.engine.ImpairmentEngine`) fed, in virtual time, exactly the arrivals the kernel's queue
  had (a UDP send on a veth is enqueued in the qdisc by the send call itself): the queue model alone.
* ``relay``: the real userspace relay (:func:`netem_profiles.relay.run_relay`) on the loopback of a third namespace,
  the bulk really sent through it (so its profile has no modelled bulk): the model and its real-time shell.
* ``relay-modelled``: the relay as the scenario runner and the lab use it: only the probes go through it, the bulk is
  the engine's modelled constant-bit-rate source.

What is compared (over the probes sent during the phase): the median and p95 *queueing delay* (one-way delay less
the median one-way delay of the probes sent before the phase, the path without the queue), the probes dropped, and
the packets the queue dropped in all (bulk and probes; the kernel's from tc's counters, the relay's from its engine).
The issue's bounds: delays within 15 %, drops within 20 % (:data:`DELAY_BOUND`, :data:`DROP_BOUND`).

Making the comparison fair (what differs between tbf and netem's rate queue, and what is done about it):

* **The limit counts packets in both**: the tbf backend puts a ``pfifo`` under the bucket (see
  :mod:`netem_profiles.tbf`); a byte limit would hold far more 142-byte states than netem's 250 places.
* **The same bytes are charged**: the relay sees UDP payloads and charges their length (its modelled bulk packets are
  1400 bytes); the kernel's qdisc sees Ethernet frames (payload + 42). The kernel queue is given ``stab overhead
  -42`` (:data:`RELAY_HEADER_BYTES`), and the bulk datagrams carry 1400-byte payloads, paced as 1400-byte packets:
  every packet costs the same bytes of the 2 Mbit/s on every path.
* **No bucket beyond two frames**: tbf's burst lets the first ~3 kB of the phase through at once; netem's queue
  serialises every packet. That is ~12 ms of the rate once, at the onset.
* **The same arrivals**: which states find a place in a full queue depends on how the bulk arrives (a state finds
  one only if a departure freed a place since the last bulk arrival). The tc sidecar's sender sends a burst of 3-4
  datagrams every 10 ms; the modelled source spaces them evenly (one every 2.8 ms), which takes a freed place
  sooner, so it drops about three times as many states. The bounds therefore hold the paths whose arrivals are the
  kernel's (:func:`gating`): ``engine`` and ``relay`` always, ``relay-modelled`` when the bulk is sent as evenly as
  it models (``bulk_tick_s`` at most the bulk's packet interval; ``--bulk-tick-ms 1``).
* **Timing of the phase**: the runner applies the tbf a tc process after the phase starts (~20-40 ms), the engine at
  the phase's exact time; the probes of the first ~40 ms of the ramp see the queue that much later.
* **The end of the phase**: netem keeps its backlog at the old rate and lets later packets overtake it, tbf drains
  its backlog first (FIFO); only probes sent during the phase are compared, and their fate is the same in both.

Every flight checks that the measurement itself lost nothing: no datagram refused by the sender's socket (its send
buffer holds a full queue), none dropped by a receiving socket (``drops`` in ``/proc/net/udp`` of the namespace),
no tc command failed; otherwise the flight is marked invalid with the reason.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import struct
import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from netem_profiles.netns import check_prefix, inside, namespace, veth_pair
from netem_profiles.profile import PhaseState, Profile, Segment, load_profile
from netem_profiles.spec import NetemSpec
from netem_profiles.tbf import ETH_HEADER_BYTES, split_spec
from netem_profiles.tc import BULK_PACKET_BYTES, BULK_TICK_S, BulkCounts, bulk_socket, loop_origin, run_apply, send_bulk
from uavedge.params import MPC_DT_S

RELAY_HEADER_BYTES = ETH_HEADER_BYTES + 20 + 8  # Ethernet + IPv4 + UDP: what the relay does not see of a datagram
PROBE_TAG, BULK_TAG = b"P", b"B"
BULK_PAYLOAD = BULK_TAG + bytes(BULK_PACKET_BYTES - 1)  # charged 1400 bytes in every flight
DELAY_BOUND = 0.15
DROP_BOUND = 0.20
PATHS = ("kernel", "engine", "relay", "relay-modelled")
START_MARGIN_S = 1.0  # the profile's origin is this far after the kernel's sockets are ready (the relays start)
RCVBUF_BYTES = 8 * 1024 * 1024
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)
LOOPBACK = "127.0.0.1"


def state_datagram_bytes() -> int:
    """The size of one of the agent's state datagrams (wire v3, sealed): the probe's size."""
    from uavedge import wire

    sealer = wire.Sealer(bytes(32), "uav-1")
    body = {"x": wire.pack_state([0.0] * wire.NX), "t_capture": 0.0, "t_mission": 0.0, "offset": 0.0}
    return len(sealer.seal(wire.STATE, body, 0.0))


@dataclass(frozen=True)
class CheckConfig:
    """One crosscheck: the profile's congestion phase, shortened to ``congestion_s`` (None: its own length), with
    ``lead_s`` of idle link before it (the probes' base delay) and ``tail_s`` after it (the queue drains)."""

    profile: str = "paper-latency"
    congestion_s: float | None = None
    lead_s: float = 2.0
    tail_s: float = 3.0
    probe_period_s: float = MPC_DT_S  # the agent sends a state every control period
    probe_bytes: int = 0  # 0: the size of a state datagram
    bulk_tick_s: float = BULK_TICK_S  # the bulk sender's wake-up period (the tc sidecar's: 10 ms)
    seed: int = 1
    prefix: str = "uavedge-qc"

    def __post_init__(self) -> None:
        for name, lo, hi in (
            ("lead_s", 0.5, 60.0),
            ("tail_s", 0.5, 60.0),
            ("probe_period_s", 0.005, 1.0),
            ("bulk_tick_s", 0.001, 0.1),
        ):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and lo <= value <= hi):
                raise ValueError(f"{name}: must be in [{lo:g}, {hi:g}] s, got {value!r}")
        if self.congestion_s is not None and not 1.0 <= self.congestion_s <= 600.0:
            raise ValueError(f"congestion_s: must be in [1, 600] s, got {self.congestion_s!r}")
        if self.probe_bytes and not 16 <= self.probe_bytes <= 1400:
            raise ValueError(f"probe_bytes: must be in [16, 1400], got {self.probe_bytes!r}")
        check_prefix(self.prefix)


def congestion_phase(profile: Profile) -> Segment:
    """The profile's first segment with uplink bulk traffic into an uplink rate (a ``ValueError`` naming the profile
    if it has none)."""
    for seg in profile.timeline():
        if seg.state.uplink_bulk_kbit > 0 and seg.state.uplink.rate_bps > 0:
            return seg
    raise ValueError(f"profile {profile.name!r}: no phase with uplink_bulk_kbit into an uplink rate (nothing queues)")


def check_profile(cfg: CheckConfig, *, bulk: bool = True) -> tuple[Profile, Segment]:
    """The crosscheck's profile: idle (no impairment) for ``lead_s``, the congestion phase's queue part (what the tbf
    backend applies, :func:`netem_profiles.tbf.split_spec`) with its bulk for ``congestion_s``, idle for
    ``tail_s``; ``bulk=False``: the same without the modelled bulk (the relay that carries the real one)."""
    source = load_profile(cfg.profile)
    seg = congestion_phase(source)
    length = cfg.congestion_s if cfg.congestion_s is not None else seg.end_s - seg.start_s
    idle = PhaseState(NetemSpec(), NetemSpec(), source.default.sinr_db, 0.0, "idle")
    queue = split_spec(seg.state.uplink).queue
    kbit = seg.state.uplink_bulk_kbit if bulk else 0.0
    state = PhaseState(queue, NetemSpec(), seg.state.sinr_db, kbit, seg.state.label)
    start, end = cfg.lead_s, cfg.lead_s + length
    prof = Profile(
        name=f"{source.name}-queue",
        description=f"the queue part of {source.name}'s {seg.state.label}: {split_spec(seg.state.uplink).applied}",
        duration_s=end + cfg.tail_s,
        default=idle,
        phases=[(start, end, state)],
        radio=None,
        source=f"{source.source} ({seg.state.label}, shortened)" if cfg.congestion_s else source.source,
    )
    return prof, Segment(start, end, state)


# ---------------------------------------------------------------------- what a flight measured (sans-IO)
@dataclass
class Flight:
    """One flight's raw record: every probe sent (seq -> profile time, monotonic send time) and received (seq ->
    monotonic receive time), the queue's own drop count, and the checks of the measurement."""

    variant: str
    phase: tuple[float, float]
    sent: dict[int, tuple[float, float]] = field(default_factory=dict)
    received: dict[int, float] = field(default_factory=dict)
    queue_drops: int | None = None
    bulk: dict[str, int] = field(default_factory=dict)
    bulk_received: int = 0
    problems: list[str] = field(default_factory=list)
    notes: dict[str, Any] = field(default_factory=dict)


def _pct(xs: list[float], q: float) -> float | None:
    return float(np.percentile(xs, q)) if xs else None


def summarize(f: Flight) -> dict[str, Any]:
    """The flight's figures: probes sent/received/dropped during the phase, base delay, queueing delay median/p95/max
    (seconds), the queue's drops, and whether the measurement is valid."""
    start, end = f.phase
    idle = [f.received[k] - t for k, (tp, t) in f.sent.items() if tp < start and k in f.received]
    base = float(np.median(idle)) if idle else None
    in_phase = [k for k, (tp, _) in f.sent.items() if start <= tp < end]
    delays = [f.received[k] - f.sent[k][1] - (base or 0.0) for k in in_phase if k in f.received]
    problems = list(f.problems)
    if base is None:
        problems.append("no probe got through before the phase (no base delay)")
    if not delays:
        problems.append("no probe got through during the phase")
    return {
        "variant": f.variant,
        "probes_sent": len(in_phase),
        "probes_received": len(delays),
        "probe_drops": len(in_phase) - len(delays),
        "base_delay_s": base,
        "median_s": _pct(delays, 50),
        "p95_s": _pct(delays, 95),
        "max_s": max(delays) if delays else None,
        "queue_drops": f.queue_drops,
        "bulk": dict(f.bulk),
        "bulk_received": f.bulk_received,
        "valid": not problems and f.queue_drops is not None,
        "problems": problems if f.queue_drops is not None else [*problems, "the queue's drop count is missing"],
        **({"notes": f.notes} if f.notes else {}),
    }


METRICS = (("median_s", DELAY_BOUND), ("p95_s", DELAY_BOUND), ("probe_drops", DROP_BOUND), ("queue_drops", DROP_BOUND))


def compare(kernel: dict[str, Any], other: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per metric: the kernel's value, the other's, the relative difference and the verdict (both 0 is
    within; a missing value or an invalid flight is not)."""
    rows = []
    for name, bound in METRICS:
        k, o = kernel.get(name), other.get(name)
        if k is None or o is None:
            rel, within = None, False
        elif k == 0:
            rel, within = (0.0, True) if o == 0 else (math.inf, False)
        else:
            rel = (o - k) / abs(k)
            within = abs(rel) <= bound
        rows.append(
            {
                "metric": name,
                "kernel": k,
                other["variant"]: o,
                "rel_diff": rel,
                "bound": bound,
                "within": bool(within and kernel["valid"] and other["valid"]),
            }
        )
    return rows


def _fmt(name: str, v: Any) -> str:
    if v is None:
        return "-"
    return f"{1e3 * v:.0f} ms" if name.endswith("_s") else str(v)


def gating(cfg: CheckConfig, seg: Segment) -> list[str]:
    """The paths whose arrivals are the kernel's, so the bounds apply to them: the engine replay and the relay
    carrying the real bulk always; the modelled relay when the bulk is sent as evenly as its model (one datagram
    per wake-up or less: ``bulk_tick_s`` at most the bulk's packet interval)."""
    interval = BULK_PACKET_BYTES * 8.0 / (seg.state.uplink_bulk_kbit * 1e3)
    return ["engine", "relay"] + (["relay-modelled"] if cfg.bulk_tick_s <= interval else [])


def markdown(
    summaries: dict[str, dict[str, Any]], comparisons: dict[str, list[dict[str, Any]]], gate: list[str]
) -> str:
    """The README table: one row per metric, one column per path, and the kernel-relative difference of each (a path
    whose arrivals differ from the kernel's is marked, its differences not held to the bounds)."""
    names = list(summaries)
    head = "| | " + " | ".join(n if n == "kernel" or n in gate else f"{n} (other arrivals)" for n in names) + " |"
    lines = [head, "|---" * (len(names) + 1) + "|"]
    for name, _ in METRICS:
        cells = []
        for v in names:
            cell = _fmt(name, summaries[v].get(name))
            row = next((r for r in comparisons.get(v, []) if r["metric"] == name), None)
            if row is not None and row["rel_diff"] is not None and math.isfinite(row["rel_diff"]):
                verdict = "" if row["within"] or v not in gate else ", outside"
                cell += f" ({100 * row['rel_diff']:+.1f} %{verdict})"
            cells.append(cell)
        label = {"median_s": "queueing delay, median", "p95_s": "queueing delay, p95"}.get(name, name.replace("_", " "))
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines.append("| probes sent in the phase | " + " | ".join(str(summaries[v]["probes_sent"]) for v in names) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- the engine, fed the kernel's arrivals
def replay(profile: Profile, arrivals: list[tuple[float, int, int]], origin_loop: float, f: Flight, seed: int) -> None:
    """The relay's semantics (:class:`~netem_profiles.link.ProfileLink`) given exactly the arrivals the kernel's queue
    had (``(loop time, size, probe seq or -1)`` as sent into it; a UDP send on a veth is enqueued by the send
    call itself), in virtual time: ``f.received`` gets each probe's departure, ``f.queue_drops`` the limit drops."""
    from netem_profiles.link import ProfileLink

    link = ProfileLink(profile, seed)
    for t, size, seq in arrivals:
        v = link.uplink(t - origin_loop, size)
        if v.departures and seq >= 0:
            f.received[seq] = min(v.departures) + origin_loop
    st = link.stats.uplink
    f.queue_drops = st.dropped_limit + st.bulk_dropped_limit
    f.notes = {"engine": {k: getattr(st, k) for k in ("submitted", "forwarded", "dropped_limit", "max_held")}}


def agreement(kernel: Flight, other: Flight) -> dict[str, Any]:
    """Probe by probe over the phase: how many had the same fate (both delivered or both dropped), and the median
    absolute difference of the delays of those both delivered (seconds)."""
    start, end = kernel.phase
    seqs = [k for k, (tp, _) in kernel.sent.items() if start <= tp < end]
    same = sum((k in kernel.received) == (k in other.received) for k in seqs)
    both = [abs(kernel.received[k] - other.received[k]) for k in seqs if k in kernel.received and k in other.received]
    return {"same_fate": same, "of": len(seqs), "median_abs_delay_diff_s": float(np.median(both)) if both else None}


# ---------------------------------------------------------------------- the flight (real time)
class _Receiver(asyncio.DatagramProtocol):
    def __init__(self, flight: Flight) -> None:
        self.flight = flight
        self.loop = asyncio.get_running_loop()

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if data[:1] == PROBE_TAG and len(data) >= 5:
            self.flight.received.setdefault(struct.unpack_from("!I", data, 1)[0], self.loop.time())
        elif data[:1] == BULK_TAG:
            self.flight.bulk_received += 1


async def _receive(sock: socket.socket, f: Flight) -> asyncio.DatagramTransport:
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(lambda: _Receiver(f), sock=sock)
    return transport


def _rx_socket(host: str, netns: str | None = None) -> socket.socket:
    with inside(netns):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, RCVBUF_BYTES)
    except OSError:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RCVBUF_BYTES)
    sock.setblocking(False)
    sock.bind((host, 0))
    return sock


def udp_socket_drops() -> int:
    """The datagrams dropped by every UDP socket of this thread's network namespace (``/proc/net/udp``'s last
    column: a full receive buffer)."""
    total = 0
    for name in ("udp", "udp6"):
        with contextlib.suppress(OSError), open(f"/proc/thread-self/net/{name}") as fh:
            total += sum(int(line.split()[-1]) for line in fh.read().splitlines()[1:] if line.strip())
    return total


class _Tee:
    """Sends each datagram on every path's socket, back to back (so every queue gets the same arrivals), counting
    what each socket refused, and logs what went into the kernel's queue (the first socket) for the replay."""

    def __init__(self, socks: list[socket.socket], log: list[tuple[float, int, int]], refused: list[int]) -> None:
        self.socks, self.log, self.refused = socks, log, refused
        self.loop = asyncio.get_running_loop()

    def send(self, data: bytes, /) -> int:
        self.log.append(
            (self.loop.time(), len(data), struct.unpack_from("!I", data, 1)[0] if data[:1] == PROBE_TAG else -1)
        )
        for i, sock in enumerate(self.socks):
            try:
                sock.send(data)
            except OSError:  # BlockingIOError: the socket's buffer is full
                self.refused[i] += 1
        return len(data)


async def _until(loop_t: float, stop: asyncio.Event) -> bool:
    with contextlib.suppress(TimeoutError):
        await asyncio.wait_for(stop.wait(), timeout=max(0.0, loop_t - asyncio.get_running_loop().time()))
        return False
    return True


async def _probe(tee: _Tee, origin_loop: float, period: float, size: int, stop: asyncio.Event, f: Flight) -> None:
    """A probe every ``period`` of profile time from 0 on (an absolute schedule), until ``stop``."""
    pad = bytes(size - 5)
    seq = 0
    while await _until(origin_loop + seq * period, stop):
        now = tee.loop.time()
        f.sent[seq] = (now - origin_loop, now)
        tee.send(PROBE_TAG + struct.pack("!I", seq) + pad)
        seq += 1


@dataclass
class _Paths:
    """The flight's sockets: index 0 the kernel's path, 1 the relay carrying the real bulk, 2 the modelled relay."""

    tx: list[socket.socket] = field(default_factory=list)
    rx: list[socket.socket] = field(default_factory=list)
    relays: list[asyncio.Task[dict[str, Any]]] = field(default_factory=list)


async def _open_relays(
    cfg: CheckConfig, paths: _Paths, origin: float, stop: asyncio.Event, tg: asyncio.TaskGroup
) -> None:
    """The two relays (real bulk, modelled bulk), on the loopback of the namespace the thread is in."""
    from netem_profiles.relay import run_relay

    loop = asyncio.get_running_loop()
    for bulk in (False, True):
        rx = _rx_socket(LOOPBACK)
        ready: asyncio.Future[tuple[str, int]] = loop.create_future()
        paths.relays.append(tg.create_task(run_relay(
            check_profile(cfg, bulk=bulk)[0], (LOOPBACK, 0), rx.getsockname()[:2], seed=cfg.seed, start_at=origin,
            stop_event=stop, on_ready=ready.set_result, quiet=True,
        )))  # fmt: skip
        paths.rx.append(rx)
        paths.tx.append(bulk_socket(await asyncio.wait_for(ready, 10.0)))


async def fly(cfg: CheckConfig) -> dict[str, Flight]:
    """One flight, every path at once: the kernel's veth pair (two fresh namespaces) and the two relays (on the
    loopback of a third), each datagram sent to each path back to back; the namespaces are removed at the end, on
    an error too. Returns the kernel's, the engine replay's and the relays' records."""
    prof, seg = check_profile(cfg)
    phase = (seg.start_s, seg.end_s)
    flights = {v: Flight(v, phase) for v in PATHS}
    for f in flights.values():
        f.sent = flights["kernel"].sent
    log: list[tuple[float, int, int]] = []
    refused = [0, 0, 0]
    events: list[dict[str, Any]] = []
    counts = BulkCounts()
    paths = _Paths()
    with veth_pair(cfg.prefix) as pair, namespace(cfg.prefix) as rns, inside(rns):  # the relays' sockets are in rns
        paths.rx.append(_rx_socket(pair.edge_addr, pair.edge_ns))
        paths.tx.append(bulk_socket(paths.rx[0].getsockname()[:2], pair.uav_ns))
        transports = []
        stop = asyncio.Event()
        origin = time.time() + START_MARGIN_S
        origin_loop = loop_origin(origin)
        try:
            async with asyncio.TaskGroup() as tg:
                await _open_relays(cfg, paths, origin, stop, tg)
                for rx, v in zip(paths.rx, ("kernel", "relay", "relay-modelled"), strict=True):
                    transports.append(await _receive(rx, flights[v]))
                bulk_tee = _Tee(paths.tx[:2], log, refused)
                probe_tee = _Tee(paths.tx, log, refused)
                tg.create_task(
                    _probe(probe_tee, origin_loop, cfg.probe_period_s, _probe_size(cfg), stop, flights["kernel"])
                )
                tg.create_task(
                    send_bulk(prof, origin, bulk_tee, stop, payload=BULK_PAYLOAD, counts=counts, tick_s=cfg.bulk_tick_s)
                )
                failures = await run_apply(
                    prof, pair.uav_dev, "uplink", start_at=origin, stop_event=stop, backend="tbf",
                    netns=pair.uav_ns, header_bytes=RELAY_HEADER_BYTES, on_event=events.append, quiet=True,
                )  # fmt: skip
            relay_drops = udp_socket_drops()
            with inside(pair.edge_ns):
                kernel_drops = udp_socket_drops()
        finally:
            for tr in transports:
                tr.close()
            for sock in paths.tx + paths.rx:
                sock.close()
    _kernel_result(flights["kernel"], events, counts, refused[0], kernel_drops, failures)
    for v, task, k in (("relay", paths.relays[0], 1), ("relay-modelled", paths.relays[1], 2)):
        _relay_result(flights[v], task.result(), counts, refused[k], relay_drops)
    replay(check_profile(cfg, bulk=False)[0], log, origin_loop, flights["engine"], cfg.seed)
    flights["engine"].bulk = flights["kernel"].bulk
    return flights


def _kernel_result(
    f: Flight, events: list[dict[str, Any]], counts: BulkCounts, refused: int, rx_drops: int, failures: int
) -> None:
    drained = [e for e in events if e.get("qdisc")]
    f.queue_drops = drained[0]["qdisc"]["drops"] if drained else None
    f.notes = {"tc": [e for e in events if e.get("event") == "tc" and e.get("cmd") != "(no command)"]}
    _check(f, counts, refused, rx_drops, failures)


def _relay_result(f: Flight, stats: dict[str, Any], counts: BulkCounts, refused: int, rx_drops: int) -> None:
    up = stats["uplink"]
    f.queue_drops = int(up["dropped_limit"]) + int(up["bulk_dropped_limit"])
    keys = ("submitted", "forwarded", "dropped_limit", "bulk_sent", "bulk_dropped_limit")
    f.notes = {"relay": {k: up[k] for k in keys}}
    _check(f, counts if f.variant == "relay" else BulkCounts(), refused, rx_drops, stats["send_errors"])


def _probe_size(cfg: CheckConfig) -> int:
    return cfg.probe_bytes or state_datagram_bytes()


def _check(f: Flight, counts: BulkCounts, refused: int, rx_drops: int, failures: int) -> None:
    f.bulk = {**asdict(counts), "refused": refused}
    if refused:
        f.problems.append(f"the sender's socket refused {refused} datagrams (its send buffer was full)")
    if rx_drops:
        f.problems.append(f"receiving sockets dropped {rx_drops} datagrams (a full receive buffer)")
    if failures:
        f.problems.append(f"{failures} tc commands or relay sends failed")


async def run_check(cfg: CheckConfig) -> dict[str, Any]:
    """Fly ``cfg`` and compare every other path with the kernel's."""
    load_before = os.getloadavg()
    flights = await fly(cfg)
    summaries = {v: summarize(f) for v, f in flights.items()}
    comparisons = {v: compare(summaries["kernel"], s) for v, s in summaries.items() if v != "kernel"}
    agree = {v: agreement(flights["kernel"], f) for v, f in flights.items() if v != "kernel"}
    prof, seg = check_profile(cfg)
    gate = gating(cfg, seg)
    within = {v: all(r["within"] for r in rows) for v, rows in comparisons.items()}
    return {
        "config": asdict(replace(cfg, probe_bytes=_probe_size(cfg))),
        "profile": prof.description,
        "phase_s": [seg.start_s, seg.end_s],
        "bulk_kbit": seg.state.uplink_bulk_kbit,
        "loadavg_before": list(load_before),
        "loadavg_after": list(os.getloadavg()),
        "summaries": summaries,
        "comparisons": comparisons,
        "agreement": agree,
        "within": within,
        "gating": gate,
        "ok": all(within[v] for v in gate),
        "markdown": markdown(summaries, comparisons, gate),
    }
