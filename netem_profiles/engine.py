"""The sans-IO impairment engine: netem's enqueue decisions as a plain class.

Feed it packets with their arrival time ``now`` (seconds, any monotonic origin); it returns the departure
times (empty = dropped, two = duplicated) and never touches a socket or a clock. The same object drives the
real-time UDP relay and the virtual-time statistical tests.

Semantics follow ``net/sched/sch_netem.c`` (``netem_enqueue``) and ``man tc-netem``:

* Correlated random numbers, ``get_crandom``: ``value = (1 - rho) * random + rho * last`` (per stream:
  delay, loss, duplicate, reorder, corrupt), uniform on [0, 1).
* Delay, ``tabledist``: no distribution = uniform on [delay - jitter, delay + jitter); with a
  distribution, ``delay + jitter * table(u)`` where the table is netem's inverse CDF indexed by the
  correlated uniform ``u``. We use the closed forms of iproute2's table generators: ``normal`` = the standard
  normal quantile; ``pareto`` (``pareto.c``, a = 3) = ``((1-u)^(-1/3) - 1.5) * 4/3`` clipped at
  32767/8192; ``paretonormal`` (``paretonormal.c``) = ``(normal(u) + 3 * pareto(u)) / 4`` at the same
  quantile. A negative result departs immediately (netem sends a packet whose time is past).
* Order of decisions per packet: duplicate (count 2), loss (random / 4-state ``state`` / Gilbert-Elliott
  ``gemodel``), corrupt (for UDP a corrupt packet fails its checksum, so we drop it and count it), ``limit``
  (drop when the packets still held, i.e. not yet departed, number ``limit`` or more), then delay or reorder.
  The duplicate copy goes through the same path with duplication off, as netem re-enqueues its clone.
* Reorder with gap: a packet is sent at once (overtaking the delayed ones) when ``counter >= gap - 1`` and
  the reorder draw succeeds; the counter then restarts.
* Rate: each packet departs at ``max(arrival + delay, last departure) + (size + overhead) / rate``, with
  ATM-like cells when ``cellsize`` is set; "last departure" is the latest packet still held.

Bulk traffic (the UAV's own uplink load in the paper's congestion experiment) is *modelled*, not sent: a
virtual constant-bit-rate source of ``bulk_packet_bytes`` packets at ``uplink_bulk_kbit`` enters the same
queue (``limit`` and ``rate``), with the base delay and no random draws, so it does not perturb the random
streams of the real packets. Control packets therefore queue behind it exactly as in a congested cell,
without loading the host (or the loopback) with megabits of junk. The tc sidecar really sends it instead.

The engine's work is proportional to the packets it carries, never to the time elapsed divided by the bulk
interval: bulk packet ``k`` of a rate arrives at ``origin + k * interval`` (no accumulated float error, and time
always moves), and while the queue is full every bulk arrival until its head departs is dropped and counted at once
(``bulk_dropped_limit``), in closed form. The bulk rate is bounded (:data:`netem_profiles.bounds.BULK_KBIT`, checked
when a profile is parsed and again by :meth:`ImpairmentEngine.set_bulk`), so the packets carried are too.
"""

from __future__ import annotations

import heapq
import math
import random
from dataclasses import dataclass
from statistics import NormalDist

from netem_profiles import bounds
from netem_profiles.constants import BULK_PACKET_BYTES
from netem_profiles.spec import NetemSpec

NETEM_DIST_SCALE = 8192  # iproute2 tables store value * 8192 in an s16
_TABLE_MAX = 32767 / NETEM_DIST_SCALE
_STD_NORMAL = NormalDist()

# 4-state model states, as sch_netem.c names them
TX_IN_GAP, TX_IN_BURST, LOST_IN_GAP, LOST_IN_BURST = 1, 2, 3, 4
GOOD, BAD = 1, 2


def pareto_table(u: float) -> float:
    """iproute2 ``pareto.c`` table value (in units of sigma) at quantile ``u``."""
    x = (1.0 - u) ** (-1.0 / 3.0) if u < 1.0 else math.inf
    return min((x - 1.5) * 4.0 / 3.0, _TABLE_MAX)


def normal_table(u: float) -> float:
    u = min(max(u, 1e-12), 1.0 - 1e-12)
    return max(-_TABLE_MAX, min(_STD_NORMAL.inv_cdf(u), _TABLE_MAX))


def paretonormal_table(u: float) -> float:
    v = (normal_table(u) + 3.0 * pareto_table(u)) / 4.0
    return max(-4.0, min(v, _TABLE_MAX))  # s16 clipping: SHRT_MIN / 8192 = -4


TABLES = {"normal": normal_table, "pareto": pareto_table, "paretonormal": paretonormal_table}


class _CRandom:
    """netem's ``struct crndstate`` and ``get_crandom``."""

    __slots__ = ("last", "rho")

    def __init__(self, rho: float, rng: random.Random) -> None:
        self.rho = rho
        self.last = rng.random()

    def draw(self, rng: random.Random) -> float:
        value = rng.random()
        if self.rho == 0:
            return value
        answer = (1.0 - self.rho) * value + self.rho * self.last
        self.last = answer
        return answer


@dataclass
class Verdict:
    """What happened to one submitted packet."""

    departures: list[float]  # absolute times; [] = dropped
    reason: str | None = None  # "loss", "corrupt", "limit" when dropped
    reordered: bool = False


@dataclass
class EngineStats:
    submitted: int = 0
    forwarded: int = 0  # copies that will depart
    dropped_loss: int = 0
    dropped_corrupt: int = 0
    dropped_limit: int = 0
    duplicated: int = 0
    reordered: int = 0
    bulk_sent: int = 0
    bulk_dropped_limit: int = 0
    dropped_cap: int = 0  # Mahimahi: packets an `infinite` queue refused at its byte cap (bounds.QUEUE_BYTES)
    max_held: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


def check_bulk_kbit(kbit: float) -> float:
    """``kbit`` as a float within :data:`netem_profiles.bounds.BULK_KBIT` (None or 0: off), else a ``ValueError``."""
    value = float(kbit or 0.0)
    problem = bounds.BULK_KBIT.problem(value)
    if problem is not None:
        raise ValueError(f"uplink_bulk_kbit: {problem}")
    return value


class _BulkClock:
    """The arrival times of a constant-bit-rate source: packet ``k`` at ``origin + k * interval``."""

    __slots__ = ("interval", "k", "kbit", "origin")

    def __init__(self) -> None:
        self.kbit = 0.0
        self.origin = math.inf
        self.interval = math.inf
        self.k = 0

    def start(self, kbit: float, now: float, packet_bytes: int) -> None:
        self.kbit = kbit
        self.origin = now if kbit > 0 else math.inf
        self.interval = packet_bytes * 8.0 / (kbit * 1000.0) if kbit > 0 else math.inf
        self.k = 0

    def time(self, k: int) -> float:
        return self.origin + k * self.interval if k else self.origin

    def next_time(self) -> float:
        return self.time(self.k)

    def first_at_or_after(self, t: float) -> int:
        """The smallest packet index >= ``k`` that arrives at or after ``t``."""
        if t == math.inf:
            return 2**62
        guess = max(self.k, math.ceil((t - self.origin) / self.interval))
        while guess > self.k and self.time(guess - 1) >= t:
            guess -= 1
        while self.time(guess) < t:
            guess += 1
        return guess

    def first_after(self, t: float) -> int:
        """The smallest packet index >= ``k`` that arrives after ``t``."""
        guess = max(self.k, math.floor((t - self.origin) / self.interval) + 1)
        while guess > self.k and self.time(guess - 1) > t:
            guess -= 1
        while self.time(guess) <= t:
            guess += 1
        return guess

    def arrivals_before(self, until: float, now: float) -> int:
        """How many packets from ``k`` on arrive before ``until`` and at or before ``now`` (at least 1: packet
        ``k`` itself, which the caller found due and refused)."""
        return max(1, min(self.first_at_or_after(until), self.first_after(now)) - self.k)


@dataclass
class _Crs:
    delay: _CRandom
    loss: _CRandom
    dup: _CRandom
    reorder: _CRandom
    corrupt: _CRandom


class ImpairmentEngine:
    """One direction of one link (netem qdisc instance). Sans-IO: every method takes ``now``."""

    def __init__(
        self,
        spec: NetemSpec,
        seed: int | str | None = None,
        *,
        bulk_kbit: float = 0.0,
        bulk_packet_bytes: int = BULK_PACKET_BYTES,
    ) -> None:
        self.rng = random.Random(seed)
        self.stats = EngineStats()
        self.bulk_packet_bytes = bulk_packet_bytes
        self._held: list[float] = []  # heap of departure times of packets still held (real + bulk)
        self._last_tfifo = -math.inf  # latest time_to_send among delayed (tfifo) packets
        self._counter = 0  # reorder gap counter
        self._clg_state = TX_IN_GAP
        self._bulk = _BulkClock()
        self.spec = spec
        self._crs = self._make_crs(spec)
        if bulk_kbit:
            self.set_bulk(bulk_kbit, 0.0)

    # ------------------------------------------------------------------ configuration
    def _make_crs(self, s: NetemSpec) -> _Crs:
        return _Crs(
            _CRandom(s.delay_corr, self.rng),
            _CRandom(s.loss_corr, self.rng),
            _CRandom(s.duplicate_corr, self.rng),
            _CRandom(s.reorder_corr, self.rng),
            _CRandom(s.corrupt_corr, self.rng),
        )

    def set_spec(self, spec: NetemSpec, now: float) -> None:
        """Change parameters at ``now`` (``tc qdisc change``): held packets keep their departure times."""
        if spec == self.spec:
            return
        self._advance_bulk(now)
        old = self.spec
        self.spec = spec
        if (old.delay_corr, old.loss_corr, old.duplicate_corr, old.reorder_corr, old.corrupt_corr) != (
            spec.delay_corr,
            spec.loss_corr,
            spec.duplicate_corr,
            spec.reorder_corr,
            spec.corrupt_corr,
        ):
            self._crs = self._make_crs(spec)
        if (old.loss_model, old.loss_params) != (spec.loss_model, spec.loss_params):
            self._clg_state = TX_IN_GAP

    def set_bulk(self, kbit: float, now: float) -> None:
        """Start/stop/change the virtual bulk source (kbit/s) from ``now`` on (a ``ValueError`` beyond
        :data:`netem_profiles.bounds.BULK_KBIT`)."""
        kbit = check_bulk_kbit(kbit)
        if kbit == self._bulk.kbit:
            return
        self._advance_bulk(now)
        self._bulk.start(kbit, now, self.bulk_packet_bytes)

    def held(self, now: float) -> int:
        """Packets (real and bulk) still held at ``now``."""
        self._advance_bulk(now)
        self._release(now)
        return len(self._held)

    # ------------------------------------------------------------------ internals
    def _release(self, now: float) -> None:
        held = self._held
        while held and held[0] <= now:
            heapq.heappop(held)

    def _advance_bulk(self, now: float) -> None:
        """Every bulk packet that arrives up to ``now``: each one the queue takes is scheduled; while it is full,
        the arrivals until its head departs are dropped and counted at once."""
        bulk = self._bulk
        while (t := bulk.next_time()) <= now:
            self._release(t)
            if len(self._held) >= self.spec.limit:
                n = bulk.arrivals_before(self._held[0], now)  # the queue is full until its head leaves
                self.stats.bulk_dropped_limit += n
                bulk.k += n
            else:
                dep = self._schedule(t, self.spec.delay_s, self.bulk_packet_bytes)
                heapq.heappush(self._held, dep)
                self.stats.bulk_sent += 1
                bulk.k += 1

    def _packet_time(self, size: int) -> float:
        s = self.spec
        if not s.rate_bps:
            return 0.0
        length = size + s.packet_overhead
        if s.cell_size:
            cells = -(-length // s.cell_size)
            length = cells * (s.cell_size + s.cell_overhead)
        return max(length, 0) * 8.0 / s.rate_bps

    def _schedule(self, now: float, delay: float, size: int) -> float:
        """time_to_send for a tfifo packet (netem_enqueue's rate block)."""
        if self.spec.rate_bps:
            if self._last_tfifo > now:  # a packet is still queued: it is the reference point
                delay = max(0.0, delay - (self._last_tfifo - now))
                now = self._last_tfifo
            delay += self._packet_time(size)
        t = now + max(delay, 0.0)
        if t > self._last_tfifo:
            self._last_tfifo = t
        return t

    def _delay(self) -> float:
        s = self.spec
        if s.jitter_s == 0:
            return s.delay_s
        u = self._crs.delay.draw(self.rng)
        if s.distribution is None:
            return s.delay_s - s.jitter_s + 2.0 * s.jitter_s * u
        return s.delay_s + s.jitter_s * TABLES[s.distribution](u)

    def _loss_event(self) -> bool:
        s = self.spec
        rng = self.rng
        if s.loss_model == "random":
            return s.loss > 0 and self._crs.loss.draw(rng) < s.loss
        if s.loss_model == "state":  # sch_netem.c loss_4state, a1=p13 a2=p31 a3=p32 a4=p14 a5=p23
            p13, p31, p32, p23, p14 = s.loss_params
            rnd = rng.random()
            st = self._clg_state
            if st == TX_IN_GAP:
                if rnd < p14:
                    self._clg_state = LOST_IN_GAP
                    return True
                if rnd < p13 + p14:
                    self._clg_state = LOST_IN_BURST
                    return True
                return False
            if st == TX_IN_BURST:
                if rnd < p23:
                    self._clg_state = LOST_IN_BURST
                    return True
                return False
            if st == LOST_IN_BURST:
                if rnd < p32:
                    self._clg_state = TX_IN_BURST
                    return False
                if rnd < p31 + p32:
                    self._clg_state = TX_IN_GAP
                    return False
                return True
            self._clg_state = TX_IN_GAP  # LOST_IN_GAP
            return False
        # gemodel, sch_netem.c loss_gilb_ell: a1=p a2=r a3=h a4=1-k; loss in BAD with probability 1-h
        p, r, one_minus_h, one_minus_k = s.loss_params
        if self._clg_state != BAD:
            if rng.random() < p:
                self._clg_state = BAD
            return rng.random() < one_minus_k
        if rng.random() < r:
            self._clg_state = GOOD
        return rng.random() < one_minus_h

    # ------------------------------------------------------------------ the enqueue path
    def submit(self, now: float, size: int, *, _copy: bool = False) -> Verdict:
        """One packet of ``size`` bytes arrives at ``now``; returns its departure time(s) or the drop reason."""
        s = self.spec
        st = self.stats
        if not _copy:
            self._advance_bulk(now)
            st.submitted += 1
        self._release(now)
        rng = self.rng
        count = 1
        if not _copy and s.duplicate > 0 and self._crs.dup.draw(rng) < s.duplicate:
            count += 1
        if self._loss_event():
            count -= 1
        if count == 0:
            st.dropped_loss += 1
            return Verdict([], "loss")
        extra: list[float] = []
        if count > 1:  # netem re-enqueues the clone at the root, duplication off
            v = self.submit(now, size, _copy=True)
            if v.departures:
                st.duplicated += 1
                extra = v.departures
        if s.corrupt > 0 and self._crs.corrupt.draw(rng) < s.corrupt:
            st.dropped_corrupt += 1
            return Verdict(extra, None if extra else "corrupt")
        if len(self._held) >= s.limit:
            st.dropped_limit += 1
            return Verdict(extra, None if extra else "limit")
        reordered = False
        if s.gap == 0 or self._counter < s.gap - 1 or s.reorder <= self._crs.reorder.draw(rng):
            dep = self._schedule(now, self._delay(), size)
            self._counter += 1
        else:  # put at the head of the queue: leaves now, ahead of the delayed packets
            dep = now
            self._counter = 0
            reordered = True
            st.reordered += 1
        heapq.heappush(self._held, dep)
        if len(self._held) > st.max_held:
            st.max_held = len(self._held)
        st.forwarded += 1
        return Verdict([dep] + extra, None, reordered)
