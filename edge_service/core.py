"""The edge's protocol as a sans-IO object, in the spirit of h11 and of the UAV's ``AgentCore``.

Datagrams and the time go in; datagrams to send and jobs to run come out. It never touches a socket, a
thread or a clock::

    core = EdgeCore(key, CoreConfig(), now=t0)
    sends = core.on_datagram(data, addr, now)       # hello, state, time_sync, bye: replies to send now
    for job in core.due(now):                       # session setups and tick solves whose time has come
        ...                                          # (the shell runs them: a thread pool, or inline)
    sends = core.on_setup(job, controller, now)     # a setup finished: the welcome
    sends = core.on_solution(job, solution, solve_ms, now)   # a solve finished: the command
    sends = core.on_job_failed(job, now)            # a job raised
    core.next_wakeup()                              # when ``due`` next has work (absolute time)
    sends = core.shutdown(now)                      # bye to every session

``due`` also reports the ticks it skipped, with a typed reason (:class:`~edge_service.session.TickSkipped`),
in :attr:`EdgeCore.skipped` and in the stats counters. A solve is timed by its caller, who passes
``solve_ms``; the core decides from it whether the command is ``ok`` or ``overrun``.

The asyncio server (:mod:`edge_service.server`) and the virtual-time lab drive this same object.
"""

from __future__ import annotations

import heapq
import itertools
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge_service.control import SOLVERS, Controller, ControllerFactory, Solution, horizon_refs
from edge_service.estimator import METHODS
from edge_service.session import (
    Admission,
    AdmissionConfig,
    Admit,
    Hello,
    Session,
    SessionTable,
    SkipReason,
    SolveJob,
    TickSkipped,
    cold_start_state,
)
from uavedge.arrays import Addr
from uavedge.configs import ConfigError, check_choice, check_positive, check_range
from uavedge.keys import Keyring
from uavedge.params import CRAZYFLIE, MPC_DT_S, MPC_HORIZON, VehicleParams
from uavedge.stats import Stats
from uavedge.wire import (
    BYE,
    COMMAND,
    HELLO,
    MAX_PLAN_ROWS,
    STATE,
    STATUS_FAILED,
    STATUS_OK,
    STATUS_OVERRUN,
    TIME_SYNC,
    UAV_TO_EDGE,
    WELCOME,
    Message,
    Opener,
    Rejected,
    Sealer,
    epoch_at,
    uav_id_problem,
)

COUNTERS = (
    "hello_rx",
    "hello_repeat",
    "hello_ignored",
    "hello_bad_mission",
    "hello_not_allowed",
    "hello_rate_limited",
    "hello_over_budget",
    "hello_rejected_address_cap",
    "hello_rejected_cap",
    "sessions_opened",
    "sessions_preempted",
    "sessions_replaced",
    "sessions_closed",
    "sessions_expired",
    "states_rx",
    "states_kept",
    "states_stale",
    "states_no_session",
    "time_sync_replies",
    "bye_rx",
    "bye_tx",
    "ticks",
    "ticks_skipped_busy",
    "ticks_no_state",
    "ticks_state_too_old",
    "ticks_not_ready",
    "commands_tx",
    "solves_ok",
    "solves_overrun",
    "solves_failed",
    "solves_on_loop",  # the shell's: solves run on its event loop, not in a solver thread (edge serve --solves)
    "solver_errors",
    "send_errors",
    "datagrams_tx",
    "no_l_u",
    "disturbance_resets",
)
EPS = 1e-9  # a tick due at t fires at now >= t - EPS (float sums of periods)
SETUPS_IN_FLIGHT = 2  # cold starts handed out at once; sessions whose UAV has not shown that it flies get one
# of them at most, so a newcomer that flies never queues behind a hello flood's cold starts
SKIP_COUNTERS = {
    SkipReason.BUSY: "ticks_skipped_busy",
    SkipReason.NO_STATE: "ticks_no_state",
    SkipReason.STATE_TOO_OLD: "ticks_state_too_old",
    SkipReason.NOT_READY: "ticks_not_ready",
}


@dataclass
class CoreConfig:
    """The protocol's settings (the server's :class:`~edge_service.server.EdgeConfig` adds its sockets)."""

    solver: str = "rti"
    horizon: int = MPC_HORIZON
    rate_hz: float = 1.0 / MPC_DT_S
    idle_timeout_s: float = 10.0
    estimator: str = "model"
    lookahead_s: float = 0.0
    max_state_age_s: float = 1.0
    send_plan: bool = True
    offset_free: bool = True  # estimate Eq. 1's disturbance (edge_service.observer) and carry it through the horizon
    max_sessions: int = 32  # admission (edge_service.session.Admission): sessions at most
    hello_rate_hz: float = 2.0  # hellos per second per source address (IPv4 address, IPv6 /64), after a burst of
    hello_burst: int = 5
    allow: frozenset[str] | None = None  # the uav_ids allowed a session (None: any)
    hello_budget_hz: float = 20.0  # hellos per second for the process, on top of the per-address buckets
    max_sessions_per_address: int = 0  # sessions per source address at most (0: half of max_sessions)

    def __post_init__(self) -> None:
        """Each setting checked once (a ConfigError names the field; ``edge serve`` maps it to its flag)."""
        check_choice(self.solver, "solver", SOLVERS)
        check_range(self.horizon, "horizon", 2, MAX_PLAN_ROWS)  # a command carries the whole plan
        check_range(self.rate_hz, "rate_hz", 1.0, 100.0, "Hz")
        check_positive(self.idle_timeout_s, "idle_timeout_s")
        check_choice(self.estimator, "estimator", METHODS)
        check_range(self.lookahead_s, "lookahead_s", 0.0, 1.0, "s")
        check_positive(self.max_state_age_s, "max_state_age_s")
        check_range(self.max_sessions, "max_sessions", 1, 100_000)
        check_range(self.hello_rate_hz, "hello_rate_hz", 0.01, 10_000.0, "Hz")
        check_range(self.hello_burst, "hello_burst", 1, 100_000)
        check_range(self.hello_budget_hz, "hello_budget_hz", 0.1, 1e6, "hellos/s")
        if not 0 <= self.max_sessions_per_address <= self.max_sessions:
            raise ConfigError(
                "max_sessions_per_address",
                f"must be between 0 (half of --max-sessions) and --max-sessions ({self.max_sessions}), "
                f"got {self.max_sessions_per_address}",
            )
        for uav_id in self.allow or ():
            problem = uav_id_problem(uav_id)
            if problem is not None:
                raise ConfigError("allow", f"{uav_id!r}: {problem}")

    def admission(self) -> AdmissionConfig:
        return AdmissionConfig(
            self.max_sessions,
            self.hello_rate_hz,
            self.hello_burst,
            self.allow,
            hello_budget_hz=self.hello_budget_hz,
            max_sessions_per_address=self.max_sessions_per_address,
        )


class SolveTimes:
    """The newest ``size`` solve times (ms), in a ring allocated once (so a long-running edge's memory stays
    flat)."""

    def __init__(self, size: int = 65536) -> None:
        self._buf = np.zeros(size)
        self._buf.fill(0.0)  # touch every page now: the process's memory does not creep up as the ring fills
        self._n = 0

    def append(self, ms: float) -> None:
        self._buf[self._n % len(self._buf)] = ms
        self._n += 1

    def __len__(self) -> int:
        return min(self._n, len(self._buf))

    def values(self) -> np.ndarray[Any, np.dtype[np.float64]]:
        return self._buf[: len(self)].copy()


@dataclass(frozen=True)
class Send:
    """A datagram for the shell to send."""

    data: bytes
    addr: Addr


@dataclass(frozen=True)
class SetupJob:
    """A new session's controller: build it and solve the cold start (converging; the first command then
    starts from a converged plan). :meth:`run` is pure computation, safe in a worker thread."""

    session: Session

    def run(self, factory: ControllerFactory) -> tuple[Controller, Solution]:
        s = self.session
        controller = factory(s.period_s, 1 if s.mission.zones else 0)
        refs = horizon_refs(s.mission, 0.0, controller.horizon, MPC_DT_S, controller.params)
        return controller, controller.solve(cold_start_state(s.mission), controller.params.u_hover, refs)


Job = SetupJob | SolveJob


@dataclass
class _Tick:
    """A heap entry; stale once its session is closed or replaced."""

    t: float
    order: int
    session: Session = field(compare=False)

    def __lt__(self, other: _Tick) -> bool:
        return (self.t, self.order) < (other.t, other.order)


class EdgeCore:
    """The edge's sessions and protocol (sans-IO). ``stats`` holds every counter of the stats line."""

    def __init__(
        self,
        key: bytes | Keyring,
        cfg: CoreConfig | None = None,
        *,
        now: float,
        epoch: int | None = None,
        params: VehicleParams = CRAZYFLIE,
    ) -> None:
        """``key``: the shared key, or a keyring (a fleet secret: each UAV's own key). ``now``: the edge clock at
        the start; this incarnation's epoch is taken from it unless given."""
        self.cfg = cfg or CoreConfig()
        self.admission = Admission(self.cfg.admission())
        self.opener = Opener(key, UAV_TO_EDGE)
        self.sealer = Sealer(key, "edge", epoch if epoch is not None else epoch_at(now))
        self.stats = Stats("edge", COUNTERS)
        self.table = SessionTable(
            self.cfg.rate_hz, params, self.cfg.estimator, self.cfg.lookahead_s, self.cfg.offset_free
        )
        self.solve_ms = SolveTimes()
        self.skipped: deque[TickSkipped] = deque(maxlen=1000)  # the newest skipped ticks, for inspection
        self.errors: deque[str] = deque(maxlen=100)  # the newest rejected hellos and failures, for the log
        self._pending: list[Session] = []  # sessions waiting for their setup job
        self._setting_up: list[Session] = []  # sessions whose setup job is out (at most SETUPS_IN_FLIGHT)
        self._now = now  # the newest time given to the core (for next_wakeup, which takes none)
        self._ticks: list[_Tick] = []
        self._order = itertools.count()
        self._next_sweep: float | None = None

    @property
    def epoch(self) -> int:
        return self.sealer.epoch

    @property
    def sweep_period_s(self) -> float:
        return max(0.05, min(1.0, self.cfg.idle_timeout_s / 4))

    # -- datagrams in ---------------------------------------------------------------------------------
    def on_datagram(self, data: bytes, addr: Addr, now: float) -> list[Send]:
        """One datagram from ``addr`` at ``now`` (edge clock); returns the replies. Never raises: a rejected
        datagram is counted by its reason."""
        self.stats.inc("datagrams_rx")
        self._now = now
        try:
            msg = self.opener.open(data)
        except Rejected as rej:
            self.stats.inc(f"rejected_{rej.reason}")
            return []
        self.stats.inc("accepted")
        if self._next_sweep is None:
            self._next_sweep = now + self.sweep_period_s
        if msg.type == TIME_SYNC:
            return self._time_sync(msg, addr, now)
        if msg.type == STATE:
            self._on_state(msg, addr, now)
        elif msg.type == HELLO:
            return self._on_hello(msg, addr, now)
        elif msg.type == BYE:
            self._on_bye(msg)
        return []

    def _seal(self, mtype: str, body: dict[str, Any], uav_id: str, addr: Addr, now: float) -> Send:
        return Send(self.sealer.seal(mtype, body, now, uav_id=uav_id), addr)

    def _time_sync(self, msg: Message, addr: Addr, now: float) -> list[Send]:
        if "t2" in msg.body:
            return []  # a reply travelling the wrong way; requests carry t1 only
        s = self.table.get(msg.uav_id)
        if s is not None and s.epoch == msg.epoch:
            s.last_seen = now
        self.stats.inc("time_sync_replies")
        return [self._seal(TIME_SYNC, {"t1": msg.body["t1"], "t2": now, "t3": now}, msg.uav_id, addr, now)]

    def _on_state(self, msg: Message, addr: Addr, now: float) -> None:
        self.stats.inc("states_rx")
        s = self.table.get(msg.uav_id)
        if s is None or s.epoch != msg.epoch:  # a UAV flying without a session here (yet): its hello is not a flood's
            self.admission.saw_state(msg.uav_id, now)
        if s is None:
            self.stats.inc("states_no_session")
            return
        resets = s.counters["disturbance_resets"]
        self.stats.inc("states_kept" if s.on_state(msg, addr, now) else "states_stale")
        if s.counters["disturbance_resets"] > resets:  # an outage reset its disturbance observer
            self.stats.inc("disturbance_resets")

    def _on_hello(self, msg: Message, addr: Addr, now: float) -> list[Send]:
        self.stats.inc("hello_rx")
        verdict = self.admission.screen(msg, addr, now)
        if verdict != Admit.OK:
            self.stats.inc(verdict.value)
            return []
        decision = self.table.classify_hello(msg)
        if decision == Hello.IGNORE:
            self.stats.inc("hello_ignored")
            return []
        if decision == Hello.REPEAT:
            s = self.table.get(msg.uav_id)
            assert s is not None
            self.stats.inc("hello_repeat")
            s.last_seen = now
            s.addr = addr
            if s.ready:
                return [self._seal(WELCOME, s.welcome_body(self.cfg.solver), s.uav_id, addr, now)]
            return []
        room = self.admission.room(self.table, msg, addr, now) if decision == Hello.OPEN else None
        if isinstance(room, Admit):
            self.stats.inc(room.value)
            what = "its address's share" if room == Admit.ADDRESS_CAP else "the cap"
            self.errors.append(f"hello from {msg.uav_id} ({addr}): {len(self.table)} sessions, {what}")
            return []
        try:
            s = self.table.open(msg, addr, now)
        except ValueError as exc:
            self.stats.inc("hello_bad_mission")
            self.errors.append(f"hello from {msg.uav_id} ({addr}): {exc}")
            return []
        if isinstance(room, Session):  # its place goes to the new session
            self._close(room.uav_id, "sessions_preempted")
        self.stats.inc("sessions_replaced" if decision == Hello.REPLACE else "sessions_opened")
        self._pending.append(s)
        return []

    def _on_bye(self, msg: Message) -> None:
        self.stats.inc("bye_rx")
        s = self.table.get(msg.uav_id)
        if s is not None and s.epoch == msg.epoch:
            self._close(s.uav_id, "sessions_closed")

    def _close(self, uav_id: str, counter: str) -> None:
        if self.table.close(uav_id) is not None:
            self.stats.inc(counter)

    # -- time -----------------------------------------------------------------------------------------
    def next_wakeup(self) -> float | None:
        """The earliest time at which :meth:`due` has something to do (``-inf``: now), or None."""
        if self._startable(self._now) is not None:
            return float("-inf")
        times = [t for t in (self._next_sweep, self._ticks[0].t if self._ticks else None) if t is not None]
        return min(times) if times else None

    def due(self, now: float) -> list[Job]:
        """The jobs whose time has come at ``now``: setups of new sessions, then the ticks that are due (each
        session at most once per call); expired sessions are closed. Skipped ticks are counted and kept in
        :attr:`skipped`."""
        jobs: list[Job] = []
        self._now = now
        if self._next_sweep is not None and now + EPS >= self._next_sweep:
            self._next_sweep = now + self.sweep_period_s
            for uav_id in self.table.expired(now, self.cfg.idle_timeout_s):
                self._close(uav_id, "sessions_expired")
        jobs.extend(SetupJob(s) for s in self._next_setups(now))
        fired: list[_Tick] = []
        while self._ticks and self._ticks[0].t <= now + EPS:
            entry = heapq.heappop(self._ticks)
            s = entry.session
            if s.closed:
                continue
            self.stats.inc("ticks")
            decision = s.tick(now, self.cfg.max_state_age_s)
            if isinstance(decision, TickSkipped):
                self.stats.inc(SKIP_COUNTERS[decision.reason])
                self.skipped.append(decision)
            else:
                if decision.estimate.l_u_raw is None:
                    self.stats.inc("no_l_u")
                jobs.append(decision)
            fired.append(entry)
        for entry in fired:
            period = entry.session.period_s
            t_next = entry.t + period
            if t_next < now - period:  # fell behind by more than a period: re-anchor, do not burst
                t_next = now
            entry.session.next_tick = t_next
            heapq.heappush(self._ticks, _Tick(t_next, next(self._order), entry.session))
        return jobs

    def _flies(self, s: Session, now: float) -> bool:
        return s.state is not None or self.admission.flying(s.uav_id, now)

    def _startable(self, now: float) -> Session | None:
        """The session whose cold start may start now, if any: those whose UAV flies first, then the oldest; at
        most SETUPS_IN_FLIGHT out at once, one of them at most for sessions that have not shown that they fly."""
        if not self._pending or len(self._setting_up) >= SETUPS_IN_FLIGHT:
            return None
        live = [s for s in self._pending if not s.closed]
        if not live:
            return None
        s = min(live, key=lambda s: (not self._flies(s, now), s.created))
        idle = sum(1 for x in self._setting_up if not self._flies(x, now))
        return s if self._flies(s, now) or idle < SETUPS_IN_FLIGHT - 1 else None

    def _next_setups(self, now: float) -> list[Session]:
        self._pending = [s for s in self._pending if not s.closed]
        out: list[Session] = []
        while (s := self._startable(now)) is not None:
            self._pending.remove(s)
            self._setting_up.append(s)
            out.append(s)
        return out

    def _setup_done(self, s: Session) -> None:
        if s in self._setting_up:
            self._setting_up.remove(s)

    # -- job results ------------------------------------------------------------------------------------
    def _current(self, s: Session) -> bool:
        return not s.closed and self.table.get(s.uav_id) is s

    def on_setup(self, job: SetupJob, controller: Controller, now: float) -> list[Send]:
        """A session's controller is built and cold-started: welcome it, start its ticks."""
        s = job.session
        self._now = now
        self._setup_done(s)
        if not self._current(s):
            return []
        s.controller = controller
        s.ready = True
        s.next_tick = now + s.period_s
        heapq.heappush(self._ticks, _Tick(s.next_tick, next(self._order), s))
        return [self._seal(WELCOME, s.welcome_body(self.cfg.solver), s.uav_id, s.addr, now)]

    def on_solution(self, job: SolveJob, solution: Solution, solve_ms: float, now: float) -> list[Send]:
        """A solve finished after ``solve_ms`` (measured by the caller): the command, unless the session is gone."""
        s = job.session
        if not self._current(s):
            s.solve_aborted()
            return []
        if not solution.ok:
            status = STATUS_FAILED
        elif solve_ms > s.period_s * 1e3:
            status = STATUS_OVERRUN
        else:
            status = STATUS_OK
        self.solve_ms.append(solve_ms)
        self.stats.inc(f"solves_{status}")
        body = s.command_body(job, solution, status, solve_ms, now, self.cfg.send_plan)
        self.stats.inc("commands_tx")
        return [self._seal(COMMAND, body, s.uav_id, s.reply_addr, now)]

    def on_job_failed(self, job: Job, now: float, error: str = "") -> list[Send]:
        """A job raised (or was cancelled): a failed setup closes its session, a failed solve frees it."""
        self.stats.inc("solver_errors")
        s = job.session
        self.errors.append(f"session {s.uav_id}: {type(job).__name__} failed: {error}")
        if isinstance(job, SetupJob):
            self._setup_done(s)
            if self._current(s):
                self.table.close(s.uav_id)
        else:
            s.solve_aborted()
        return []

    def shutdown(self, now: float) -> list[Send]:
        """Tell every welcomed UAV its session ends (the agent then says hello again, to a successor)."""
        out = [self._seal(BYE, {}, s.uav_id, s.reply_addr, now) for s in self.table.sessions.values() if s.ready]
        self.stats.inc("bye_tx", len(out))
        return out

    # -- reporting --------------------------------------------------------------------------------------
    def stats_extra(self) -> dict[str, Any]:
        """The stats line's figures beyond the counters: sessions, solver, solve-time percentiles."""
        replay = self.opener.replay
        out: dict[str, Any] = {
            "sessions": len(self.table),
            "solver": self.cfg.solver,
            "horizon": self.cfg.horizon,
            "max_sessions": self.cfg.max_sessions,
            "replay_ids": len(replay),
            "replay_tombstones": replay.tombstones,
            "replay_evicted": replay.evicted,
            "hello_sources": len(self.admission.rate),
            "setups_waiting": len(self._pending),
            "hello_budget_hz": self.cfg.hello_budget_hz,
            "max_sessions_per_address": self.admission.cfg.per_address_cap,
            "offset_free": self.cfg.offset_free,
        }
        if len(self.solve_ms):
            arr = self.solve_ms.values()
            out.update(
                solve_ms_p50=round(float(np.median(arr)), 3),
                solve_ms_p99=round(float(np.percentile(arr, 99)), 3),
                solve_ms_max=round(float(arr.max()), 3),
            )
        return out


__all__ = ["COUNTERS", "CoreConfig", "EdgeCore", "Job", "Send", "SetupJob", "SolveJob", "TickSkipped"]
