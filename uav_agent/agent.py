"""The UAV agent core, sans-IO: the vehicle, the KPI monitor, the switch, the PID and the planner, tied
together. The asyncio shell (:mod:`uav_agent.client`) and the virtual-time harness (:mod:`uav_agent.harness`)
drive the same :class:`AgentCore`:

* ``on_datagram(data, now)``: an edge datagram (welcome, command, time_sync reply, bye);
* ``on_sinr(datagram, now)``: a modem feed datagram;
* ``step(now) -> (datagrams to send, telemetry row or None)``: advances the vehicle to ``now``, sends what is
  due (hello until welcomed, state at the sensor rate, time-sync requests), and at each control tick runs the
  switch and applies an input.

What is applied in ``edge`` mode: a fresh command, over its own period (plus half a period of jitter); then, if
the command carried
the MPC's ``plan``, the plan's next inputs while the command's state is younger than the stale bound; then
the hot-standby PID. A command is never re-applied just because nothing newer came. Every change of the
input's source goes through a slew-rate limiter (bumpless transfer both ways).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uav_agent.kpi import FRESH, STALE, STALE_BOUND_S, KpiMonitor, KpiSample
from uav_agent.pid import PositionPid
from uav_agent.plan import PlanTracker
from uav_agent.planner import FallbackPlanner
from uav_agent.sim import VICON_ATT_STD, VICON_POS_STD, VICON_VEL_STD, Odometry, SimVehicle, Vehicle, Wind
from uav_agent.sinr import SILENT_TIMEOUT_S, SinrMonitor
from uav_agent.switch import DEFAULT_POLICY, EDGE, ONBOARD, KpiView, default_fallback, make_policy
from uav_agent.vehicle import VehicleIO
from uavedge import modem_feed, wire
from uavedge.arrays import Vec
from uavedge.clock import TimeSyncFilter
from uavedge.missions import Circle, Mission, Reference
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE, MPC_DT_S, VehicleParams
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
    "state_bytes_tx",
    "command_bytes_rx",
)

KPI_SPEEDS = ("measured", "reference", "max")  # v of Eq. 8-9, see AgentCore._kpi_speed
HOLD_PERIODS = 1.5  # a command covers its own period plus half a period of arrival jitter
SLEW = (40.0, 3.0, 3.0)  # bumpless-transfer rate limits: thrust m/s^2 per s, roll and pitch rad/s


@dataclass
class AgentConfig:
    uav_id: str = "uav1"
    mission: Mission = field(default_factory=Circle)
    policy: str = DEFAULT_POLICY
    policy_opts: dict[str, Any] = field(default_factory=dict)
    fallback: str | None = None  # None: default_fallback(policy, mission)
    duration: float = 60.0  # mission seconds, then stop
    start_at: float | None = None  # mission t = 0 at this time on the agent's clock (None: at start)
    clock_offset: float = 0.0  # the agent's clock = unix time + clock_offset
    sensor_rate: float = 50.0
    control_rate: float = 50.0
    latency: str = "loop"
    kpi_speed: str = "max"  # v of Eq. 8-9: measured | reference | max (see _kpi_speed)
    stale_bound: float = STALE_BOUND_S
    t_exec: float = MPC_DT_S
    sinr_enabled: bool = False
    sinr_timeout: float = SILENT_TIMEOUT_S
    hello_period: float = 1.0
    time_sync_period: float = 0.1  # 10 Hz: time sync and the link's liveness evidence
    reopen_after: float = 1.0  # no command for this long: the session is presumed lost, say hello
    rate_hz: float | None = None  # command rate asked for in hello
    wind: Wind | None = None
    pos_noise: float = VICON_POS_STD
    vel_noise: float = VICON_VEL_STD
    att_noise: float = VICON_ATT_STD
    seed: int | None = None
    vehicle: VehicleParams = CRAZYFLIE  # what the onboard PID and the input bounds assume (the model)
    plant: VehicleParams | None = None  # the simulated vehicle's true parameters (None: exactly the model)
    physics_hz: float = 400.0


@dataclass
class _Cmd:
    u: Vec
    plan: list[list[float]] | None
    t_arrival: float
    t_capture: float
    cmd_seq: int
    applied: bool = False


@dataclass(frozen=True)
class CommandRecord:
    """One received command as the agent judged it (kept only with ``record_commands``; benches read them)."""

    t_arrival: float
    verdict: str
    status: str
    solve_ms: float
    l_loop: float


def sim_vehicle(cfg: AgentConfig, now: float) -> SimVehicle:
    """The simulated vehicle of ``cfg``: hovering at the mission's start, the plant's parameters and wind."""
    x0 = hover_state(cfg.mission.reference(0.0).p)
    t0 = now if cfg.start_at is None else cfg.start_at  # mission time 0 on the agent's clock
    vehicle = Vehicle(x0, cfg.plant or cfg.vehicle, cfg.wind, physics_hz=cfg.physics_hz, seed=cfg.seed, t0=now - t0)
    odom = Odometry(cfg.sensor_rate, cfg.pos_noise, cfg.vel_noise, cfg.att_noise, seed=cfg.seed)
    return SimVehicle(vehicle, odom, now, t0)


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
        self.sealer = wire.Sealer(key, cfg.uav_id, epoch if epoch is not None else wire.epoch_at(now))
        self.opener = wire.Opener(key, wire.EDGE_TO_UAV)
        self.stats = Stats("uav", COUNTERS)
        self.kpi = KpiMonitor(cfg.t_exec, latency=cfg.latency, stale_bound=cfg.stale_bound)
        self.sync = TimeSyncFilter()
        self.sinr = SinrMonitor(cfg.sinr_enabled, cfg.sinr_timeout, start=now)
        self.policy = make_policy(cfg.policy, **cfg.policy_opts)
        self.planner = FallbackPlanner(cfg.mission, cfg.fallback or default_fallback(cfg.policy, cfg.mission))
        self.pid = PositionPid(p=cfg.vehicle)
        self.t0 = now if cfg.start_at is None else cfg.start_at
        self.vehicle: VehicleIO = vehicle if vehicle is not None else sim_vehicle(cfg, now)
        self.x_meas: Vec = hover_state(cfg.mission.reference(0.0).p)  # until the first measurement
        # the flight starts onboard: the fallback target applies until the edge engages (hold: hover at the start)
        self.planner.engage(0.0, self.x_meas[:3])
        self.t_sim = now
        self.plans = PlanTracker(cfg.vehicle)  # the newest command's plan and what it predicts (uav_agent.plan)
        self._plan_t: float | None = None  # when the newest plan arrived
        self._plan_first: int | None = None  # cmd_seq of a plan whose first input is not applied yet
        self.commands: list[CommandRecord] | None = [] if record_commands else None
        self.sync_rtts: list[tuple[float, float]] = []  # (t, rtt) of each time-sync sample, with record_commands
        self.u = np.array(cfg.vehicle.u_hover)
        self.mode, self.reason = ONBOARD, Reason.NO_SESSION
        self.offset: float | None = None  # time-sync estimate, edge clock - agent clock
        self.edge_epoch: int | None = None
        self.session_open = False
        self.cmd: _Cmd | None = None
        self.source = Source.PID
        self._slewing = False
        self._next_control = now
        self._next_sync = now
        self._next_hello = now
        self._fresh_rx = False
        self._last_link_ok: float | None = None
        self._tick_sample: KpiSample | None = None
        self._tick_verdict: str | None = None
        self.last_row: dict[str, Any] | None = None
        self.rows = 0

    # -- time --------------------------------------------------------------------------------------
    def mission_time(self, now: float) -> float:
        return now - self.t0

    def done(self, now: float) -> bool:
        return self.mission_time(now) >= self.cfg.duration

    # -- inbound -----------------------------------------------------------------------------------
    def on_datagram(self, data: bytes, now: float) -> None:
        """One datagram from the edge (never raises; rejects are counted)."""
        self.stats.inc("datagrams_rx")
        try:
            msg = self.opener.open(data)
        except wire.Rejected as exc:
            self.stats.inc(f"rejected_{exc.reason}")
            return
        self.stats.inc("accepted")
        if msg.type == wire.COMMAND:
            self.stats.inc("command_bytes_rx", len(data))
            self._on_command(msg, now)
        elif msg.type == wire.TIME_SYNC:
            b = msg.body
            if "t2" in b and "t3" in b and self._adopt_edge(msg.epoch):
                self.stats.inc("time_sync_rx")
                sample = self.sync.add(b["t1"], b["t2"], b["t3"], now)
                if sample is not None:
                    if self.commands is not None:
                        self.sync_rtts.append((now, sample.rtt))
                    self.offset = self.sync.offset(now)
                    if now - b["t1"] <= self.cfg.stale_bound:
                        self._last_link_ok = now  # a fast round trip: link and edge alive
        elif msg.type == wire.WELCOME:
            if msg.body["echo"] != self.sealer.epoch:
                self.stats.inc("commands_wrong_echo")
                return
            self.stats.inc("welcomes_rx")
            self._adopt_edge(msg.epoch)
            self.session_open = True
            rate = msg.body.get("rate_hz")
            if rate and rate > 0:
                self.kpi.t_exec = 1.0 / rate
        elif msg.type == wire.BYE:
            self.stats.inc("byes_rx")
            if msg.epoch == self.edge_epoch:
                self.session_open = False
                self._next_hello = now

    def _adopt_edge(self, epoch: int) -> bool:
        """Track the edge incarnation; a newer epoch is a new session (k starts over). False if older."""
        if self.edge_epoch == epoch:
            return True
        if self.edge_epoch is not None and epoch < self.edge_epoch:
            return False
        self.edge_epoch = epoch
        self.kpi.reset_session()
        self.cmd = None
        self.sync = TimeSyncFilter()  # a new edge may run on another host: its clock offset starts over
        self.offset = None
        self.stats.inc("edge_sessions")
        return True

    def _on_command(self, msg: wire.Message, now: float) -> None:
        self.stats.inc("commands_rx")
        b = msg.body
        if b["echo"] != self.sealer.epoch:
            self.stats.inc("commands_wrong_echo")
            return
        if not self._adopt_edge(msg.epoch):
            self.stats.inc("commands_old_epoch")
            return
        self.session_open = True
        speed = self._kpi_speed(now)
        verdict, sample = self.kpi.on_command(now, b, speed, self.offset)
        if self.commands is not None:
            self.commands.append(CommandRecord(now, verdict, b["status"], b["solve_ms"], now - b["t_capture"]))
        if verdict != FRESH:
            self.stats.inc(f"commands_{verdict}")
        self._tick_verdict = verdict
        if sample is not None:
            self._tick_sample = sample
        if verdict in (FRESH, STALE):
            self._new_plan(b, now)
        # edge-only is the system without an onboard controller: nothing else can fly, so it applies
        # late (stale) commands too, as an offboard-only UAV would.
        if verdict == FRESH or (verdict == STALE and not self.has_onboard):
            if self.cmd is not None and not self.cmd.applied:
                self.stats.inc("commands_superseded")
            self.cmd = _Cmd(np.array(b["u"]), b.get("plan"), now, b["t_capture"], b["cmd_seq"])
            self._fresh_rx = True

    def _new_plan(self, b: dict[str, Any], now: float) -> None:
        """A fresh or late command: its plan (time-indexed from its stamps) and the trajectory it predicts."""
        rows = b.get("plan") or [b["u"]]
        t_plan = b.get("t_mission")
        if t_plan is None:  # an edge that does not stamp the plan: it starts where the command answers
            t_plan = b["t_capture"] - self.t0
        plan = self.plans.on_command(b["state_seq"], float(t_plan), rows, b["cmd_seq"], self.kpi.t_exec)
        if plan is not None:
            self._plan_t, self._plan_first = now, b["cmd_seq"]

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
    def step(self, now: float) -> tuple[list[bytes], dict[str, Any] | None]:
        """Advance to ``now``: physics, due datagrams, and the control tick if due."""
        out: list[bytes] = []
        self.vehicle.advance(now)
        self.t_sim = max(self.t_sim, now)
        t = self.mission_time(now)
        x = self.vehicle.odometry(now)
        if x is not None:
            self.x_meas = x
            body = {"x": wire.pack_state(self.x_meas), "t_capture": now, "t_mission": t}
            off = self.offset
            if off is not None:
                body["offset"] = off
            datagram = self.sealer.seal(wire.STATE, body, now)
            self.plans.state_sent(self.sealer.seq, t, self.x_meas)
            out.append(datagram)
            self.stats.inc("states_tx")
            self.stats.inc("state_bytes_tx", len(datagram))
        if self.kpi.since_valid(now) > self.cfg.reopen_after and self.session_open:
            self.session_open = False  # presumed lost: keep trying to reopen it
        if not self.session_open and now >= self._next_hello:
            self._next_hello = now + self.cfg.hello_period
            body = {"mission": self.cfg.mission.spec()}
            if self.cfg.rate_hz:
                body["rate_hz"] = self.cfg.rate_hz
            out.append(self.sealer.seal(wire.HELLO, body, now))
            self.stats.inc("hellos_tx")
        if now >= self._next_sync:
            self._next_sync = now + self.cfg.time_sync_period
            out.append(self.sealer.seal(wire.TIME_SYNC, {"t1": now}, now))
            self.stats.inc("time_sync_tx")
        row = None
        if now >= self._next_control:
            period = 1.0 / self.cfg.control_rate
            self._next_control = max(self._next_control + period, now - period)
            row = self._control(now, t, period)
        return out, row

    def kpi_view(self, now: float) -> KpiView:
        k = self.kpi
        plan = self.plans.plan
        t = self.mission_time(now)
        return KpiView(
            now=now,
            e_window=k.e_window,
            e_short=k.e_short,
            e_pending=k.e_pending(now),
            since_fresh=k.since_fresh(now),
            since_valid=k.since_valid(now),
            info_age=k.info_age(now),
            sinr_db=self.sinr.current(now),
            sinr_status=self.sinr.status(now),
            fresh_rx=self._fresh_rx,
            since_link_ok=math.inf if self._last_link_ok is None else now - self._last_link_ok,
            since_plan=math.inf if self._plan_t is None else now - self._plan_t,
            plan_deviation=None if plan is None else plan.deviation(t, self.x_meas),
            plan_remaining=0.0 if plan is None else plan.remaining(t),
        )

    def _control(self, now: float, t: float, period: float) -> dict[str, Any]:
        view = self.kpi_view(now)
        decision = self.policy.update(now, view)
        self._fresh_rx = False
        if decision.mode != self.mode:
            if decision.mode == ONBOARD:
                self.stats.inc("switches_to_onboard")
                self.planner.engage(t, self.x_meas[:3])
            else:
                self.planner.release()
                self.stats.inc("edge_engagements" if decision.reason == Reason.ENGAGED else "switches_to_edge")
        self.mode, self.reason = decision.mode, decision.reason
        ref = self.cfg.mission.reference(t)  # computed once per tick: the PID's target on the edge, and the log's
        target = self.planner.reference(t) if self.mode == ONBOARD else ref
        u_pid = self.pid.update(period, self.x_meas, target)  # hot standby: runs every tick
        u_target, source = u_pid, Source.PID
        if self.mode == EDGE:
            u_target, source = self._plan_input(t, u_pid) if self.flies_plan else self._edge_input(now, u_pid)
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
        return self._row(now, t, view, ref, target, source)

    @property
    def flies_plan(self) -> bool:
        """The ``plan`` policy flies the edge's plan through gaps, time-indexed, for as long as it judges it
        trustworthy (plan deviation and plan remaining), instead of the PID after the stale bound."""
        return self.cfg.policy == "plan"

    def _plan_input(self, t: float, u_pid: Vec) -> tuple[Vec, Source]:
        """The newest plan's input for mission time ``t`` (the first input of a new plan counts as the command
        applied); the hot-standby PID where no plan covers ``t``."""
        plan = self.plans.plan
        u = None if plan is None else plan.input_at(t)
        if plan is None or u is None:
            return u_pid, Source.PID_FILL
        if self._plan_first == plan.cmd_seq:
            self._plan_first = None
            self.stats.inc("commands_applied")
            return u, Source.MPC
        return u, Source.PLAN

    @property
    def has_onboard(self) -> bool:
        """False for the ``edge-only`` baseline: no onboard controller, not even to fill gaps."""
        return self.cfg.policy != "edge-only"

    def _edge_input(self, now: float, u_pid: Vec) -> tuple[Vec, Source]:
        """The newest command over its own period, then its plan, then a gap filler; never a re-applied command.

        With an onboard controller, the plan is played while the command's state is younger than the stale
        bound and the hot-standby PID fills the gap ("pid_fill"). ``edge-only`` has no onboard controller: it
        plays the whole plan, however old, as the edge meant it, then gives the LLC its neutral setpoint, a
        level hover input ("hover")."""
        c = self.cmd
        if self.has_onboard:
            fill, fill_source, plan_age_limit = u_pid, Source.PID_FILL, self.cfg.stale_bound
        else:
            fill, fill_source, plan_age_limit = np.array(self.cfg.vehicle.u_hover, dtype=float), Source.HOVER, math.inf
        if c is None:
            return fill, fill_source
        age = now - c.t_arrival
        if not c.applied:
            c.applied = True
            self.stats.inc("commands_applied")
            return c.u, Source.MPC
        if age < HOLD_PERIODS * self.kpi.t_exec:
            return c.u, Source.MPC  # still within its own period (+ jitter margin; the tick is faster than commands)
        if c.plan and now - c.t_capture <= plan_age_limit:
            j = int(age / self.kpi.t_exec)
            if j < len(c.plan):
                return np.array(c.plan[j], dtype=float), Source.PLAN
        return fill, fill_source

    def _row(
        self, now: float, t: float, view: KpiView, ref: Reference, target: Reference, source: Source
    ) -> dict[str, Any]:
        x = self.vehicle.truth()
        s = self._tick_sample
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
            "verdict": self._tick_verdict,
            "e_short": view.e_short,
            "e_pending": view.e_pending,
            "offset": self.offset,
            "since_fresh": view.since_fresh,
            "plan_deviation": view.plan_deviation,
            "plan_remaining": view.plan_remaining if self.plans.plan is not None else None,
        }
        row.update(l_c=None, l_d=None, l_loop=None, k=None, e_c=None, e_d=None, e=None, cmd_seq=None)
        if s is not None:
            row.update(l_c=s.l_c, l_d=s.l_d, l_loop=s.l_loop, k=s.k, e_c=s.e_c, e_d=s.e_d, e=s.e, cmd_seq=s.cmd_seq)
        self._tick_sample = None
        self._tick_verdict = None
        self.last_row = row
        self.rows += 1
        return row

    def bye(self, now: float) -> bytes:
        return self.sealer.seal(wire.BYE, {}, now)

    def summary(self) -> dict[str, Any]:
        return {"policy": self.cfg.policy, "uav_id": self.cfg.uav_id, "epoch": self.sealer.epoch}
