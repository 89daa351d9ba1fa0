"""Mahimahi cellular traces: the trace format and ``mm-link``'s delivery semantics as a sans-IO engine.

Source of the format and of the semantics: Mahimahi (Netravali et al., "Mahimahi: Accurate Record-and-Replay
for HTTP", USENIX ATC 2015; https://github.com/ravinet/mahimahi), ``man mm-link``, ``man mm-delay`` and
``src/frontend/link_queue.cc`` (``LinkQueue``: ``rationalize``, ``use_a_delivery_opportunity``),
``src/packet/drop_tail_packet_queue.hh`` and ``dropping_packet_queue.cc`` (the ``droptail`` queue), and
``src/frontend/delay_queue.cc`` (``mm-delay``). Nothing of Mahimahi's code is used; this re-states what it does.

**The trace** (:func:`parse_trace`): one integer per line, the millisecond at which one delivery opportunity
occurs; a number repeated ``n`` times is ``n`` opportunities in that millisecond. Values must not decrease, the
file must have at least one line and its last value must be > 0; an empty line is an error (all as Mahimahi's
``LinkQueue`` constructor, which refuses them too). We also refuse what Mahimahi's ``strtol`` would misread: signs,
spaces inside, decimals. A trailing newline at the end of the file and a ``\\r`` before each newline are fine. The
trace repeats with the period of its last value (``base_timestamp_ += schedule_.back()`` at each wrap-around;
``--once`` is not supported).

**Byte accounting** (``rationalize``): each opportunity can carry :data:`PACKET_SIZE` = 1504 bytes (a 1500-byte
MTU plus the 4-byte tun packet-information header that Mahimahi's tun device reads with every packet). At an
opportunity the head of the queue is sent; what the opportunity has left after a packet carries the next ones
(several small packets per opportunity); a packet larger than what is left is sent in part and finishes at a
later opportunity; bytes of an opportunity that finds the queue empty are wasted. A packet leaves the queue when
its first byte is sent and departs at the opportunity that sends its last byte. A packet that arrives in
millisecond ``T`` can only use opportunities after ``T`` (Mahimahi burns the opportunities up to ``now`` before it
enqueues the packet that arrives ``now``).

What a packet costs here: the relay sees UDP payloads, so a datagram of ``n`` bytes is the IPv4 packet(s) that
would carry it over a 1500-byte MTU, each with the 4-byte tun header: one packet of ``n + 8 + 20 + 4`` bytes up to
``n = 1472``, above that IPv4 fragments of at most 1504 bytes (the datagram is lost if any fragment is dropped, and
departs with its last fragment). The modelled bulk packets are IP packets of ``bulk_packet_bytes`` (as the tc
sidecar's 1400-byte datagrams on the wire) plus the tun header.

**Queues** (``--uplink-queue=... --uplink-queue-args=...``): ``infinite`` (mm-link's default) or ``droptail`` with
``packets=N`` and/or ``bytes=N``: a packet is accepted if the queue (packets waiting, not the one in transit) with
it stays within every limit given, else dropped on arrival. No queue here is really infinite: one without a byte
limit holds at most :data:`netem_profiles.bounds.INFINITE_QUEUE_BYTES` (64 MiB, 45 s of a 12 Mbit/s trace), and
what it refuses at that cap is dropped and counted (``dropped_cap``, besides ``dropped_limit`` or
``bulk_dropped_limit``), so bulk traffic above a trace's capacity cannot grow memory without limit. ``drophead``,
``codel`` and ``pie`` are refused: they drop packets after they were accepted, which a departure decided at arrival
(this engine's contract) cannot say.

**Delay** (``mm-delay D``, a whole number of milliseconds): ``mm-delay D mm-link UP DOWN`` puts the delay outside
the link, so the uplink goes through the link and then the delay, the downlink through the delay and then the
link. With integer milliseconds everywhere, that is exact without a millisecond clock.

:class:`MahimahiLink` has the engine interface of :class:`netem_profiles.engine.ImpairmentEngine`
(``submit(now, size) -> Verdict``, ``set_bulk``, ``held``, ``stats``). Times are seconds on any axis whose
millisecond boundaries are the trace's (the profile time of :mod:`netem_profiles.link`: the trace's cycle 0 starts
at profile time 0, and it repeats before and after). Calls must come with non-decreasing ``now``.
"""

from __future__ import annotations

import bisect
import itertools
import math
import re
from collections import deque
from dataclasses import dataclass

from netem_profiles import bounds
from netem_profiles.constants import BULK_PACKET_BYTES, DIRECTIONS
from netem_profiles.engine import EngineStats, Verdict, _BulkClock, check_bulk_kbit
from netem_profiles.errors import ProfileError, TraceError

PACKET_SIZE = 1504  # bytes per delivery opportunity: link_queue.hh (1500-byte MTU + 4-byte tun header)
MTU = 1500
TUN_HEADER = 4
IPV4_HEADER = 20
UDP_HEADER = 8
MAX_FRAGMENT_PAYLOAD = MTU - IPV4_HEADER  # 1480, a multiple of 8 as IPv4 fragment offsets need
MAX_TRACE_MS = int(bounds.TRACE_MS.hi)  # refuse absurd values before they become float trouble
QUEUE_KINDS = ("infinite", "droptail")
REFUSED_QUEUES = ("drophead", "codel", "pie")
_DIGITS = re.compile(r"[0-9]+")
_EPS_MS = 1e-6  # float noise when turning seconds into whole milliseconds


@dataclass(frozen=True)
class MahimahiTrace:
    """A parsed trace: delivery opportunities in milliseconds, non-decreasing, the last one > 0."""

    source: str
    schedule: tuple[int, ...]

    @property
    def period_ms(self) -> int:
        """The trace repeats with this period (its last value)."""
        return self.schedule[-1]

    @property
    def mean_rate_bps(self) -> float:
        """Mean capacity in bits/s of IP packets (1500 bytes per opportunity, as ``man mm-link`` counts)."""
        return len(self.schedule) * MTU * 8 * 1000.0 / self.period_ms

    def gaps(self, min_ms: int = 100) -> list[tuple[int, int]]:
        """The windows ``(start, end)`` (ms, in cycle 0) of at least ``min_ms`` with no delivery opportunity: a packet
        arriving there waits until ``end``. A gap across the wrap-around shows as ``(0, first value)``."""
        s = self.schedule
        out = [(0, s[0])] if s[0] >= min_ms else []
        out += [(a, b) for a, b in itertools.pairwise(s) if b - a >= min_ms]
        return out

    def describe(self) -> str:
        return (
            f"{self.source} ({len(self.schedule)} opportunities per {self.period_ms} ms, "
            f"{self.mean_rate_bps / 1e6:.3g} Mbit/s mean)"
        )


def parse_trace(text: str, source: str = "trace") -> MahimahiTrace:
    """Parse a Mahimahi trace; a bad one raises :class:`TraceError` naming ``source`` and the line."""
    if not isinstance(text, str):
        raise TraceError(f"{source}: expected text, got {type(text).__name__}")
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()  # the newline that ends the last line
    if not lines:
        raise TraceError(f"{source}: empty trace: no delivery opportunities (one integer millisecond per line)")
    schedule: list[int] = []
    prev = 0
    for n, raw in enumerate(lines, start=1):
        line = raw[:-1] if raw.endswith("\r") else raw
        if line.strip() == "":
            raise TraceError(f"{source}: line {n}: empty line (Mahimahi refuses it: 'invalid empty line')")
        token = line.strip()
        if not _DIGITS.fullmatch(token):
            raise TraceError(f"{source}: line {n}: expected a non-negative integer millisecond, got {line[:40]!r}")
        if len(token) > len(str(MAX_TRACE_MS)):
            raise TraceError(f"{source}: line {n}: {token[:20]}... ms is beyond {MAX_TRACE_MS} ms")
        ms = int(token)
        if ms > MAX_TRACE_MS:
            raise TraceError(f"{source}: line {n}: {ms} ms is beyond {MAX_TRACE_MS} ms")
        if ms < prev:
            raise TraceError(f"{source}: line {n}: {ms} is before the previous value {prev} (values must not decrease)")
        schedule.append(ms)
        prev = ms
    if schedule[-1] == 0:
        raise TraceError(
            f"{source}: line {len(schedule)}: the trace must last a nonzero time (its last value is 0; "
            "it repeats with the period of its last value)"
        )
    return MahimahiTrace(source, tuple(schedule))


@dataclass(frozen=True)
class QueueSpec:
    """An mm-link queue: ``infinite``, or ``droptail`` with a packet and/or byte limit (0 = no such limit)."""

    kind: str = "infinite"
    packets: int = 0
    bytes: int = 0

    def args(self) -> str:
        """The ``--*-queue-args`` text (``packets=100, bytes=150000``); empty for ``infinite``."""
        parts = [f"packets={self.packets}"] if self.packets else []
        parts += [f"bytes={self.bytes}"] if self.bytes else []
        return ", ".join(parts)

    def describe(self) -> str:
        return self.kind if self.kind == "infinite" else f"{self.kind} {self.args()}"

    def admits(self, packets: int, nbytes: int) -> bool:
        """``DroppingPacketQueue::good_with``: within every limit given, and within the byte cap
        (:data:`netem_profiles.bounds.INFINITE_QUEUE_BYTES`) when no byte limit is given."""
        return self.refusal(packets, nbytes) is None

    def refusal(self, packets: int, nbytes: int) -> str | None:
        """Why a queue holding ``packets`` packets of ``nbytes`` bytes (the newcomer included) is refused: ``"limit"``
        (a limit given), ``"cap"`` (no byte limit given, beyond the cap), or None (admitted)."""
        if (self.packets and packets > self.packets) or (self.bytes and nbytes > self.bytes):
            return "limit"
        if not self.bytes and nbytes > bounds.INFINITE_QUEUE_BYTES:
            return "cap"
        return None


def parse_queue(kind: object, args: object, where: str) -> QueueSpec:
    """An mm-link queue from its ``--*-queue`` type and ``--*-queue-args`` text; :class:`ProfileError` if bad."""
    if kind is None:
        kind = "infinite"
    if not isinstance(kind, str) or kind not in QUEUE_KINDS:
        if isinstance(kind, str) and kind in REFUSED_QUEUES:
            raise ProfileError(
                f"{where}: queue {kind!r} is not supported: it drops packets after accepting them; "
                f"use one of {', '.join(QUEUE_KINDS)}"
            )
        raise ProfileError(f"{where}: expected a queue type, one of {', '.join(QUEUE_KINDS)}, got {kind!r}")
    if args is None:
        args = ""
    if not isinstance(args, str):
        raise ProfileError(f"{where}: queue args: expected a string like 'packets=100', got {args!r}")
    limits: dict[str, int] = {}
    for part in (p.strip() for p in args.split(",")):
        if not part and not args.strip():
            break
        name, eq, value = part.partition("=")
        name, value = name.strip(), value.strip()
        if name not in ("packets", "bytes") or not eq:
            raise ProfileError(f"{where}: queue args: expected NAME=NUMBER with NAME packets or bytes, got {part!r}")
        if name in limits:
            raise ProfileError(f"{where}: queue args: {name!r} given twice")
        if not _DIGITS.fullmatch(value) or int(value[:20]) == 0:
            raise ProfileError(f"{where}: queue args: {name}: expected a positive integer, got {value[:40]!r}")
        bound = bounds.QUEUE_PACKETS if name == "packets" else bounds.QUEUE_BYTES
        if len(value) > 20 or not bound.contains(int(value)):
            raise ProfileError(f"{where}: queue args: {name}: must be {bound.describe()}, got {value[:40]}")
        limits[name] = int(value)
    if kind == "infinite" and limits:
        raise ProfileError(f"{where}: queue args {args!r} given for an infinite queue (use droptail)")
    if kind == "droptail" and not limits:
        raise ProfileError(f"{where}: a droptail queue needs packets=N and/or bytes=N (as mm-link)")
    return QueueSpec(kind, limits.get("packets", 0), limits.get("bytes", 0))


def datagram_packets(payload: int) -> list[int]:
    """The byte cost (tun header + IPv4 packet) of each packet that carries a UDP datagram of ``payload`` bytes."""
    ip_payload = max(payload, 0) + UDP_HEADER
    if ip_payload <= MAX_FRAGMENT_PAYLOAD:
        return [ip_payload + IPV4_HEADER + TUN_HEADER]
    full, last = divmod(ip_payload, MAX_FRAGMENT_PAYLOAD)
    sizes = [PACKET_SIZE] * full
    if last:
        sizes.append(last + IPV4_HEADER + TUN_HEADER)
    return sizes


def to_ms(t: float) -> int:
    """The whole millisecond that contains ``t`` seconds (Mahimahi's clock is whole milliseconds)."""
    return math.floor(t * 1000.0 + _EPS_MS)


class MahimahiLink:
    """One direction of ``mm-delay D mm-link UP DOWN`` as a sans-IO engine (every method takes ``now``).

    ``delay_first``: the delay comes before the link (the downlink of ``mm-delay D mm-link``); else after it.
    """

    def __init__(
        self,
        trace: MahimahiTrace,
        queue: QueueSpec | None = None,
        delay_ms: int = 0,
        *,
        delay_first: bool = False,
        bulk_packet_bytes: int = BULK_PACKET_BYTES,
    ) -> None:
        if delay_ms < 0:
            raise ValueError(f"delay_ms must be >= 0, got {delay_ms}")
        self.trace = trace
        self.queue = queue or QueueSpec()
        self.delay_ms = int(delay_ms)
        self.delay_first = delay_first
        self.bulk_packet_bytes = bulk_packet_bytes
        self.stats = EngineStats()
        self._sched = trace.schedule
        self._n = len(trace.schedule)
        self._period = trace.period_ms
        self._cursor: int | None = None  # opportunity index that sent the last byte of the latest accepted packet
        self._left = 0  # bytes that opportunity still had after it
        self._queued: deque[tuple[int, int]] = deque()  # (ms of the first byte, bytes) of packets still queued
        self._queued_bytes = 0
        self._in_link: deque[int] = deque()  # ms of the last byte of every accepted packet not yet delivered
        self._last_ms: int | None = None
        self._bulk = _BulkClock()

    # ------------------------------------------------------------------ the schedule
    def opportunity_ms(self, k: int) -> int:
        """The millisecond of opportunity ``k`` (any integer; 0 is the first of the trace's cycle 0)."""
        cycle, i = divmod(k, self._n)
        return cycle * self._period + self._sched[i]

    def first_after(self, ms: int) -> int:
        """The index of the first opportunity strictly after millisecond ``ms``."""
        cycle = ms // self._period
        i = bisect.bisect_right(self._sched, ms - cycle * self._period)
        return cycle * self._n + i

    # ------------------------------------------------------------------ the link
    def _arrive(self, ms: int, nbytes: int) -> int | None:
        """One packet of ``nbytes`` enters the link queue in millisecond ``ms``; its delivery ms, or None (dropped)."""
        if self._last_ms is not None and ms < self._last_ms:
            raise ValueError(f"MahimahiLink: time went back from {self._last_ms} ms to {ms} ms")
        self._last_ms = ms
        queued = self._queued
        while queued and queued[0][0] <= ms:  # their first byte has been sent: in transit or delivered
            self._queued_bytes -= queued.popleft()[1]
        in_link = self._in_link
        while in_link and in_link[0] <= ms:
            in_link.popleft()
        refusal = self.queue.refusal(len(queued) + 1, self._queued_bytes + nbytes)
        if refusal is not None:
            if refusal == "cap":
                self.stats.dropped_cap += 1
            return None
        cur = self._cursor
        if cur is not None and self.opportunity_ms(cur) > ms:  # the link is still busy with earlier packets
            if self._left > 0:
                k, avail = cur, self._left
            else:
                k, avail = cur + 1, PACKET_SIZE
        else:
            k, avail = self.first_after(ms), PACKET_SIZE
        first_ms = self.opportunity_ms(k)
        rest = nbytes - avail
        if rest <= 0:
            end, left = k, -rest
        else:
            more = -(-rest // PACKET_SIZE)
            end, left = k + more, more * PACKET_SIZE - rest
        self._cursor, self._left = end, left
        done_ms = self.opportunity_ms(end)
        queued.append((first_ms, nbytes))
        self._queued_bytes += nbytes
        in_link.append(done_ms)
        if len(in_link) > self.stats.max_held:
            self.stats.max_held = len(in_link)
        return done_ms

    def _advance_bulk(self, now: float) -> None:
        """Every bulk packet that arrives up to ``now`` enters the link queue; while the queue refuses them, the
        arrivals until its head leaves (or, with nothing queued, all of them) are dropped and counted at once."""
        bulk = self._bulk
        size = self.bulk_packet_bytes + TUN_HEADER
        while (t := bulk.next_time()) <= now:
            cap_before = self.stats.dropped_cap
            if self._arrive(to_ms(t), size) is not None:
                self.stats.bulk_sent += 1
                bulk.k += 1
                continue
            # refused: nothing changes until the head of the queue leaves, in the millisecond of its first byte
            # (with nothing queued, never: the packet alone is beyond the byte limit)
            if self._queued:
                head_ms = self._queued[0][0]
                n = bulk.arrivals_before(head_ms / 1000.0 - _EPS_MS / 1000.0, now)
                while to_ms(bulk.time(bulk.k + n)) < head_ms and bulk.time(bulk.k + n) <= now:
                    n += 1  # float noise at the millisecond boundary, either way
                while n > 1 and to_ms(bulk.time(bulk.k + n - 1)) >= head_ms:
                    n -= 1
            else:
                n = bulk.arrivals_before(math.inf, now)
            self.stats.bulk_dropped_limit += n
            if self.stats.dropped_cap > cap_before:
                self.stats.dropped_cap += n - 1
            bulk.k += n

    def set_bulk(self, kbit: float, now: float) -> None:
        """Start/stop/change the virtual bulk source (kbit/s) into the link queue from ``now`` on (a ``ValueError``
        beyond :data:`netem_profiles.bounds.BULK_KBIT`)."""
        kbit = check_bulk_kbit(kbit)
        if kbit == self._bulk.kbit:
            return
        if kbit and self.delay_first:
            raise ValueError("the bulk source enters the link directly: a link with the delay first has none")
        self._advance_bulk(now)
        self._bulk.start(kbit, now, self.bulk_packet_bytes)

    def held(self, now: float) -> int:
        """Packets (real and bulk) accepted by the link and not yet delivered at ``now``."""
        self._advance_bulk(now)
        ms = to_ms(now)
        while self._in_link and self._in_link[0] <= ms:
            self._in_link.popleft()
        return len(self._in_link)

    def submit(self, now: float, size: int) -> Verdict:
        """A UDP datagram of ``size`` payload bytes arrives at ``now``; its departure time or the drop reason."""
        st = self.stats
        st.submitted += 1
        delay_s = self.delay_ms / 1000.0
        at_link = to_ms(now) + (self.delay_ms if self.delay_first else 0)
        self._advance_bulk(at_link / 1000.0 if self.delay_first else now)
        done: int | None = None
        lost = False
        for nbytes in datagram_packets(size):
            d = self._arrive(at_link, nbytes)
            if d is None:
                lost = True
            else:
                done = d
        if lost or done is None:
            st.dropped_limit += 1
            return Verdict([], "limit")
        st.forwarded += 1
        return Verdict([done / 1000.0 + (0.0 if self.delay_first else delay_s)])


@dataclass(frozen=True)
class MahimahiConfig:
    """A profile's ``[mahimahi]`` table: a trace per direction (or None: that direction is netem), delay, queues."""

    uplink: MahimahiTrace | None = None
    downlink: MahimahiTrace | None = None
    delay_ms: int = 0
    uplink_queue: QueueSpec = QueueSpec()
    downlink_queue: QueueSpec = QueueSpec()

    def trace(self, direction: str) -> MahimahiTrace | None:
        return self.uplink if direction == "uplink" else self.downlink

    def queue(self, direction: str) -> QueueSpec:
        return self.uplink_queue if direction == "uplink" else self.downlink_queue

    def directions(self) -> tuple[str, ...]:
        """The directions driven by a trace."""
        return tuple(d for d in DIRECTIONS if self.trace(d) is not None)

    def describe(self, direction: str) -> str:
        """One line for ``netem show``."""
        tr = self.trace(direction)
        if tr is None:
            return ""
        return f"mahimahi trace {tr.describe()}, mm-delay {self.delay_ms} ms, queue {self.queue(direction).describe()}"

    def engine(self, direction: str, *, bulk_packet_bytes: int = BULK_PACKET_BYTES) -> MahimahiLink:
        """The engine of one trace-driven direction (the downlink has the delay before the link)."""
        tr = self.trace(direction)
        if tr is None:
            raise ValueError(f"{direction} has no Mahimahi trace")
        return MahimahiLink(
            tr,
            self.queue(direction),
            self.delay_ms,
            delay_first=direction == "downlink",
            bulk_packet_bytes=bulk_packet_bytes,
        )
