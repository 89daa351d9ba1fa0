"""Per-UAV sessions of the edge (sans-IO): hello / state / tick / expiry decisions, no sockets, no clocks.

One session per ``uav_id``; it holds that UAV's mission, estimator (Eq. 3-6), controller (Eq. 2, its own warm
start), the newest state and the reply address. The asyncio shell (:mod:`edge_service.server`) feeds it
messages with the time of arrival and runs the solves it asks for.

Hello handling: a hello whose epoch is newer than the session's replaces the session (the UAV restarted); one
with the same epoch is a repeat (the UAV resends hello every second until welcomed) and is answered with
another welcome; an older epoch is ignored.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from edge_service.estimator import Estimate, Estimator
from uavedge.missions import Mission, from_spec
from uavedge.params import CRAZYFLIE, MPC_DT_S, MPC_HORIZON, VehicleParams
from uavedge.wire import STATUS_FAILED, Message

OPEN, REPLACE, REPEAT, IGNORE = "open", "replace", "repeat", "ignore"
MIN_RATE_HZ, MAX_RATE_HZ = 1.0, 100.0


@dataclass
class TickJob:
    """What one tick asks the controller to solve (built by :meth:`Session.plan_tick`)."""

    x0: np.ndarray
    u_prev: np.ndarray
    t_mission: float  # mission time of the estimated state
    state_seq: int
    t_capture: float
    estimate: Estimate
    t_start: float  # edge clock when the tick fired


@dataclass
class Session:
    uav_id: str
    epoch: int
    mission: Mission
    addr: Any
    rate_hz: float
    estimator: Estimator
    controller: Any = None  # edge_service.mpc.Controller (kept untyped: no CasADi import here)
    created: float = 0.0
    last_seen: float = 0.0
    ready: bool = False  # cold start done, welcome sent
    busy: bool = False  # a solve is running
    state: Message | None = None  # newest state received
    state_rx: float = 0.0  # its arrival time (edge clock)
    state_addr: Any = None
    cmd_seq: int = 0
    closed: bool = False
    counters: dict[str, int] = field(default_factory=lambda: {"ticks": 0, "skipped_busy": 0, "no_state": 0})

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    # ------------------------------------------------------------------------------------------
    def on_state(self, msg: Message, addr: Any, now: float) -> bool:
        """Keep ``msg`` if it is newer (higher seq) than the state held; returns whether it was kept."""
        self.last_seen = now
        if msg.epoch != self.epoch:
            return False
        if self.state is not None and msg.seq <= self.state.seq:
            return False  # reordered or duplicated: an older state than the one held
        self.state, self.state_rx, self.state_addr = msg, now, addr
        return True

    def plan_tick(self, now: float, max_state_age_s: float = 1.0) -> TickJob | None:
        """A tick: the solve to run now, or ``None`` (busy: skip, do not queue; or no recent state)."""
        self.counters["ticks"] += 1
        if self.busy:
            self.counters["skipped_busy"] += 1
            return None
        if not self.ready or self.state is None or now - self.state_rx > max_state_age_s:
            self.counters["no_state"] += 1
            return None
        b = self.state.body
        est = self.estimator.estimate(np.array(b["x"]), b["t_capture"], b["t_mission"], b.get("offset"), now)
        self.busy = True
        return TickJob(est.x, self.estimator.last_input, est.t_mission, self.state.seq, b["t_capture"], est, now)

    def command_body(self, job: TickJob, solution: Any, now: float, send_plan: bool = True) -> dict:
        """The command answering ``job`` (``solution``: an mpc.Solution); records it for the estimator."""
        self.busy = False
        self.cmd_seq += 1
        u = [float(v) for v in solution.u]
        if solution.status != STATUS_FAILED:
            # the UAV never applies failed commands, so only the others are "the last command sent"
            self.estimator.record_command(now, solution.u)
        body = {
            "u": u,
            "cmd_seq": self.cmd_seq,
            "t_gen": now,
            "state_seq": job.state_seq,
            "t_capture": job.t_capture,
            "echo": self.epoch,
            "solve_ms": float(solution.solve_ms),
            "status": solution.status,
            "t_mission": job.t_mission,
        }
        if send_plan:
            body["plan"] = [[float(v) for v in row] for row in solution.plan]
        return body

    def solve_aborted(self) -> None:
        self.busy = False

    def welcome_body(self, solver: str) -> dict:
        return {"echo": self.epoch, "rate_hz": self.rate_hz, "solver": solver}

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
    ) -> None:
        self.rate_hz = rate_hz
        self.params = params
        self.estimator_method = estimator_method
        self.lookahead_s = lookahead_s
        self.sessions: dict[str, Session] = {}

    def __len__(self) -> int:
        return len(self.sessions)

    def get(self, uav_id: str) -> Session | None:
        return self.sessions.get(uav_id)

    def classify_hello(self, msg: Message) -> str:
        s = self.sessions.get(msg.uav_id)
        if s is None:
            return OPEN
        if msg.epoch > s.epoch:
            return REPLACE
        if msg.epoch == s.epoch:
            return REPEAT
        return IGNORE

    def open(self, msg: Message, addr: Any, now: float) -> Session:
        """A new session for a hello (replacing any older one); raises ValueError on a bad mission spec."""
        mission = from_spec(msg.body["mission"])  # validates the untrusted spec (finite, in range)
        rate = msg.body.get("rate_hz") or self.rate_hz
        rate = min(max(float(rate), MIN_RATE_HZ), MAX_RATE_HZ)
        old = self.sessions.get(msg.uav_id)
        if old is not None:
            old.closed = True
        s = Session(
            msg.uav_id,
            msg.epoch,
            mission,
            addr,
            rate,
            Estimator(self.params, self.estimator_method, self.lookahead_s),
            created=now,
            last_seen=now,
        )
        self.sessions[msg.uav_id] = s
        return s

    def close(self, uav_id: str) -> Session | None:
        s = self.sessions.pop(uav_id, None)
        if s is not None:
            s.closed = True
        return s

    def expired(self, now: float, idle_timeout_s: float) -> list[str]:
        return [k for k, s in self.sessions.items() if s.expired(now, idle_timeout_s)]


def cold_start_state(mission: Mission) -> np.ndarray:
    """The state a cold start solves from: hovering at the mission's start point."""
    x = np.zeros(8)
    x[:3] = mission.reference(0.0).p
    return x


__all__ = [
    "IGNORE",
    "MPC_HORIZON",
    "OPEN",
    "REPEAT",
    "REPLACE",
    "Session",
    "SessionTable",
    "TickJob",
    "cold_start_state",
]
