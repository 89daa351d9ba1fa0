"""The UAV agent core, sans-IO: the vehicle, the KPI monitor, the switch, the PID and the fallback target, tied
together, built from one :class:`~uav_agent.config.AgentConfig`. The asyncio shell (:mod:`uav_agent.client`)
and the virtual-time lab (:mod:`experiments.lab`) drive the same :class:`AgentCore`:

* ``on_datagram(data, now, edge=0)``: a datagram from edge ``edge`` (welcome, command, time_sync reply, bye);
* ``on_sinr(datagram, now)``: a modem feed datagram;
* ``step(now) -> ([(edge, datagram) to send], telemetry row or None)``: advances the vehicle to ``now``, sends
  what is due to each edge (hello until welcomed, state at the sensor rate, time-sync requests), and at each
  control tick runs the switch and applies an input. A state is stamped (``t_capture``, ``t_mission``) with its
  measurement time, :meth:`~uav_agent.vehicles.interface.VehicleIO.measured_at` (a real autopilot's estimate
  lags), so the loop age the KPI monitor computes from the echo includes the sensor-to-agent latency.

Redundant edges (``AgentConfig.edges`` > 1, ``uav fly --edge A --edge B``): each edge is an
:class:`~uav_agent.peers.EdgePeer` with its own session, epoch, anti-replay window, KPI monitor and clock
offset; every state goes to every edge; the freshest valid command of any edge (the one answering the newest
state) is applied, and the switch sees the best of the edges' KPIs (each KPI the best over the edges), so the
UAV goes onboard only when no edge is good. Each telemetry row says which edge drove the tick (``edge``).

What is applied in ``edge`` mode: the newest command's plan, time-indexed by the command's own stamp, as the
edge solved it: input j holds over mission time [t_mission + j dt, t_mission + (j + 1) dt) (dt = ``MPC_DT_S``,
the MPC's stage), so the command's first input covers its own period and the next inputs follow on time,
however late the command arrived; the later inputs only while the command's state is younger than the stale
bound (``edge-only``: the whole plan); then the hot-standby PID. A command without a plan is held over its own
period (plus half a period of jitter) from its arrival. A command is never re-applied just because nothing
newer came. Every change of the input's source goes through a slew-rate limiter (bumpless transfer both ways).

Why by the stamp and not by the arrival: the edge solves for the state it estimated at ``t_mission`` (Eq. 3-6
compensate the uplink only); the solve, the downlink and the wait for the next control tick come after. Played
from its arrival, every command's input sequence lands that much late, and on a mission that needs most of the
tilt authority (figure8) the lag cannot be made up again: it ratchets up lobe after lobe (issue 23).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from uav_agent.config import AgentConfig
from uav_agent.fallback import Fallback
from uav_agent.forecast import OnboardForecast, forecast
from uav_agent.kpi import FRESH, STALE, KpiMonitor
from uav_agent.peers import EdgePeer
from uav_agent.pid import PositionPid
from uav_agent.plan import PlanTracker
from uav_agent.safety import KeepOutFilter
from uav_agent.sinr import SinrMonitor
from uav_agent.switch import EDGE, ONBOARD, QUEUE_MEMORY_S, KpiView
from uav_agent.vehicles.interface import VehicleIO
from uav_agent.vehicles.sim import Odometry, SimVehicle, Vehicle
from uavedge import modem_feed, wire
from uavedge.arrays import Vec
from uavedge.missions import Reference
from uavedge.model import hover_state
from uavedge.params import DISTURBANCE_NAMES, MPC_DT_S, ND
from uavedge.stats import Stats
from uavedge.telemetry import Reason, Source

COUNTERS = (
    "commands_rx",
    "commands_applied",
    "commands_stale",
    "commands_out_of_order",
    "commands_duplicate",
    "commands_failed",
    "commands_wrong_echo",
    "commands_old_epoch",
    "commands_superseded",
    "commands_not_freshest",
    "switches_to_onboard",
    "switches_to_edge",
    "edge_engagements",
    "edge_sessions",
    "hellos_tx",
    "welcomes_rx",
    "states_tx",
    "time_sync_tx",
    "time_sync_rx",
    "byes_rx",
    "sinr_rx",
    "sinr_empty",
    "sinr_malformed",
    "ticks",
    "ticks_edge",
    "ticks_onboard",
    "ticks_plan",
    "ticks_pid_fill",
    "ticks_safety_filter",
    "state_bytes_tx",
    "command_bytes_rx",
    "rebinds",
    "sessions_refused",
    "commands_refused",
)

HOLD_PERIODS = 1.5  # a command covers its own period plus half a period of arrival jitter
SLEW = (40.0, 3.0, 3.0)  # bumpless-transfer rate limits: thrust m/s^2 per s, roll and pitch rad/s


@dataclass
class _Cmd:
    u: Vec
    plan: list[list[float]] | None
    t_arrival: float
    t_capture: float
    cmd_seq: int
    edge: int = 0  # the edge it came from
    applied: bool = False
    t_plan: float = 0.0  # mission time from which the command's first input holds (its ``t_mission`` stamp)

    def stage(self, t: float) -> int:
        """The plan's input for mission time ``t`` (a command applied before its own start: its first input)."""
        return max(0, math.floor((t - self.t_plan) / MPC_DT_S + 1e-9))


@dataclass(frozen=True)
class CommandRecord:
    """One received command as the agent judged it (kept only with ``record_commands``; benches read them)."""

    t_arrival: float
    verdict: str
    status: str
    solve_ms: float
    l_loop: float
    t_gen: float  # when the edge sent it, on this agent's clock (the time-sync offset; the edge's own before one)


def sim_vehicle(cfg: AgentConfig, now: float) -> SimVehicle:
    """The simulated vehicle of ``cfg``: hovering at the mission's start, the plant's parameters and wind."""
    x0 = hover_state(cfg.mission.reference(0.0).p)
    t0 = now if cfg.start_at is None else cfg.start_at  # mission time 0 on the agent's clock
    vehicle = Vehicle(x0, cfg.plant or cfg.vehicle, cfg.wind, physics_hz=cfg.physics_hz, seed=cfg.seed, t0=now - t0)
    odom = Odometry(cfg.sensor_rate, cfg.pos_noise, cfg.vel_noise, cfg.att_noise, seed=cfg.seed)
    return SimVehicle(vehicle, odom, now, t0)


def onboard_forecast(cfg: AgentConfig) -> OnboardForecast | None:
    """What going onboard would cost on ``cfg``'s mission, for a policy that weighs it (None: it does not, or its
    fallback leaves the route: home and hold cost the whole error of leaving it, a high stake). Memoised: a shell
    calls it before it reads the clock that starts the mission (it takes ~0.5 s for a minute's flight)."""
    if cfg.policy.kind.needs_stake and cfg.fallback_target == "continue":
        return forecast(cfg.mission, cfg.duration, cfg.vehicle, cfg.safety_filter)
    return None


class AgentCore:
    def __init__(
        self,
        cfg: AgentConfig,
        key: bytes,
        now: float,
        epoch: int | None = None,
        vehicle: VehicleIO | None = None,
        record_commands: bool = False,
    ) -> None:
        self.cfg = cfg
        assert cfg.stale_bound is not None  # AgentConfig resolves it (the policy's default)
        if cfg.edges < 1:
            raise ValueError(f"edges: at least one edge, got {cfg.edges}")
        self.sealer = wire.Sealer(key, cfg.uav_id, epoch if epoch is not None else wire.epoch_at(now))
        self.stats = Stats("uav", COUNTERS)
        self.policy = cfg.policy.build()
        # s: a time-sync round trip this much slower than its link's best says a queue grows (BridgeSwitch); 0: the
        # policy never judges queues, and no round trip is looked at for it
        self.queue_rtt: float = getattr(self.policy, "queue_rtt", 0.0)
        self.peers = [
            EdgePeer(
                i,
                wire.Opener(key, wire.EDGE_TO_UAV),
                KpiMonitor(
                    cfg.t_exec,
                    latency=cfg.latency,
                    stale_bound=cfg.stale_bound,
                    stale_cap=self.policy.stale_cap,
                ),
                next_hello=now,
                next_sync=now,
            )
            for i in range(cfg.edges)
        ]
        self.active = 0  # the edge whose command was adopted last
        self.t_start = now
        self.sinr = SinrMonitor(cfg.sinr_enabled, cfg.sinr_timeout, start=now)
        self.fallback = Fallback(cfg.mission, cfg.fallback_target)
        # what going onboard would cost on this mission (uav_agent.forecast), for a policy that weighs it; a
        # fallback that leaves the route (home, hold) costs the whole error of leaving it: a high stake
        self.forecast = onboard_forecast(cfg)
        zones = cfg.mission.zones if cfg.safety_filter else ()
        self.pid = PositionPid(p=cfg.vehicle, safety=KeepOutFilter(zones, p=cfg.vehicle) if zones else None)
        self.t0 = now if cfg.start_at is None else cfg.start_at
        self.vehicle: VehicleIO = vehicle if vehicle is not None else sim_vehicle(cfg, now)
        self.x_meas: Vec = hover_state(cfg.mission.reference(0.0).p)  # until the first measurement
        # the flight starts onboard: the fallback target applies until the edge engages (hold: hover at the start)
        self.fallback.engage(0.0, self.x_meas[:3])
        self.t_sim = now
        # the newest command's plan and what it predicts (uav_agent.plan); it keeps ~8 s of the states sent
        self.plans = PlanTracker(cfg.vehicle, sent=400 * cfg.edges)
        self._plan_t: float | None = None  # when the newest plan arrived
        self._plan_capture: float | None = None  # the capture time of the state the newest plan answers
        self._plan_edge = 0  # the edge the newest plan came from
        self._plan_unapplied = False  # the newest plan's first input is not applied yet
        self.commands: list[CommandRecord] | None = [] if record_commands else None
        self.sync_rtts: list[tuple[float, float]] = []  # (t, rtt) of each time-sync sample, with record_commands
        self.u = np.array(cfg.vehicle.u_hover)
        self.mode, self.reason = ONBOARD, Reason.NO_SESSION
        self.cmd: _Cmd | None = None
        self.source = Source.PID
        self._slewing = False
        self._next_control = now
        self._fresh_rx = False
        self.last_row: dict[str, Any] | None = None
        self.rows = 0
        self.refused: str | None = None  # why the flight was refused before it flew (the shell stops and says it)

    # -- the active edge (the one whose command was adopted last) -----------------------------------------
    @property
    def kpi(self) -> KpiMonitor:
        """The active edge's KPI monitor (Eq. 8-10)."""
        return self.peers[self.active].kpi

    @property
    def offset(self) -> float | None:
        """The active edge's time-sync estimate, its clock - the agent's clock."""
        return self.peers[self.active].offset

    @property
    def session_open(self) -> bool:
        """Whether any edge has a session open."""
        return any(peer.session_open for peer in self.peers)

    # -- time --------------------------------------------------------------------------------------
    def mission_time(self, now: float) -> float:
        return now - self.t0

    def done(self, now: float) -> bool:
        """The flight is over: the mission's duration has elapsed, or it was refused before it flew
        (:attr:`refused` says why; the shell then stops with that message)."""
        return self.refused is not None or self.mission_time(now) >= self.cfg.duration

    # -- inbound -----------------------------------------------------------------------------------
    def on_datagram(self, data: bytes, now: float, edge: int = 0) -> None:
        """One datagram from edge ``edge`` (never raises; rejects are counted)."""
        self.stats.inc("datagrams_rx")
        if not 0 <= edge < len(self.peers):
            self.stats.inc("rejected_unknown_edge")
            return
        peer = self.peers[edge]
        try:
            msg = peer.opener.open(data)
        except wire.Rejected as exc:
            self.stats.inc(f"rejected_{exc.reason}")
            return
        self.stats.inc("accepted")
        peer.last_rx = now
        if msg.type == wire.COMMAND:
            self.stats.inc("command_bytes_rx", len(data))
            self._on_command(peer, msg, now)
        elif msg.type == wire.TIME_SYNC:
            b = msg.body
            if "t2" in b and "t3" in b and self._adopt_edge(peer, msg.epoch):
                self.stats.inc("time_sync_rx")
                sample = peer.sync.add(b["t1"], b["t2"], b["t3"], now)
                if sample is not None:
                    if self.commands is not None and edge == 0:
                        self.sync_rtts.append((now, sample.rtt))
                    peer.offset = peer.sync.offset(now)
                    if now - b["t1"] <= peer.kpi.bound(now):
                        peer.last_link_ok = now  # a fast round trip: link and edge alive
                    best = peer.sync.best(now) if self.queue_rtt else None
                    if best is not None and sample.rtt > best.rtt + self.queue_rtt:
                        peer.last_queued = now  # a queue is growing on the path (BridgeSwitch.queue_rtt)
        elif msg.type == wire.WELCOME:
            if msg.body["echo"] != self.sealer.epoch:
                self.stats.inc("commands_wrong_echo")
                return
            self.stats.inc("welcomes_rx")
            self._adopt_edge(peer, msg.epoch)
            if self._refuse(peer, msg.body):
                return
            peer.session_open = True
            rate = msg.body.get("rate_hz")
            if rate and rate > 0:
                peer.kpi.t_exec = 1.0 / rate
        elif msg.type == wire.BYE:
            self.stats.inc("byes_rx")
            if msg.epoch == peer.epoch:
                peer.session_open = False
                peer.next_hello = now

    def _refuse(self, peer: EdgePeer, body: dict[str, Any]) -> bool:
        """Whether the session this welcome opens is refused: the policy cannot work with the edge's horizon
        (``horizon_s``: the plan policy's ``plan_margin + return_reserve`` must be below it). Each edge's welcome is
        judged. Before the edge has ever flown the vehicle the whole flight is refused (:attr:`refused`; the
        agent stops before it flies, as a misconfiguration must); later (an edge restarted with another horizon)
        only that edge is: no state or hello goes to it and its commands are dropped (``commands_refused``) until
        a new incarnation of it speaks."""
        if peer.refused is not None:
            return True
        horizon = body.get("horizon_s")
        problem = None if horizon is None else self.policy.horizon_problem(float(horizon))
        if problem is None:
            return False
        peer.refused, peer.session_open = problem, False
        peer.counters["sessions_refused"] += 1
        self.stats.inc("sessions_refused")
        if not self.policy.engaged and self.refused is None:
            self.refused = (
                f"edge {peer.name or peer.index}: {problem}; lower --plan-margin (or the policy's return_reserve), "
                "or serve the edge with a longer --horizon"
            )
        return True

    def _adopt_edge(self, peer: EdgePeer, epoch: int) -> bool:
        """Track the edge's incarnation; a newer epoch is a new session (k starts over). False if older."""
        adopted = peer.adopt(epoch)
        if adopted is None:  # a new incarnation: its predecessor's command is void
            self.stats.inc("edge_sessions")
            if self.cmd is not None and self.cmd.edge == peer.index:
                self.cmd = None
            return True
        return adopted

    def _on_command(self, peer: EdgePeer, msg: wire.Message, now: float) -> None:
        self.stats.inc("commands_rx")
        peer.counters["commands_rx"] += 1
        b = msg.body
        if b["echo"] != self.sealer.epoch:
            self.stats.inc("commands_wrong_echo")
            return
        if not self._adopt_edge(peer, msg.epoch):
            self.stats.inc("commands_old_epoch")
            return
        if peer.refused is not None:
            self.stats.inc("commands_refused")
            return
        peer.session_open = True
        speed = self._kpi_speed(now)
        verdict, sample = peer.kpi.on_command(now, b, speed, peer.offset)
        if self.commands is not None:
            t_gen = b["t_gen"] - (peer.offset or 0.0)
            self.commands.append(CommandRecord(now, verdict, b["status"], b["solve_ms"], now - b["t_capture"], t_gen))
        if verdict != FRESH:
            self.stats.inc(f"commands_{verdict}")
        else:
            peer.counters["commands_fresh"] += 1
        peer.tick_verdict = verdict
        peer.stale_run = 0 if verdict == FRESH else peer.stale_run + (verdict == STALE)
        if sample is not None:
            peer.tick_sample = sample
        if verdict in (FRESH, STALE):
            self._new_plan(peer, b, now)
        # edge-only is the system without an onboard controller: nothing else can fly, so it applies
        # late (stale) commands too, as an offboard-only UAV would.
        if verdict == FRESH or (verdict == STALE and not self.has_onboard):
            c = self.cmd
            if c is not None and c.edge != peer.index and b["t_capture"] < c.t_capture:
                self.stats.inc("commands_not_freshest")  # another edge answered a newer state
                return
            if c is not None and not c.applied:
                self.stats.inc("commands_superseded")
            u, plan, t_plan = np.array(b["u"]), b.get("plan"), self._t_plan(b)
            self.cmd = _Cmd(u, plan, now, b["t_capture"], b["cmd_seq"], peer.index, t_plan=t_plan)
            peer.counters["commands_adopted"] += 1
            self.active = peer.index
            self._fresh_rx = True

    def _new_plan(self, peer: EdgePeer, b: dict[str, Any], now: float) -> None:
        """A fresh or late command: its plan (time-indexed from its stamps) and the trajectory it predicts,
        unless another edge's plan answers a newer state."""
        if self._plan_capture is not None and b["t_capture"] < self._plan_capture and peer.index != self._plan_edge:
            return
        rows = b.get("plan") or [b["u"]]
        plan = self.plans.on_command(b["state_seq"], self._t_plan(b), rows, b["cmd_seq"], MPC_DT_S, b.get("d"))
        if plan is not None:
            self._plan_t, self._plan_capture, self._plan_edge = now, b["t_capture"], peer.index
            self._plan_unapplied = True

    def _t_plan(self, b: dict[str, Any]) -> float:
        """Mission time from which a command's plan holds: its ``t_mission`` stamp (the mission time of the state
        the edge solved from); an edge that does not stamp it: where the command answers, its capture."""
        t_plan = b.get("t_mission")
        return float(b["t_capture"] - self.t0 if t_plan is None else t_plan)

    def _kpi_speed(self, now: float) -> float:
        """v of Eq. 8-9. ``measured``: |v| from odometry (the paper). ``reference``: the mission's speed
        now, i.e. the speed the edge would fly. ``max`` (default): the larger, so the estimate equals the
        paper's while the edge flies the mission, but does not collapse to 0 while the onboard PID hovers at
        p_home (which would send the UAV back to a still-congested edge and chatter)."""
        measured = float(np.linalg.norm(self.x_meas[3:6]))
        if self.cfg.kpi_speed == "measured":
            return measured
        ref = float(np.linalg.norm(self.cfg.mission.reference(self.mission_time(now)).v))
        return ref if self.cfg.kpi_speed == "reference" else max(measured, ref)

    def on_sinr(self, datagram: bytes, now: float) -> None:
        try:
            value = modem_feed.decode(datagram)
        except ValueError:
            self.stats.inc("sinr_malformed")
            return
        self.stats.inc("sinr_rx")
        if value is None:
            self.stats.inc("sinr_empty")
        self.sinr.on_report(value, now)

    # -- outbound + control --------------------------------------------------------------------------
    def step(self, now: float) -> tuple[list[tuple[int, bytes]], dict[str, Any] | None]:
        """Advance to ``now``: physics, due datagrams (``(edge, datagram)`` pairs), and the control tick if due."""
        out: list[tuple[int, bytes]] = []
        self.vehicle.advance(now)
        self.t_sim = max(self.t_sim, now)
        t = self.mission_time(now)
        x = self.vehicle.odometry(now)
        if x is not None:
            self.x_meas = x
            packed = wire.pack_state(self.x_meas)
            held = wire.pack_input(self.u)  # the input the vehicle held up to this capture (the edge's observer)
            t_meas = min(self.vehicle.measured_at(now), now)  # the measurement's time: the loop age starts there
            t_state = self.mission_time(t_meas)
        for peer in self.peers:
            if x is not None and peer.refused is None:  # to every edge, each with its own clock offset
                body: dict[str, Any] = {"x": packed, "t_capture": t_meas, "t_mission": t_state, "u": held}
                if peer.offset is not None:
                    body["offset"] = peer.offset
                datagram = self.sealer.seal(wire.STATE, body, now)
                self.plans.state_sent(self.sealer.seq, t_state, self.x_meas)
                out.append((peer.index, datagram))
                self.stats.inc("states_tx")
                self.stats.inc("state_bytes_tx", len(datagram))
            if peer.kpi.since_valid(now) > self.cfg.reopen_after and peer.session_open:
                peer.session_open = False  # presumed lost: keep trying to reopen it
            if not peer.session_open and peer.refused is None and now >= peer.next_hello:
                peer.next_hello = now + self.cfg.hello_period
                hello: dict[str, Any] = {"mission": self.cfg.mission.spec()}
                if self.cfg.rate_hz:
                    hello["rate_hz"] = self.cfg.rate_hz
                out.append((peer.index, self.sealer.seal(wire.HELLO, hello, now)))
                self.stats.inc("hellos_tx")
            if now >= peer.next_sync:
                peer.next_sync = now + self.cfg.time_sync_period
                out.append((peer.index, self.sealer.seal(wire.TIME_SYNC, {"t1": now}, now)))
                self.stats.inc("time_sync_tx")
        row = None
        if now >= self._next_control:
            period = 1.0 / self.cfg.control_rate
            self._next_control = max(self._next_control + period, now - period)
            row = self._control(now, t, period)
        return out, row

    def silent_for(self, edge: int, now: float) -> float:
        """Seconds without an authenticated datagram from edge ``edge`` (since the start if none yet)."""
        return self.peers[edge].since_rx(now, self.t_start)

    def kpi_view(self, now: float) -> KpiView:
        """What the switch sees: each link KPI the best over the edges (one edge: exactly its KPIs), so the
        switch opens only when no edge is good; the SINR (one modem) and the newest plan."""
        kpis = [peer.kpi for peer in self.peers]
        heard = [k for k in kpis if k.last_valid_t is not None]  # e_pending is 0 for an edge never heard
        plan = self.plans.plan
        t = self.mission_time(now)
        return KpiView(
            now=now,
            e_window=_best(k.e_window for k in kpis),
            e_short=_best(k.e_short for k in kpis),
            e_pending=min((k.e_pending(now) for k in heard), default=0.0),
            since_fresh=min(k.since_fresh(now) for k in kpis),
            since_valid=min(k.since_valid(now) for k in kpis),
            info_age=min(k.info_age(now) for k in kpis),
            sinr_db=self.sinr.current(now),
            sinr_status=self.sinr.status(now),
            fresh_rx=self._fresh_rx,
            since_link_ok=min(peer.since_link_ok(now) for peer in self.peers),
            since_plan=math.inf if self._plan_t is None else now - self._plan_t,
            plan_deviation=None if plan is None else plan.deviation(t, self.x_meas),
            plan_remaining=0.0 if plan is None else plan.remaining(t),
            stake=self._stake(t),
            stale_run=min(peer.stale_run for peer in self.peers),
        )

    def _stake(self, t: float) -> float:
        if not self.cfg.policy.kind.needs_stake:
            return 0.0
        return math.inf if self.forecast is None else self.forecast.stake(t)

    def _control(self, now: float, t: float, period: float) -> dict[str, Any]:
        view = self.kpi_view(now)
        decision = self.policy.update(now, view)
        self._fresh_rx = False
        if decision.mode != self.mode:
            if decision.mode == ONBOARD:
                self.stats.inc("switches_to_onboard")
                self.fallback.engage(t, self.x_meas[:3])
            else:
                self.fallback.release()
                self.stats.inc("edge_engagements" if decision.reason == Reason.ENGAGED else "switches_to_edge")
        self.mode, self.reason = decision.mode, decision.reason
        ref = self.cfg.mission.reference(t)  # computed once per tick: the log's, and the PID's without zones
        target = self.fallback.reference(t, ref) if self.mode == ONBOARD else self.fallback.route(t, ref)
        u_pid = self.pid.update(period, self.x_meas, target)  # hot standby: runs every tick
        if self.pid.filtered:
            self.stats.inc("ticks_safety_filter")
        u_target, source = u_pid, Source.PID
        driver: int | None = None
        if self.mode == EDGE:
            u_target, source = self._plan_input(t, u_pid) if self.flies_plan else self._edge_input(now, t, view, u_pid)
            if source in (Source.MPC, Source.PLAN):
                driver = self._plan_edge if self.flies_plan else (self.cmd.edge if self.cmd is not None else None)
                if driver is not None:
                    self.peers[driver].counters["ticks_driven"] += 1
        family_changed = source.onboard != self.source.onboard
        if family_changed:
            self._slewing = True
        if self._slewing:
            step = np.array(SLEW) * period
            u_new = self.u + np.clip(u_target - self.u, -step, step)
            if np.all(np.abs(u_target - u_new) < 1e-9):
                self._slewing = False
        else:
            u_new = u_target
        p = self.cfg.vehicle
        self.u = np.clip(u_new, p.u_min, p.u_max)
        self.vehicle.setpoint(self.u, now)
        self.plans.input_applied(t, self.u)
        self.source = source
        self.stats.inc("ticks")
        self.stats.inc("ticks_edge" if self.mode == EDGE else "ticks_onboard")
        if source == Source.PLAN:
            self.stats.inc("ticks_plan")
        elif source == Source.PID_FILL:
            self.stats.inc("ticks_pid_fill")
        return self._row(now, t, view, ref, target, source, driver)

    @property
    def flies_plan(self) -> bool:
        """The ``plan`` policy flies the edge's plan through gaps, time-indexed, for as long as it judges it
        trustworthy (plan deviation and plan remaining), instead of the PID after the stale bound."""
        return self.cfg.policy.flies_plan

    def _plan_input(self, t: float, u_pid: Vec) -> tuple[Vec, Source]:
        """The newest plan's input for mission time ``t`` (the first input of a new plan counts as the command
        applied); the hot-standby PID where no plan covers ``t``."""
        plan = self.plans.plan
        u = None if plan is None else plan.input_at(t)
        if plan is None or u is None:
            return u_pid, Source.PID_FILL
        if self._plan_unapplied:
            self._plan_unapplied = False
            self.stats.inc("commands_applied")
            return u, Source.MPC
        return u, Source.PLAN

    def _bridges(self, c: _Cmd, view: KpiView) -> bool:
        """Whether ``c``'s plan may bridge the gap after it (a ``bridges_gaps`` policy): the flight still keeps to
        the newest plan's prediction: within the policy's ``bridge_deviation``, or within what the onboard PID
        would be off on this part of the mission (the stake), if that is more: where the PID is worse, a plan a
        little off is still the better controller. ``c`` was fresh when it arrived (with an onboard controller
        only fresh commands are adopted: :meth:`_on_command`), and a run of stale commands, a congested uplink,
        takes the switch onboard (:class:`uav_agent.switch.BridgeSwitch`). Never while a queue grows on the path
        of ``c``'s edge (a time-sync round trip ``queue_rtt`` slower than that link's best within the last
        QUEUE_MEMORY_S): the plan then answers an ever older state, and a congestion outlasts it."""
        if self.queue_rtt and self.peers[c.edge].since_queued(view.now) <= QUEUE_MEMORY_S:
            return False
        bound = max(getattr(self.policy, "bridge_deviation", math.inf), view.stake)  # the tick's view: no second
        return view.plan_deviation is None or view.plan_deviation <= bound  # prediction or forecast lookup

    @property
    def has_onboard(self) -> bool:
        """False for the ``edge-only`` baseline: no onboard controller, not even to fill gaps."""
        return self.cfg.policy.has_onboard

    def _edge_input(self, now: float, t: float, view: KpiView, u_pid: Vec) -> tuple[Vec, Source]:
        """The newest command's plan at mission time ``t``, time-indexed by its stamp; then a gap filler; never a
        re-applied command.

        The command's first input ("mpc") holds over its own stage; the plan's later inputs ("plan") follow on
        time. With an onboard controller they are played while the command's state is younger than the stale
        bound and the hot-standby PID fills the gap ("pid_fill"). ``edge-only`` has no onboard controller: it
        plays the whole plan, however old, as the edge meant it, then gives the LLC its neutral setpoint, a
        level hover input ("hover"). A command without a plan holds over its own period (plus half a period of
        jitter) from its arrival."""
        c = self.cmd
        if self.has_onboard:
            fill, fill_source, plan_age_limit = u_pid, Source.PID_FILL, self.peers[self.active].kpi.bound(now)
            if c is not None and self.cfg.policy.kind.bridges_gaps and self._bridges(c, view):
                plan_age_limit = math.inf  # a command fresh on arrival, the flight on its plan: the plan bridges
        else:
            fill, fill_source, plan_age_limit = np.array(self.cfg.vehicle.u_hover, dtype=float), Source.HOVER, math.inf
        if c is None:
            return fill, fill_source
        first = not c.applied
        if c.plan:
            j = c.stage(t)
            if j >= len(c.plan) or (j > 0 and not first and now - c.t_capture > plan_age_limit):
                return fill, fill_source
        elif first or now - c.t_arrival < HOLD_PERIODS * self.peers[c.edge].kpi.t_exec:
            j = 0  # its own period (+ jitter margin; the tick is faster than commands)
        else:
            return fill, fill_source
        if first:
            c.applied = True
            self.stats.inc("commands_applied")
        if j == 0 or not c.plan:
            return c.u, Source.MPC
        return np.array(c.plan[j], dtype=float), Source.MPC if first else Source.PLAN

    def _row(
        self, now: float, t: float, view: KpiView, ref: Reference, target: Reference, source: Source, driver: int | None
    ) -> dict[str, Any]:
        x = self.vehicle.truth()
        active = self.peers[self.active]
        s = active.tick_sample
        row = {
            "t": t,
            "unix_t": now - self.cfg.clock_offset,
            "px": x[0],
            "py": x[1],
            "pz": x[2],
            "ref_x": ref.p[0],
            "ref_y": ref.p[1],
            "ref_z": ref.p[2],
            "vx": x[3],
            "vy": x[4],
            "vz": x[5],
            "mode": self.mode,
            "reason": self.reason,
            "thrust": self.u[0],
            "roll": self.u[1],
            "pitch": self.u[2],
            "e_window": view.e_window,
            "sinr_db": view.sinr_db,
            "error_m": float(np.linalg.norm(x[:3] - ref.p)),
            "target_x": target.p[0],
            "target_y": target.p[1],
            "target_z": target.p[2],
            "u_source": source,
            "verdict": active.tick_verdict,
            "e_short": view.e_short,
            "e_pending": view.e_pending,
            "offset": self.offset,
            "since_fresh": view.since_fresh,
            "plan_deviation": view.plan_deviation,
            "plan_remaining": view.plan_remaining if self.plans.plan is not None else None,
            "edge": driver,
        }
        d = self.plans.plan.d if self.plans.plan is not None else None  # the newest plan's disturbance estimate
        row.update(zip(DISTURBANCE_NAMES, (None,) * ND if d is None else (float(v) for v in d)))
        row.update(l_c=None, l_d=None, l_loop=None, k=None, e_c=None, e_d=None, e=None, cmd_seq=None)
        if s is not None:
            row.update(l_c=s.l_c, l_d=s.l_d, l_loop=s.l_loop, k=s.k, e_c=s.e_c, e_d=s.e_d, e=s.e, cmd_seq=s.cmd_seq)
        for peer in self.peers:
            peer.tick_sample, peer.tick_verdict = None, None
        self.last_row = row
        self.rows += 1
        return row

    def bye(self, now: float) -> bytes:
        return self.sealer.seal(wire.BYE, {}, now)

    def summary(self) -> dict[str, Any]:
        return {
            "policy": self.cfg.policy.name,
            "uav_id": self.cfg.uav_id,
            "epoch": self.sealer.epoch,
            "edges": [peer.summary() for peer in self.peers],
        }


def _best(values: Any) -> float | None:
    """The smallest of the known values (None if none is known)."""
    known = [v for v in values if v is not None]
    return min(known) if known else None
