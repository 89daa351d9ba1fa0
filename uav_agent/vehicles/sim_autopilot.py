"""``uavedge uav sim-autopilot``: our simulated vehicle behind a MAVLink endpoint, as a PX4 (or ArduPilot)
autopilot in offboard (guided) mode would be, so ``uav fly --vehicle mavlink:...`` flies the whole loop with
real MAVLink messages in between.

:class:`SimAutopilot` is sans-IO: the simulator of :mod:`uav_agent.vehicles.sim` (built by
:func:`uav_agent.agent.sim_vehicle`, so the same seed gives the same noise and wind as ``uav fly``), the
frames of :mod:`uav_agent.vehicles.mavlink` and a :class:`~uav_agent.vehicles.mavlink.MavlinkCodec`.

* ``receive(data, now)``: SET_ATTITUDE_TARGET is checked as the autopilots check it (addressed to us, attitude
  and thrust used with the three body rates ignored, a finite unit quaternion; ArduPilot's test is
  | |q| - 1 | <= 1e-3), converted back to our frame (:func:`~uav_agent.vehicles.mavlink.quaternion_to_attitude`, the
  thrust through the hover parameter) and applied from ``now`` on; PARAM_REQUEST_READ is answered for the
  hover thrust (and GUID_OPTIONS as ArduPilot); SET_MESSAGE_INTERVAL is acknowledged. A setpoint older than
  the newest (its time_boot_ms) is never applied. Anything malformed, unsigned or badly signed (with
  signing on) is counted, never raised.
* ``step(now)``: the physics up to ``now``, a HEARTBEAT at 1 Hz, the odometry at the sensor rate in NED
  (ODOMETRY with the velocity in the body frame, as PX4 sends it with child_frame_id = BODY_FRD; or
  LOCAL_POSITION_NED + ATTITUDE, as ArduPilot streams them). Without a setpoint for ``offboard_timeout``
  (PX4's COM_OF_LOSS_T, 1 s by default), and before the first one, the vehicle holds its position with the
  onboard PID (:class:`uav_agent.pid.PositionPid`), as the autopilots' failsafe would.
* ``latency``: the odometry leaves that long after it was measured, stamped with the measurement's time (as a
  real autopilot's estimator output lags its sensors); :meth:`SimAutopilot.next_due` says when the next one
  is due, so the shell sends it on time (a late wake-up of this process, on a loaded machine, adds to it:
  ``odometry_lag_us`` sums the delays as sent, from the stamps; divided by ``odometry_tx`` it is the mean).
* TIMESYNC is answered as PX4 answers it (``mavlink_timesync.cpp``): a request (``tc1 = 0``) gets ``tc1`` = the
  time since boot in ns at receipt, ``ts1`` echoed; the odometry stamps (``time_usec``, ``time_boot_ms``) are on
  that same clock.

:func:`run_sim_autopilot` is the asyncio shell: one :class:`uav_agent.vehicles.drivers.UdpTransport`, a ticker at the
sensor rate, clean stop on SIGTERM/SIGINT with a ``{"event": "stats", "service": "sim-autopilot", ...}`` line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import Any

import numpy as np

from uav_agent.agent import sim_vehicle
from uav_agent.config import AgentConfig
from uav_agent.pid import PositionPid
from uav_agent.vehicles.conventions import thrust_from_command
from uav_agent.vehicles.drivers import UdpTransport
from uav_agent.vehicles.mavlink import (
    GUIDED_OPTIONS_PARAM,
    GUIDED_THRUST_AS_THRUST,
    HOVER_PARAMS,
    TYPE_MASK_ATTITUDE_THRUST,
    Endpoint,
    MavlinkCodec,
    ned_from_state,
    quat_to_matrix,
    quaternion_to_attitude,
    require_pymavlink,
    signing_time,
)
from uav_agent.vehicles.sim import SimVehicle
from uavedge.missions import Reference
from uavedge.runtime import on_stop_signals

log = logging.getLogger("uav_agent.vehicles.sim_autopilot")

ODOMETRY_FORMS = ("odometry", "local-position")
DEFAULT_HOVER = {"px4": 0.5, "ardupilot": 0.35}  # MPC_THR_HOVER and MOT_THST_HOVER defaults
CUSTOM_MODE = {"px4": 6 << 16, "ardupilot": 4}  # PX4 main mode OFFBOARD; ArduPilot Copter mode GUIDED
COUNTERS = (
    "setpoints_rx",
    "setpoints_applied",
    "setpoints_rejected",
    "setpoints_stale",
    "setpoints_not_for_us",
    "heartbeats_rx",
    "heartbeats_tx",
    "odometry_tx",
    "params_tx",
    "params_unknown",
    "commands_rx",
    "failsafe_holds",
    "timesync_replies_tx",
    "odometry_lag_us",
)
MAX_LATENCY_S = 1.0


class SimAutopilot:
    """A simulated autopilot speaking MAVLink (sans-IO). ``kind`` is ``px4`` or ``ardupilot`` (the HEARTBEAT's
    autopilot field, the hover parameter's name, the default odometry form)."""

    HEARTBEAT_PERIOD_S = 1.0

    def __init__(
        self,
        vehicle: SimVehicle,
        now: float,
        *,
        kind: str = "px4",
        hover_thrust: float | None = None,
        odometry: str | None = None,
        signing_key: bytes | None = None,
        guided_options: int = GUIDED_THRUST_AS_THRUST,
        offboard_timeout: float = 1.0,
        latency: float = 0.0,
        system: int = 1,
        component: int = 1,
    ) -> None:
        m = require_pymavlink()
        if not 0 <= latency <= MAX_LATENCY_S:
            raise ValueError(f"latency: between 0 and {MAX_LATENCY_S:g} s, got {latency}")
        if kind not in HOVER_PARAMS:
            raise ValueError(f"autopilot: expected px4 or ardupilot, got {kind!r}")
        self.m = m
        self.kind = kind
        self.vehicle = vehicle
        self.params = vehicle.vehicle.p
        self.hover = DEFAULT_HOVER[kind] if hover_thrust is None else hover_thrust
        if not 0 < self.hover <= 1:
            raise ValueError(f"hover thrust: a normalised thrust in (0, 1], got {self.hover}")
        self.odometry_form = odometry or ("odometry" if kind == "px4" else "local-position")
        if self.odometry_form not in ODOMETRY_FORMS:
            raise ValueError(f"odometry: expected one of {', '.join(ODOMETRY_FORMS)}, got {self.odometry_form!r}")
        self.guided_options = guided_options
        self.offboard_timeout = offboard_timeout
        self.system, self.component = system, component
        self.stats: Counter[str] = Counter(dict.fromkeys(COUNTERS, 0))
        self.codec = MavlinkCodec(system, component, self.stats, signing_key, signing_time(now))
        self.t0 = now
        self._next_heartbeat = now
        self._last_setpoint: float | None = None
        self._last_sp_ms: dict[tuple[int, int], int] = {}
        self._hold_pid = PositionPid(p=self.params)
        self._hold_target: np.ndarray | None = None
        self._last_hold_t = now
        self._queue: list[bytes] = []
        self.latency = latency
        self._delayed: deque[tuple[float, float, np.ndarray]] = deque()  # (measured, due, state) not sent yet
        self._engage_hold(now, lost=False)  # hold where it starts until the first setpoint

    # -- state -------------------------------------------------------------------------------------
    @property
    def offboard(self) -> bool:
        """True while setpoints arrive (PX4 OFFBOARD / ArduPilot GUIDED under the companion's control)."""
        return self._hold_target is None

    def _engage_hold(self, now: float, lost: bool = True) -> None:
        self._hold_target = np.array(self.vehicle.truth()[:3], dtype=float)
        self._hold_pid.reset()
        self._last_hold_t = now
        if lost:
            self.stats["failsafe_holds"] += 1

    def _boot_ms(self, now: float) -> int:
        return int((now - self.t0) * 1000) & 0xFFFFFFFF

    # -- inbound -----------------------------------------------------------------------------------
    def receive(self, data: bytes, now: float) -> bool:
        """One datagram (never raises; rejects are counted). True if it held a good message."""
        msgs = self.codec.decode(data)
        for msg in msgs:
            kind = msg.get_type()
            if kind == "SET_ATTITUDE_TARGET":
                self._on_setpoint(msg, now)
            elif kind == "HEARTBEAT":
                self.stats["heartbeats_rx"] += 1
            elif kind == "PARAM_REQUEST_READ":
                self._on_param_request(msg)
            elif kind == "COMMAND_LONG":
                self._on_command(msg)
            elif kind == "TIMESYNC" and msg.tc1 == 0:  # a request: our boot time in ns at receipt (never 0)
                reply = self.m.MAVLink_timesync_message(max(int((now - self.t0) * 1e9), 1), msg.ts1)
                self._queue.append(self.codec.encode(reply))
                self.stats["timesync_replies_tx"] += 1
        return bool(msgs)

    def _for_us(self, msg: Any) -> bool:
        return msg.target_system in (0, self.system) and msg.target_component in (0, self.component)

    def _on_setpoint(self, msg: Any, now: float) -> None:
        self.stats["setpoints_rx"] += 1
        if not self._for_us(msg):
            self.stats["setpoints_not_for_us"] += 1
            return
        q = np.array(msg.q, dtype=float)
        ok = (
            msg.type_mask == TYPE_MASK_ATTITUDE_THRUST
            and np.all(np.isfinite(q))
            and math.isfinite(msg.thrust)
            and abs(float(np.linalg.norm(q)) - 1.0) <= 1e-3
        )
        if not ok:
            self.stats["setpoints_rejected"] += 1
            return
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        last = self._last_sp_ms.get(sender)
        if last is not None and msg.time_boot_ms < last:
            self.stats["setpoints_stale"] += 1  # reordered: a setpoint is never applied after a newer one
            return
        self._last_sp_ms[sender] = msg.time_boot_ms
        phi, theta = quaternion_to_attitude(q)
        thrust = thrust_from_command(min(max(float(msg.thrust), 0.0), 1.0), self.hover, self.params.g)
        self.vehicle.setpoint(np.array([thrust, phi, theta]), now)
        self._hold_target = None
        self._last_setpoint = now
        self.stats["setpoints_applied"] += 1

    def _param(self, name: str) -> tuple[float, int] | None:
        m = self.m
        if name == HOVER_PARAMS[self.kind]:
            return self.hover, m.MAV_PARAM_TYPE_REAL32
        if self.kind == "ardupilot" and name == GUIDED_OPTIONS_PARAM:
            return float(self.guided_options), m.MAV_PARAM_TYPE_INT32  # ArduPilot: the integer's float value
        return None

    def _on_param_request(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        raw = msg.param_id
        name = (raw.decode("ascii", "replace") if isinstance(raw, bytes) else str(raw)).rstrip("\x00")
        found = self._param(name)
        if found is None:
            self.stats["params_unknown"] += 1
            return
        value, ptype = found
        reply = self.m.MAVLink_param_value_message(name.encode(), value, ptype, 2, 0)
        self._queue.append(self.codec.encode(reply))
        self.stats["params_tx"] += 1

    def _on_command(self, msg: Any) -> None:
        if not self._for_us(msg):
            return
        self.stats["commands_rx"] += 1
        m = self.m
        accepted = msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL
        result = m.MAV_RESULT_ACCEPTED if accepted else m.MAV_RESULT_UNSUPPORTED
        self._queue.append(self.codec.encode(m.MAVLink_command_ack_message(msg.command, result)))

    # -- outbound + physics ------------------------------------------------------------------------
    def step(self, now: float) -> list[bytes]:
        """Advance the physics to ``now``; return the datagrams due (heartbeat, odometry, replies)."""
        m = self.m
        self.codec.clock(signing_time(now))
        if self.offboard and self._last_setpoint is not None and now - self._last_setpoint > self.offboard_timeout:
            self._engage_hold(now)  # offboard lost (COM_OF_LOSS_T / GUID_TIMEOUT): hold position
        if not self.offboard:
            self._hold(now)
        self.vehicle.advance(now)
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + self.HEARTBEAT_PERIOD_S
            autopilot = m.MAV_AUTOPILOT_PX4 if self.kind == "px4" else m.MAV_AUTOPILOT_ARDUPILOTMEGA
            base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_SAFETY_ARMED
            custom = CUSTOM_MODE[self.kind] if self.offboard else 0
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, autopilot, base, custom, m.MAV_STATE_ACTIVE, 3)
            self._queue.append(self.codec.encode(hb))
            self.stats["heartbeats_tx"] += 1
        x = self.vehicle.odometry(now)
        if x is not None:
            self._delayed.append((now, now + self.latency, x))
        while self._delayed and self._delayed[0][1] <= now:
            t_meas, _, x = self._delayed.popleft()
            self._queue.extend(self._odometry(x, t_meas))
            self.stats["odometry_tx"] += 1
            self.stats["odometry_lag_us"] += round((now - t_meas) * 1e6)
        out, self._queue = self._queue, []
        return out

    def outgoing(self) -> list[bytes]:
        """The replies queued by what was received (parameters, acks, TIMESYNC), sent at once by the shell, as
        an autopilot answers from its receive thread; :meth:`step` sends them too."""
        out, self._queue = self._queue, []
        return out

    def next_due(self) -> float | None:
        """When the oldest delayed odometry is due (None: none is waiting)."""
        return self._delayed[0][1] if self._delayed else None

    def _hold(self, now: float) -> None:
        assert self._hold_target is not None
        dt = now - self._last_hold_t
        if dt <= 0:
            return
        self._last_hold_t = now
        zero = np.zeros(3)
        u = self._hold_pid.update(dt, self.vehicle.truth(), Reference(self._hold_target, zero, zero))
        self.vehicle.setpoint(u, now)

    def _odometry(self, x: np.ndarray, now: float) -> list[bytes]:
        """The messages of the state ``x`` measured at ``now`` (its stamps)."""
        m = self.m
        p, v, q = ned_from_state(x)
        if self.odometry_form == "odometry":
            v_body = quat_to_matrix(q).T @ v  # child_frame_id BODY_FRD: the velocity in the body frame
            cov = [math.nan] + [0.0] * 20  # NaN first: covariance unknown (MAVLink ODOMETRY)
            msg = m.MAVLink_odometry_message(
                round((now - self.t0) * 1e6),
                m.MAV_FRAME_LOCAL_NED,
                m.MAV_FRAME_BODY_FRD,
                *(float(c) for c in p),
                [float(c) for c in q],
                *(float(c) for c in v_body),
                0.0,
                0.0,
                0.0,
                cov,
                cov,
                0,
                m.MAV_ESTIMATOR_TYPE_MOCAP,
                100,
            )
            return [self.codec.encode(msg)]
        ms = self._boot_ms(now)
        # ATTITUDE first so the LOCAL_POSITION_NED that follows finds its pair
        roll, pitch, yaw = float(x[6]), -float(x[7]), math.pi / 2
        att = m.MAVLink_attitude_message(ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
        lpn = m.MAVLink_local_position_ned_message(ms, *(float(c) for c in p), *(float(c) for c in v))
        return [self.codec.encode(att), self.codec.encode(lpn)]


async def run_sim_autopilot(
    core: SimAutopilot,
    endpoint: Endpoint,
    *,
    clock: Callable[[], float] = time.time,
    stop: asyncio.Event | None = None,
    ready: Callable[[dict[str, Any]], None] | None = None,
    install_signals: bool = True,
) -> dict[str, Any]:
    """Serve ``core`` on ``endpoint`` until SIGTERM/SIGINT (or ``stop``); returns the stats (the caller prints
    them)."""
    stop = stop or asyncio.Event()
    by_signal = False

    def on_signal() -> None:
        nonlocal by_signal
        by_signal = True
        stop.set()

    def reply() -> None:
        for d in core.outgoing():
            link.send(d)

    def on_datagram(data: bytes) -> bool:
        accepted = core.receive(data, clock())
        asyncio.get_running_loop().call_soon(reply)  # once the transport knows the peer (udpin)
        return accepted

    link = UdpTransport(endpoint, on_datagram)
    with contextlib.ExitStack() as stack:
        if install_signals:
            stack.enter_context(on_stop_signals(on_signal))
        await link.open()
        try:
            if ready:
                ready(
                    {
                        "event": "ready",
                        "service": "sim-autopilot",
                        "mavlink": str(endpoint),
                        "bind": link.local,
                        "autopilot": core.kind,
                        "odometry": core.odometry_form,
                        "signing": core.codec.signing,
                        "latency_ms": core.latency * 1e3,
                    }
                )
            loop = asyncio.get_running_loop()
            period = core.vehicle.sensor_period
            next_t = loop.time()
            while not stop.is_set():
                for d in core.step(clock()):
                    link.send(d)
                if loop.time() >= next_t:
                    next_t += period
                if next_t - loop.time() < -0.5:  # fell far behind (suspended?): do not burst to catch up
                    next_t = loop.time()
                delay = next_t - loop.time()
                due = core.next_due()
                if due is not None:  # a delayed odometry falls due before the next tick: wake for it
                    delay = min(delay, due - clock())
                if delay > 0:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(stop.wait(), delay)
                else:
                    await asyncio.sleep(0)
        finally:
            link.close()
    return {
        "event": "stats",
        "service": "sim-autopilot",
        **dict(core.stats),
        **{f"link_{k}": v for k, v in link.stats.items()},
        "signal": by_signal,
        "offboard": core.offboard,
    }


def build(
    now: float,
    *,
    cfg: AgentConfig,
    kind: str = "px4",
    hover_thrust: float | None = None,
    odometry: str | None = None,
    signing_key: bytes | None = None,
    offboard_timeout: float = 1.0,
    latency: float = 0.0,
) -> SimAutopilot:
    """A :class:`SimAutopilot` around the simulated vehicle ``cfg`` describes (mission start, plant, wind,
    sensor rate and noise, seed), exactly as ``uav fly`` would simulate it."""
    return SimAutopilot(
        sim_vehicle(cfg, now),
        now,
        kind=kind,
        hover_thrust=hover_thrust,
        odometry=odometry,
        signing_key=signing_key,
        offboard_timeout=offboard_timeout,
        latency=latency,
    )


__all__ = ["ODOMETRY_FORMS", "SimAutopilot", "build", "run_sim_autopilot"]
