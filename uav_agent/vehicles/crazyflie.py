"""The Crazyflie behind :class:`~uav_agent.vehicles.interface.VehicleIO`, sans-IO (cflib's units and sign conventions).

The adapter never touches the radio: :class:`uav_agent.vehicles.drivers.CrazyflieDriver` sets up the log blocks it
declares (:meth:`CrazyflieVehicle.log_blocks`), hands it the records cflib decodes (:meth:`~CrazyflieVehicle.on_log`)
and sends what it returns (:meth:`~CrazyflieVehicle.take_setpoints`) with ``cf.commander.send_setpoint``.

Conventions (``docs/vehicles.md`` has the sources):

* **Frames.** Our x and y are the Crazyflie's world x and y (both frames z up, right-handed); the body frame
  is x forward, y left, z up. ``stateEstimate.x/y/z`` (m) and ``vx/vy/vz`` (m/s) are world-frame, as our p, v.
* **Attitude.** ``stateEstimate.roll`` is the right-handed roll about body x; ``stateEstimate.pitch`` is the
  firmware's *legacy* pitch, the negative of the right-handed pitch (kalman_core: ``.pitch = -pitch``, positive
  = nose up). ``send_setpoint(roll, pitch, ...)`` takes degrees and cflib puts ``-pitch`` on the wire, which the
  firmware compares with that legacy pitch: so cflib's ``pitch`` argument is the right-handed pitch (positive =
  nose down = thrust tilted to +x), and its ``roll`` the right-handed roll (positive = right side down = thrust
  tilted to -y). At yaw 0 both are exactly our theta and phi. At another yaw the tilt is rotated into the
  body's heading through the thrust axis of Eq. 1, both ways, so what Eq. 1 sees (the thrust direction in the
  world) is what the Crazyflie flies.
* **Yaw.** Eq. 1 has none: the yaw rate sent is 0, so the firmware holds the heading it had when its thrust
  started (place the Crazyflie facing its world +x).
* **Thrust.** cflib's thrust is an integer in 10001..60000; ``thrust = hover * T / g``
  (:func:`uav_agent.vehicles.drivers.thrust_command`), rounded and clipped, with ``hover`` = 36000 by default (the
  firmware's hover base thrust, posCtlPid.thrustBase). Linear because with battery compensation the firmware
  treats the command as thrust (65536 = 60 g, motors.c). The legacy commander ignores thrust until it has seen
  a setpoint with thrust 0 (crtp_commander_rpyt.c: ``thrustLocked``), so the first setpoint sent is all zeros.
* **External pose.** Motion capture goes to the Crazyflie (``cf.extpos.send_extpose``) for its estimator to fuse,
  and the state comes back through stateEstimate: :meth:`CrazyflieVehicle.external_pose` queues one.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from uav_agent.vehicles.conventions import thrust_axis, thrust_command
from uavedge.arrays import ArrayLike, Vec
from uavedge.model import hover_state, tilt_for
from uavedge.params import CRAZYFLIE, VehicleParams

THRUST_MIN = 10001  # cflib: "10001 (next to no power)"
THRUST_MAX = 60000  # cflib: "60000 (full power)"; the firmware caps at MAX_THRUST = 60000
HOVER_THRUST = 36000  # the firmware's hover base thrust (position_controller_pid.c, posCtlPid.thrustBase)
POSE_BLOCK = "uavedge_pose"
ATTITUDE_BLOCK = "uavedge_att"
TIMESTAMP_MOD = 1 << 24  # cflib's log timestamps: 24 bits of ms
ATTITUDE_MATCH_MS = 100  # a pose record pairs with an attitude record at most this far apart
STATE_TIMEOUT_S = 0.5  # no state for this long: stop commanding (the firmware's watchdog levels, then stops)


@dataclass(frozen=True)
class LogBlock:
    """One cflib log configuration: ``LogConfig(name, period_in_ms)`` with these (variable, C type) pairs.
    A block carries at most 26 bytes (cflib's LogConfig.MAX_LEN): 6 floats fit, 8 do not, hence two blocks."""

    name: str
    period_ms: int
    variables: tuple[tuple[str, str], ...]


def _rot_z(yaw: float) -> Vec:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def setpoint_to_cflib(
    u: ArrayLike, yaw: float = 0.0, hover: float = HOVER_THRUST, p: VehicleParams = CRAZYFLIE
) -> tuple[float, float, float, int]:
    """u = [T, phi, theta] and the vehicle's yaw (rad) -> ``send_setpoint(roll, pitch, yawrate, thrust)``
    arguments in cflib's units: degrees, degrees, deg/s (0: hold the heading), an integer thrust."""
    uu = np.asarray(u, dtype=float)
    axis_body = _rot_z(-yaw) @ thrust_axis(float(uu[1]), float(uu[2]), p)
    _, roll, pitch = tilt_for(axis_body)
    thrust = round(min(max(thrust_command(float(uu[0]), hover, p.g), THRUST_MIN), THRUST_MAX))
    return math.degrees(float(roll)), math.degrees(float(pitch)), 0.0, thrust


def attitude_from_cflib(roll_deg: float, pitch_deg: float, yaw_deg: float, p: VehicleParams = CRAZYFLIE) -> Vec:
    """``stateEstimate.roll/pitch/yaw`` (degrees; pitch the legacy one) -> our (phi, theta)."""
    yaw = math.radians(yaw_deg)
    axis_world = _rot_z(yaw) @ thrust_axis(math.radians(roll_deg), -math.radians(pitch_deg), p)
    _, phi, theta = tilt_for(axis_world)
    return np.array([phi, theta])


COUNTERS = (
    "log_rx",
    "log_unknown_block",
    "log_invalid",
    "log_stale",
    "odometry_rx",
    "setpoints_tx",
    "setpoints_held",
    "extpose_tx",
)


class CrazyflieVehicle:
    """The agent's side of a Crazyflie (sans-IO VehicleIO): the newest stateEstimate in, legacy RPYT setpoints
    out. Setpoints are held until a state has arrived within STATE_TIMEOUT_S (never from a frozen state); the
    first one sent unlocks the thrust (all zeros).
    ``truth()`` is the newest measurement."""

    def __init__(
        self,
        now: float,
        *,
        x0: ArrayLike | None = None,
        hover_thrust: float | None = None,
        params: VehicleParams = CRAZYFLIE,
        log_rate: float = 50.0,
    ) -> None:
        self.hover = HOVER_THRUST if hover_thrust is None else float(hover_thrust)
        if not THRUST_MIN <= self.hover <= THRUST_MAX:
            raise ValueError(f"hover thrust: a cflib thrust in {THRUST_MIN}..{THRUST_MAX}, got {hover_thrust}")
        self.params = params
        # cflib counts log periods in 10 ms units (1..254)
        self.period_ms = int(min(max(round(1000.0 / log_rate / 10.0), 1), 254) * 10)
        self.stats: Counter[str] = Counter(dict.fromkeys(COUNTERS, 0))
        self.x: Vec = hover_state() if x0 is None else np.array(x0, dtype=float)
        self._fresh: Vec | None = None
        self.have_state = False
        self._state_t = -math.inf  # when the newest state arrived
        self._log_now = now
        self.yaw = 0.0  # rad, the newest stateEstimate.yaw
        self._attitude: tuple[int, Vec] | None = None  # (timestamp ms, [phi, theta])
        self._last_pose_ms: int | None = None
        self._unlocked = False
        self._setpoints: list[tuple[float, float, float, int]] = []
        self._extpose: list[tuple[tuple[float, float, float], tuple[float, float, float, float]]] = []

    def log_blocks(self) -> list[LogBlock]:
        pose = tuple((f"stateEstimate.{v}", "float") for v in ("x", "y", "z", "vx", "vy", "vz"))
        att = tuple((f"stateEstimate.{v}", "float") for v in ("roll", "pitch", "yaw"))
        return [LogBlock(POSE_BLOCK, self.period_ms, pose), LogBlock(ATTITUDE_BLOCK, self.period_ms, att)]

    # -- inbound -----------------------------------------------------------------------------------
    def on_log(self, block: str, timestamp_ms: int, data: dict[str, float], now: float) -> None:
        """One record of a log block as cflib decodes it (``data_received_cb(timestamp, data, logconf)``)."""
        self.stats["log_rx"] += 1
        self._log_now = now
        try:
            if block == ATTITUDE_BLOCK:
                r, p, y = (float(data[f"stateEstimate.{k}"]) for k in ("roll", "pitch", "yaw"))
                if not all(map(math.isfinite, (r, p, y))):
                    raise ValueError("not finite")
                self.yaw = math.radians(y)
                self._attitude = (int(timestamp_ms), attitude_from_cflib(r, p, y, self.params))
            elif block == POSE_BLOCK:
                pv = np.array([float(data[f"stateEstimate.{k}"]) for k in ("x", "y", "z", "vx", "vy", "vz")])
                if not np.all(np.isfinite(pv)):
                    raise ValueError("not finite")
                self._on_pose(int(timestamp_ms), pv)
            else:
                self.stats["log_unknown_block"] += 1
        except (KeyError, TypeError, ValueError):
            self.stats["log_invalid"] += 1

    def _on_pose(self, ts: int, pv: Vec) -> None:
        last = self._last_pose_ms
        if last is not None and (ts == last or (ts - last) % TIMESTAMP_MOD >= TIMESTAMP_MOD // 2):
            self.stats["log_stale"] += 1  # not newer (24-bit wrap-around aware)
            return
        att = self._attitude
        if att is None or min((ts - att[0]) % TIMESTAMP_MOD, (att[0] - ts) % TIMESTAMP_MOD) > ATTITUDE_MATCH_MS:
            return  # no attitude to pair it with yet
        self._last_pose_ms = ts
        x = np.concatenate([pv, att[1]])
        self.x = x
        self._fresh = x
        self.have_state = True
        self._state_t = self._log_now
        self.stats["odometry_rx"] += 1

    # -- VehicleIO -----------------------------------------------------------------------------------
    def advance(self, now: float) -> None:
        """A real vehicle advances by itself."""

    def odometry(self, now: float) -> Vec | None:
        x, self._fresh = self._fresh, None
        return x

    def measured_at(self, now: float) -> float:
        """The newest state's arrival time (cflib's log timestamp is the Crazyflie's own millisecond tick, which
        nothing maps to the agent's clock: the radio latency is not in the loop age)."""
        return self._state_t if self.have_state else now

    def setpoint(self, u: Vec, now: float) -> None:
        if not self.have_state or now - self._state_t > STATE_TIMEOUT_S:
            self.stats["setpoints_held"] += 1
            return
        if not self._unlocked:  # the legacy commander's thrust lock opens on a zero-thrust setpoint
            self._setpoints.append((0.0, 0.0, 0.0, 0))
            self._unlocked = True
        self._setpoints.append(setpoint_to_cflib(u, self.yaw, self.hover, self.params))
        self.stats["setpoints_tx"] += 1

    def truth(self) -> Vec:
        return self.x

    # -- outbound ------------------------------------------------------------------------------------
    def take_setpoints(self, now: float) -> list[tuple[float, float, float, int]]:
        out, self._setpoints = self._setpoints, []
        return out

    def external_pose(self, position: ArrayLike, quaternion_xyzw: ArrayLike) -> None:
        """Queue a motion-capture pose (our frame = the Crazyflie's world; quaternion x, y, z, w as cflib takes
        it) for ``cf.extpos.send_extpose``."""
        p = tuple(float(v) for v in np.asarray(position, dtype=float)[:3])
        q = tuple(float(v) for v in np.asarray(quaternion_xyzw, dtype=float)[:4])
        self._extpose.append(((p[0], p[1], p[2]), (q[0], q[1], q[2], q[3])))
        self.stats["extpose_tx"] += 1

    def take_extpose(self) -> list[tuple[tuple[float, float, float], tuple[float, float, float, float]]]:
        out, self._extpose = self._extpose, []
        return out


__all__ = [
    "ATTITUDE_BLOCK",
    "HOVER_THRUST",
    "POSE_BLOCK",
    "THRUST_MAX",
    "THRUST_MIN",
    "CrazyflieVehicle",
    "LogBlock",
    "attitude_from_cflib",
    "setpoint_to_cflib",
]
