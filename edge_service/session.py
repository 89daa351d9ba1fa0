"""Per-UAV sessions of the edge (sans-IO): hello / state / tick / expiry decisions, no sockets, no clocks.

One session per ``uav_id``; it holds that UAV's mission, estimator (Eq. 3-6), controller (Eq. 2, its own warm
start), the newest state and the reply address. :class:`edge_service.core.EdgeCore` feeds it messages with
the time of arrival and turns its tick decisions into solve jobs.

Hello handling: a hello whose epoch is newer than the session's replaces the session (the UAV restarted); one
with the same epoch is a repeat (the UAV resends hello every second until welcomed) and is answered with
another welcome; an older epoch is ignored.

Admission (:class:`Admission`), before any of that, so that one key holder cannot starve the fleet, in this order:

1. an optional allow-list of uav_ids;
2. a token bucket of hellos per **source address** (:func:`source_of`: an IPv4 address, an IPv6 /64; never the
   port, which any sender picks at will): a UAV says hello once a second at most, a flood from one address gets
   its burst and no more, whatever ports it uses;
3. a **budget of hellos per second** for the whole process, on top (a flood from many addresses), which a hello
   skips if its uav_id sent states just before it (:meth:`Admission.saw_state`: a UAV sends states from its first
   step, before and with its hello; a flood of hellos does not);
4. a cap on sessions per source address, and the cap on sessions: at either, a new session may only take the
   place of the oldest session (of that address, or of any) that never sent a state (a hello nobody followed
   up: a flood's): one at least ``preempt_after_s`` old, or any such session if the newcomer itself sends states
   and the other's uav_id never did. A UAV that is flying (one that sent a state) is never evicted.

The cold starts of the sessions admitted (:class:`edge_service.core.EdgeCore`) go to those whose UAV flies
first, with one of the two handed out at once kept for them, so a real UAV never queues behind a flood's.

A per-address cap and a carrier NAT: behind a carrier-grade NAT (or a relay, or a compose network's gateway) many
real UAVs share one address, so the per-address limits are theirs together. The defaults keep them for a small
NATed fleet and still stop one address from taking every place: a burst of 5 hellos then 2 a second per
address, and at most half of a process's sessions per address (``max_sessions_per_address`` 0). A fleet behind
one NAT address raises both (``edge serve --hello-burst``, ``--max-sessions-per-address``, up to
``--max-sessions``); an edge on the operator's network, where each UAV has its own address, can lower the cap to
1 or 2. With a fleet secret a key speaks for one uav_id only, so one stolen key holds one session whatever the
caps.
"""

from __future__ import annotations

import ipaddress
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from enum import StrEnum

from edge_service.control import Controller, Solution, horizon_refs
from edge_service.estimator import Estimate, Estimator
from uavedge.arrays import Addr, Vec
from uavedge.missions import Mission, from_spec
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE, MPC_DT_S, VehicleParams
from uavedge.wire import Message, pack_disturbance, pack_plan

MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 100.0


class Hello(StrEnum):
    """What a hello does to the session table."""

    OPEN = "open"  # no session for this uav_id: open one
    REPLACE = "replace"  # a newer epoch: the UAV restarted, replace its session
    REPEAT = "repeat"  # the same epoch: answer with another welcome
    IGNORE = "ignore"  # an older epoch: a late or replayed hello of a gone incarnation


OPEN, REPLACE, REPEAT, IGNORE = Hello.OPEN, Hello.REPLACE, Hello.REPEAT, Hello.IGNORE


class SkipReason(StrEnum):
    """Why a session's tick produced no solve."""

    NOT_READY = "not_ready"  # the cold start has not finished
    BUSY = "busy"  # the previous solve still runs: skip the tick, never queue
    NO_STATE = "no_state"  # no state received in this session yet
    STATE_TOO_OLD = "state_too_old"  # the newest state is older than the edge's bound


@dataclass(frozen=True)
class TickSkipped:
    uav_id: str
    reason: SkipReason


@dataclass(frozen=True)
class SolveJob:
    """One tick's solve: what :meth:`run` computes in a worker (the horizon references, then the solve)."""

    session: Session
    x0: Vec
    u_prev: Vec
    t_mission: float  # mission time of the estimated state
    state_seq: int
    t_capture: float
    estimate: Estimate
    t_start: float  # edge clock when the tick fired

    def run(self) -> Solution:
        """Pure computation, safe in a worker thread: Eq. 2 references at the estimate's mission time (with the
        estimate's disturbance), then the session's controller. Time it from the caller."""
        s = self.session
        assert s.controller is not None
        c = s.controller
        refs = horizon_refs(s.mission, self.t_mission, c.horizon, MPC_DT_S, c.params, self.estimate.d)
        return c.solve(self.x0, self.u_prev, refs)


@dataclass(eq=False)
class Session:
    uav_id: str
    epoch: int
    mission: Mission
    addr: Addr
    rate_hz: float
    estimator: Estimator
    controller: Controller | None = None
    source: str = ""  # the source address its hello came from (source_of), for the per-address cap
    created: float = 0.0
    last_seen: float = 0.0
    ready: bool = False  # cold start done, welcome sent
    busy: bool = False  # a solve is running
    state: Message | None = None  # newest state received
    state_rx: float = 0.0  # its arrival time (edge clock)
    state_addr: Addr = None
    cmd_seq: int = 0
    closed: bool = False
    next_tick: float = 0.0
    counters: dict[str, int] = field(
        default_factory=lambda: {"ticks": 0, "disturbance_resets": 0, **{r.value: 0 for r in SkipReason}}
    )

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def reply_addr(self) -> Addr:
        """Where commands go: the source of the newest state (the UAV may have moved), else of its hello."""
        return self.state_addr if self.state_addr is not None else self.addr

    # ------------------------------------------------------------------------------------------
    def on_state(self, msg: Message, addr: Addr, now: float) -> bool:
        """Keep ``msg`` if it is newer (higher seq) than the state held (and feed it to the disturbance
        observer); returns whether it was kept."""
        self.last_seen = now
        if msg.epoch != self.epoch:
            return False
        if self.state is not None and msg.seq <= self.state.seq:
            return False  # reordered or duplicated: an older state than the one held
        self.state, self.state_rx, self.state_addr = msg, now, addr
        b = msg.body
        if self.estimator.observe(b["x"], b["t_capture"], b.get("offset"), now, b.get("u")):
            self.counters["disturbance_resets"] += 1
        return True

    def tick(self, now: float, max_state_age_s: float = 1.0) -> SolveJob | TickSkipped:
        """A tick: the solve to run now, or why there is none (busy: skip, do not queue; no recent state)."""
        self.counters["ticks"] += 1
        reason: SkipReason | None = None
        if not self.ready:
            reason = SkipReason.NOT_READY
        elif self.busy:
            reason = SkipReason.BUSY
        elif self.state is None:
            reason = SkipReason.NO_STATE
        elif now - self.state_rx > max_state_age_s:
            reason = SkipReason.STATE_TOO_OLD
        if reason is not None or self.state is None:
            reason = reason or SkipReason.NO_STATE
            self.counters[reason.value] += 1
            return TickSkipped(self.uav_id, reason)
        b = self.state.body
        est = self.estimator.estimate(b["x"], b["t_capture"], b["t_mission"], b.get("offset"), now)
        self.busy = True
        return SolveJob(self, est.x, self.estimator.last_input, est.t_mission, self.state.seq, b["t_capture"], est, now)

    def command_body(
        self, job: SolveJob, solution: Solution, status: str, solve_ms: float, now: float, send_plan: bool = True
    ) -> dict[str, object]:
        """The command answering ``job``; records it for the estimator (failed solves are never applied by the
        UAV, so only the others count as "the last command sent")."""
        self.busy = False
        self.cmd_seq += 1
        if solution.ok:
            self.estimator.record_command(now, solution.u)
        body: dict[str, object] = {
            "u": [float(v) for v in solution.u],
            "cmd_seq": self.cmd_seq,
            "t_gen": now,
            "state_seq": job.state_seq,
            "t_capture": job.t_capture,
            "echo": self.epoch,
            "solve_ms": float(solve_ms),
            "status": status,
            "t_mission": job.t_mission,
        }
        if send_plan:
            body["plan"] = pack_plan(solution.plan)
        if job.estimate.d is not None:
            body["d"] = pack_disturbance(job.estimate.d)
        return body

    def solve_aborted(self) -> None:
        self.busy = False

    def welcome_body(self, solver: str) -> dict[str, object]:
        """The welcome: the session's epoch echoed, its rate, the solver and the horizon its plans cover (s)."""
        body: dict[str, object] = {"echo": self.epoch, "rate_hz": self.rate_hz, "solver": solver}
        if self.controller is not None:
            body["horizon_s"] = self.controller.horizon * MPC_DT_S
        return body

    def expired(self, now: float, idle_timeout_s: float) -> bool:
        return now - self.last_seen > idle_timeout_s


class SessionTable:
    """The sessions by uav_id, and the hello decision (sans-IO)."""

    def __init__(
        self,
        rate_hz: float = 1.0 / MPC_DT_S,
        params: VehicleParams = CRAZYFLIE,
        estimator_method: str = "model",
        lookahead_s: float = 0.0,
        offset_free: bool = True,
    ) -> None:
        self.rate_hz = rate_hz
        self.params = params
        self.estimator_method = estimator_method
        self.lookahead_s = lookahead_s
        self.offset_free = offset_free
        self.sessions: dict[str, Session] = {}
        self.per_source: Counter[str] = Counter()  # sessions by the source address of their hello

    def __len__(self) -> int:
        return len(self.sessions)

    def get(self, uav_id: str) -> Session | None:
        return self.sessions.get(uav_id)

    def classify_hello(self, msg: Message) -> Hello:
        s = self.sessions.get(msg.uav_id)
        if s is None:
            return Hello.OPEN
        if msg.epoch > s.epoch:
            return Hello.REPLACE
        if msg.epoch == s.epoch:
            return Hello.REPEAT
        return Hello.IGNORE

    def open(self, msg: Message, addr: Addr, now: float) -> Session:
        """A new session for a hello (replacing any older one); raises ValueError on a bad mission spec."""
        mission = from_spec(msg.body["mission"])  # validates the untrusted spec (finite, in range)
        rate = msg.body.get("rate_hz") or self.rate_hz
        rate = min(max(float(rate), MIN_RATE_HZ), MAX_RATE_HZ)
        old = self.sessions.get(msg.uav_id)
        if old is not None:
            old.closed = True
            self._uncount(old)
        s = Session(
            msg.uav_id,
            msg.epoch,
            mission,
            addr,
            rate,
            Estimator(self.params, self.estimator_method, self.lookahead_s, offset_free=self.offset_free),
            created=now,
            last_seen=now,
            source=source_of(addr),
        )
        self.sessions[msg.uav_id] = s
        self.per_source[s.source] += 1
        return s

    def close(self, uav_id: str) -> Session | None:
        s = self.sessions.pop(uav_id, None)
        if s is not None:
            s.closed = True
            self._uncount(s)
        return s

    def _uncount(self, s: Session) -> None:
        self.per_source[s.source] -= 1
        if self.per_source[s.source] <= 0:
            del self.per_source[s.source]

    def expired(self, now: float, idle_timeout_s: float) -> list[str]:
        return [k for k, s in self.sessions.items() if s.expired(now, idle_timeout_s)]


class Admit(StrEnum):
    """Whether a hello may go on to the session table, and why not."""

    OK = "ok"
    NOT_ALLOWED = "hello_not_allowed"  # its uav_id is not on the allow-list
    RATE_LIMITED = "hello_rate_limited"  # its source address said hello too often
    BUDGET = "hello_over_budget"  # the process's hellos per second were spent (a flood from many addresses)
    ADDRESS_CAP = "hello_rejected_address_cap"  # its source address holds its share of sessions, all flying
    CAP = "hello_rejected_cap"  # the table is full of sessions that all sent states


def source_of(addr: Addr) -> str:
    """The source a hello limit counts: the IPv4 address (also mapped into IPv6), or the IPv6 address's /64 (one
    subscriber's prefix, within which a host picks addresses at will). Never the port."""
    host = addr[0] if isinstance(addr, tuple) else addr
    try:
        ip = ipaddress.ip_address(str(host).split("%", 1)[0])
    except ValueError:
        return str(host)
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((int(ip) >> 64 << 64, 64)))
    return str(ip)


class HelloRateLimit:
    """A token bucket of hellos per source address (:func:`source_of`; sans-IO): ``burst`` at once, then
    ``rate_hz`` per second. At most ``max_sources`` buckets (least recently used dropped: such a source starts
    again with a full bucket)."""

    def __init__(self, rate_hz: float, burst: int, max_sources: int = 4096) -> None:
        self.rate_hz, self.burst, self.max_sources = float(rate_hz), max(1, int(burst)), max(1, max_sources)
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # source -> (tokens, at)

    def __len__(self) -> int:
        return len(self._buckets)

    def allow(self, source: str, now: float) -> bool:
        tokens, at = self._buckets.pop(source, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + max(0.0, now - at) * self.rate_hz)
        ok = tokens >= 1.0
        self._buckets[source] = (tokens - 1.0 if ok else tokens, now)
        if len(self._buckets) > self.max_sources:
            self._buckets.popitem(last=False)
        return ok


class TokenBucket:
    """One token bucket (sans-IO): ``rate_hz`` tokens a second, at most ``burst`` held (full at the start)."""

    def __init__(self, rate_hz: float, burst: float) -> None:
        self.rate_hz, self.burst = float(rate_hz), max(1.0, float(burst))
        self.tokens = self.burst
        self._at: float | None = None

    def take(self, now: float) -> bool:
        """Take a token at ``now``, if there is one."""
        if self._at is not None:
            self.tokens = min(self.burst, self.tokens + max(0.0, now - self._at) * self.rate_hz)
        self._at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass(frozen=True)
class AdmissionConfig:
    max_sessions: int = 32
    hello_rate_hz: float = 2.0
    hello_burst: int = 5
    allow: frozenset[str] | None = None  # None: every uav_id
    preempt_after_s: float = 1.0  # a session this old without a state may give its place to a new one (a UAV
    # sends states at the sensor rate from its first step, so a real one has sent 50 by then)
    hello_budget_hz: float = 20.0  # hellos per second for the process (burst: as many), after the per-address ones
    max_sessions_per_address: int = 0  # 0: half of max_sessions (at least 1)
    flying_memory_s: float = 2.0  # a uav_id that sent a state this recently is flying (for its hello)
    max_flying: int = 4096  # uav_ids remembered as flying without a session (least recently heard dropped)

    @property
    def per_address_cap(self) -> int:
        return self.max_sessions_per_address or max(1, self.max_sessions // 2)


class Admission:
    """The hello admission decisions (sans-IO); the counters are the caller's (:class:`Admit` names them)."""

    def __init__(self, cfg: AdmissionConfig) -> None:
        self.cfg = cfg
        self.rate = HelloRateLimit(cfg.hello_rate_hz, cfg.hello_burst)
        self.budget = TokenBucket(cfg.hello_budget_hz, cfg.hello_budget_hz)
        self._flying: OrderedDict[str, float] = OrderedDict()  # uav_id -> when it last sent a state, no session

    def saw_state(self, uav_id: str, now: float) -> None:
        """An authenticated state of ``uav_id`` that no current session took (none yet, or of another epoch)."""
        self._flying.pop(uav_id, None)
        self._flying[uav_id] = now
        if len(self._flying) > self.cfg.max_flying:
            self._flying.popitem(last=False)

    def flying(self, uav_id: str, now: float) -> bool:
        """Whether ``uav_id`` sent a state (that no session took) within ``flying_memory_s``."""
        t = self._flying.get(uav_id)
        return t is not None and now - t <= self.cfg.flying_memory_s

    def screen(self, msg: Message, addr: Addr, now: float) -> Admit:
        """Before the hello is classified: the allow-list, the source address's rate, the process's budget."""
        if self.cfg.allow is not None and msg.uav_id not in self.cfg.allow:
            return Admit.NOT_ALLOWED
        if not self.rate.allow(source_of(addr), now):
            return Admit.RATE_LIMITED
        if not self.budget.take(now) and not self.flying(msg.uav_id, now):
            return Admit.BUDGET
        return Admit.OK

    def room(self, table: SessionTable, msg: Message, addr: Addr, now: float) -> Session | Admit | None:
        """Room for a new session: None (there is), the session to pre-empt for it, or why not
        (:attr:`Admit.ADDRESS_CAP`, :attr:`Admit.CAP`)."""
        newcomer_flies = self.flying(msg.uav_id, now)
        source = source_of(addr)
        if table.per_source[source] >= self.cfg.per_address_cap:
            mine = [s for s in table.sessions.values() if s.source == source]
            victim = self._victim(mine, newcomer_flies, now)
            if victim is None:
                return Admit.ADDRESS_CAP
            return victim
        if len(table) < self.cfg.max_sessions:
            return None
        victim = self._victim(list(table.sessions.values()), newcomer_flies, now)
        return victim if victim is not None else Admit.CAP

    def _victim(self, sessions: list[Session], newcomer_flies: bool, now: float) -> Session | None:
        """The oldest session that may give way: it never sent a state and is ``preempt_after_s`` old, or (for a
        newcomer that sends states) it never sent a state and its uav_id has not either."""
        idle = [
            s
            for s in sessions
            if s.state is None
            and (now - s.created >= self.cfg.preempt_after_s or (newcomer_flies and not self.flying(s.uav_id, now)))
        ]
        return min(idle, key=lambda s: s.created) if idle else None


def cold_start_state(mission: Mission) -> Vec:
    """The state a cold start solves from: hovering at the mission's start point."""
    return hover_state(mission.reference(0.0).p)


__all__ = [
    "IGNORE",
    "OPEN",
    "REPEAT",
    "REPLACE",
    "Admission",
    "AdmissionConfig",
    "Admit",
    "Hello",
    "HelloRateLimit",
    "Session",
    "SessionTable",
    "SkipReason",
    "SolveJob",
    "TickSkipped",
    "TokenBucket",
    "cold_start_state",
    "source_of",
]
